"""What FoP-ASM adds to CMNeXt: LFX-B2 against its CMNeXt-B2 baseline, side by side in one process.

    python benchmarks/bench_overhead.py [--threads 1] [--repeats 15] [--warmup 3] [--size 480 640] [--views 5]
        [--variant b2] [--batch 1] [--compile] [--no-forward] [--no-train] [--no-memory] [--block-share]
        [--steady-allocator] [--need-loss] [--plain-adamw] [--name overhead]

Parameters, MACs (torch.utils.flop_counter.FlopCounterMode; MACs = FLOPs / 2), forward latency (eval,
no grad, ``need_loss=False``: inference, which reads no regularization loss; ``--need-loss`` times the
forward that computes it), training-step latency (forward, backward, AdamW step: the main job's optimizer,
``lfx.optim.build_optimizer``, fused where PyTorch has the kernel; ``--plain-adamw`` gives
``torch.optim.AdamW(model.parameters())`` in PyTorch's default implementation, what every training-step figure
before 2026-12-22's thirteenth session measured) and peak memory, for ``--batch`` (default 1). The two
models are timed in alternation (lfx, cmnext, lfx, ...) so machine noise hits both alike; medians of
``--repeats`` runs after warm-up. Peak memory: each model and mode runs in a fresh subprocess, after a
warm-up run; on CUDA ``max_memory_allocated`` above the allocation before the run, on CPU the resident
set's high-water mark above the one before the run (see ``_common.peak_memory_of``).
``--compile`` times both models under ``torch.compile`` (inductor; compiled in the warm-up runs, eval and
training graphs each once) instead of eagerly, and skips peak memory.
``--block-share`` also times LFX's FoP-ASM blocks inside each of its timed forwards (forward hooks around
each block call; CUDA events on a GPU) and reports, per round, the blocks' time over CMNeXt's forward beside
it and LFX's forward without its blocks over CMNeXt's: what the blocks cost, and whether anything around
them does. The hooks add a few Python calls per block to LFX's timed forwards (microseconds).
Each timed run's minor page faults are counted (the table gives the medians): with glibc's default, dynamic
thresholds a process may settle at none or keep faulting thousands of pages a run, which costs both models
time and differs from run to run. ``--steady-allocator`` keeps glibc from trimming the heap
(``_common.steady_allocator``: the same as ``MALLOC_TRIM_THRESHOLD_=1073741824 MALLOC_MMAP_THRESHOLD_=33554432``
in the environment) for the timed runs.
Writes results/overhead.{md,json} (``--name`` picks another name), with the per-round LFX/CMNeXt ratios and a
distribution-free 95% interval of their median (``_common.median_interval``; from 6 rounds on).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from _common import (
    MEMORY_ENV,
    machine,
    markdown_table,
    peak_memory_of,
    per_round_summary,
    percent_summary,
    steady_allocator,
    time_alternating,
    write_results,
)
from lfx.models import build_lfx
from lfx.optim import build_optimizer

from fopasm import FoPASM


def build(name: str, variant: str, views: int, device: torch.device) -> torch.nn.Module:
    """``lfx``, ``cmnext`` (FoP-ASM off) or ``lfx-ckpt`` (LFX with activation-checkpointed FoP-ASM blocks)."""
    torch.manual_seed(0)
    options = {"checkpoint": True} if name == "lfx-ckpt" else {}
    return build_lfx("seg", variant, num_views=views, num_classes=14, fopasm=(name != "cmnext"), **options).to(device)


def count_macs(model: torch.nn.Module, x: torch.Tensor) -> int:
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model.eval()(x)
    return counter.get_total_flops() // 2


def train_step_fn(model, x, target, plain: bool = False, fused: bool | None = None):
    """One training step as a function: forward, cross-entropy plus the FoP-ASM loss, backward, AdamW.

    The main job's optimizer (its three groups; ``fused`` as :func:`lfx.optim.build_optimizer` takes it,
    ``None``: fused where PyTorch has the kernel), or with ``plain`` ``torch.optim.AdamW(model.parameters())``
    in PyTorch's default implementation (on the CPU a loop of a dozen operators per parameter).
    """
    if plain:
        opt = torch.optim.AdamW(model.parameters(), lr=1e-5)
    else:  # a compiled model's parameters, named as the model's own
        opt = build_optimizer(getattr(model, "_orig_mod", model), lr=1e-5, weight_decay=0.01, fused=fused)

    def step():
        model.train()
        out = model(x)
        loss = torch.nn.functional.cross_entropy(out.logits, target, ignore_index=255) + out.reg_loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return step


class BlockTimer:
    """The time of a model's FoP-ASM block calls, summed per forward (forward hooks; CUDA events on a GPU)."""

    def __init__(self, model: torch.nn.Module, device: torch.device) -> None:
        self.cuda = device.type == "cuda"
        self.spans: list = []
        blocks = [m for m in model.modules() if isinstance(m, FoPASM)]
        if not blocks:
            raise ValueError("the model has no FoPASM blocks to time")
        self.handles = [h for b in blocks for h in (b.register_forward_pre_hook(self._start),
                                                   b.register_forward_hook(self._stop))]

    def _now(self):
        if self.cuda:
            event = torch.cuda.Event(enable_timing=True)
            event.record()
            return event
        return time.perf_counter()

    def _start(self, module, args) -> None:
        self._t0 = self._now()

    def _stop(self, module, args, output) -> None:
        self.spans.append((self._t0, self._now()))

    def take(self) -> float:
        """Seconds spent in the blocks since the last ``take``."""
        if self.cuda:
            torch.cuda.synchronize()
            total = sum(a.elapsed_time(b) for a, b in self.spans) / 1e3
        else:
            total = sum(b - a for a, b in self.spans)
        self.spans.clear()
        return total

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()


def peak_memory_child(args) -> None:
    """Run in a fresh subprocess: print the peak memory (bytes) of one forward or one training step."""
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    model = build(args.child, args.variant, args.views, device)
    x = torch.randn(args.batch, args.views, 3, *args.size, device=device)
    target = torch.randint(0, 14, (args.batch, *args.size), device=device)
    if args.mode == "train_step":
        run = train_step_fn(model, x, target, plain=args.plain_adamw)
    else:
        def run():
            with torch.no_grad():
                model.eval()(x, need_loss=args.need_loss)
    run()  # warm-up: one-time allocations (optimizer state, kernels' workspaces) are not the step's peak
    print(json.dumps({"peak": peak_memory_of(run, device)}))


def peak_memory(name: str, mode: str, args) -> int:
    cmd = [sys.executable, __file__, "--child", name, "--mode", mode, "--variant", args.variant, "--batch", str(args.batch),
           "--views", str(args.views), "--size", *map(str, args.size), "--threads", str(args.threads),
           "--device", args.device, *(["--need-loss"] if args.need_loss else []),
           *(["--plain-adamw"] if args.plain_adamw else [])]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env={**os.environ, **MEMORY_ENV}).stdout
    return json.loads(out.strip().splitlines()[-1])["peak"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1, help="CPU threads (default 1, the stable setting)")
    parser.add_argument("--repeats", type=int, default=15,
                        help="alternations (default 15: with fewer, this machine's drift dominates the training-step ratio)")
    parser.add_argument("--warmup", type=int, default=3, help="warm-up runs of each model (default 3)")
    parser.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--variant", default="b2")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--no-train", action="store_true", help="skip the training-step timing")
    parser.add_argument("--no-forward", action="store_true", help="skip the forward timing")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory runs")
    parser.add_argument("--block-share", action="store_true",
                        help="also time LFX's FoP-ASM blocks inside its timed forwards (forward hooks)")
    parser.add_argument("--steady-allocator", action="store_true",
                        help="keep glibc from trimming the heap in the timed runs (no page faults once warm)")
    parser.add_argument("--need-loss", action="store_true",
                        help="time the forward with need_loss=True (LFX also computes its regularization loss)")
    parser.add_argument("--plain-adamw", action="store_true",
                        help="the training step with torch.optim.AdamW(model.parameters()) in PyTorch's default "
                             "implementation, not the main job's optimizer (build_optimizer: fused where available)")
    parser.add_argument("--compile", action="store_true",
                        help="time both models under torch.compile (inductor) instead of eagerly; no peak memory")
    parser.add_argument("--child", choices=("lfx", "cmnext", "lfx-ckpt"),
                        help="only print the peak memory of this model (lfx-ckpt: FoPASM(checkpoint=True)) for --mode "
                             "in this process; run it with MALLOC_MMAP_THRESHOLD_=65536 MALLOC_TRIM_THRESHOLD_=0 as the "
                             "full benchmark does")
    parser.add_argument("--mode", choices=("forward", "train_step"), default="train_step")
    parser.add_argument("--name", default="overhead", help="results/<name>.{md,json} (default overhead)")
    args = parser.parse_args()
    if args.child:
        return peak_memory_child(args)
    if args.block_share and (args.compile or args.no_forward):
        parser.error("--block-share times the blocks in the eager forward: it takes neither --compile nor --no-forward")
    if args.steady_allocator and not steady_allocator():
        parser.error("--steady-allocator needs glibc (mallopt), which this process does not have")
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    models = {name: build(name, args.variant, args.views, device) for name in ("lfx", "cmnext")}
    x = torch.randn(args.batch, args.views, 3, *args.size, device=device)
    target = torch.randint(0, 14, (args.batch, *args.size), device=device)
    params = {n: sum(p.numel() for p in m.parameters()) for n, m in models.items()}
    macs = {n: count_macs(m, x) for n, m in models.items()}
    print("params", params, "MACs", macs, flush=True)
    runs = {n: torch.compile(m) for n, m in models.items()} if args.compile else models

    def forward(model):
        def run():
            with torch.no_grad():
                model.eval()(x, need_loss=args.need_loss)
        return run

    fwd = None
    blocks = None  # seconds in LFX's blocks in each of its forwards, warm-up ones first
    if not args.no_forward:
        fns = {n: forward(m) for n, m in runs.items()}
        if args.block_share:
            timer, lfx_forward, blocks = BlockTimer(runs["lfx"], device), fns["lfx"], []

            def timed_lfx():
                lfx_forward()
                blocks.append(timer.take())
            fns["lfx"] = timed_lfx
        fwd = time_alternating(fns, repeats=args.repeats, warmup=args.warmup, device=device)
        print("forward", {n: v["median"] for n, v in fwd.items()}, flush=True)
        if blocks is not None:
            timer.remove()
            fwd["lfx"]["blocks"] = blocks = blocks[-args.repeats:]
    train = None
    if not args.no_train:
        train = time_alternating({n: train_step_fn(m, x, target, plain=args.plain_adamw) for n, m in runs.items()},
                                 repeats=args.repeats, warmup=args.warmup, device=device)
        print("train", {n: v["median"] for n, v in train.items()}, flush=True)
    memory = None if args.compile or args.no_memory else \
        {n: {mode: peak_memory(n, mode, args) for mode in ("forward", "train_step")} for n in models}
    print("memory", memory, flush=True)

    def pct(a, b):
        return f"{100 * (a / b - 1):+.2f}%"

    def paired(t):
        """:func:`per_round_summary` of the per-round ratios lfx/cmnext."""
        return per_round_summary(a / b for a, b in zip(t["lfx"]["all"], t["cmnext"]["all"]))

    ratios = {name: paired(t) for name, t in (("forward", fwd), ("train", train)) if t}
    if blocks is not None:
        cm, lf = fwd["cmnext"]["all"], fwd["lfx"]["all"]
        # per round: the blocks' time over CMNeXt's forward, and LFX's forward without them over CMNeXt's
        ratios["blocks_share"] = per_round_summary(t / c for t, c in zip(blocks, cm))
        ratios["forward_without_blocks"] = per_round_summary((t - s) / c for t, s, c in zip(lf, blocks, cm))

    rows = [
        ["parameters", f"{params['cmnext'] / 1e6:.3f}M", f"{params['lfx'] / 1e6:.3f}M", pct(params["lfx"], params["cmnext"])],
        ["GMACs", f"{macs['cmnext'] / 1e9:.2f}", f"{macs['lfx'] / 1e9:.2f}", pct(macs["lfx"], macs["cmnext"])],
    ]
    def paired_row(label, r, share=False):
        """``r``'s median, range and interval as percentages: a ratio's excess over 1, or (``share``) ``r`` itself."""
        return [f"{label}, median of per-round ratios (range{'' if r['ci95'] is None else '; interval'})", "", "",
                percent_summary(r, share)]

    if fwd:
        rows.append(["forward (ms)", f"{fwd['cmnext']['median'] * 1e3:.0f}", f"{fwd['lfx']['median'] * 1e3:.0f}",
                     pct(fwd["lfx"]["median"], fwd["cmnext"]["median"])])
        rows.append(paired_row("forward", ratios["forward"]))
        rows.append(["minor page faults per forward (median)", fwd["cmnext"]["faults"], fwd["lfx"]["faults"], ""])
    if blocks is not None:
        rows.append(["FoP-ASM blocks inside LFX's forward (ms, forward hooks)", "", f"{statistics.median(blocks) * 1e3:.1f}",
                     ""])
        rows.append(paired_row("the blocks' time over CMNeXt's forward", ratios["blocks_share"], share=True))
        rows.append(paired_row("LFX's forward without its blocks over CMNeXt's", ratios["forward_without_blocks"]))
    if train:
        rows.append(["training step (ms)", f"{train['cmnext']['median'] * 1e3:.0f}", f"{train['lfx']['median'] * 1e3:.0f}",
                     pct(train["lfx"]["median"], train["cmnext"]["median"])])
        rows.append(paired_row("training step", ratios["train"]))
        rows.append(["minor page faults per training step (median)", train["cmnext"]["faults"], train["lfx"]["faults"], ""])
    for mode in ("forward", "train_step") if memory else ():
        rows.append([f"peak memory above weights and state, {mode.replace('_', ' ')} (MiB)", f"{memory['cmnext'][mode] / 2**20:.0f}",
                     f"{memory['lfx'][mode] / 2**20:.0f}", pct(memory["lfx"][mode], memory["cmnext"][mode])])
    info = machine(args.threads)
    md = (f"# FoP-ASM overhead: LFX-{args.variant.upper()} vs CMNeXt-{args.variant.upper()}\n\n"
          f"{args.size[0]}x{args.size[1]}, {args.views} views, 14 classes, batch {args.batch}, device {args.device}, "
          f"{args.threads} thread(s){', both models under torch.compile (inductor)' if args.compile else ''}; "
          + ("" if args.no_forward else f"forward with need_loss={args.need_loss}; ")
          + ("" if args.no_train else "training step with " + (
              "torch.optim.AdamW(model.parameters()), PyTorch's default implementation; " if args.plain_adamw
              else "the main job's AdamW (build_optimizer, fused where available); "))
          + f"latencies are medians of {args.repeats} alternating runs after {args.warmup} warm-up run(s); the "
          f"per-round ratios pair each LFX run with the CMNeXt run beside it.\n\n"
          + markdown_table(["", f"CMNeXt-{args.variant.upper()}", f"LFX-{args.variant.upper()}", "LFX vs CMNeXt"], rows)
          + f"\n\nMachine: `{info}`\n")
    print(write_results(args.name, md, {"machine": info, "params": params, "macs": macs, "forward": fwd,
                                         "train": train, "ratios": ratios, "memory": memory, "args": vars(args)}))


if __name__ == "__main__":
    main()
