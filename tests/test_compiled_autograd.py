"""Compiled autograd (``torch._dynamo.compiled_autograd``) over an eager forward: the fused Functions' backward traces.

A compiled forward takes the flat path in standard operators, but a user may compile only the backward
(compiled autograd, as FSDP2 setups do) around an eager model, whose blocks then run the CPU's fused
``autograd.Function`` kernels. Two things failed there before they were fixed:

- ``TokenBlock``'s backward handed its update's part to the update form's ``backward``, which Dynamo traces only
  with a context of autograd's own (``Expected FakeBackwardCFunction``): it calls ``grads`` now;
- the pixel-block path's link (``_update._After``) returned a None gradient for the views' output, which
  compiled autograd (torch 2.14) added to the output's other gradients (``add(): ... not NoneType``): traced,
  it returns an expanded zero.

Each case is compiled with compiled autograd enabled around the forward and backward, and around the backward
alone (the forward eager before it).
"""

from __future__ import annotations

import contextlib
import functools

import pytest
import torch
from torch._dynamo import compiled_autograd
from torch._dynamo.utils import counters

import fopasm
from fopasm import _flat, _flat_train, _ops, _update
from fopasm._flat_update import FactoredUpdate, SubspaceUpdate


def _views(layout: str, b: int, a: int, c: int, h: int) -> torch.Tensor:
    if layout == "nhwc":  # channels-last views, as CMNeXt's hub hands them over
        return torch.randn(b, a, h, h, c).permute(0, 1, 4, 2, 3)
    return torch.randn(b, a, c, h, h)


def _grads(block, center, aux, seed: int, backward=contextlib.nullcontext) -> list[torch.Tensor]:
    """The gradients of every parameter and both inputs after one backward (inside ``backward()``) through the
    block's three outputs."""
    torch.manual_seed(seed)  # the same dropout draws in every run
    center, aux = center.detach().requires_grad_(), aux.detach().requires_grad_()
    new_center, new_aux, loss = block(center, aux)
    with backward():
        (new_center.square().sum() + (new_aux * new_aux.detach().cos()).sum() + 3 * loss).backward()
    grads = [p.grad for p in block.parameters()] + [center.grad, aux.grad]
    block.zero_grad(set_to_none=True)
    return grads


# (path, map side, views' layout, the block's options, the fused Functions the case runs): 2 samples, 2 views,
# 32 channels. The flat path's cases compile the captured graph with Dynamo (which traces each Function's backward:
# what failed on TokenBlock); the pixel-block path's run it as captured (Dynamo takes ~50 s a case over its many
# graph breaks, and the capture is what failed there).
CASES = [
    ("auto", 4, "nhwc", {"drop": 0.0}, (_flat_train.TokenBlock, FactoredUpdate)),  # 64 tokens: the factored form
    ("auto", 2, "nhwc", {"drop": 0.2}, (_flat_train.TokenBlock, SubspaceUpdate)),  # 16 tokens: residuals formed
    ("auto", 4, "nhwc", {"drop": 0.2, "merge": "cat"}, (FactoredUpdate,)),  # the update form on its own
    ("auto", 4, "nchw", {"drop": 0.2}, (_flat._MaskedUpdate,)),  # NCHW views
    ("blocked", 4, "nhwc", {"drop": 0.2}, (_ops.MarkerHidden, _update.AffineUpdate, _update.SquaredError)),
    ("blocked", 4, "nchw", {"drop": 0.0}, (_ops.MarkerHidden, _update.AffineUpdate, _update.SquaredError)),
]


@pytest.mark.parametrize("around", ["forward+backward", "backward"])
@pytest.mark.parametrize("path, h, layout, options, functions", CASES,
                         ids=["-".join([c[0], str(c[1]), c[2], *map(str, c[3].values())]) for c in CASES])
@pytest.mark.usefixtures("fresh_dynamo")
def test_compiled_autograd_equals_eager(path, h, layout, options, functions, around, count_calls):
    torch.manual_seed(0)
    block = fopasm.FoPASM(32, **options).train()
    with torch.no_grad():
        for p in block.parameters():
            p.normal_(0, 0.3)
    center, aux = torch.randn(2, 32, h, h), _views(layout, 2, 2, 32, h)
    calls = {fn: count_calls(fn, "forward") for fn in functions}
    with fopasm.impl(path):
        want = _grads(block, center, aux, seed=1)
        ran = {fn.__name__: len(c) for fn, c in calls.items()}
        assert all(ran.values()), f"the case was to run {ran}"
        captures = counters["compiled_autograd"]["captures"]
        compiler = torch.compile(backend="eager") if path != "blocked" else (lambda graph: graph)
        enabled = functools.partial(compiled_autograd._enable, compiler)
        if around == "backward":
            got = _grads(block, center, aux, seed=1, backward=enabled)
        else:
            with enabled():
                got = _grads(block, center, aux, seed=1)
        assert counters["compiled_autograd"]["captures"] > captures  # the backward was compiled
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w)

