"""FoP-ASM on a GPU: the reference equality in fp32, bf16/fp16 autocast, the flat path chosen, compile parity,
second derivatives.

Run on a machine with CUDA: ``pytest -m cuda``. Without CUDA every test here is skipped.
``FOPASM_CUDA_TESTS_DEVICE=cpu`` runs them on the CPU instead, to check the tests' own code on a
machine without a GPU; with ``FOPASM_IMPL=flat`` as well, since the CPU takes the blocked path for
large maps (the flat-path test then fails, as it should).
"""

import copy
import os
from contextlib import nullcontext

import pytest
import torch
from test_compile_lfx import assert_grads_close, assert_logits_close, inputs, lfx_b0, train_grads
from test_core import (
    assert_all_close,
    assert_param_grads_close,
    block_grads,
    naive_block,
    randomize,
    reference_grads,
)

import fopasm
import fopasm._ops
import fopasm._update
from fopasm import FoPASM
from fopasm._impl import use_blocked

DEVICE = torch.device(os.environ.get("FOPASM_CUDA_TESTS_DEVICE", "cuda"))
pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(DEVICE.type == "cuda" and not torch.cuda.is_available(), reason="needs a CUDA device"),
]
STAGE1 = (64, 120, 160)  # MiT-B2's stage 1 at 480x640


@pytest.fixture(autouse=True)
def exact_fp32():
    """fp32 means fp32: no TF32 in cuDNN convolutions or matmuls (both may be on by default)."""
    cudnn, matmul = torch.backends.cudnn, torch.backends.cuda.matmul
    saved = cudnn.allow_tf32, matmul.allow_tf32
    cudnn.allow_tf32 = matmul.allow_tf32 = False
    yield
    cudnn.allow_tf32, matmul.allow_tf32 = saved


class OnDevice(torch.nn.Module):
    """A block on DEVICE (fp32, optional autocast) behind a CPU interface, so that test_core's helpers,
    which draw their output gradients from CPU generators, drive it unchanged."""

    def __init__(self, block, autocast=None):
        super().__init__()
        self.block, self.autocast = block, autocast

    def forward(self, center, aux):
        ctx = torch.autocast(DEVICE.type, dtype=self.autocast) if self.autocast else nullcontext()
        with ctx:
            out = self.block(center.to(DEVICE, torch.float32), aux.to(DEVICE, torch.float32))
        return tuple(t.cpu() for t in out)


def on_device(block, autocast=None):
    return OnDevice(copy.deepcopy(block).float().to(DEVICE), autocast)


def cpu(tensors):
    return [None if t is None else t.cpu() for t in tensors]


def block_and_views(shape, seed=0, dtype=torch.float64):
    b, a, c, h, w = shape
    g = torch.Generator().manual_seed(seed)
    center, aux = torch.randn(b, c, h, w, generator=g, dtype=dtype), torch.randn(b, a, c, h, w, generator=g, dtype=dtype)
    return randomize(FoPASM(c, dtype=dtype), seed).eval(), center, aux


@pytest.mark.parametrize("shape", [(2, 4, 16, 12, 10), (1, 4, *STAGE1), (1, 4, 512, 15, 20)])
def test_block_equals_per_view_reference_in_fp32(shape):
    block, center, aux = block_and_views(shape)
    want, want_grads = reference_grads(block, center, aux)  # float64 on the CPU
    got, got_grads = block_grads(on_device(block), center, aux)
    assert_all_close(got, want, scaled=1e-5)
    assert_all_close(cpu(got_grads[:2]), want_grads[:2], scaled=1e-5)
    assert_param_grads_close(block, center, aux, want, cpu(got_grads), want_grads)  # sums over pixels


def test_second_derivatives_on_the_device_equal_the_reference():
    """A gradient of a gradient (``create_graph=True``) through the block on the device, float64: the path the
    device takes by default is standard operators (on the CPU that is ``fopasm.impl("autograd")``)."""
    from test_double_backward import inputs, second_order

    block = randomize(FoPASM(6, drop=0.0, dtype=torch.float64), 3).train()
    center, aux = inputs(True)  # NHWC views, as LFX's hub hands them over
    want = second_order(lambda c, a: naive_block(block, c, a), block, center, aux)
    moved = copy.deepcopy(block).to(DEVICE)
    c, a = (t.detach().to(DEVICE).requires_grad_() for t in (center, aux))
    with fopasm.impl("autograd") if DEVICE.type == "cpu" else nullcontext():
        got = second_order(lambda c, a: tuple(moved(c, a)), moved, c, a)
    for g, w in zip(got, want):
        torch.testing.assert_close(g.cpu(), w, rtol=1e-7, atol=1e-9 * (1 + w.abs().max().item()))


# Tolerances against the fp32 block, relative to each tensor's largest entry. Autocast rounds the GEMMs'
# inputs and outputs to 8 (bf16) or 11 (fp16) significant bits (eps 2**-8, 2**-10), about six times along
# the block's longest chain (input, hidden, GELU, residual, down and up projections), and the marker's
# 1/tau = 14 amplifies the pooled term. Seen on the CPU's autocast: 1.4% (bf16) and 0.13% (fp16) on the
# outputs, as the per-view equations under the same autocast; the bounds are about 8 eps.
AUTOCAST_TOL = {torch.bfloat16: 3e-2, torch.float16: 8e-3}


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=["bf16", "fp16"])
def test_block_under_autocast_is_finite_and_close_to_fp32(dtype):
    # MiT-B2's stage-1 channels on a 30x40 map: at 120x160 this test's loss (sums over every output)
    # gives gamma a gradient of 9e4 in fp32, beyond float16's 65504, a range question a GradScaler answers.
    block, center, aux = block_and_views((1, 4, 64, 30, 40), dtype=torch.float32)
    want, want_grads = block_grads(on_device(block), center, aux)
    got, got_grads = block_grads(on_device(block, autocast=dtype), center, aux)
    assert got[2].dtype == torch.float32  # reg_loss stays float32 under autocast
    for t in [*got, *cpu(got_grads)]:
        assert t is None or torch.isfinite(t).all()
    assert_all_close([t.float() for t in got], want, scaled=AUTOCAST_TOL[dtype])
    assert_all_close([g.float() for g in cpu(got_grads)], cpu(want_grads), scaled=2 * AUTOCAST_TOL[dtype])


class BlockedPathCalled(AssertionError):
    pass


@pytest.fixture
def no_blocked_functions(monkeypatch):
    """The pixel-blocked path's autograd Functions raise when called."""
    def refuse(*args, **kwargs):
        raise BlockedPathCalled("a blocked-path Function ran")
    for fn in (fopasm._ops.MarkerHidden, fopasm._ops.ChannelPool, fopasm._update.AffineUpdate,
               fopasm._update.SquaredError):
        monkeypatch.setattr(fn, "apply", refuse)


def test_auto_takes_the_flat_path_at_every_size(no_blocked_functions):
    c, h, w = STAGE1
    assert not use_blocked(DEVICE.type, 4 * c * h * w, False)
    block, center, aux = block_and_views((1, 4, *STAGE1), dtype=torch.float32)
    block = block.to(DEVICE).train()
    center, aux = center.to(DEVICE).requires_grad_(), aux.to(DEVICE).requires_grad_()
    with fopasm.impl("auto"):
        out = block(center, aux)
        (out.center.sum() + out.aux.sum() + out.reg_loss).backward()
    with fopasm.impl("blocked"), pytest.raises(BlockedPathCalled):  # the spy sees the blocked path when it runs
        block(center, aux)


def test_compiled_block_equals_eager():
    block, center, aux = block_and_views((1, 4, 64, 30, 40), dtype=torch.float32)
    eager = on_device(block)
    compiled = OnDevice(torch.compile(eager.block, fullgraph=True))
    want, want_grads = block_grads(eager, center, aux)
    got, got_grads = block_grads(compiled, center, aux)
    assert_all_close(got, want, scaled=1e-5)
    assert_all_close(cpu(got_grads[:2]), cpu(want_grads[:2]), scaled=1e-4)
    assert_param_grads_close(block, center, aux, cpu(want), cpu(got_grads), cpu(want_grads))
    ref = naive_block(block.double(), center.double(), aux.double())  # and the equations (float64: its
    assert_all_close(got, ref, scaled=1e-5)                            # unshifted exp overflows float32)


@pytest.mark.slow
def test_compiled_lfx_equals_eager():
    model = lfx_b0(DEVICE)
    x, target = inputs(DEVICE)
    compiled = torch.compile(model)
    with torch.no_grad():
        want, got = model.eval()(x), compiled.eval()(x)
    assert_logits_close(got.logits, want.logits)  # inductor sums in other orders (1.3e-5 apart on the CPU)
    torch.testing.assert_close(got.reg_loss, want.reg_loss, rtol=1e-4, atol=1e-7)
    names, params = zip(*model.named_parameters())
    want, got = train_grads(model, params, x, target), train_grads(compiled, params, x, target)
    assert_logits_close(got[0], want[0])
    assert_grads_close(zip(names, got[2]), want[2], rel=1e-3)


def test_lfx_training_step_on_the_device_equals_the_cpu():
    model = lfx_b0(DEVICE)
    x, target = inputs(DEVICE, batch=2)
    names, params = zip(*model.named_parameters())
    on_cpu = lfx_b0("cpu")
    want = train_grads(on_cpu, list(on_cpu.parameters()), x.cpu(), target.cpu())
    got = train_grads(model, params, x, target)
    torch.testing.assert_close(got[0].cpu(), want[0], rtol=1e-3, atol=1e-4)
    assert_grads_close(zip(names, cpu(got[2])), want[2], rel=1e-3)
    opt = torch.optim.AdamW(params, lr=1e-3)
    before = [p.detach().clone() for p in params]
    for p, g in zip(params, got[2]):
        p.grad = g
    opt.step()
    assert all(torch.isfinite(p).all() for p in params)
    assert all(not torch.equal(p, b) for p, b in zip(params, before) if p.grad.abs().sum() > 0)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=["bf16", "fp16"])
def test_lfx_training_step_under_autocast_is_finite(dtype):
    model = lfx_b0(DEVICE)
    x, target = inputs(DEVICE, batch=2)
    # A moderate first scale: the default 2**16 may overflow the first step by design (the scaler then
    # skips it); here the unscaled gradients must come out finite.
    scaler = torch.amp.GradScaler(DEVICE.type, init_scale=2.0**8, enabled=dtype == torch.float16)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    with torch.autocast(DEVICE.type, dtype=dtype):
        out = model.train()(x)
    assert out.reg_loss.dtype == torch.float32 and out.reg_loss > 0
    loss = torch.nn.functional.cross_entropy(out.logits.float(), target) + out.reg_loss
    scaler.scale(loss).backward()
    scaler.unscale_(opt)
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    scaler.step(opt)
    scaler.update()
    assert all(torch.isfinite(p).all() for p in model.parameters())
