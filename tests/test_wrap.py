"""fopasm.wrap on real timm and torchvision backbones with random weights and small inputs."""

from __future__ import annotations

import copy
import re
import subprocess
import sys
from pathlib import Path

import pytest
import timm
import torch
import torchvision.models as tvm
from torch import nn

from fopasm import FoPASMError
from fopasm.adapters import (
    adapter_parameter_counts,
    freeze_backbone,
    load_adapter,
    print_trainable_parameters,
    save_adapter,
)
from fopasm.wrap import to_nchw, wrap

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
SIZE = (64, 96)


def tiny_swin() -> nn.Module:
    return timm.create_model("swin_tiny_patch4_window7_224", img_size=SIZE, window_size=2, embed_dim=16,
                             depths=(1, 1, 1, 1), num_heads=(1, 1, 1, 1))


# (id, builder, aux paths it supports)
BACKBONES = {
    "timm-pvt_v2_b0": (lambda: timm.create_model("pvt_v2_b0", num_classes=0), ("shared", "downsample")),
    "timm-convnext_atto-features": (lambda: timm.create_model("convnext_atto", features_only=True),
                                    ("shared", "downsample")),
    "timm-resnet18-features": (lambda: timm.create_model("resnet18", features_only=True), ("shared",)),
    "timm-swin": (tiny_swin, ("shared", "downsample")),
    "tv-resnet18": (tvm.resnet18, ("shared",)),
    "tv-mobilenet_v3_small": (tvm.mobilenet_v3_small, ("shared",)),
}
CASES = [(name, path) for name, (_, paths) in BACKBONES.items() for path in paths]


def views(b: int = 2, s: int = 3, seed: int = 0) -> torch.Tensor:
    return torch.rand(b, s, 3, *SIZE, generator=torch.Generator().manual_seed(seed))


def stage_outputs(backbone: nn.Module, x: torch.Tensor, model) -> list[torch.Tensor]:
    """The plain backbone's stage outputs (NCHW), read with our own hooks."""
    modules, got = dict(backbone.named_modules()), {}
    handles = [modules[s.name].register_forward_hook(lambda m, a, o, n=s.name: got.__setitem__(n, o))
               for s in model.stages]
    try:
        backbone(x)
    finally:
        for h in handles:
            h.remove()
    return [to_nchw(got[s.name], s.layout, tuple(x.shape[-2:]), s.stride) for s in model.stages]


def perturb(model) -> None:
    """Make every adapter parameter non-zero, so the wrap is no longer the identity."""
    gen = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for p in model.adapters.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=gen))


@pytest.mark.parametrize(("name", "aux_path"), CASES)
def test_fresh_wrap_is_the_backbone(name: str, aux_path: str) -> None:
    backbone = BACKBONES[name][0]().eval()
    keys = list(backbone.state_dict())
    model = wrap(backbone, num_views=3, aux_path=aux_path)
    assert list(backbone.state_dict()) == keys  # checkpoints keep loading
    assert all(k.startswith(("backbone.", "adapters.")) for k in model.state_dict())
    x = views()
    with torch.no_grad():
        out = model(x)
        center_only = stage_outputs(backbone, x[:, 0], model)
        folded = [f.unflatten(0, (2, 3)) for f in stage_outputs(backbone, x.flatten(0, 1), model)]
    assert [f.shape[-2:] for f in out.center] == [torch.Size((SIZE[0] // s, SIZE[1] // s)) for s in (4, 8, 16, 32)]
    assert [f.shape[:2] for f in out.center] == [torch.Size((2, c)) for c in model.channels]
    assert [tuple(a.shape) for a in out.aux] == [(2, 2, *f.shape[1:]) for f in out.center]
    assert out.reg_loss.dim() == 0
    if aux_path == "downsample":  # the center runs alone: bit-exact against the backbone on the center view
        assert all(torch.equal(a, b) for a, b in zip(out.center, center_only))
    else:  # views share the batch: bit-exact against the same folded batch, close to the center alone
        assert all(torch.equal(a, b[:, 0]) for a, b in zip(out.center, folded))
        assert all(torch.equal(a, b[:, 1:]) for a, b in zip(out.aux, folded))
        for a, b in zip(out.center, center_only):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(("name", "aux_path"), CASES)
def test_gradients_reach_adapters_and_round_trip(name: str, aux_path: str, tmp_path: Path) -> None:
    model = wrap(BACKBONES[name][0](), num_views=3, aux_path=aux_path)
    out = model(views())
    (sum(f.square().mean() for f in out.center) + out.reg_loss).backward()
    grads = {n: p.grad for n, p in model.adapters.named_parameters()}
    assert all(g is not None and torch.isfinite(g).all() for g in grads.values())
    assert all(grads[f"blocks.{k}.subspace.gamma"].abs() > 0 for k in range(4))
    assert all(grads[f"fusion.{k}.proj.weight"].abs().sum() > 0 for k in range(4))
    assert grads["blocks.0.subspace.down.weight"].abs().sum() > 0  # through reg_loss

    perturb(model)
    model.eval()
    path = save_adapter(model, tmp_path / "adapter.safetensors")
    other = wrap(BACKBONES[name][0](), num_views=3, aux_path=aux_path).eval()
    other.backbone.load_state_dict(model.backbone.state_dict())
    meta = load_adapter(other, path)
    assert meta["channels"] == model.channels and meta["num_views"] == 3
    with torch.no_grad():
        a, b = model(views(seed=1)), other(views(seed=1))
    assert all(torch.equal(x, y) for x, y in zip(a.center + a.aux, b.center + b.aux))


@pytest.mark.parametrize("name", ["timm-swin", "tv-resnet18"])
def test_a_training_step_keeps_nothing_alive(name: str) -> None:
    """A wrapped backbone's training step frees its blocks' outputs once dropped (a reference cycle through
    autograd's graph would leak them every step): a backbone with NHWC stage maps (timm's Swin) and one with
    NCHW maps."""
    import gc
    import weakref

    model = wrap(BACKBONES[name][0](), num_views=3).train()
    refs = []
    hooks = [blk.register_forward_hook(lambda m, a, out: refs.extend(weakref.ref(t) for t in out))
             for blk in model.adapters.blocks.values()]
    out = model(views())
    (sum(f.square().mean() for f in out.center) + out.reg_loss).backward()
    for h in hooks:
        h.remove()
    del out
    gc.collect()
    assert len(refs) == 12 and [r() for r in refs if r() is not None] == []


@pytest.mark.parametrize("name", ["tv-resnet18", "timm-swin"])
def test_unwrap_restores_the_backbone(name: str) -> None:
    backbone = BACKBONES[name][0]().eval()
    x = views()[:, 0]
    with torch.no_grad():
        before = backbone(x)
    model = wrap(backbone, num_views=3)
    perturb(model)
    with torch.no_grad():
        assert torch.equal(backbone(x), before)  # called on its own, the backbone is unchanged while wrapped
        model(views())
    assert model.unwrap() is backbone
    assert all(not m._forward_hooks for m in backbone.modules())
    with torch.no_grad():
        assert torch.equal(backbone(x), before)
    with pytest.raises(FoPASMError, match="unwrapped"):
        model(views())
    wrap(backbone, num_views=3)  # can be wrapped again


def test_failed_wrap_leaves_backbone_untouched() -> None:
    backbone = tvm.resnet18()
    with pytest.raises(FoPASMError, match="downsampling layer.*layer1"):
        wrap(backbone, num_views=3, aux_path="downsample")
    with pytest.raises(FoPASMError, match="unknown option"):
        wrap(backbone, num_views=3, ranks=4)
    with pytest.raises(FoPASMError, match="rank"):
        wrap(backbone, num_views=3, rank=0)  # fails while building the blocks
    with pytest.raises(FoPASMError, match="num_views"):
        wrap(backbone, num_views=1)
    assert all(not m._forward_hooks for m in backbone.modules())
    model = wrap(backbone, num_views=3)
    with pytest.raises(FoPASMError, match="already wrapped"):
        wrap(backbone, num_views=3)
    model.unwrap()


def test_bad_input_is_named_before_computation() -> None:
    model = wrap(tvm.resnet18(), num_views=3)
    calls = []
    model.backbone.register_forward_pre_hook(lambda m, a: calls.append(1))
    with pytest.raises(FoPASMError, match=r"s >= 2"):
        model(torch.rand(1, 1, 3, 64, 64))
    with pytest.raises(FoPASMError, match="3-channel images, got 4 channels"):
        model(torch.rand(1, 3, 4, 64, 64))
    with pytest.raises(FoPASMError, match="too small.*32x32"):
        model(torch.rand(1, 3, 3, 64, 16))
    with pytest.raises(FoPASMError, match=r"\(b, s, 3, h, w\)"):
        model(torch.rand(3, 3, 64, 64))
    with pytest.raises(TypeError, match="floating point"):
        model(torch.zeros(1, 3, 3, 64, 64, dtype=torch.uint8))
    assert calls == []
    fixed = wrap(tvm.resnet18(), num_views=3, fusion=lambda c: FirstAux())
    with pytest.raises(FoPASMError, match="num_views=3"):
        fixed(torch.rand(1, 5, 3, 64, 64))


class FirstAux(nn.Module):
    """A user fusion: the center plus the first auxiliary view."""

    def forward(self, center: torch.Tensor, aux: torch.Tensor) -> torch.Tensor:
        return center + aux[:, 0]


def test_list_of_views_equals_stacked_tensor() -> None:
    model = wrap(timm.create_model("resnet18", features_only=True), num_views=3).eval()
    x = views()
    with torch.no_grad():
        a, b = model(x), model([x[:, i] for i in range(3)])
    assert all(torch.equal(u, v) for u, v in zip(a.center, b.center))


def test_light_field_information_reaches_center_only_with_fusion() -> None:
    x = views()
    x2 = x.clone()
    x2[:, 1:] = torch.rand(x2[:, 1:].shape, generator=torch.Generator().manual_seed(3))  # other aux views
    for fusion, depends in (("none", False), ("light", True), ("full", True)):
        model = wrap(timm.create_model("pvt_v2_b0", num_classes=0), num_views=3, aux_path="downsample",
                     fusion=fusion, drop=0.0)
        perturb(model)
        with torch.no_grad():
            a, b = model(x), model(x2)
        same = all(torch.equal(u, v) for u, v in zip(a.center, b.center))
        assert same != depends, fusion


def test_parameter_counts_and_stage_subset() -> None:
    model = wrap(timm.create_model("pvt_v2_b0", num_classes=0), num_views=5)
    counts = adapter_parameter_counts(model)
    assert counts["fusion"] == sum(3 * c for c in (32, 64, 160, 256))
    assert counts["fopasm"] == sum(p.numel() for p in model.adapters.blocks.parameters()) > 0
    full = adapter_parameter_counts(wrap(timm.create_model("pvt_v2_b0"), num_views=5, fusion="full"))
    assert full["fusion"] == sum(2 * c * c + c for c in (32, 64, 160, 256))
    partial = wrap(timm.create_model("pvt_v2_b0"), num_views=5, at_stages=(2, 3))
    assert sorted(partial.adapters.blocks) == ["2", "3"]
    assert partial(torch.rand(1, 5, 3, 64, 64)).reg_loss.dim() == 0


def test_freeze_backbone_keeps_batchnorm_statistics(capsys) -> None:
    model = freeze_backbone(wrap(tvm.resnet18(), num_views=3)).train()
    stats = {k: v.clone() for k, v in model.backbone.state_dict().items() if "running" in k}
    out = model(views())
    (sum(f.mean() for f in out.center) + out.reg_loss).backward()
    assert all(torch.equal(v, model.backbone.state_dict()[k]) for k, v in stats.items())
    assert not model.backbone.bn1.training and model.adapters.training
    assert all(p.grad is None for p in model.backbone.parameters())
    line = print_trainable_parameters(model)
    assert capsys.readouterr().out.strip() == line
    trainable = sum(p.numel() for p in model.adapters.parameters())
    total = sum(p.numel() for p in model.parameters())
    assert line == f"trainable params: {trainable:,d} || all params: {total:,d} || trainable%: {100 * trainable / total:.4f}"
    assert re.fullmatch(r"trainable params: [\d,]+ \|\| all params: [\d,]+ \|\| trainable%: \d+\.\d{4}", line)


def test_strict_load_names_keys(tmp_path: Path, monkeypatch) -> None:
    model = wrap(timm.create_model("resnet18", features_only=True), num_views=3)
    path = save_adapter(model, tmp_path / "a.safetensors")
    other = wrap(timm.create_model("resnet18", features_only=True), num_views=3, rank=4)
    with pytest.raises(FoPASMError, match="block_options"):
        load_adapter(other, path)
    # the same config but a different state: strict key check names missing, unexpected, mismatched
    state = dict(model.adapters.state_dict())
    state["blocks.0.subspace.down.weight"] = torch.zeros(1, 1, 1, 1)
    state["extra"] = torch.zeros(1)
    del state["fusion.3.proj.bias"]
    import safetensors.torch as st

    st.save_file(state, str(tmp_path / "b.safetensors"), metadata={"fopasm": __import__("json").dumps(model.config)})
    before = copy.deepcopy(model.adapters.state_dict())
    with pytest.raises(FoPASMError) as info:
        load_adapter(model, tmp_path / "b.safetensors")
    msg = str(info.value)
    assert "missing keys ['fusion.3.proj.bias']" in msg and "unexpected keys ['extra']" in msg
    assert "blocks.0.subspace.down.weight: file (1, 1, 1, 1), model (8, 64, 1, 1)" in msg
    assert all(torch.equal(v, model.adapters.state_dict()[k]) for k, v in before.items())
    with pytest.raises(FileNotFoundError, match="nope"):
        load_adapter(model, tmp_path / "nope.safetensors")
    # without safetensors: torch.save, read back with weights_only=True
    from fopasm import adapters

    monkeypatch.setattr(adapters, "_st", None)
    perturb(model)
    path = save_adapter(model, tmp_path / "a.pt")
    fresh = wrap(timm.create_model("resnet18", features_only=True), num_views=3)
    load_adapter(fresh, path)
    assert all(torch.equal(v, fresh.adapters.state_dict()[k]) for k, v in model.adapters.state_dict().items())


def test_compile_fullgraph_equals_eager() -> None:
    model = wrap(timm.create_model("resnet18", features_only=True), num_views=3, drop=0.0).eval()
    perturb(model)
    x = views(b=1)
    compiled = torch.compile(model, fullgraph=True, backend="eager")
    with torch.no_grad():
        a, b = model(x), compiled(x)
    # traced, the blocks take the flat path as every device runs it; eager on the CPU takes the CPU's
    # own steps (log-sum-exp from log_softmax, W_q folded): the same equations, float32 rounding apart
    for u, v in zip(a.center + a.aux + [a.reg_loss], b.center + b.aux + [b.reg_loss]):
        torch.testing.assert_close(u, v, rtol=1e-5, atol=1e-6)


def test_exported_wrap_serves_other_image_sizes() -> None:
    """Exported with a symbolic image size, a wrap serves other image sizes (a model trained on crops,
    evaluated on whole images). tests/test_core.py compiles a block with symbolic shapes (here that
    takes ~50 s)."""
    model = wrap(timm.create_model("resnet18", features_only=True), num_views=3, drop=0.0).eval()
    perturb(model)
    h, w = torch.export.Dim("h", min=1, max=8), torch.export.Dim("w", min=1, max=8)
    program = torch.export.export(model, (views(b=1),), dynamic_shapes=({3: 32 * h, 4: 32 * w},))
    for size in [SIZE, (96, 64), (128, 160)]:  # every stage's map above 1x1 (torch's export specializes 1s)
        x = torch.rand(1, 3, 3, *size)
        with torch.no_grad():
            want, got = model(x), program.module()(x)
        for u, v in zip(got.center + got.aux + [got.reg_loss], want.center + want.aux + [want.reg_loss]):
            torch.testing.assert_close(u, v, rtol=1e-4, atol=1e-5)


def test_example_runs(tmp_path: Path) -> None:
    script = ROOT / "examples" / "wrap_backbone.py"
    assert len(script.read_text().splitlines()) < 40
    proc = subprocess.run([sys.executable, str(script), str(tmp_path / "a.safetensors")], capture_output=True,
                          text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "trainable params:" in proc.stdout and "(2, 32, 32, 40)" in proc.stdout
    assert (tmp_path / "a.safetensors").is_file()
