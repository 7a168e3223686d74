"""The FoP-ASM block's two execution paths side by side: where each is faster on this device.

    python benchmarks/bench_paths.py [--repeats 30] [--device cpu] [--name paths_cpu]

One block in training mode (dropout 0.1, gamma 0.1), forward and forward + backward, at the stage
shapes of the main job (MiT-B0, 64x64 input, batch 8, 5 views: the views channels-last as CMNeXt's
hub hands them over) and of LFX-B2 at 480x640 (batch 1), timed ``flat`` against ``blocked`` in
alternation (medians and minima of ``--repeats`` rounds). ``auto`` picks the blocked path on the CPU
above 2^17 aux elements (``fopasm._impl``); the table shows what that choice gains at each shape.
Writes results/<name>.{md,json}.
"""

from __future__ import annotations

import argparse

import torch
from _common import machine, markdown_table, sync, time_alternating, write_results

import fopasm
from fopasm._impl import use_blocked

# (label, channels, h, w, batch): the main job's four stages, then LFX-B2's at 480x640
SHAPES = [("main job, stage 1", 32, 16, 16, 8), ("main job, stage 2", 64, 8, 8, 8),
          ("main job, stage 3", 160, 4, 4, 8), ("main job, stage 4", 256, 2, 2, 8),
          ("B2 480x640, stage 1", 64, 120, 160, 1), ("B2 480x640, stage 2", 128, 60, 80, 1),
          ("B2 480x640, stage 3", 320, 30, 40, 1), ("B2 480x640, stage 4", 512, 15, 20, 1)]


def runner(block, center, aux, impl: str, backward: bool):
    def run():
        with fopasm.impl(impl):
            out = block(center, aux)
            if backward:
                (out.center.sum() + out.aux.sum() + out.reg_loss).backward()
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--name", default="paths_cpu")
    parser.add_argument("--views", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    device = torch.device(args.device)
    rows, data = [], {}
    for label, c, h, w, b in SHAPES:
        block = fopasm.FoPASM(c, device=device).train()
        with torch.no_grad():
            block.subspace.gamma.fill_(0.1)
        center = torch.randn(b, c, h, w, device=device, requires_grad=True)
        aux = torch.randn(b, args.views - 1, h, w, c, device=device).permute(0, 1, 4, 2, 3).requires_grad_()
        auto = "blocked" if use_blocked(device.type, aux.numel(), False) else "flat"
        for backward in (False, True):
            mode = "forward + backward" if backward else "forward"
            t = time_alternating({impl: runner(block, center, aux, impl, backward) for impl in ("flat", "blocked")},
                                 repeats=args.repeats, warmup=3, device=device)
            sync(device)
            flat, blocked = t["flat"]["median"], t["blocked"]["median"]
            rows.append([label, f"{c} x {h}x{w} x {b}", aux.numel(), mode, f"{flat * 1e3:.2f}", f"{blocked * 1e3:.2f}",
                         f"{t['flat']['min'] * 1e3:.2f} / {t['blocked']['min'] * 1e3:.2f}",
                         f"{flat / blocked:.2f}", auto])
            data[f"{label}, {mode}"] = {"aux_elements": aux.numel(), "auto": auto, **t}
            print(rows[-1], flush=True)
    md = (f"# FoP-ASM block: flat vs blocked path ({args.device})\n\n"
          f"Training mode (dropout 0.1), {args.views} views, 1 thread; medians of {args.repeats} alternating rounds "
          f"after 3 warm-ups (minima beside them). `auto` is the path `fopasm.impl('auto')` takes at that size.\n\n"
          + markdown_table(["shape", "C x HxW x batch", "aux elements", "", "flat (ms)", "blocked (ms)",
                            "minima flat / blocked", "flat / blocked", "auto"], rows)
          + f"\n\nMachine: `{machine(1)}`\n")
    print(write_results(args.name, md, {"machine": machine(1), "results": data, "args": vars(args)}))


if __name__ == "__main__":
    main()
