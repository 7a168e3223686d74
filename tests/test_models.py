"""LFX / CMNeXt / MiT models of examples/lfx: shapes, gradients, parameter parity, checkpoints, ablations."""

from __future__ import annotations

import pytest
import torch
from lfx.fusion import FFM, FRM
from lfx.mit import build_mit, load_mit_checkpoint, mit_stage
from lfx.models import LFX, LFXOutput, build_lfx

from fopasm import FoPASM
from fopasm.functional import angular_marker

B0 = (32, 64, 160, 256)


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def views(b: int = 2, s: int = 5, h: int = 64, w: int = 96, seed: int = 0) -> torch.Tensor:
    return torch.randn(b, s, 3, h, w, generator=torch.Generator().manual_seed(seed))


# ---------------------------------------------------------------- forward / backward


@pytest.mark.parametrize("task, classes", [("seg", 14), ("sod", 1)])
@pytest.mark.parametrize("s", [5, 3])
def test_forward_backward_reaches_every_part(task: str, classes: int, s: int) -> None:
    torch.manual_seed(0)
    # gamma != 0 so the FoP-ASM internals are on the gradient path (at gamma = 0 only gamma is).
    model = build_lfx(task, "b0", num_views=5, gamma_init=0.1)
    x = views(s=s)
    out = model(x)
    assert isinstance(out, LFXOutput)
    assert out.logits.shape == (2, classes, 64, 96)
    assert out.reg_loss.dim() == 0 and out.reg_loss.item() > 0
    (out.logits.square().mean() + out.reg_loss).backward()

    def grad_ok(p: torch.Tensor) -> bool:
        return p.grad is not None and bool(p.grad.abs().sum() > 0)

    for k in range(4):
        fop = model.fopasm[str(k)]
        assert grad_ok(fop.gamma) and grad_ok(fop.marker.proj.weight) and grad_ok(fop.subspace.down.weight)
        assert grad_ok(model.frm[k].channel_mlp[0].weight) and grad_ok(model.frm[k].spatial_mlp[0].weight)
        assert grad_ok(model.ffm[k].cross.kv[1].weight) and grad_ok(
            model.ffm[k].channel_embed.residual.weight
        )
        assert grad_ok(model.hub[k].dw_weight) and grad_ok(model.hub[k].score_weight)
        assert grad_ok(model.ppx[k][0].mlp.fc1.weight) and grad_ok(model.ppx[k][0].layer_scale_1)
        assert grad_ok(model.aux_embed[k].proj.weight)
    # The per-view weights of views the call did not use get no gradient; the used ones do.
    norm = model.aux_embed[0].norm.weight.grad
    assert bool((norm[: s - 1].abs().sum(1) > 0).all()) and bool((norm[s - 1 :] == 0).all())
    assert grad_ok(model.camera.patch_embed.proj.weight) and grad_ok(model.head.classifier.weight)


@pytest.mark.parametrize("checkpoint", [False, True])
def test_a_training_step_keeps_nothing_alive(checkpoint: bool) -> None:
    """After a training step of LFX (channels-last views, its blocks on the CPU's whole-block Function;
    with ``checkpoint`` recomputed in backward), every block's outputs are freed: a step must not leak
    memory, however many steps a run takes."""
    import gc
    import weakref

    torch.manual_seed(0)
    model = build_lfx("seg", "b0", num_views=5, gamma_init=0.1, checkpoint=checkpoint).train()
    refs = []
    hooks = [blk.register_forward_hook(lambda m, a, out: refs.extend(weakref.ref(t) for t in out))
             for blk in model.fopasm.values()]
    out = model(views(h=32, w=32))
    (out.logits.square().mean() + out.reg_loss).backward()
    for h in hooks:
        h.remove()
    del out
    gc.collect()
    assert len(refs) == 12 and [r() for r in refs if r() is not None] == []


def test_gamma_gets_gradient_at_init() -> None:
    model = build_lfx("seg", "b0", num_views=3)
    out = model(views(s=3, h=64, w=64))
    out.logits.mean().backward()
    assert all(model.fopasm[str(k)].gamma.grad.abs() > 0 for k in range(4))
    assert model.gammas() == [0.0, 0.0, 0.0, 0.0]


@pytest.mark.parametrize("h, w", [(50, 70), (96, 96), (33, 200)])
def test_any_input_size_gives_logits_at_that_size(h: int, w: int) -> None:
    model = build_lfx("sod", "b0", num_views=3).eval()
    assert model(views(b=1, s=3, h=h, w=w)).logits.shape == (1, 1, h, w)


def test_two_view_model_has_no_hub_and_runs() -> None:
    model = build_lfx("seg", "b0", num_views=2, num_classes=3)
    assert model.hub is None
    out = model(views(s=2, h=64, w=64))
    assert out.logits.shape == (2, 3, 64, 64)


def test_center_only_is_mit_plus_head() -> None:
    model = build_lfx("seg", "b0", num_classes=6, center_only=True)
    assert n_params(model) == n_params(build_mit("b0")) + n_params(model.head)
    out = model(views(s=1))
    assert out.logits.shape == (2, 6, 64, 96) and out.reg_loss.item() == 0
    model.eval()
    x = views(s=5)
    # Only the center view is read.
    torch.testing.assert_close(model(x).logits, model(x[:, :1]).logits, rtol=0, atol=0)
    assert model.angular_markers(x) == [None] * 4 and model.gammas() == [None] * 4


# ---------------------------------------------------------------- structural parity


def test_parameter_parity_with_the_paper_b2() -> None:
    assert n_params(build_mit("b2")) == 24_196_288  # MiT-B2
    cmnext = n_params(build_lfx("seg", "b2", num_views=5, num_classes=14, fopasm=False))
    lfx = n_params(build_lfx("seg", "b2", num_views=5, num_classes=14))
    assert abs(cmnext / 58.74e6 - 1) < 0.003, cmnext
    assert abs(lfx / 58.99e6 - 1) < 0.003, lfx
    # The DELIVER README's RGB-only CMNeXt-B2 (25 classes): 25.79M.
    assert abs(n_params(build_lfx("seg", "b2", num_classes=25, center_only=True)) / 25.79e6 - 1) < 0.003


def test_ablation_flags_change_the_parameter_count_as_expected() -> None:
    def count(**kw) -> int:
        return n_params(build_lfx("seg", "b0", **{"num_views": 5, **kw}))

    full = count()
    fop = [n_params(FoPASM(c)) for c in B0]
    assert full - count(fopasm=False) == sum(fop)
    assert full - count(fopasm_stages=(True, False, True, False)) == fop[1] + fop[3]
    assert full - count(frm=False) == sum(n_params(FRM(c)) for c in B0)
    assert full - count(ffm=False) == sum(n_params(FFM(c, num_heads=h)) for c, h in zip(B0, (1, 2, 5, 8)))
    assert full - count(marker=False) == sum(
        n_params(FoPASM(c)) - n_params(FoPASM(c, marker=False)) for c in B0
    )
    assert full - count(manifold=False) == sum(
        n_params(FoPASM(c)) - n_params(FoPASM(c, manifold=False)) for c in B0
    )
    assert count(regularization=False) == full
    # One more view: one channel-first LayerNorm per stage (2C) and one hub scorer (9C + C + C + 1).
    assert count(num_views=6) - full == sum(2 * c + 11 * c + 1 for c in B0)
    assert count(embed_dim=64) < full


def test_regularization_off_gives_zero_loss_and_markers_follow_stages() -> None:
    model = build_lfx(
        "seg", "b0", num_views=3, regularization=False, fopasm_stages=(True, False, True, False)
    )
    x = views(s=3, h=64, w=64)
    assert model(x).reg_loss.item() == 0
    markers = model.angular_markers(x)
    assert markers[1] is None and markers[3] is None
    assert markers[0].shape == (2, 2, 1, 16, 16) and markers[2].shape == (2, 2, 1, 4, 4)
    assert model.gammas() == [0.0, None, 0.0, None]


# ---------------------------------------------------------------- FoP-ASM inside the model


def test_fresh_lfx_equals_cmnext_with_the_same_weights() -> None:
    torch.manual_seed(1)
    lfx = build_lfx("seg", "b0", num_views=5).eval()
    cmnext = build_lfx("seg", "b0", num_views=5, fopasm=False).eval()
    result = cmnext.load_state_dict(lfx.state_dict(), strict=False)
    assert result.missing_keys == [] and all(k.startswith("fopasm.") for k in result.unexpected_keys)
    x = views(s=5)
    with torch.no_grad():
        assert torch.equal(lfx(x).logits, cmnext(x).logits)
        # The comparison can fail: a non-zero gamma changes the logits.
        lfx.fopasm["2"].subspace.gamma.fill_(0.5)
        assert not torch.equal(lfx(x).logits, cmnext(x).logits)


def test_angular_markers_match_the_marker_on_stage_one_inputs() -> None:
    model = build_lfx("seg", "b0", num_views=5, merge="cat").eval()
    x = views(s=4)
    markers = model.angular_markers(x)
    assert [tuple(m.shape) for m in markers] == [(2, 3, 2, 16 // 2**k, 24 // 2**k) for k in range(4)]
    with torch.no_grad():
        center = mit_stage(model.camera, 0, x[:, 0])
        aux = model.aux_embed[0](x[:, 1:])
    torch.testing.assert_close(markers[0], angular_marker(center, aux, merge="cat"))
    assert model._markers is None  # recording is off again after the call


def test_frm_and_ffm_off_and_bug_compat_run() -> None:
    x = views(s=5, h=64, w=64)
    for kw in ({"frm": False}, {"ffm": False}, {"frm": False, "ffm": False}):
        model = build_lfx("seg", "b0", num_views=5, **kw)
        assert model(x).logits.shape == (2, 14, 64, 64)
        assert (model.frm is None) == ("frm" in kw) and (model.ffm is None) == ("ffm" in kw)
    torch.manual_seed(2)
    fixed = build_lfx("seg", "b0", num_views=5).eval()
    buggy = build_lfx("seg", "b0", num_views=5, bug_compat=True).eval()
    buggy.load_state_dict(fixed.state_dict())
    with torch.no_grad():
        assert not torch.allclose(fixed(x).logits, buggy(x).logits)


# ---------------------------------------------------------------- the official MiT checkpoint


def official_state_dict(mit: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The backbone's tensors under the official SegFormer names, read off architecture.md §1.3."""
    out: dict[str, torch.Tensor] = {}

    def put(prefix: str, module: torch.nn.Module) -> None:
        for name, p in module.named_parameters():
            out[f"{prefix}.{name}"] = p.detach().clone()

    for s in range(1, 5):
        stage = mit.stages[s - 1]
        put(f"patch_embed{s}", mit.patch_embed if s == 1 else stage.downsample)
        for j, blk in enumerate(stage.blocks):
            parts = {
                "norm1": blk.norm1,
                "attn.q": blk.attn.q,
                "attn.kv": blk.attn.kv,
                "attn.proj": blk.attn.proj,
                "norm2": blk.norm2,
                "mlp.fc1": blk.mlp.fc1,
                "mlp.dwconv.dwconv": blk.mlp.dwconv,
                "mlp.fc2": blk.mlp.fc2,
            }
            if blk.attn.sr is not None:
                parts.update({"attn.sr": blk.attn.sr, "attn.norm": blk.attn.norm})
            for name, module in parts.items():
                put(f"block{s}.{j}.{name}", module)
        put(f"norm{s}", stage.norm)
    return out


def test_checkpoint_round_trip(tmp_path) -> None:
    torch.manual_seed(3)
    source = build_mit("b0")
    with torch.no_grad():  # biases and norms of a fresh model are 0/1: make every tensor distinctive
        for p in source.parameters():
            p.add_(torch.randn_like(p))
    official = official_state_dict(source)
    assert len(official) == len(source.state_dict())  # every tensor of the backbone is named
    official |= {"head.weight": torch.randn(1000, 256), "head.bias": torch.zeros(1000)}
    path = tmp_path / "mit_b0.pth"
    torch.save(official, path)

    torch.manual_seed(4)
    target = build_mit("b0")
    assert not any(torch.equal(a, b) for a, b in zip(source.parameters(), target.parameters()))
    report = load_mit_checkpoint(target, str(path))
    assert report.missing == [] and report.mismatched == []
    assert report.unexpected == ["head.weight", "head.bias"] and len(report.loaded) == len(official) - 2
    for (name, a), b in zip(source.state_dict().items(), target.state_dict().values()):
        assert torch.equal(a, b), name
    # Into a whole LFX through the builder, wrapped as re-saved checkpoints often are.
    torch.save({"state_dict": official}, tmp_path / "wrapped.pth")
    model = build_lfx("seg", "b0", num_views=3, pretrained=str(tmp_path / "wrapped.pth"))
    assert model.pretrained_report.missing == []
    x = torch.randn(1, 3, 64, 64)
    source.eval(), model.eval()
    with torch.no_grad():
        expected = source.forward_intermediates(x, intermediates_only=True)
        y = x
        for k in range(4):
            y = mit_stage(model.camera, k, y)
            assert torch.equal(y, expected[k])


def test_checkpoint_mismatch_strict_and_missing_file(tmp_path) -> None:
    # Noise on every tensor, so that biases and norms (0 and 1 in a fresh model) differ too.
    official = {k: v + torch.randn_like(v) for k, v in official_state_dict(build_mit("b0")).items()}
    official["block2.1.mlp.fc1.weight"] = torch.randn(10, 64)  # one tensor of the wrong shape
    target = build_mit("b0")
    before = {k: v.clone() for k, v in target.state_dict().items()}
    with pytest.raises(ValueError, match="strict=True"):
        load_mit_checkpoint(target, official, strict=True)
    assert all(torch.equal(v, before[k]) for k, v in target.state_dict().items())  # strict failed untouched
    report = load_mit_checkpoint(target, official)
    assert report.mismatched == [("block2.1.mlp.fc1.weight", (10, 64), (256, 64))]
    assert report.missing == ["stages.1.blocks.1.mlp.fc1.weight"] and report.unexpected == []
    changed = {k for k, v in target.state_dict().items() if not torch.equal(v, before[k])}
    assert len(changed) == len(report.loaded) == len(official) - 1
    assert "stages.1.blocks.1.mlp.fc1.weight" not in changed
    # A b1 checkpoint into b0: every tensor mismatches, none is copied.
    report = load_mit_checkpoint(target, official_state_dict(build_mit("b1")))
    assert (
        report.loaded == []
        and ("patch_embed1.proj.weight", (64, 3, 7, 7), (32, 3, 7, 7)) in report.mismatched
    )
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        load_mit_checkpoint(target, tmp_path / "nope.pth")
    with pytest.raises(TypeError, match="PyramidVisionTransformerV2"):
        load_mit_checkpoint(torch.nn.Linear(2, 2), official)


# ---------------------------------------------------------------- errors


@pytest.fixture(scope="module")
def small() -> LFX:
    return build_lfx("seg", "b0", num_views=5)


@pytest.mark.parametrize(
    "x, error, match",
    [
        (torch.randn(2, 3, 64, 64), ValueError, "unsqueeze"),
        (torch.randn(1, 6, 3, 64, 64), ValueError, "at most 4"),
        (torch.randn(1, 5, 1, 64, 64), ValueError, "3 \\(RGB\\) channels"),
        (torch.randn(1, 1, 3, 64, 64), ValueError, "S >= 2"),
        (torch.zeros(1, 5, 3, 64, 64, dtype=torch.uint8), TypeError, "floating"),
        (torch.randn(1, 5, 3, 16, 64), ValueError, "H=16 is too small"),
        (torch.randn(1, 5, 3, 32, 32), ValueError, "one value per channel at stage 4"),
    ],
)
def test_bad_views_raise(small: LFX, x: torch.Tensor, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        small(x)


def test_one_pixel_at_stage_four_is_refused_only_where_batchnorm_trains() -> None:
    x = torch.randn(1, 5, 3, 32, 32)
    model = build_lfx("seg", "b0", num_views=5, num_classes=2)
    with pytest.raises(ValueError, match="batch of 2 or more"):
        model.train()(x)
    with torch.no_grad():
        assert model.eval()(x).logits.shape == (1, 2, 32, 32)  # BatchNorm in eval mode takes one value
    model.train()
    for m in model.modules():  # BatchNorm frozen (its statistics kept): the rest trains on one sample
        if isinstance(m, torch.nn.BatchNorm2d):
            m.eval()
    model(x).logits.sum().backward()
    model.train()(torch.randn(1, 5, 3, 33, 32))  # ceil(33/32) = 2 rows at stage 4
    build_lfx("seg", "b0", num_views=5, num_classes=2, center_only=True).train()(x)  # MiT has no BatchNorm


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"variant": "b9"}, ValueError, "variant"),
        ({"task": "depth"}, ValueError, "task"),
        ({"task": "sod", "num_classes": 14}, ValueError, "one saliency channel"),
        ({"num_views": 1}, ValueError, "num_views"),
        ({"fopasm_stages": (True, False)}, ValueError, "fopasm_stages"),
        ({"gama_init": 0.1}, TypeError, "unknown FoP-ASM option"),
        ({"tau": -1.0}, ValueError, "tau"),
    ],
)
def test_bad_builder_arguments_raise(kwargs: dict, error: type, match: str) -> None:
    kwargs = {"variant": "b0", **kwargs}
    with pytest.raises(error, match=match):
        build_lfx(**kwargs)
