"""Gradients of gradients (``create_graph=True``): right on the standard-operator path, a clear error elsewhere.

The CPU's fused Functions compute first-order gradients; a backward that records a graph through them
used to return second derivatives that were silently wrong (the default block on NHWC views) or fail
deep inside with an unrelated message (the pixel-block path). ``fopasm.impl("autograd")`` runs standard
operators, which differentiate to any order.
"""

from __future__ import annotations

import pytest
import torch
from lfx.models import build_lfx
from test_core import naive_block, randn, randomize
from torch.nn.attention import SDPBackend, sdpa_kernel

import fopasm
from fopasm import FoPASM, FoPASMError
from fopasm._flat import cpu_steps
from fopasm.functional import angular_marker

torch.set_num_threads(1)

OPTIONS = {
    "default": {},
    "mean-only": {"lse_pool": False},
    "lse-only": {"mean_pool": False},
    "cat": {"merge": "cat"},
    "no-manifold": {"manifold": False},
    "no-regularization": {"regularization": False},
    "checkpoint": {"checkpoint": True},
}
# (impl, the CPU's own steps): every forced path, and the flat path as CUDA runs it
PATHS = [("auto", True), ("flat", True), ("blocked", True), ("autograd", True), ("flat", False)]


def nhwc(t):
    return t.movedim(-3, -1).contiguous().movedim(-1, -3)


def inputs(channels_last: bool):
    center = randn(1, 2, 6, 3, 4).requires_grad_()
    aux = randn(2, 2, 2, 6, 3, 4)
    return center, (nhwc(aux) if channels_last else aux).requires_grad_()


def second_order(fn, block, center, aux):
    """``d/d(center, aux, params) sum ||dL/d(center, aux)||^2`` for a loss ``L`` of ``fn``'s outputs."""
    out = fn(center, aux)
    ramp = torch.linspace(-1, 1, out[1].shape[-1], dtype=out[1].dtype, device=out[1].device)
    loss = out[0].square().sum() + (out[1] * ramp).square().sum()
    if out[2] is not None:
        loss = loss + 3.0 * out[2]
    grads = torch.autograd.grad(loss, [center, aux], create_graph=True)
    penalty = sum(g.square().sum() for g in grads)
    return torch.autograd.grad(penalty, [center, aux, *block.parameters()], allow_unused=True)


@pytest.mark.parametrize("layout", ["NCHW", "NHWC"])
@pytest.mark.parametrize("option", list(OPTIONS))
@pytest.mark.parametrize(("impl", "steps"), PATHS, ids=["auto", "flat", "blocked", "autograd", "flat-gpu-steps"])
def test_second_derivatives_are_right_or_refused(impl, steps, option, layout):
    """Against the per-view reference in autograd: equal on ``autograd`` and on the GPU's steps; elsewhere
    equal or a FoPASMError that names ``fopasm.impl("autograd")``, never a wrong value."""
    block = randomize(FoPASM(6, drop=0.0, dtype=torch.float64, **OPTIONS[option]), 3).train()
    center, aux = inputs(layout == "NHWC")
    want = second_order(lambda c, a: naive_block(block, c, a), block, center, aux)
    try:
        with fopasm.impl(impl), cpu_steps(steps):
            got = second_order(lambda c, a: tuple(block(c, a)), block, center, aux)
    except FoPASMError as e:
        assert impl != "autograd" and steps, "the standard-operator paths must differentiate twice"
        assert 'fopasm.impl("autograd")' in str(e) and "create_graph=True" in str(e)
        return
    for g, w in zip(got, want):
        if w is None:
            assert g is None or not g.any()
        else:
            assert g is not None
            torch.testing.assert_close(g, w, rtol=1e-7, atol=1e-9 * (1 + w.abs().max().item()))


@pytest.mark.parametrize("impl", ["auto", "flat", "blocked"])
def test_the_fused_training_paths_refuse_a_graph_of_their_gradients(impl):
    """The default block on NHWC views (what LFX trains on the CPU) and the pixel-block path: they returned
    wrong second derivatives or failed with an unrelated error before; now a FoPASMError in the backward that
    asks for the graph. Without ``create_graph`` the same backward runs as before."""
    block = randomize(FoPASM(6, drop=0.0, dtype=torch.float64), 3).train()
    center, aux = inputs(True)
    with fopasm.impl(impl):
        out = block(center, aux)
    loss = out.center.square().sum() + out.aux.square().sum() + out.reg_loss
    with pytest.raises(FoPASMError, match=r"first-order gradients only.*create_graph=True"):
        torch.autograd.grad(loss, [center, aux], create_graph=True, retain_graph=True)
    got = torch.autograd.grad(loss, [center, aux])
    want = torch.autograd.grad(sum(t.square().sum() for t in naive_block(block, center, aux)[:2])
                               + naive_block(block, center, aux)[2], [center, aux])
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w)


@pytest.mark.parametrize("layout", ["NCHW", "NHWC"])
@pytest.mark.parametrize("options", [
    {}, {"marker_lowpass": 3}, {"residual_lowpass": 3}, {"marker": False}, {"manifold": False}, {"merge": "cat"},
    {"lse_pool": False, "regularization": False},
], ids=["default", "marker-lowpass", "residual-lowpass", "no-marker", "no-manifold", "cat", "mean-only-no-reg"])
def test_autograd_impl_passes_gradgradcheck(options, layout):
    """Every switch, the low-passes and the switched-off marker included (which the per-view reference
    does not cover): second derivatives of the block's outputs against finite differences, float64."""
    block = randomize(FoPASM(4, embed_dim=3, rank=2, drop=0.0, dtype=torch.float64, **options), 1).train()
    center = randn(0, 1, 4, 3, 3).requires_grad_()
    aux = randn(1, 1, 2, 4, 3, 3)
    aux = (nhwc(aux) if layout == "NHWC" else aux).requires_grad_()
    params = list(block.parameters())

    def f(center, aux, *weights):  # the weights are the block's own tensors: gradgradcheck perturbs them in place
        with fopasm.impl("autograd"):
            out = block(center, aux)
        return out.center, out.aux, out.reg_loss

    assert torch.autograd.gradgradcheck(f, (center, aux, *params))


@pytest.mark.parametrize("impl", ["auto", "blocked", "autograd"])
def test_torch_func_transforms_take_the_standard_operators(impl):
    """``torch.func.grad``, ``jvp`` and per-sample gradients (``vmap`` of ``grad``) through the block on NHWC
    views, whatever path is forced: custom Functions need ``setup_context`` for these transforms, which the
    fused ones do not define, so inside a transform the block runs standard operators."""
    block = randomize(FoPASM(6, drop=0.0, dtype=torch.float64), 3).train()
    center, aux = (t.detach() for t in inputs(True))
    params = {k: v.detach() for k, v in block.named_parameters()}

    def loss(p, center, aux):
        out = torch.func.functional_call(block, p, (center, aux))
        return out.center.square().sum() + out.aux.square().sum() + out.reg_loss

    with fopasm.impl(impl):
        got = torch.func.grad(loss)(params, center, aux)
        _, tangent = torch.func.jvp(lambda c: loss(params, c, aux), (center,), (torch.ones_like(center),))
        per_sample = torch.func.vmap(torch.func.grad(loss), in_dims=(None, 0, 0))(
            params, center.unsqueeze(1), aux.unsqueeze(1))
    c = center.clone().requires_grad_()
    want = torch.autograd.grad(loss(dict(block.named_parameters()), c, aux), [*block.parameters(), c])
    for name, w in zip(params, want):
        torch.testing.assert_close(got[name], w)
    torch.testing.assert_close(tangent, want[-1].sum())
    one = torch.autograd.grad(loss(dict(block.named_parameters()), center[1:], aux[1:]), list(block.parameters()))
    for name, w in zip(params, one):  # the second sample's own gradient (its loss alone)
        torch.testing.assert_close(per_sample[name][1], w)


@pytest.mark.parametrize("options", [{}, {"merge": "cat"}, {"lse_pool": False}, {"mean_pool": False}, {"lowpass": 3}])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
def test_angular_marker_is_the_same_in_standard_operators(options, dtype):
    center, aux = torch.randn(2, 8, 5, 6).to(dtype), torch.randn(2, 3, 8, 5, 6).to(dtype)
    want = angular_marker(center, aux, **options)
    with fopasm.impl("autograd"):
        got = angular_marker(center, aux, **options)
    assert got.dtype == want.dtype and got.shape == want.shape
    torch.testing.assert_close(got.float(), want.float(), **({"rtol": 2e-3, "atol": 2e-3} if dtype == torch.float16 else {}))


def test_lfx_gradient_penalty():
    """A gradient penalty on LFX's input views (R1: ``||dL/dviews||^2``), float64, on the CPU, with the
    views NHWC inside the model as its hub hands them over. The default path refuses the graph; under
    ``fopasm.impl("autograd")`` the penalty's gradient matches a central difference along a random
    direction in the blocks' weights. MiT's attention runs PyTorch's math kernel: the CPU's flash attention has
    no second derivative either."""
    torch.manual_seed(0)
    model = build_lfx("seg", "b0", num_views=3, num_classes=3, gamma_init=0.5).double().eval()
    views = torch.rand(1, 3, 3, 32, 32, dtype=torch.float64)

    def penalty(create_graph: bool):
        x = views.clone().requires_grad_()
        with sdpa_kernel(SDPBackend.MATH):
            out = model(x)
        loss = out.logits.square().mean() + out.reg_loss
        (g,) = torch.autograd.grad(loss, [x], create_graph=create_graph)
        return g.square().sum()

    with pytest.raises(FoPASMError, match=r'fopasm.impl\("autograd"\)'):
        penalty(create_graph=True)
    names, params = zip(*((n, p) for n, p in model.named_parameters() if p.requires_grad))
    with fopasm.impl("autograd"):
        grads = torch.autograd.grad(penalty(create_graph=True), params, allow_unused=True)
    blocks = [g for n, g in zip(names, grads) if n.startswith("fopasm.")]
    assert blocks and all(g is not None for g in blocks), "the blocks' weights get second-order gradients"
    # a unit step in the blocks' weights (the code under test), none in the rest
    direction = [torch.randn_like(p) if n.startswith("fopasm.") else torch.zeros_like(p) for n, p in zip(names, params)]
    norm = sum(d.square().sum() for d in direction).sqrt()
    direction = [d / norm for d in direction]
    slope = sum((g * d).sum() for g, d in zip(grads, direction) if g is not None)
    eps = 1e-6
    with torch.no_grad():
        for p, d in zip(params, direction):
            p.add_(d, alpha=eps)
    up = penalty(create_graph=False)  # the default path: first-order gradients are exact there
    with torch.no_grad():
        for p, d in zip(params, direction):
            p.add_(d, alpha=-2 * eps)
    down = penalty(create_graph=False)
    torch.testing.assert_close(slope, (up - down) / (2 * eps), rtol=1e-5, atol=1e-8 * abs(slope.item()))
