"""Dropout in a compiled block on the CPU: the eager block's 16-bit Bernoulli mask, traced, one graph, used consistently.

Under ``torch.compile`` on the CPU the flat path draws its dropout mask as the eager CPU path does (16 random
bits an element, four from each 64-bit draw, here by ``torch.randint``: Dynamo breaks the graph at ``random_``),
not through ``native_dropout``, whose compiled random numbers are one scalar Philox draw per element (4.2
against 1.2 ms for 327,680 elements; a block's training step at the main job's stage 1 took 3.4x its eager
time compiled, 1.7x now). Elsewhere (CUDA) the compiled path keeps ``native_dropout``.
"""

from __future__ import annotations

import pytest
import torch

import fopasm
from fopasm._update import dropout_keep_mask

pytestmark = pytest.mark.usefixtures("fresh_dynamo")


def test_compiled_keep_mask_is_bernoulli_in_every_lane():
    """Each of the four 16-bit lanes of a 64-bit draw keeps at the rate asked for, and the draws differ per call."""

    def keep(x):
        mask, _ = dropout_keep_mask((200_000,), 0.1, x.device)
        return mask.to(torch.float32)

    torch.manual_seed(0)
    compiled = torch.compile(keep, fullgraph=True, backend="inductor")
    masks = torch.stack([compiled(torch.zeros(1)) for _ in range(5)])  # 1e6 draws: the rate's sd is 3e-4
    for lane in range(4):
        assert abs(float(masks[:, lane::4].mean()) - 0.9) < 0.003, lane
    assert (masks[0] != masks[1]).any()
    dropped = 1 - masks  # neighbours independent: both dropped at p^2
    assert abs(float((dropped[:, :-1] * dropped[:, 1:]).mean()) - 0.01) < 0.002


def _graph_ops(block, center, aux) -> str:
    """The code of the FX graph Dynamo captures for ``block(center, aux)`` (run eagerly from it)."""
    code = []

    def backend(gm, inputs):
        code.append(gm.code)
        return gm.forward

    torch.compile(block, fullgraph=True, backend=backend)(center, aux)
    return "\n".join(code)


@pytest.mark.parametrize("layout", ["nhwc", "nchw"])
def test_compiled_cpu_block_draws_the_cpu_mask(layout):
    block = fopasm.FoPASM(16, drop=0.1).train()
    aux = torch.randn(2, 3, 6, 6, 16).permute(0, 1, 4, 2, 3) if layout == "nhwc" else torch.randn(2, 3, 16, 6, 6)
    code = _graph_ops(block, torch.randn(2, 16, 6, 6), aux)
    assert "randint" in code and "native_dropout" not in code and "bernoulli" not in code


@pytest.mark.parametrize("checkpoint", [False, True])
def test_compiled_dropout_forward_and_backward_use_one_mask(checkpoint):
    """With ``L = <X^ - X, G>`` (``X`` detached), ``dL/dgamma = L / gamma`` exactly when backward applies the
    forward's mask (also when the checkpointed block recomputes it); the residuals are dropped at rate p."""
    torch.manual_seed(0)
    block = fopasm.FoPASM(16, drop=0.3, gamma_init=0.5, checkpoint=checkpoint).train()
    center = torch.randn(2, 16, 8, 8)
    aux = torch.randn(2, 3, 8, 8, 16).permute(0, 1, 4, 2, 3)
    g_center, g_aux = torch.randn_like(center), torch.randn_like(aux)
    compiled = torch.compile(block, fullgraph=True, backend="inductor")
    for _ in range(2):  # two draws
        block.zero_grad(set_to_none=True)
        new_center, new_aux, _ = compiled(center.requires_grad_(), aux.requires_grad_())
        d_center, d_aux = new_center - center.detach(), new_aux - aux.detach()
        loss = (d_center * g_center).sum() + (d_aux * g_aux).sum()
        loss.backward()
        torch.testing.assert_close(block.gamma.grad, loss.detach() / block.gamma.detach(), rtol=1e-4, atol=1e-5)
        kept = float((d_aux != 0).float().mean())
        assert abs(kept - 0.7) < 0.05, kept  # 2*3*64*16 = 6144 elements: the rate's sd is 0.006
        center.grad = aux.grad = None


@pytest.mark.parametrize(("layout", "backend"), [("nhwc", "aot_eager"), ("nchw", "aot_eager"), ("nhwc", "inductor")])
def test_a_graph_drawing_from_the_generator_drops_what_eager_drops(layout, backend):
    """Compiled with a backend that draws from the CPU generator as eager does (aot_eager; inductor with
    ``fallback_random``), the block drops the elements eager drops: the same outputs and gradients from one seed."""
    torch.manual_seed(0)
    block = fopasm.FoPASM(16, drop=0.3, gamma_init=0.5).train()
    center = torch.randn(2, 16, 8, 8)
    aux = torch.randn(2, 3, 8, 8, 16).permute(0, 1, 4, 2, 3) if layout == "nhwc" else torch.randn(2, 3, 16, 8, 8)
    g_center, g_aux = torch.randn_like(center), torch.randn_like(aux)

    def run(fn):
        torch.manual_seed(1)
        c, a = center.clone().requires_grad_(), aux.clone().requires_grad_()
        new_center, new_aux, loss = fn(c, a)
        grads = torch.autograd.grad([new_center, new_aux, loss], [c, a, block.gamma], [g_center, g_aux, None])
        return new_center, new_aux, loss, *grads

    eager = run(block)
    with torch._inductor.config.patch(fallback_random=True):
        traced = run(torch.compile(block, fullgraph=True, backend=backend))
    dropped = eager[1] == aux  # the update's zeros: dropped residuals
    assert 0.2 < float(dropped.float().mean()) < 0.4
    assert torch.equal(traced[1] == aux, dropped)
    for got, want in zip(traced, eager):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
