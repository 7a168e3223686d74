"""torch.compile against eager on the CPU: a whole LFX model, inference and a training step.

    python benchmarks/bench_compile.py [--variant b2] [--size 480 640] [--backend inductor] [--repeats 7]

LFX (5 views, 14 classes, batch 1, one thread). The compiled and the eager model share their weights
and are timed in alternation (compiled, eager, compiled, ...), medians after ``--warmup`` runs each:
forward (eval, no grad) and training step (forward, loss, backward, AdamW as the main job builds it,
fused where available; the optimizer runs eagerly in both). Compile time is reported apart: the first
compiled forward and the first compiled training step, each minus an eager run of the same. The compiled
logits are checked against eager's.
Writes results/compile_cpu.{md,json} (``--name`` picks another name).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from _common import machine, markdown_table, time_alternating, write_results
from bench_overhead import build, train_step_fn

VIEWS, CLASSES = 5, 14


def forward_fn(model, x):
    def run():
        model.eval()
        with torch.no_grad():
            return model(x)
    return run


def seconds(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", default="b2", help="MiT size b0..b5 (default b2)")
    parser.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    parser.add_argument("--backend", default="inductor", help="torch.compile backend (default inductor)")
    parser.add_argument("--repeats", type=int, default=7, help="alternations (default 7)")
    parser.add_argument("--warmup", type=int, default=2, help="warm-up runs of each candidate (default 2)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--no-train", action="store_true", help="inference only")
    parser.add_argument("--name", default="compile_cpu", help="results/<name>.{md,json} (default compile_cpu)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = build("lfx", args.variant, VIEWS, torch.device("cpu"))
    compiled = torch.compile(model, backend=args.backend)
    torch.manual_seed(1)
    x = torch.randn(1, VIEWS, 3, *args.size)
    target = torch.randint(0, CLASSES, (1, *args.size))

    eager_s = seconds(forward_fn(model, x))
    compile_s = {"forward": seconds(forward_fn(compiled, x)) - eager_s}
    diff = (forward_fn(compiled, x)().logits - forward_fn(model, x)().logits).abs().max().item()
    print(f"forward compiled in {compile_s['forward']:.0f} s, max |logits - eager| {diff:.1e}", flush=True)
    fwd = time_alternating({"compiled": forward_fn(compiled, x), "eager": forward_fn(model, x)},
                           repeats=args.repeats, warmup=args.warmup)
    print("forward", {n: v["median"] for n, v in fwd.items()}, flush=True)
    results = {"forward": fwd}
    if not args.no_train:
        steps = {"compiled": train_step_fn(compiled, x, target), "eager": train_step_fn(model, x, target)}
        eager_step = seconds(steps["eager"])
        compile_s["train_step"] = seconds(steps["compiled"]) - eager_step
        print(f"training step compiled in {compile_s['train_step']:.0f} s", flush=True)
        results["train_step"] = time_alternating(steps, repeats=args.repeats, warmup=args.warmup)
        print("train_step", {n: v["median"] for n, v in results["train_step"].items()}, flush=True)

    rows = []
    for mode, t in results.items():
        ratio = statistics.median(c / e for c, e in zip(t["compiled"]["all"], t["eager"]["all"]))
        rows.append([mode.replace("_", " "), f"{t['eager']['median'] * 1e3:.0f}", f"{t['compiled']['median'] * 1e3:.0f}",
                     f"{ratio:.3f}", f"{compile_s[mode]:.0f}"])
    info = machine(args.threads)
    name = f"LFX-{args.variant.upper()}"
    md = (f"# torch.compile vs eager on the CPU: {name}\n\n"
          f"{args.size[0]}x{args.size[1]}, {VIEWS} views, {CLASSES} classes, batch 1, {args.threads} thread(s), "
          f"backend `{args.backend}`; medians of {args.repeats} alternating runs after {args.warmup} warm-up "
          f"run(s); compiled/eager is the median of the per-round ratios. Compile time: the first compiled "
          f"call minus an eager one. Compiled logits vs eager: max |diff| {diff:.1e}.\n\n"
          + markdown_table(["", "eager ms", "compiled ms", "compiled/eager", "compile s"], rows)
          + f"\n\nCommand: `python benchmarks/bench_compile.py --variant {args.variant} --size {args.size[0]} "
            f"{args.size[1]} --backend {args.backend} --repeats {args.repeats} --warmup {args.warmup}`\n\n"
            f"Machine: `{info}`\n")
    print(write_results(args.name, md, {"machine": info, "args": vars(args), "compile_s": compile_s,
                                         "max_abs_diff": diff, **results}))


if __name__ == "__main__":
    main()
