"""The block keeps no copy of its auxiliary input for backward: it is rebuilt from the block's output.

`fopasm._update.InputFromOutput`: in eager training the marker's backward rebuilds ``X`` from
``X^ = X + gamma * Dropout(r^S)``, which whatever follows the block keeps anyway. These tests check
that nothing saved shares ``X``'s storage, that the gradients stay those of the equations on every
path through the graph, and that misuse (in-place edits of the output, a second backward) is caught.
"""

import copy

import pytest
import torch
from test_core import assert_all_close, block_grads, randn, randomize, reference_grads

import fopasm
from fopasm import FoPASM


@pytest.fixture(autouse=True)
def blocked_path():
    """The rebuilt input is the blocked path's (the flat one lets autograd keep what it needs)."""
    with fopasm.impl("blocked"):
        yield


def saved_storages(fn):
    """Run ``fn()`` and return its result and the storages of every tensor autograd saved meanwhile."""
    ptrs = []

    def pack(t):
        ptrs.append(t.untyped_storage().data_ptr())
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    return out, set(ptrs)


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("options", [{}, {"manifold": False}, {"merge": "cat"}])
def test_training_forward_saves_nothing_sharing_the_aux_input(channels_last, options):
    block = randomize(FoPASM(16, **options), 1).train()
    center = torch.randn(2, 16, 6, 7, requires_grad=True)
    aux = torch.randn(2, 3, 16, 6, 7)
    if channels_last:
        aux = aux.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)
    aux.requires_grad_()
    out, ptrs = saved_storages(lambda: block(center, aux))
    assert aux.untyped_storage().data_ptr() not in ptrs
    assert out.aux.untyped_storage().data_ptr() in ptrs  # what it keeps instead: its own output
    # The control, so the check can fail: a marker that low-passes D has no fused backward to rebuild
    # aux in, and keeps it.
    lowpass = randomize(FoPASM(16, marker_lowpass=3, **options), 1).train()
    _, ptrs = saved_storages(lambda: lowpass(center, aux))
    assert aux.untyped_storage().data_ptr() in ptrs


def _grads_for(block, center, aux, loss_of, wrt):
    center, aux = center.clone().requires_grad_(), aux.clone().requires_grad_()
    out = block(center, aux)
    inputs = {"center": center, "aux": aux, **dict(block.named_parameters())}
    names = list(inputs) if wrt == "all" else [n for n in inputs if n in wrt or wrt == "params" and "." in n]
    grads = torch.autograd.grad(loss_of(out), [inputs[n] for n in names], allow_unused=True)
    return [g if g is not None else torch.zeros_like(inputs[n]) for g, n in zip(grads, names)]


@pytest.mark.parametrize("loss_of", [
    lambda o: o.reg_loss + o.center.square().sum(),  # the aux output does not reach the loss
    lambda o: o.aux.sum() * 0.5 + 2 * o.reg_loss,
], ids=["reg-only", "aux-and-reg"])
@pytest.mark.parametrize("wrt", ["all", "params", ["aux"], ["marker.down.weight"], ["subspace.gamma"]])
def test_every_path_through_the_graph_gives_the_reference_gradients(loss_of, wrt):
    """The same gradients with the rebuild (training, grad on) as with the input kept (checkpoint=True)."""
    center, aux = randn(0, 2, 16, 5, 4), randn(1, 2, 3, 16, 5, 4)
    block = randomize(FoPASM(16, drop=0.0, dtype=torch.float64), 2).train()
    got = _grads_for(block, center, aux, loss_of, wrt)
    block.checkpoint = True  # keeps the inputs and recomputes the block in backward: no rebuild
    want = _grads_for(block, center, aux, loss_of, wrt)
    assert len(got) == len(want) >= 1
    assert_all_close(got, want)
    assert any(g.abs().sum() > 0 for g in got)


def test_frozen_backbone_features_still_train_the_block():
    """aux and center without grad (a frozen backbone): the block's parameter gradients are the equations'."""
    block = randomize(FoPASM(16, drop=0.0, dtype=torch.float64), 3).train()
    center, aux = randn(0, 1, 16, 4, 6), randn(1, 1, 2, 16, 4, 6)
    out = block(center, aux)
    g = torch.Generator().manual_seed(0)
    gc, ga = (torch.randn(t.shape, generator=g).double() for t in out[:2])  # as reference_grads draws them
    loss = (out.center * gc).sum() + (out.aux * ga).sum() + 3.0 * out.reg_loss
    got = torch.autograd.grad(loss, list(block.parameters()), allow_unused=True)
    _, want = reference_grads(block, center, aux)
    assert_all_close(got, want[2:])


def test_float32_rebuild_error_stays_within_the_reference_tolerance():
    """A large gamma, so X^ - gamma * r~ cancels: the rebuilt X still gives gradients to 1e-5 of scale."""
    block = randomize(FoPASM(32, drop=0.0), 5).train()
    with torch.no_grad():
        block.subspace.gamma.fill_(3.0)
    center, aux = randn(0, 2, 32, 6, 6, dtype=torch.float32), randn(1, 2, 4, 32, 6, 6, dtype=torch.float32)
    _, got = block_grads(block, center, aux)
    ref = copy.deepcopy(block).double()
    _, want = reference_grads(ref, center.double(), aux.double())
    assert_all_close(got[:2], want[:2], scaled=1e-5)
    assert_all_close(got[2:], want[2:], scaled=1e-4)


@pytest.mark.parametrize("aux_in_loss", [True, False])
def test_retain_graph_backward_twice_doubles_the_gradients(aux_in_loss):
    block = randomize(FoPASM(16), 4).train()
    aux = torch.randn(1, 2, 16, 5, 5, requires_grad=True)
    out = block(torch.randn(1, 16, 5, 5), aux)
    loss = out.reg_loss + (out.aux.square().sum() if aux_in_loss else 0)
    loss.backward(retain_graph=True)
    first = [aux.grad.clone()] + [p.grad.clone() for p in block.parameters()]
    loss.backward()
    for a, b in zip([aux.grad] + [p.grad for p in block.parameters()], first):
        torch.testing.assert_close(a, 2 * b)
    assert first[0].abs().sum() > 0


@pytest.mark.parametrize("aux_in_loss", [True, False])
def test_in_place_edit_of_the_aux_output_is_caught(aux_in_loss):
    """The block's backward reads its output: editing it in place is an error, as for any saved tensor."""
    block = randomize(FoPASM(16), 4).train()
    aux = torch.randn(1, 2, 16, 5, 5, requires_grad=True)
    out = block(torch.randn(1, 16, 5, 5), aux)
    with torch.no_grad():
        out.aux.mul_(2)
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        (out.reg_loss + (out.aux.sum() if aux_in_loss else 0)).backward()


def test_autocast_keeps_the_input_instead_of_rebuilding_it_from_16_bit_output():
    """Under bf16 autocast the output is 16-bit: X rebuilt from it, through the softmax weights exp(D / tau),
    gave input gradients 60% off their scale. The block keeps X then; they are as close as the flat path's."""
    block = randomize(FoPASM(64, drop=0.0), 0).train()
    center, aux = torch.randn(1, 64, 60, 80), torch.randn(1, 4, 64, 60, 80)

    def aux_grad(autocast):
        a = aux.clone().requires_grad_()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            out = block(center, a)
            (out.center.float().sum() + out.aux.float().square().sum() * 0.01 + out.reg_loss).backward()
        return a.grad

    ref, got = aux_grad(False), aux_grad(True)
    assert (got - ref).abs().max() <= 0.03 * ref.abs().max()
