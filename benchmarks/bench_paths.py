"""The FoP-ASM block's two execution paths side by side: where each is faster on this device.

    python benchmarks/bench_paths.py [--repeats 30] [--device cpu] [--name paths_cpu]

One block (gamma 0.1) in inference (eval, no grad) and in training (dropout 0.1): forward, and
forward + backward, at the stage shapes of the main job (MiT-B0, 64x64 input, batch 8, 5 views: the
views channels-last as CMNeXt's hub hands them over) and of LFX-B2 at 480x640 (batch 1), timed ``flat``
against ``blocked`` in alternation (medians and minima of ``--repeats`` rounds, and the minor page faults
per call). ``flat`` in inference is its CPU inference form (:mod:`fopasm._infer`). ``auto`` is the
path ``fopasm._impl`` picks on the CPU (blocked above 2^19 aux elements in inference and in training,
above 2^17 in an eval-mode forward with gradients); the table shows what that choice gains at each shape.

glibc is kept from trimming the heap (``_common.steady_allocator``): alone in a small process a block's
fresh temporaries fault their pages in on every call, which inside a whole model they do not
(``--default-allocator`` measures that case). Writes results/<name>.{md,json}.
"""

from __future__ import annotations

import argparse
import contextlib

import torch
from _common import machine, markdown_table, steady_allocator, sync, time_alternating, write_results

import fopasm
from fopasm._impl import use_blocked

# (label, channels, h, w, batch): the main job's four stages, then LFX-B2's at 480x640
SHAPES = [("main job, stage 1", 32, 16, 16, 8), ("main job, stage 2", 64, 8, 8, 8),
          ("main job, stage 3", 160, 4, 4, 8), ("main job, stage 4", 256, 2, 2, 8),
          ("B2 480x640, stage 1", 64, 120, 160, 1), ("B2 480x640, stage 2", 128, 60, 80, 1),
          ("B2 480x640, stage 3", 320, 30, 40, 1), ("B2 480x640, stage 4", 512, 15, 20, 1)]


MODES = ("inference", "forward", "forward + backward")  # eval and no grad; training with grad on


def runner(block, center, aux, impl: str, mode: str):
    def run():
        block.train(mode != "inference")
        with fopasm.impl(impl), torch.no_grad() if mode == "inference" else contextlib.nullcontext():
            out = block(center, aux)
            if mode == "forward + backward":
                (out.center.sum() + out.aux.sum() + out.reg_loss).backward()
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--name", default="paths_cpu")
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--default-allocator", action="store_true",
                        help="leave glibc's allocator as it is (a block alone then faults its temporaries in)")
    args = parser.parse_args()
    if not args.default_allocator:
        steady_allocator()
    torch.set_num_threads(1)
    device = torch.device(args.device)
    rows, data = [], {}
    for label, c, h, w, b in SHAPES:
        block = fopasm.FoPASM(c, device=device).train()
        with torch.no_grad():
            block.subspace.gamma.fill_(0.1)
        center = torch.randn(b, c, h, w, device=device, requires_grad=True)
        aux = torch.randn(b, args.views - 1, h, w, c, device=device).permute(0, 1, 4, 2, 3).requires_grad_()
        for mode in MODES:
            auto = "blocked" if use_blocked(device.type, aux.numel(), False, training=mode != "inference",
                                            inference=mode == "inference") else "flat"
            t = time_alternating({impl: runner(block, center, aux, impl, mode) for impl in ("flat", "blocked")},
                                 repeats=args.repeats, warmup=3, device=device)
            sync(device)
            flat, blocked = t["flat"]["median"], t["blocked"]["median"]
            rows.append([label, f"{c} x {h}x{w} x {b}", aux.numel(), mode, f"{flat * 1e3:.2f}", f"{blocked * 1e3:.2f}",
                         f"{t['flat']['min'] * 1e3:.2f} / {t['blocked']['min'] * 1e3:.2f}",
                         f"{t['flat']['faults']:g} / {t['blocked']['faults']:g}", f"{flat / blocked:.2f}", auto])
            data[f"{label}, {mode}"] = {"aux_elements": aux.numel(), "auto": auto, **t}
            print(rows[-1], flush=True)
    allocator = "glibc's default allocator" if args.default_allocator else \
        "glibc kept from trimming the heap, as inside a model (`_common.steady_allocator`)"
    md = (f"# FoP-ASM block: flat vs blocked path ({args.device})\n\n"
          f"Inference (eval, no grad) and training (dropout 0.1, grad on), {args.views} views, 1 thread, {allocator}; "
          f"medians of {args.repeats} alternating rounds after 3 warm-ups (minima beside them), minor page faults per "
          f"call (medians). `flat` in inference is its CPU inference form. `auto` is the path `fopasm.impl('auto')` takes at that size and mode.\n\n"
          + markdown_table(["shape", "C x HxW x batch", "aux elements", "", "flat (ms)", "blocked (ms)",
                            "minima flat / blocked", "page faults flat / blocked", "flat / blocked", "auto"], rows)
          + f"\n\nMachine: `{machine(1)}`\n")
    print(write_results(args.name, md, {"machine": machine(1), "results": data, "args": vars(args)}))


if __name__ == "__main__":
    main()
