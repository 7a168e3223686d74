"""``need_loss=False``: the same views on every path, ``reg_loss`` None, and the loss's operators not run.

For inference, where nothing reads the regularization loss (``FoPASM``, ``fopasm.wrap``'s backbones and
the LFX example take the flag, as ``nn.MultiheadAttention`` takes ``need_weights``).
"""

import sys
from pathlib import Path

import pytest
import timm
import torch
from test_core import ABLATIONS, randn, randomize
from torch.utils._python_dispatch import TorchDispatchMode

import fopasm
from fopasm import FoPASM, ManifoldSubspace
from fopasm import block as block_module

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from lfx.models import build_lfx


class OpCount(TorchDispatchMode):
    """aten operators dispatched, views included."""

    def __init__(self):
        super().__init__()
        self.n = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.n += 1
        return func(*args, **(kwargs or {}))


def run(block, center, aux, need_loss, grad, seed=5):
    """The block's output and, with ``grad``, the gradients of its views' sum (inputs and parameters)."""
    center, aux = center.clone().requires_grad_(grad), aux.clone().requires_grad_(grad)
    torch.manual_seed(seed)  # the same dropout draws in both runs
    with torch.set_grad_enabled(grad):
        out = block(center, aux, need_loss=need_loss)
    if not grad:
        return out, []
    inputs = [center, aux, *(p for p in block.parameters() if p.requires_grad)]
    grads = torch.autograd.grad(out.center.sum() + out.aux.sum(), inputs, allow_unused=True)
    return out, grads


PATHS = [  # (impl, training, gradients on): the inference form, the flat and the blocked paths
    ("auto", False, False), ("flat", False, False), ("blocked", False, False),
    ("flat", True, True), ("blocked", True, True), ("flat", False, True), ("blocked", False, True),
]


@pytest.mark.parametrize("options", [*ABLATIONS, {"checkpoint": True}, {"drop": 0.0}])
@pytest.mark.parametrize("impl, training, grad", PATHS)
def test_views_and_gradients_are_those_with_the_loss(options, impl, training, grad):
    block = randomize(FoPASM(16, **options), 2).train(training)
    center, aux = randn(0, 2, 16, 6, 5, dtype=torch.float32), randn(1, 2, 3, 16, 6, 5, dtype=torch.float32)
    with fopasm.impl(impl):
        with_loss, want_grads = run(block, center, aux, True, grad)
        without, got_grads = run(block, center, aux, False, grad)
    assert without.reg_loss is None and with_loss.reg_loss is not None
    torch.testing.assert_close(without.center, with_loss.center, rtol=0, atol=0)
    torch.testing.assert_close(without.aux, with_loss.aux, rtol=0, atol=0)
    for got, want in zip(got_grads, want_grads, strict=True):
        assert (got is None) == (want is None)
        if got is not None:
            torch.testing.assert_close(got, want, rtol=0, atol=0)


@pytest.mark.parametrize("impl, grad, path", [("auto", False, "infer_block"), ("flat", True, "flat_block"),
                                               ("blocked", False, "forward_factored"),
                                               ("blocked", True, "forward_factored")])
def test_the_loss_is_not_computed(count_calls, impl, grad, path):
    """Every path runs fewer operators without the loss (taking the path counted)."""
    calls = count_calls(ManifoldSubspace, path) if path == "forward_factored" else count_calls(block_module, path)
    block = randomize(FoPASM(32), 0).train(grad)
    center = randn(0, 2, 32, 8, 8, dtype=torch.float32)
    aux = randn(1, 2, 4, 8, 8, 32, dtype=torch.float32).movedim(-1, -3)  # token views, as LFX's hub hands them
    counts = {}
    for need_loss in (True, False):
        with fopasm.impl(impl), torch.set_grad_enabled(grad), OpCount() as ops:
            block(center, aux, need_loss=need_loss)
        counts[need_loss] = ops.n
    assert len(calls) == 2
    assert counts[False] < counts[True] - 3, counts


def test_lfx_logits_are_the_same_and_its_loss_none():
    torch.manual_seed(0)
    model = build_lfx("seg", "b0", num_views=3, num_classes=5, gamma_init=0.5).eval()
    views = torch.randn(2, 3, 3, 64, 64)
    with torch.no_grad():
        want, got = model(views), model(views, need_loss=False)
    assert got.reg_loss is None and want.reg_loss.ndim == 0
    torch.testing.assert_close(got.logits, want.logits, rtol=0, atol=0)


def test_wrapped_timm_backbone_returns_no_loss_and_the_same_maps():
    torch.manual_seed(0)
    lf = fopasm.wrap(timm.create_model("resnet18", features_only=True), num_views=3, gamma_init=0.5).eval()
    views = torch.randn(1, 3, 3, 64, 64)
    with torch.no_grad():
        want, got = lf(views), lf(views, need_loss=False)
    assert got.reg_loss is None and want.reg_loss.ndim == 0
    for g, w in zip(got.center + got.aux, want.center + want.aux, strict=True):
        torch.testing.assert_close(g, w, rtol=0, atol=0)
