"""Parameters and multiply-accumulates of FoP-ASM at MiT-B2's four stages (the paper's overhead table).

    python benchmarks/block_cost.py [--views 5] [--size 480 640]

"As printed" counts the equations' 1x1 projections (W_q, W_down, W_up per auxiliary view, W_down^S and
W_up^S per view), the paper's measure. "fopasm" is what the implementation runs, counted with
torch.utils.flop_counter.FlopCounterMode (FLOPs = 2 x MACs): W_q is folded into W_down and the residuals
stay factored (r_s = W_up g_s), so W_up and the subspace act through products of small matrices.
"""

from __future__ import annotations

import argparse

import torch
from torch.utils.flop_counter import FlopCounterMode

from fopasm import FoPASM

PAPER_PARAMS = {64: "3.52K", 128: "11.10K", 320: "66.06K", 512: "≈167K"}


def stage_costs(channels=(64, 128, 320, 512), views: int = 5, size=(480, 640)) -> list[dict]:
    rows = []
    for k, c in enumerate(channels):
        stride = 4 * 2**k
        h, w = -(-size[0] // stride), -(-size[1] // stride)
        block = FoPASM(c).eval()
        with FlopCounterMode(display=False) as counter, torch.no_grad():
            block(torch.zeros(1, c, h, w), torch.zeros(1, views - 1, c, h, w))
        mk, sub = block.marker, block.subspace
        per_aux = mk.proj.in_channels * mk.embed_dim + mk.down.in_channels * mk.hidden_dim + mk.hidden_dim * c
        printed = (views - 1) * h * w * per_aux + views * h * w * 2 * c * sub.rank
        rows.append({"stage": k + 1, "channels": c, "size": (h, w),
                     "params": sum(p.numel() for p in block.parameters()),
                     "printed_macs": printed, "macs": counter.get_total_flops() // 2})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", type=int, default=5, help="views S including the center (default 5)")
    parser.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    args = parser.parse_args()
    rows = stage_costs(views=args.views, size=tuple(args.size))
    print(f"| stage | C | H x W | params | paper | GMACs as printed ({args.views} views) | GMACs fopasm |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['stage']} | {r['channels']} | {r['size'][0]}x{r['size'][1]} | {r['params'] / 1e3:.2f}K "
              f"| {PAPER_PARAMS.get(r['channels'], '')} | {r['printed_macs'] / 1e9:.3f} | {r['macs'] / 1e9:.3f} |")
    print(f"| total | | | {sum(r['params'] for r in rows) / 1e6:.3f}M | 0.248M "
          f"| {sum(r['printed_macs'] for r in rows) / 1e9:.3f} (paper: 1.043) | {sum(r['macs'] for r in rows) / 1e9:.3f} |")


if __name__ == "__main__":
    main()
