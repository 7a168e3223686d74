"""The main job's training step with AdamW's fused kernel against its loop implementation, side by side.

    python benchmarks/bench_optimizer.py [--variant b0] [--size 64 64] [--batch 8] [--repeats 61]
        [--warmup 3] [--threads 1] [--steady-allocator] [--name optimizer_cpu]

CMNeXt and LFX (5 views, 14 classes), each with the main job's optimizer (``lfx.optim.build_optimizer``:
three groups) once fused and once as PyTorch's loop over the parameters (``fused=False``, the CPU's
default), four candidates timed in rotation in one process (``_common.time_alternating``), medians of
``--repeats`` rounds. Reports each step's median, fused over loop per model, and LFX over CMNeXt per
implementation as the median of per-round ratios with its 95% interval. The defaults are the main
job's scale (MiT-B0, 64x64, batch 8). Writes results/<name>.{md,json}.
"""

from __future__ import annotations

import argparse
import json

import torch
from _common import (
    machine,
    markdown_table,
    per_round_summary,
    percent_summary,
    steady_allocator,
    time_alternating,
    write_results,
)
from bench_overhead import build, train_step_fn

VIEWS, CLASSES = 5, 14


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", default="b0", help="MiT size b0..b5 (default b0, the main job's)")
    parser.add_argument("--size", type=int, nargs=2, default=(64, 64), metavar=("H", "W"))
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=61, help="rounds of the four candidates (default 61)")
    parser.add_argument("--warmup", type=int, default=3, help="warm-up runs of each candidate (default 3)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steady-allocator", action="store_true",
                        help="keep glibc from trimming the heap in the timed runs (no page faults once warm)")
    parser.add_argument("--name", default="optimizer_cpu", help="results/<name>.{md,json} (default optimizer_cpu)")
    args = parser.parse_args(argv)
    if args.steady_allocator and not steady_allocator():
        parser.error("--steady-allocator needs glibc (mallopt), which this process does not have")
    try:
        torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], fused=True)
    except RuntimeError:
        parser.error(f"needs AdamW's fused kernel for the CPU (PyTorch 2.4 or later); this is PyTorch {torch.__version__}")
    torch.set_num_threads(args.threads)
    cpu = torch.device("cpu")
    x = torch.randn(args.batch, VIEWS, 3, *args.size)
    target = torch.randint(0, CLASSES, (args.batch, *args.size))
    fns = {f"{name} {impl}": train_step_fn(build(name, args.variant, VIEWS, cpu), x, target, fused=impl == "fused")
           for name in ("cmnext", "lfx") for impl in ("fused", "loop")}
    t = time_alternating(fns, repeats=args.repeats, warmup=args.warmup)
    def ratio(a: str, b: str) -> dict:
        return per_round_summary(x / y for x, y in zip(t[a]["all"], t[b]["all"]))

    ratios = {**{f"{name} fused/loop": ratio(f"{name} fused", f"{name} loop") for name in ("cmnext", "lfx")},
              **{f"lfx/cmnext {impl}": ratio(f"lfx {impl}", f"cmnext {impl}") for impl in ("fused", "loop")}}
    v = args.variant.upper()
    rows = [[f"training step, {impl} (ms)", f"{t[f'cmnext {impl}']['median'] * 1e3:.0f}",
             f"{t[f'lfx {impl}']['median'] * 1e3:.0f}", percent_summary(ratios[f"lfx/cmnext {impl}"])] for impl in ("fused", "loop")]
    rows.append(["fused over loop, per round", percent_summary(ratios["cmnext fused/loop"]), percent_summary(ratios["lfx fused/loop"]), ""])
    info = machine(args.threads)
    md = (f"# The main job's training step: AdamW fused against its loop implementation\n\n"
          f"{args.size[0]}x{args.size[1]}, {VIEWS} views, {CLASSES} classes, batch {args.batch}, CPU, "
          f"{args.threads} thread(s); the main job's optimizer (build_optimizer: three groups); medians of "
          f"{args.repeats} rounds of the four candidates in rotation after {args.warmup} warm-up run(s); the "
          f"ratios pair the runs of one round.\n\n"
          + markdown_table(["", f"CMNeXt-{v}", f"LFX-{v}", "LFX vs CMNeXt, per round"], rows)
          + f"\n\nMachine: `{info}`\n")
    data = json.loads(json.dumps({"times": t, "ratios": ratios, "machine": info, "args": vars(args)}))  # as written
    print(md)
    print(write_results(args.name, md, data))
    return data


if __name__ == "__main__":
    main()
