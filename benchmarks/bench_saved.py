"""What one FoP-ASM block keeps for backward, on each execution path: the memory its training forward holds.

    python benchmarks/bench_saved.py [--views 5] [--name saved]

For one block in training mode (dropout on, the regularization loss computed) at MiT-B2's four stage shapes
for a 480x640 input, batch 1: the bytes of the tensors its forward leaves alive besides its outputs (what
autograd keeps for backward; ``lfx.memory.LiveBytes`` follows every storage the forward's operators make),
in units of the auxiliary views' own size (``a*C*H*W`` elements), and whether it keeps the auxiliary input
itself alive (a saved-tensor hook sees it), which whatever follows the block would otherwise free. Paths:

- ``flat, CUDA steps``: the flat path as CUDA and every device but the CPU runs it (standard operators through
  autograd), run on the CPU (``cpu_steps(False)``); the meta device, and so ``--dry-run``, runs it too;
- ``flat``: the CPU's flat path (its fused Functions, ``TokenBlock`` on channels-last views);
- ``blocked``: the CPU's pixel-block path (the residuals factored, the input rebuilt from the output);
- ``checkpoint``: ``FoPASM(checkpoint=True)`` on the CUDA steps (``--checkpoint-blocks``): only the inputs.

The views are channels-last, as LFX's hub hands them over. Also the largest saved tensors of the CUDA steps
at stage 1, by shape. Counts do not depend on the machine. Writes results/<name>.{md,json}.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from bench_block import STAGES
from lfx.memory import LiveBytes

import fopasm
from fopasm._flat import cpu_steps

PATHS = {"flat, CUDA steps": ("flat", False, False), "flat": ("flat", True, False), "blocked": ("blocked", True, False),
         "checkpoint": ("flat", False, True)}


def kept(shape: tuple[int, int, int], views: int, path: str, largest: int = 0) -> dict:
    """What a block's training forward keeps on ``path``: bytes in aux units, the input kept, the largest saves."""
    impl, cpu, checkpoint = PATHS[path]
    c, h, w = shape
    torch.manual_seed(0)
    block = fopasm.FoPASM(c, checkpoint=checkpoint).train()
    with torch.no_grad():
        block.subspace.gamma.fill_(0.1)
    center = torch.randn(1, c, h, w, requires_grad=True)
    aux = torch.randn(1, views - 1, h, w, c).permute(0, 1, 4, 2, 3).requires_grad_()  # channels-last views
    unit = aux.numel() * aux.element_size()
    saved: dict[int, tuple[int, tuple]] = {}

    def pack(t):
        saved[id(t.untyped_storage())] = (t.untyped_storage().nbytes(), tuple(t.shape))
        return t

    with cpu_steps(cpu), fopasm.impl(impl):
        block(center, aux)  # warm-up
        with LiveBytes() as live, torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            live.track(center, aux, list(block.parameters()))  # known before: not the forward's
            before = live.live
            out = block(center, aux)
        # the maps it returns (a 0-dim reg_loss holding a large buffer counts as kept)
        outputs = {id(t.untyped_storage()): t.untyped_storage().nbytes() for t in (out.center, out.aux)}
        held = live.live - before - sum(outputs.values())
        (out.center.sum() + out.aux.sum() + out.reg_loss).backward()  # it trains: the saved tensors suffice
    keeps_input = id(aux.untyped_storage()) in saved or checkpoint
    top = sorted(saved.values(), key=lambda s: -s[0])[:largest]
    return {"shape": f"{c}x{h}x{w}", "units": held / unit, "keeps_input": keeps_input,
            "total_units": held / unit + (1.0 if keeps_input else 0.0),
            "largest": [{"units": n / unit, "shape": list(s)} for n, s in top]}


def main() -> None:
    from _common import machine, markdown_table, write_results

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", type=int, default=5, help="views with the center (default 5: 4 auxiliary)")
    parser.add_argument("--name", default="saved", help="results/<name>.{md,json} (default saved)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = {path: [kept(s, args.views, path, largest=10 if (path, i) == ("flat, CUDA steps", 0) else 0)
                   for i, s in enumerate(STAGES)] for path in PATHS}
    table = markdown_table(
        ["path", *[f"stage {i + 1} ({r['shape']})" for i, r in enumerate(rows["flat"])]],
        [[path, *[f"{r['total_units']:.2f}" + (" (input kept)" if r["keeps_input"] else "") for r in rs]]
         for path, rs in rows.items()])
    top = markdown_table(["aux units", "shape"], [[f"{t['units']:.3f}", tuple(t["shape"])]
                                                   for t in rows["flat, CUDA steps"][0]["largest"]])
    md = "\n".join([
        "# What one FoP-ASM block keeps for backward", "",
        f"One block in training mode, {args.views - 1} auxiliary views (channels-last), batch 1, at MiT-B2's stage "
        "shapes for 480x640: the memory its forward leaves alive besides its outputs, in units of the auxiliary "
        "views' size, plus 1 where it keeps the auxiliary input alive (which the layers after the block would "
        "otherwise free). `python benchmarks/bench_saved.py`.", "", table, "",
        "The largest tensors the CUDA steps save at stage 1:", "", top, "",
        f"Machine: `{machine(1)}`"])
    print(md)
    write_results(args.name, md, {"views": args.views, "rows": rows, "machine": machine(1)})


if __name__ == "__main__":
    main()
