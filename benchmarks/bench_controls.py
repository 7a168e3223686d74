"""Where LFX's forward overhead lives: LFX beside CMNeXt and two controls, in rotation in one process.

    python benchmarks/bench_controls.py [--variant b0] [--size 64 64] [--batch 8] [--views 5] [--repeats 81]
        [--warmup 3] [--threads 1] [--steady-allocator] [--name controls_b0_main_job]

``bench_overhead.py --block-share`` splits LFX's forward into its FoP-ASM blocks (timed by hooks) and the
rest, and the rest has measured +0.2% to +1.7% over CMNeXt's whole forward, though it runs CMNeXt's own
operators. This asks why, without hooks. Four models run the eval forward (``need_loss=False``, no grad)
in rotation (``_common.time_alternating``), each round's times divided by CMNeXt's of the same round:

- ``lfx``: LFX (seed 0), as ``bench_overhead.py`` builds it;
- ``cmnext``: CMNeXt (seed 0), the baseline;
- ``lfx_without_blocks``: the same LFX with its ``fopasm`` blocks removed: CMNeXt's computations on LFX's
  weights. At CMNeXt's time, the rest is not in the weights or the other modules;
- ``cmnext_other_seed``: CMNeXt built from seed 1: how far two sets of random weights alone move the time.

``lfx`` minus ``lfx_without_blocks`` is what the blocks cost inside the model, with what they do to the
caches and the allocator around them, and no hooks. Writes results/<name>.{md,json}.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from _common import (
    machine,
    markdown_table,
    per_round_summary,
    percent_summary,
    steady_allocator,
    time_alternating,
    write_results,
)
from lfx.models import build_lfx

MODELS = ("lfx", "cmnext", "lfx_without_blocks", "cmnext_other_seed")


def build(name: str, variant: str, views: int) -> nn.Module:
    torch.manual_seed(1 if name == "cmnext_other_seed" else 0)
    model = build_lfx("seg", variant, num_views=views, num_classes=14, fopasm=name.startswith("lfx")).eval()
    if name == "lfx_without_blocks":
        model.fopasm = nn.ModuleDict()  # LFX.forward skips a stage without a block: CMNeXt's computations
    return model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", default="b0")
    parser.add_argument("--size", type=int, nargs=2, default=(64, 64), metavar=("H", "W"))
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=81, help="rounds of the four forwards (default 81)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="CPU threads (default 1, the stable setting)")
    parser.add_argument("--steady-allocator", action="store_true",
                        help="keep glibc from trimming the heap (no page faults once warm), as bench_overhead.py")
    parser.add_argument("--name", default="controls", help="results/<name>.{md,json} (default controls)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    steady = steady_allocator() if args.steady_allocator else False
    models = {name: build(name, args.variant, args.views) for name in MODELS}
    if len(models["lfx"].fopasm) == 0 or len(models["lfx_without_blocks"].fopasm) != 0:
        raise RuntimeError("the controls are not what they claim: LFX must carry blocks and its copy none")
    torch.manual_seed(0)
    views = torch.randn(args.batch, args.views, 3, *args.size)
    fns = {name: (lambda m=m: m(views, need_loss=False)) for name, m in models.items()}
    with torch.no_grad():
        times = time_alternating(fns, repeats=args.repeats, warmup=args.warmup)
    base = times["cmnext"]["all"]
    ratios = {name: per_round_summary(a / b for a, b in zip(times[name]["all"], base)) for name in MODELS if name != "cmnext"}
    blocks = per_round_summary((a - b) / c for a, b, c in zip(times["lfx"]["all"], times["lfx_without_blocks"]["all"], base))
    mach = machine(args.threads)
    title = f"LFX-{args.variant.upper()} vs CMNeXt-{args.variant.upper()} and two controls"
    rows = [[name, f"{times[name]['median'] * 1e3:.1f}", "" if name == "cmnext" else percent_summary(ratios[name])]
            for name in MODELS]
    rows.append(["lfx - lfx_without_blocks, over CMNeXt's forward", "", percent_summary(blocks, share=True)])
    md = "\n\n".join([
        f"# Forward overhead, controls: {title}",
        (f"{args.size[0]}x{args.size[1]}, {args.views} views, batch {args.batch}, eval forward with need_loss=False "
        f"under no_grad, {args.threads} thread(s); medians of {args.repeats} rounds in rotation after {args.warmup} "
        f"warm-up rounds; per-round ratios to CMNeXt's run of the same round (median, range, 95% interval)."),
        markdown_table(["model", "forward (ms)", "per round vs CMNeXt"], rows),
        f"Machine: `{mach | {'allocator': 'steady (glibc mallopt)' if steady else 'default'}}`",
    ])
    data = {"args": vars(args), "machine": mach, "times": times, "ratios": ratios,
            "blocks_share": blocks, "steady_allocator": steady}
    print(md)
    print(write_results(args.name, md, data))


if __name__ == "__main__":
    main()
