"""Execution paths of the FoP-ASM block: how the path is chosen, and the flat path's operator budget.

The budget (issue #17, ``benchmarks/bench_dispatch.py`` prints the full table): one block at MiT-B2's
stage-1 shape dispatches <= 25 aten operators forward and <= 75 forward + backward on the flat path;
these tests hold it at the shapes they can afford, with a little slack for other torch versions.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

import fopasm
from fopasm import FoPASMError
from fopasm._impl import use_blocked

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))
from bench_dispatch import block_counts, build, model_counts


def test_auto_blocks_only_large_cpu_maps_and_never_under_compile():
    # the main job's stage 1 (8 x 4 views, 32 x 16 x 16): blocked in eval mode, flat in training mode
    assert use_blocked("cpu", 2**18, False) and not use_blocked("cpu", 2**18, False, training=True)
    assert not use_blocked("cpu", 2**17, False)  # its stage 2 (8 x 4 views, 64 x 8 x 8)
    assert use_blocked("cpu", 4 * 512 * 15 * 20, False, training=True)  # LFX-B2's stage 4 at 480x640
    assert not use_blocked("cuda", 2**24, False)
    assert not use_blocked("meta", 2**24, False)
    assert not use_blocked("cpu", 2**24, True)
    with fopasm.impl("blocked"):
        assert use_blocked("cuda", 16, False) and not use_blocked("cpu", 2**24, True)
    with fopasm.impl("flat"):
        assert not use_blocked("cpu", 2**24, False)


def test_impl_nests_and_the_environment_variable_is_read(monkeypatch):
    assert fopasm.get_impl() == "auto"
    with fopasm.impl("flat"):
        with fopasm.impl("blocked"):
            assert fopasm.get_impl() == "blocked"
        assert fopasm.get_impl() == "flat"
    monkeypatch.setenv("FOPASM_IMPL", "blocked")
    assert fopasm.get_impl() == "blocked"
    monkeypatch.setenv("FOPASM_IMPL", "fast")
    with pytest.raises(FoPASMError, match="FOPASM_IMPL must be one of 'auto', 'flat', 'blocked', 'autograd', got 'fast'"):
        fopasm.get_impl()
    with pytest.raises(FoPASMError, match="impl must be one of"), fopasm.impl("Flat"):
        pass


def test_impl_holds_in_its_own_thread():
    """Two threads forcing different paths at once each see their own, inner and outer (a shared stack
    let one thread's exit pop the other's choice)."""
    import threading

    barrier, seen = threading.Barrier(2, timeout=30), {}  # a thread that fails breaks it for the other: no hang

    def run(outer: str, inner: str) -> None:
        with fopasm.impl(outer):
            barrier.wait()
            with fopasm.impl(inner):
                barrier.wait()
                seen[outer, "inner"] = fopasm.get_impl()
                barrier.wait()
            barrier.wait()  # the other thread's inner `with` has exited too
            seen[outer, "outer"] = fopasm.get_impl()

    threads = [threading.Thread(target=run, args=args) for args in (("flat", "blocked"), ("blocked", "autograd"))]
    with fopasm.impl("autograd"):
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert fopasm.get_impl() == "autograd"
    assert seen == {("flat", "inner"): "blocked", ("flat", "outer"): "flat",
                    ("blocked", "inner"): "autograd", ("blocked", "outer"): "blocked"}
    assert fopasm.get_impl() == "auto"


def test_a_thread_started_inside_impl_takes_it_through_copy_context():
    """As ``impl``'s docstring says: a new thread starts without the choice, and ``copy_context().run`` hands it on."""
    import contextvars
    import threading

    seen = {}

    def record(name: str) -> None:
        seen[name] = fopasm.get_impl()

    with fopasm.impl("blocked"):
        plain = threading.Thread(target=record, args=("plain",))
        context = contextvars.copy_context()
        copied = threading.Thread(target=context.run, args=(record, "copied"))
        for t in (plain, copied):
            t.start()
            t.join()
    assert seen == {"plain": "auto", "copied": "blocked"}


def test_the_environment_variable_chooses_the_path_in_a_new_process():
    """``FOPASM_IMPL=blocked`` runs the blocked Functions on a small map (which auto runs flat)."""
    code = ("import torch, fopasm, fopasm._ops as ops\n"
            "calls = []\n"
            "orig = ops.MarkerHidden.apply\n"
            "ops.MarkerHidden.apply = lambda *a: calls.append(1) or orig(*a)\n"
            "fopasm.FoPASM(8)(torch.randn(1, 8, 4, 4), torch.randn(1, 2, 8, 4, 4))\n"
            "print(len(calls))\n")
    for impl, calls in (("blocked", "1"), ("auto", "0"), ("flat", "0")):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             env={**os.environ, "FOPASM_IMPL": impl})
        assert out.stdout.strip() == calls, (impl, out.stdout, out.stderr)


@pytest.mark.parametrize("device", ["cpu", "meta"])
def test_flat_block_operator_budget(device):
    """<= 25 forward, <= 75 forward + backward, the same at any map size (no pixel-block loops).

    ``meta`` runs the formulation every device but the CPU runs (fused dropout, plain log-sum-exp).
    """
    counts = [block_counts(64, size, 5, "flat", device) for size in ((16, 20), (120, 160))]
    assert counts[0] == counts[1], counts
    assert counts[0]["forward"] <= 25 and counts[0]["forward + backward"] <= 75, counts[0]


def test_blocked_path_grows_with_the_map_and_the_counter_can_fail():
    small, large = (block_counts(64, size, 5, "blocked") for size in ((16, 20), (120, 160)))
    assert large["forward"] > small["forward"] > 25, (small, large)


def test_lfx_dispatches_at_most_a_fifth_more_than_cmnext_on_the_flat_path():
    """Whole models at a small size (MiT-B0 has fewer operators than B2, so its ratio is the larger).

    The flat path as GPUs run it; on the CPU a forward without gradients takes the CPU's inference form,
    which dispatches about twice the flat path's operators a block (fewer passes over the views), and a
    training step the factored Function where it pays (some 30 operators on the weights alone more for
    fewer and smaller token GEMMs).
    """
    x, target = torch.randn(1, 5, 3, 64, 64), torch.randint(0, 14, (1, 64, 64))
    cmnext, lfx = build("b0", 5, False), build("b0", 5, True)
    base, gpu_steps, cpu = (model_counts(m, x, target, impl)
                            for m, impl in ((cmnext, "flat"), (lfx, "flat-cuda"), (lfx, "flat")))
    for key in ("forward", "forward + backward"):
        assert gpu_steps[key] / base[key] <= 1.2, (key, gpu_steps, base)
    assert cpu["forward + backward"] / base["forward + backward"] <= 1.3, (cpu, base)
    assert cpu["forward"] / base["forward"] <= 1.35, (cpu, base)


def test_cpu_inference_form_dispatches_the_same_at_any_map_size():
    """No pixel-block loops in the inference form either: <= 50 operators a block, whatever the map."""
    from bench_dispatch import count_ops

    block = fopasm.FoPASM(64, gamma_init=0.1).eval()
    counts = []
    for h, w in ((16, 20), (120, 160)):
        center = torch.randn(1, 64, h, w)
        aux = torch.randn(1, 4, h, w, 64).permute(0, 1, 4, 2, 3)  # NHWC views
        with torch.no_grad(), fopasm.impl("flat"):
            counts.append(count_ops(lambda c=center, a=aux: block(c, a)))
    assert counts[0] == counts[1] <= 50, counts



class _GemmShapes(TorchDispatchMode):
    """The (rows, columns) of every matrix product's result, with its operands' layouts."""

    def __init__(self) -> None:
        super().__init__()
        self.results: list[tuple[str, tuple[int, ...], list]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        if func.overloadpacket.__name__ in ("mm", "addmm", "bmm", "baddbmm"):
            self.results.append((str(func), tuple(out.shape),
                                 [(tuple(a.shape), a.stride()) for a in args if isinstance(a, torch.Tensor)]))
        return out


@pytest.mark.parametrize("channels", [32, 64, 160])
def test_cpu_token_path_computes_no_narrow_gemm(channels):
    """On the CPU's token path no GEMM, forward or backward, writes fewer than 16 contiguous output columns.

    MKL runs those 3-5x slower than their transposes. At 32 channels the hidden width and the rank are 8,
    at 64 the rank, at 160 the rank 10: every down-projection and, in backward, every weight gradient of
    an up-projection would otherwise be one. Matrix-vector products (one row or column) are exempt, and
    so are products of the weights alone (the factored form's ``E = W_up - W_up^S M`` and the like), whose
    rows are channels, not pixel tokens.
    """
    block = fopasm.FoPASM(channels).train()
    with torch.no_grad():
        block.subspace.gamma.fill_(0.1)
    center = torch.randn(2, channels, 8, 8, requires_grad=True)
    aux = torch.randn(2, 4, 8, 8, channels).permute(0, 1, 4, 2, 3).requires_grad_()  # NHWC views, as in LFX
    with fopasm.impl("flat"), _GemmShapes() as gemms:
        out = block(center, aux)
        (out.center.sum() + out.aux.sum() + out.reg_loss).backward()
    assert len(gemms.results) >= 12  # six projections, each with its backward
    tokens = {2 * 64, 2 * 4 * 64, 2 * 5 * 64}  # the centers', the views', all of them
    narrow = [r for r in gemms.results if min(r[1][-2:]) > 1 and r[1][-1] < 16 and r[1][-2] in tokens]
    assert not narrow, narrow


def test_reentrant_checkpointing_recomputes_the_same_path_and_dropout():
    """The forward of reentrant checkpointing runs without grad and its recomputation with grad: both take
    the path of the block's mode (here flat, 2^18 aux elements in training), so the recomputed dropout
    masks are those of the forward and the gradients are those of the outputs the loss saw."""
    block = fopasm.FoPASM(32, gamma_init=0.1).train()
    center = torch.randn(2, 32, 32, 32, requires_grad=True)
    aux = torch.randn(2, 4, 32, 32, 32, requires_grad=True)  # 2^18 elements

    def grads(run):
        torch.manual_seed(1)
        out = run()
        (out[0].square().sum() + out[1].square().sum() + out[2]).backward()
        result = [t.detach().clone() for t in out] + [center.grad.clone(), aux.grad.clone()]
        center.grad = aux.grad = None
        return result

    plain = grads(lambda: block(center, aux))
    checkpointed = grads(lambda: torch.utils.checkpoint.checkpoint(block, center, aux, use_reentrant=True))
    for a, b in zip(plain, checkpointed):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("path", ["flat", "blocked"])
def test_cpu_dropout_masks_are_kept_at_one_byte_per_element(path):
    """Both CPU paths keep their dropout masks for backward as uint8, not as bool or float.

    A float mask is four bytes per element of every view; a bool one converts into float (each time
    a kernel applies it) 5-15x slower than uint8 on the CPU. Found among the saved tensors as the ones
    of the views' size holding only zeros and ones.
    """
    block = fopasm.FoPASM(16, gamma_init=0.1, drop=0.3).train()
    center = torch.randn(2, 16, 8, 8, requires_grad=True)
    aux = torch.randn(2, 3, 8, 8, 16).permute(0, 1, 4, 2, 3).requires_grad_()
    saved = []
    with fopasm.impl(path), torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t) or t, lambda t: t):
        block(center, aux)

    def is_mask(t):
        return t.numel() >= aux.numel() and (not t.is_floating_point() or bool(((t == 0) | (t == 1)).all()))

    masks = [t for t in saved if is_mask(t)]
    assert masks, "no dropout mask among the saved tensors"
    assert all(t.dtype == torch.uint8 for t in masks), [(t.dtype, tuple(t.shape)) for t in masks]


@pytest.mark.parametrize("cl", [False, True])
def test_dropout_keep_mask_is_the_generators_words_against_the_quantized_threshold(cl):
    """Each keep bit is one 16-bit word of the generator's raw 64-bit draws, kept where it is at least the
    threshold of ``p`` quantized to 1/65536; the mask is uint8, laid out as asked, and the rate exact."""
    from fopasm._update import dropout_keep_mask

    shape, p = torch.Size([3, 5, 7]), 0.3  # 105 elements: the last 64-bit word is only partly used
    torch.manual_seed(11)
    keep, rate = dropout_keep_mask(shape, p, torch.device("cpu"), cl=cl)
    torch.manual_seed(11)
    words = torch.empty(27, dtype=torch.int64).random_(-(2**63), None).numpy().view("int16")[:105]
    drop = round(p * 65536)
    want = torch.from_numpy((words.astype("int64") + 32768 >= drop).astype("uint8"))
    want = want.view(3, 7, 5).transpose(-1, -2) if cl else want.view(shape)
    assert keep.dtype == torch.uint8 and keep.shape == shape
    assert keep.transpose(-1, -2).is_contiguous() if cl else keep.is_contiguous()
    assert torch.equal(keep, want)
    assert rate == 1 - drop / 65536
