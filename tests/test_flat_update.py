"""The flat path's subspace, update and loss as one Function on the CPU (``fopasm._flat_update``).

It serves training blocks on NHWC views (as LFX's hub hands them over); each check runs the real block
and compares values and every gradient with the per-view equations (``naive_block`` of test_core), in
both of its forms: the residuals formed (``SubspaceUpdate``) and factored (``FactoredUpdate``).
"""

import contextlib
import copy

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from test_core import (
    ABLATIONS,
    assert_all_close,
    assert_param_grads_close,
    block_grads,
    randn,
    randomize,
    reference_grads,
)

import fopasm
from fopasm import FoPASM, _flat, _flat_train, _flat_update
from fopasm._flat_update import FactoredUpdate, SubspaceUpdate, update_function
from fopasm._update import dropout_keep_mask

FORMS = {"formed": SubspaceUpdate, "factored": FactoredUpdate}


class _Calls:
    """Calls of each form, counted as ``update_function`` hands them out (the real ones run), and of the
    whole-block Function that runs them inside itself."""

    def __init__(self, monkeypatch, count_calls):
        self.by_form = {name: [] for name in FORMS}
        real = _flat_update.update_function

        def counted(rows, channels):
            fn = real(rows, channels)
            self.by_form[next(k for k, v in FORMS.items() if v is fn)].append(1)
            return fn

        monkeypatch.setattr(_flat_update, "update_function", counted)
        monkeypatch.setattr(_flat, "update_function", counted)
        self.token_block = count_calls(_flat_train.TokenBlock, "apply")

    def __len__(self):
        return sum(len(calls) for calls in self.by_form.values())


@pytest.fixture
def function_calls(monkeypatch, count_calls):
    """How often the block went through either form of the Function."""
    return _Calls(monkeypatch, count_calls)


@contextlib.contextmanager
def form(name):
    """Every call in the block takes the form ``name`` (the threshold moved to 0 or out of reach)."""
    old = _flat_update.FACTORED_MIN_TOKENS_PER_CHANNEL
    _flat_update.FACTORED_MIN_TOKENS_PER_CHANNEL = 0 if name == "factored" else 1 << 60
    try:
        yield
    finally:
        _flat_update.FACTORED_MIN_TOKENS_PER_CHANNEL = old


def nhwc(t):
    return t.movedim(-3, -1).contiguous().movedim(-1, -3)


def test_the_form_follows_the_tokens_per_channel():
    """Factored from FACTORED_MIN_TOKENS_PER_CHANNEL tokens a channel: the main job's stages 1-3, not 4."""
    assert _flat_update.FACTORED_MIN_TOKENS_PER_CHANNEL == 2
    assert [update_function(rows, c) for rows, c in ((8192, 32), (2048, 64), (512, 160), (128, 256))] == \
        [FactoredUpdate] * 3 + [SubspaceUpdate]
    assert update_function(0, 8) is SubspaceUpdate  # no views: nothing to factor


@pytest.mark.parametrize("form_name", sorted(FORMS))
@settings(max_examples=max(100, settings.default.max_examples), deadline=None)
@given(st.tuples(st.integers(1, 3), st.integers(0, 3), st.integers(1, 12), st.integers(1, 6), st.integers(1, 6)),
       st.integers(0, 2**16), st.sampled_from(ABLATIONS), st.booleans(), st.booleans())
def test_training_on_nhwc_views_matches_the_per_view_equations(form_name, shape, seed, options, center_nhwc, train):
    """float64, dropout off, every ablation switch: outputs, loss and the gradients of inputs and parameters."""
    b, a, c, h, w = shape
    block = randomize(FoPASM(c, drop=0.0, dtype=torch.float64, **options), seed).train(train)
    center, aux = randn(seed, b, c, h, w), nhwc(randn(seed + 1, b, a, c, h, w))
    center = nhwc(center) if center_nhwc else center
    with fopasm.impl("flat"), form(form_name):
        got, got_grads = block_grads(block, center, aux)
    want, want_grads = reference_grads(block, center, aux)
    assert_all_close(got, want)
    assert_all_close(got_grads, want_grads)


def token_keep_masks(seed, p, b, a, c, h, w):
    """The keep masks the Function draws after ``torch.manual_seed(seed)``: one over every view's pixel
    tokens ``(b*h*w + b*a*h*w, c)``, the centers' rows first; as maps ``(center, aux, rate)``."""
    torch.manual_seed(seed)
    keep, rate = dropout_keep_mask(torch.Size([b * h * w * (a + 1), c]), p, "cpu")
    keep = keep.double()
    n1 = b * h * w
    return (keep[:n1].view(b, h, w, c).permute(0, 3, 1, 2), keep[n1:].view(b, a, h, w, c).permute(0, 1, 4, 2, 3),
            rate)


@pytest.mark.parametrize("options", [{}, {"bias": False}, {"regularization": False}, {"reg_weight": 0.3}])
@pytest.mark.parametrize("shape", [(2, 3, 16, 5, 7), (8, 4, 32, 4, 4), (1, 1, 8, 3, 3)])
@pytest.mark.parametrize("drop", [0.1, 0.5])
@pytest.mark.parametrize("form_name", sorted(FORMS))
def test_float32_with_dropout_matches_the_equations_with_the_same_masks(function_calls, options, shape, drop,
                                                                         form_name):
    b, a, c, h, w = shape
    block = randomize(FoPASM(c, drop=drop, **options), 2).train()
    center = randn(3, b, c, h, w, dtype=torch.float32)
    aux = nhwc(randn(4, b, a, c, h, w, dtype=torch.float32))
    torch.manual_seed(5)
    with fopasm.impl("flat"), form(form_name):
        got, got_grads = block_grads(block, center, aux)
    assert len(function_calls.by_form[form_name]) == len(function_calls) == 1
    keep = token_keep_masks(5, drop, b, a, c, h, w)
    ref = copy.deepcopy(block).double()  # the same float32 values, in float64
    want, want_grads = reference_grads(ref, center.double(), aux.double(), keep)
    assert_all_close(got, want, scaled=1e-5)
    assert_all_close(got_grads[:2], want_grads[:2], scaled=1e-4)
    assert_param_grads_close(block, center, aux, want, got_grads, want_grads)


@pytest.mark.parametrize("fn", FORMS.values(), ids=FORMS.keys())
def test_function_gradcheck_float64(fn):
    """torch.autograd.gradcheck of each form itself, every input that takes a gradient (dropout off)."""
    g = torch.Generator().manual_seed(0)

    def t(*shape):
        return torch.randn(*shape, generator=g, dtype=torch.float64, requires_grad=True)

    b, a, c, h, w, hid, k = 2, 2, 5, 2, 3, 3, 2
    center = t(b, c, h, w)
    x1 = t(b * h * w, c)
    x, gg = t(b * a * h * w, c), t(b * a * h * w, hid)
    args = (center, x1, x, gg, t(c, hid), t(c), t(k, c), t(k), t(c, k), t(c), t(()))
    assert torch.autograd.gradcheck(lambda *xs: fn.apply(*xs, 0.0, 0.7), args)
    no_bias = (center, x1, x, gg, args[4], None, args[6], None, args[8], None, args[10])
    assert torch.autograd.gradcheck(lambda *xs: fn.apply(*xs, 0.0, 0.7), no_bias)
    only_up = (center, x1, x, gg, args[4], args[5], args[6], None, args[8], None, args[10])  # b_up alone
    assert torch.autograd.gradcheck(lambda *xs: fn.apply(*xs, 0.0, 0.7), only_up)
    assert torch.autograd.gradcheck(lambda *xs: fn.apply(*xs, 0.0, None)[:2], args)


def test_nchw_views_and_autocast_keep_the_autograd_steps(function_calls):
    block = FoPASM(8, gamma_init=0.1).train()
    center, aux = torch.randn(2, 8, 4, 4), torch.randn(2, 3, 8, 4, 4)
    with fopasm.impl("flat"):
        block(center, aux)  # NCHW views: batched GEMMs, autograd
        assert not function_calls
        with torch.autocast("cpu", dtype=torch.bfloat16):
            block(center, nhwc(aux))
        assert not function_calls
        block(center, nhwc(aux))
        assert len(function_calls) == 1


@pytest.mark.parametrize("options, whole", [({}, True), ({"bias": False}, True), ({"regularization": False}, True),
                                            ({"act_layer": torch.nn.GELU}, True), ({"merge": "cat"}, False),
                                            ({"mean_pool": False}, False), ({"lse_pool": False}, False),
                                            ({"manifold": False}, False), ({"marker_lowpass": 3}, False),
                                            ({"act_layer": torch.nn.ReLU}, False)])
def test_the_whole_block_function_takes_the_default_marker_only(function_calls, options, whole):
    """TokenBlock (the whole block in one node) for the marker it writes out; the other options keep the
    marker in autograd (and still go through the update Function where the subspace projects)."""
    block = FoPASM(8, gamma_init=0.1, **options).train()
    center, aux = torch.randn(2, 8, 4, 4, requires_grad=True), nhwc(torch.randn(2, 3, 8, 4, 4)).requires_grad_()
    with fopasm.impl("flat"):
        out = block(center, aux)
        (out.center.square().sum() + out.aux.square().sum() + out.reg_loss).backward()
    assert len(function_calls.token_block) == int(whole)
    with torch.autocast("cpu", dtype=torch.bfloat16), fopasm.impl("flat"):
        block(center, aux)  # autocast: autograd's steps
    assert len(function_calls.token_block) == int(whole)


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("reg", [True, False])
@pytest.mark.parametrize("form_name", sorted(FORMS))
@pytest.mark.parametrize("approximate", ["none", "tanh"])
def test_whole_block_function_gradcheck_float64(bias, reg, form_name, approximate):
    """torch.autograd.gradcheck of TokenBlock itself: every input, both update forms, both GELUs (dropout off)."""
    block = randomize(FoPASM(5, embed_dim=3, hidden_dim=3, rank=2, bias=bias, regularization=reg,
                             act_layer=lambda: torch.nn.GELU(approximate), dtype=torch.float64), 1).train()
    mk, sub = block.marker, block.subspace
    g = torch.Generator().manual_seed(0)
    center = torch.randn(2, 5, 2, 3, dtype=torch.float64, generator=g, requires_grad=True)
    aux = torch.randn(2, 2, 2, 3, 5, dtype=torch.float64, generator=g).permute(0, 1, 4, 2, 3).requires_grad_()
    params = [mk.down.weight, mk.down.bias, mk.proj.weight, mk.proj.bias, mk.up.weight, mk.up.bias,
              sub.down.weight, sub.down.bias, sub.up.weight, sub.up.bias, sub.gamma]
    scale = 0.7 if reg else None

    def fn(*xs):
        return _flat_train.TokenBlock.apply(*xs, (2, 2, 5, 2, 3), mk.tau, approximate, 0.0, scale)

    with form(form_name):
        args = (center, aux, *[p.detach().clone().requires_grad_() if p is not None else None for p in params])
        assert torch.autograd.gradcheck(lambda *xs: fn(*xs) if reg else fn(*xs)[:2], args)


@pytest.mark.parametrize("form_name", sorted(FORMS))
def test_whole_block_function_with_exponents_far_apart(function_calls, form_name):
    """One channel 10 above the rest (40 in one view): the other terms of the log-sum-exp fall below the
    floor (e^-143 and e^-571), and the largest would overflow exp unshifted (S = 143 and 571); values
    and gradients still equal float64's."""
    block = randomize(FoPASM(16, drop=0.0), 0).train()
    center = torch.zeros(2, 16, 3, 3)
    aux = torch.zeros(2, 2, 16, 3, 3)
    aux[:, :, 0] = 10.0
    aux[:, :, 1] = -7.0
    aux[1, 1, 2] = 40.0
    aux = nhwc(aux)
    with fopasm.impl("flat"):
        got, got_grads = block_grads(block, center, aux)
    assert len(function_calls.token_block) == 1
    ref = copy.deepcopy(block).double()
    want, want_grads = reference_grads(ref, center.double(), aux.double(), None)
    assert all(torch.isfinite(t).all() for t in (*got, *got_grads) if t is not None)
    assert_all_close(got, want, scaled=1e-5)
    assert_all_close(got_grads[:2], want_grads[:2], scaled=1e-5)
    assert_param_grads_close(block, center, aux, want, got_grads, want_grads)


def test_whole_block_function_reads_parametrized_weights(function_calls):
    """A weight computed by a parametrization (weight norm on W_down, an orthogonal W_up^S) is what the
    Function gets: values and gradients, the parametrizations' own parameters included, equal float64's."""
    from torch.nn.utils import parametrizations

    block = randomize(FoPASM(8, drop=0.0), 3).train().double()
    parametrizations.weight_norm(block.marker.down)
    parametrizations.orthogonal(block.subspace.up)
    center = randn(4, 2, 8, 3, 4)
    aux = nhwc(randn(5, 2, 3, 8, 3, 4))
    with fopasm.impl("flat"):
        got, got_grads = block_grads(block, center, aux)
    assert len(function_calls.token_block) == 1
    with fopasm.impl("blocked"):  # the pixel-block path, autograd through the parametrizations
        want, want_grads = block_grads(block, center, aux)
    assert_all_close(got, want, rtol=1e-10, atol=1e-10)
    assert_all_close(got_grads, want_grads, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("form_name", sorted(FORMS))
def test_whole_block_function_outputs_can_be_changed_in_place(function_calls, form_name):
    """What follows a block may change its outputs in place (an in-place activation, ``x += pos``): both are
    tensors of their own, the views' maps in the views' layout, and the gradients equal those computed
    out of place."""
    block = randomize(FoPASM(8, drop=0.0), 6).train().double()
    center = randn(7, 2, 8, 3, 4).requires_grad_()
    aux = nhwc(randn(8, 2, 3, 8, 3, 4)).requires_grad_()
    grads = []
    for inplace in (False, True):
        with fopasm.impl("flat"), form(form_name):
            out = block(center, aux)
        assert not out.aux._is_view() and out.aux.stride() == aux.stride()
        if inplace:
            new_center, new_aux = out.center.mul_(2.0), out.aux.add_(1.0)
        else:
            new_center, new_aux = out.center * 2.0, out.aux + 1.0
        (new_center.square().sum() + new_aux.square().sum() + out.reg_loss).backward()
        grads.append((center.grad, aux.grad))
        center.grad = aux.grad = None
    assert len(function_calls.token_block) == 2
    assert_all_close(grads[0], grads[1], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("impl", ["flat", "blocked"])
@pytest.mark.parametrize("layout", ["nhwc", "nchw"])
@pytest.mark.parametrize("form_name", sorted(FORMS))
def test_a_training_step_frees_the_outputs(function_calls, form_name, layout, impl):
    """Once a training step's outputs are dropped, nothing keeps them alive: no reference cycle through
    autograd's graph (a Function's ``ctx`` holding a view of its own output is one: Python's gc cannot see
    it, and every step would leak the views' maps, some 7 MiB a step inside the main job's LFX-B0)."""
    import gc
    import weakref

    block = randomize(FoPASM(8, drop=0.1), 6).train()
    center = randn(7, 2, 8, 3, 4).float().requires_grad_()
    aux = randn(8, 2, 3, 8, 3, 4).float()
    aux = (nhwc(aux) if layout == "nhwc" else aux).requires_grad_()
    with fopasm.impl(impl), form(form_name):
        out = block(center, aux)
    (out.center.square().sum() + out.aux.square().sum() + out.reg_loss).backward()
    refs = [weakref.ref(t) for t in out]
    del out
    gc.collect()
    assert [r() is None for r in refs] == [True] * len(refs)
    if impl == "flat" and layout == "nhwc":
        assert len(function_calls.token_block) == 1
