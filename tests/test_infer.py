"""The CPU's inference form of the flat path (``fopasm._infer``): the same block, no autograd, factored residuals.

Every check runs the real block under ``torch.no_grad()`` and compares it with the per-view equations
(``naive_block`` of test_core) and with the same block run with gradients on (the autograd flat path).
"""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from test_core import ABLATIONS, naive_block, randn, randomize

import fopasm
from fopasm import FoPASM
from fopasm import block as block_module
from fopasm._impl import BLOCKED_MIN_ELEMENTS_INFER, use_blocked
from fopasm._infer import wants_infer


@pytest.fixture
def infer_calls(count_calls):
    """How often the block took the inference form (the real function, counted on its way through)."""
    return count_calls(block_module, "infer_block")


def nhwc(t):
    """The same maps laid out channels-last (as CMNeXt's hub hands the views over)."""
    return t.movedim(-3, -1).contiguous().movedim(-1, -3)


def same_layout(t, like):
    """Whether ``t`` has the strides of ``like`` in every dim of more than one element (empty: any)."""
    return t.numel() == 0 or all(s == r for s, r, n in zip(t.stride(), like.stride(), t.shape) if n > 1)


@settings(max_examples=max(100, settings.default.max_examples))
@given(st.tuples(st.integers(1, 3), st.integers(0, 4), st.integers(1, 12), st.integers(1, 6), st.integers(1, 6)),
       st.integers(0, 2**16), st.sampled_from(ABLATIONS), st.booleans())
def test_inference_form_matches_the_per_view_equations(shape, seed, options, center_nhwc):
    """float64, every ablation switch, NHWC views beside an NCHW or NHWC center: the equations' outputs and loss."""
    b, a, c, h, w = shape
    block = randomize(FoPASM(c, dtype=torch.float64, **options), seed).eval()
    center, aux = randn(seed, b, c, h, w), nhwc(randn(seed + 1, b, a, c, h, w))
    center = nhwc(center) if center_nhwc else center
    with torch.no_grad(), fopasm.impl("flat"):
        got = block(center, aux)
    want = naive_block(block, center, aux)
    for g, wnt in zip(got, want):
        torch.testing.assert_close(g, wnt)
    assert [same_layout(*t) for t in ((got.center, center), (got.aux, aux))] == [True, True]


@pytest.mark.parametrize("options", [{}, {"bias": False}, {"merge": "cat"}, {"lse_pool": False},
                                     {"mean_pool": False}, {"regularization": False}])
@pytest.mark.parametrize("c, hw, rank", [(32, 16, None), (64, 8, None), (160, 4, None), (256, 2, None), (32, 6, 4)])
def test_inference_form_equals_the_autograd_path_in_float32(infer_calls, options, c, hw, rank):
    """At the main job's stage shapes (batch 8, 4 views; both GEMM routes: rank below and at the hidden width)."""
    block = randomize(FoPASM(c, rank=rank, **options), 3).eval()
    g = torch.Generator().manual_seed(1)
    center = torch.randn(8, c, hw, hw, generator=g) * 2
    aux = nhwc(center.unsqueeze(1) + torch.randn(8, 4, c, hw, hw, generator=g))
    with fopasm.impl("flat"):
        want = block(center, aux)  # gradients on: the autograd flat path
        assert not infer_calls
        with torch.no_grad():
            got = block(center, aux)
    assert len(infer_calls) == 1
    for x, y in zip(got[:2], want[:2]):
        scale = max(1.0, y.abs().max().item())
        torch.testing.assert_close(x, y.detach(), rtol=0, atol=2e-6 * scale)
    # the loss, a float32 sum over every element in another order (a Gram matrix of g against r - r^S)
    torch.testing.assert_close(got[2], want[2].detach(), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("layout", ["nchw", "nhwc", "nchw-slice", "nhwc-slice", "nchw-expanded"])
@pytest.mark.parametrize("options", [{}, {"merge": "cat"}])
def test_inference_form_takes_centers_in_any_layout(infer_calls, layout, options):
    """Centers NCHW, NHWC, sliced (neither) or broadcast across the batch: the equations' outputs and loss,
    each output in its input's layout (the centers' residuals are formed channel-major only for NCHW)."""
    block = randomize(FoPASM(6, dtype=torch.float64, **options), 5).eval()
    wide = randn(2, 2, 6, 4, 7)
    center = {"nchw": wide[..., :5].contiguous(), "nhwc": nhwc(wide[..., :5]), "nchw-slice": wide[..., :5],
              "nhwc-slice": nhwc(wide)[..., :5], "nchw-expanded": wide[:1, :, :, :5].expand(2, -1, -1, -1)}[layout]
    aux = nhwc(randn(3, 2, 3, 6, 4, 5))
    with torch.no_grad(), fopasm.impl("flat"):
        got = block(center, aux)
    assert len(infer_calls) == 1
    want = naive_block(block, center, aux)
    for g, wnt in zip(got, want):
        torch.testing.assert_close(g, wnt)
    assert same_layout(got.aux, aux)
    if layout in ("nchw", "nhwc"):
        assert same_layout(got.center, center)


@pytest.mark.parametrize("layout", ["nchw", "nhwc", "nchw-slice", "nchw-expanded"])
@pytest.mark.parametrize("options", [{}, {"regularization": False}, {"merge": "cat"}, {"bias": False}])
@pytest.mark.parametrize("need_loss", [True, False])
def test_inplace_writes_the_same_views_into_the_inputs(infer_calls, layout, options, need_loss):
    """``inplace=True``: the views of ``inplace=False`` in the inputs' memory (the centers only when no loss
    reads them and they are dense; a broadcast or sliced center is left alone)."""
    block = randomize(FoPASM(6, dtype=torch.float64, gamma_init=0.3, **options), 7).eval()
    wide = randn(4, 2, 6, 4, 7)
    center = {"nchw": wide[..., :5].contiguous(), "nhwc": nhwc(wide[..., :5]), "nchw-slice": wide[..., :5],
              "nchw-expanded": wide[:1, :, :, :5].expand(2, -1, -1, -1)}[layout]
    aux = nhwc(randn(5, 2, 3, 6, 4, 5))
    with torch.no_grad(), fopasm.impl("flat"):
        want = block(center, aux, need_loss=need_loss)
        center_in, aux_in = center.clone(), aux.clone()
        got = block(center, aux, need_loss=need_loss, inplace=True)
    assert len(infer_calls) == 2
    for g, wnt in zip(got, want):
        assert (g is None and wnt is None) or torch.equal(g, wnt)
    assert got.aux.data_ptr() == aux.data_ptr() and torch.equal(aux, want.aux)
    writes_center = layout in ("nchw", "nhwc") and not (need_loss and block.reg is not None)
    assert (got.center.data_ptr() == center.data_ptr()) == writes_center
    assert torch.equal(center, want.center if writes_center else center_in)
    assert not torch.equal(aux_in, aux)  # gamma 0.3: the views changed


@pytest.mark.parametrize("need_loss", [True, False])
@pytest.mark.parametrize("inplace", [True, False])
def test_views_at_a_storage_offset(infer_calls, need_loss, inplace):
    """Dense channels-last views that start inside their storage (a batch slice ``views[1:]``): the equations'
    outputs, written in place into that memory, not the storage's first sample's (which they once were)."""
    block = randomize(FoPASM(6, dtype=torch.float64, gamma_init=0.3), 9).eval()
    whole = nhwc(randn(10, 3, 3, 6, 4, 5))
    aux, center = whole[1:], randn(11, 2, 6, 4, 5)
    assert aux.storage_offset() > 0
    whole_in = whole.clone()
    want = naive_block(block, center, aux.clone())
    with torch.no_grad(), fopasm.impl("flat"):
        got = block(center.clone(), aux, need_loss=need_loss, inplace=inplace)
    assert len(infer_calls) == 1
    torch.testing.assert_close(got.aux, want[1])
    torch.testing.assert_close(got.center, want[0])
    assert torch.equal(whole[0], whole_in[0])  # the sample before the slice is left alone
    assert (got.aux.data_ptr() == aux.data_ptr()) == inplace
    if inplace:
        torch.testing.assert_close(aux, want[1])
    else:
        assert torch.equal(aux, whole_in[1:])


@pytest.mark.parametrize("mode", ["grad", "blocked", "nchw-views", "inference-tensors"])
def test_inplace_leaves_the_inputs_alone_outside_the_inference_form(infer_calls, mode):
    """With autograd, on the blocked path, with NCHW views, or for tensors made in ``torch.inference_mode``
    and passed outside it (PyTorch forbids writing them there), ``inplace=True`` changes nothing."""
    block = randomize(FoPASM(6, gamma_init=0.3), 8).eval()
    with torch.inference_mode(mode == "inference-tensors"):
        center, aux = randn(6, 2, 6, 4, 5).float(), randn(7, 2, 3, 6, 4, 5).float()
        aux = aux if mode == "nchw-views" else nhwc(aux)
    assert center.is_inference() == (mode == "inference-tensors")
    center_in, aux_in = center.clone(), aux.clone()
    with torch.set_grad_enabled(mode == "grad"), fopasm.impl("blocked" if mode == "blocked" else "flat"):
        want = block(center_in, aux_in, need_loss=False)
        got = block(center, aux, need_loss=False, inplace=True)
    assert len(infer_calls) == (2 if mode == "inference-tensors" else 0)  # that one in the inference form
    assert torch.equal(center, center_in) and torch.equal(aux, aux_in)
    torch.testing.assert_close(got.center, want.center, rtol=0, atol=0)
    torch.testing.assert_close(got.aux, want.aux, rtol=0, atol=0)


def test_exponents_far_below_the_maximum_stay_exact(infer_calls):
    """View differences 100x tau apart (exp underflows below the floor): the log-sum-exp equals float64's."""
    block = randomize(FoPASM(16), 0).eval()
    center = torch.zeros(1, 16, 3, 3)
    aux = torch.zeros(1, 2, 16, 3, 3)
    aux[:, :, 0] = 10.0  # one channel 10 above the rest: the others' terms are e^(-10 / 0.07) = e^-143
    aux[:, :, 1] = -7.0
    aux = nhwc(aux)
    with torch.no_grad():
        got = block(center, aux)
        want = naive_block(block.double(), center.double(), aux.double())
    assert infer_calls
    for x, y in zip(got, want):
        torch.testing.assert_close(x.double(), y, rtol=1e-5, atol=1e-5)


def test_which_calls_take_the_inference_form():
    block = FoPASM(8).eval()
    center, aux = torch.randn(2, 8, 4, 4), nhwc(torch.randn(2, 3, 8, 4, 4))
    with torch.no_grad():
        assert wants_infer(block, center, aux, False)
        assert not wants_infer(block, center, aux, True)  # under torch.compile: the flat path
        assert not wants_infer(block, center, aux.contiguous(), False)  # NCHW views: the flat path
        assert not wants_infer(block, center.double(), aux.double(), False)  # another dtype than the block's
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert not wants_infer(block, center, aux, False)
        assert not wants_infer(block.train(), center, aux, False)  # dropout on
        assert wants_infer(FoPASM(8, drop=0.0).train(), center, aux, False)
        for off in ({"marker": False}, {"manifold": False}, {"marker_lowpass": 3}, {"residual_lowpass": 3}):
            assert not wants_infer(FoPASM(8, **off).eval(), center, aux, False), off
    assert not wants_infer(block.eval(), center, aux, False)  # gradients on


def test_auto_takes_the_inference_form_below_its_own_threshold():
    n = BLOCKED_MIN_ELEMENTS_INFER
    assert not use_blocked("cpu", n, False, inference=True) and use_blocked("cpu", n + 1, False, inference=True)
    assert use_blocked("cpu", 2**18, False)  # what the same map takes with gradients on in eval mode
    with fopasm.impl("blocked"):
        assert use_blocked("cpu", 16, False, inference=True)


def test_auto_runs_the_main_jobs_stage_1_in_the_inference_form_and_large_maps_blocked(infer_calls):
    block = FoPASM(32, gamma_init=0.1).eval()
    with torch.no_grad():
        block(torch.randn(8, 32, 16, 16), nhwc(torch.randn(8, 4, 32, 16, 16)))  # 2^18 aux elements
        assert len(infer_calls) == 1
        block(torch.randn(1, 32, 64, 72), nhwc(torch.randn(1, 4, 32, 64, 72)))  # 2^19.2: blocked
        assert len(infer_calls) == 1


def test_inference_form_inside_lfx_equals_the_autograd_path():
    """A whole LFX-B0 (random weights) in eval: no_grad logits equal those computed with gradients on."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    from lfx.models import build_lfx

    torch.manual_seed(0)
    model = build_lfx("seg", "b0", num_views=5, num_classes=14).eval()
    for block in model.fopasm.values():
        torch.nn.init.constant_(block.subspace.gamma, 0.5)
    views = torch.randn(2, 5, 3, 64, 64)
    views_in = views.clone()
    with torch.no_grad():  # the blocks write their views into LFX's own maps (inplace=True)
        got, got_infer = model(views), model(views, need_loss=False)
    want = model(views)
    assert torch.equal(views, views_in)  # never into the caller's views
    torch.testing.assert_close(got.logits, want.logits.detach(), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(got_infer.logits, want.logits.detach(), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(got.reg_loss, want.reg_loss.detach(), rtol=1e-4, atol=1e-6)
