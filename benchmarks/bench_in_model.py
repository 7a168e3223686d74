"""A FoP-ASM block inside LFX against the same block alone: what the model's surroundings add to its time.

    python benchmarks/bench_in_model.py [--variant b0] [--size 64 64] [--batch 8] [--views 5] [--repeats 60]
        [--flush-mib 64] [--name in_model]

For each stage of LFX (eval forward, no grad, ``need_loss=False``: the main job's evaluation, the shapes of
``bench_overhead.py``'s main-job figures by default), the block's time three ways, each the median of
``--repeats`` calls after warm-up:

- ``inside``: inside the model's forward (forward hooks around the block call);
- ``alone``: the same block on the inputs it received there (captured, in their strides), called in a loop:
  what a micro-benchmark of the block measures, its code and data hot in the caches;
- ``alone, flushed``: the same, with a ``--flush-mib`` MiB buffer written before each call, so that its code,
  the Python objects it reads and its data come from memory, as after a backbone stage.

A block whose time inside is near ``alone, flushed`` and well above ``alone`` pays for its operators' and
Python's cold caches, not for arithmetic: cutting arithmetic helps less there than a micro-benchmark suggests.
One thread, the heap kept (``_common.steady_allocator``). Writes results/<name>.{md,json}.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from _common import machine, markdown_table, steady_allocator, write_results
from lfx.models import build_lfx


def stage_times(model, views: torch.Tensor, repeats: int, flush_mib: int) -> list[dict]:
    """Per stage: the block's median microseconds inside ``model``'s forward, alone, alone after a flush."""
    inside: dict[str, list[float]] = {k: [] for k in model.fopasm}
    captured: dict[str, tuple] = {}
    start: list[float] = [0.0]

    def before(k):
        def hook(module, args, kwargs):
            if k not in captured:  # the inputs as the model hands them over, in their strides
                captured[k] = tuple(torch.empty_strided(t.shape, t.stride()).copy_(t) for t in args[:2])
            start[0] = time.perf_counter()
        return hook

    def after(k):
        def hook(module, args, kwargs, out):
            inside[k].append(time.perf_counter() - start[0])
        return hook

    handles = [h for k, block in model.fopasm.items()
               for h in (block.register_forward_pre_hook(before(k), with_kwargs=True),
                         block.register_forward_hook(after(k), with_kwargs=True))]
    warmup = max(1, repeats // 10)
    with torch.no_grad():
        for _ in range(warmup + repeats):
            model(views, need_loss=False)
    for h in handles:
        h.remove()
    flush = torch.ones(flush_mib << 18)  # float32: 4 bytes an element
    rows = []
    for k, block in model.fopasm.items():
        center, aux = captured[k]
        alone = {}
        for flushed in (False, True):
            times = []
            with torch.no_grad():
                for i in range(warmup + repeats):
                    c, a = center.clone(), torch.empty_strided(aux.shape, aux.stride()).copy_(aux)
                    if flushed:
                        flush.mul_(1.0)
                    t0 = time.perf_counter()
                    block(c, a, need_loss=False, inplace=True)  # as LFX calls it
                    if i >= warmup:
                        times.append(time.perf_counter() - t0)
            alone[flushed] = statistics.median(times) * 1e6
        rows.append({"stage": int(k) + 1, "channels": center.shape[1], "size": tuple(center.shape[-2:]),
                     "inside_us": statistics.median(inside[k][warmup:]) * 1e6, "alone_us": alone[False],
                     "flushed_us": alone[True]})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variant", default="b0")
    parser.add_argument("--size", type=int, nargs=2, default=(64, 64), metavar=("H", "W"))
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=60, help="timed calls a figure (default 60)")
    parser.add_argument("--flush-mib", type=int, default=64,
                        help="MiB written before each flushed call (default 64)")
    parser.add_argument("--name", default="in_model")
    args = parser.parse_args()
    if args.repeats < 1 or args.flush_mib < 1:
        parser.error(f"--repeats and --flush-mib must be >= 1, got {args.repeats} and {args.flush_mib}")
    torch.set_num_threads(1)
    steady_allocator()
    torch.manual_seed(0)
    model = build_lfx("seg", args.variant, num_views=args.views, num_classes=14).eval()
    views = torch.randn(args.batch, args.views, 3, *args.size)
    rows = stage_times(model, views, args.repeats, args.flush_mib)
    table = markdown_table(
        ["stage", "channels, map", "inside the model (us)", "alone (us)", "alone, caches flushed (us)",
         "inside / alone", "inside / flushed"],
        [[r["stage"], f"{r['channels']}, {r['size'][0]}x{r['size'][1]}", f"{r['inside_us']:.0f}",
          f"{r['alone_us']:.0f}", f"{r['flushed_us']:.0f}", f"{r['inside_us'] / r['alone_us']:.2f}",
          f"{r['inside_us'] / r['flushed_us']:.2f}"] for r in rows])
    info = machine(1)
    md = (f"# A FoP-ASM block inside LFX-{args.variant.upper()} against the same block alone\n\n"
          f"{args.size[0]}x{args.size[1]}, {args.views} views, batch {args.batch}, eval forward with "
          f"need_loss=False, CPU, one thread; medians of {args.repeats} calls; flushed: a "
          f"{args.flush_mib} MiB buffer written before each call.\n\n{table}\n\nMachine: `{info}`")
    print(md)
    print(write_results(args.name, md, {"machine": info, "args": vars(args), "stages": rows}))


if __name__ == "__main__":
    main()
