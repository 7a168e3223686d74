"""ONNX export (``torch.onnx.export``, its default torch.export-based exporter) runs in onnxruntime as in eager.

What a user deploys: the block, a wrapped timm / torchvision backbone and the LFX example model, exported in
eval mode and run by onnxruntime on the CPU, against the eager forward. Every adapter parameter (gamma and the
zero-initialised fusions included) is set to random values first, so an export that dropped a block would fail.
Under export the blocks take the flat path in standard operators (as under ``torch.compile``).
"""

from __future__ import annotations

import numpy as np
import onnxruntime
import pytest
import timm
import torch
import torchvision
from test_core import randomize
from torch.export import Dim

import fopasm
from fopasm.wrap import wrap


def _session(model: torch.nn.Module, args: tuple, path, names: list[str], **export) -> onnxruntime.InferenceSession:
    torch.onnx.export(model, args, str(path), input_names=names, **export)
    return onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def _check(session, feeds: dict[str, torch.Tensor], want) -> None:
    got = session.run(None, {k: v.numpy() for k, v in feeds.items()})
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g.shape == tuple(w.shape)
        np.testing.assert_allclose(g, w.numpy(), rtol=1e-4, atol=1e-4 * float(w.abs().max()))


class _Block(torch.nn.Module):
    """The block's outputs as a tuple: the new center and views, and the loss if asked for."""

    def __init__(self, block: fopasm.FoPASM, need_loss: bool) -> None:
        super().__init__()
        self.block, self.need_loss = block, need_loss

    def forward(self, center, aux):
        out = self.block(center, aux, need_loss=self.need_loss)
        return (out.center, out.aux, out.reg_loss) if self.need_loss else (out.center, out.aux)


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
@pytest.mark.parametrize("need_loss", [False, True])
def test_block_onnx_with_dynamic_batch_and_size(tmp_path, layout, need_loss):
    model = _Block(randomize(fopasm.FoPASM(32), std=0.2).eval(), need_loss)

    def inputs(b, h, w):
        aux = torch.randn(b, 4, h, w, 32).permute(0, 1, 4, 2, 3) if layout == "nhwc" else torch.randn(b, 4, 32, h, w)
        return torch.randn(b, 32, h, w), aux

    b, h, w = Dim("b", min=1, max=64), Dim("h", min=2, max=1024), Dim("w", min=2, max=1024)
    session = _session(model, inputs(2, 8, 8), tmp_path / "block.onnx", ["center", "aux"],
                       dynamic_shapes={"center": {0: b, 2: h, 3: w}, "aux": {0: b, 3: h, 4: w}})
    for shape in [(2, 8, 8), (1, 5, 7), (3, 16, 12)]:  # the export's size and two others
        center, aux = inputs(*shape)
        with torch.no_grad():
            want = model(center, aux)
        _check(session, {"center": center, "aux": aux}, want)


class _Centers(torch.nn.Module):
    def __init__(self, model) -> None:
        super().__init__()
        self.model = model

    def forward(self, views):
        return tuple(self.model(views, need_loss=False).center)


@pytest.mark.parametrize("make, aux_path", [
    (lambda: timm.create_model("pvt_v2_b0", num_classes=0), "downsample"),
    (lambda: torchvision.models.resnet18(), "shared"),
], ids=["timm-pvt_v2_b0-downsample", "torchvision-resnet18-shared"])
def test_wrapped_backbone_onnx(tmp_path, make, aux_path):
    torch.manual_seed(0)
    model = wrap(make(), num_views=3, aux_path=aux_path)
    randomize(model.adapters, std=0.2)
    model = _Centers(model).eval()
    views = torch.rand(1, 3, 3, 64, 64)
    session = _session(model, (views,), tmp_path / "wrapped.onnx", ["views"])
    with torch.no_grad():
        want = model(views)
    _check(session, {"views": views}, want)


def test_lfx_b0_onnx(tmp_path):
    from lfx.models import build_lfx

    class Logits(torch.nn.Module):
        def __init__(self, model) -> None:
            super().__init__()
            self.model = model

        def forward(self, views):
            return self.model(views, need_loss=False).logits

    torch.manual_seed(0)
    lfx = build_lfx("seg", "b0", num_views=5)
    for block in lfx.fopasm.values():
        randomize(block, std=0.2)
    model = Logits(lfx).eval()
    views = torch.randn(1, 5, 3, 64, 64)
    session = _session(model, (views,), tmp_path / "lfx.onnx", ["views"])
    with torch.no_grad():
        want = model(views)
    _check(session, {"views": views}, (want,))
