"""FoP-ASM block (fopasm) against a literal per-view implementation of the paper's equations.

    python benchmarks/bench_block.py [--threads 1] [--repeats 7] [--views 5]

Same weights, outputs checked equal, forward time at MiT-B2's four stage shapes for 480x640
(strides 4/8/16/32), in eval mode without gradients (inference) and in train mode with a backward pass.
Writes results/block_vs_literal.{md,json}.
"""

from __future__ import annotations

import argparse
from functools import partial

import torch
import torch.nn.functional as F
from _common import machine, markdown_table, time_alternating, write_results

from fopasm import FoPASM

STAGES = [(64, 120, 160), (128, 60, 80), (320, 30, 40), (512, 15, 20)]


def literal_fopasm(block: FoPASM, center: torch.Tensor, aux: torch.Tensor):
    """Sec. III-D word for word: a loop over the views, concatenations as printed, the same weights."""
    mk, sub, tau = block.marker, block.subspace, block.marker.tau
    views = [aux[:, s] for s in range(aux.shape[1])]
    residuals = [center]  # r* = {X_1, r_2, ..., r_S}
    for x_s in views:
        d_s = x_s - center
        a_s = d_s.mean(dim=1, keepdim=True)
        p_s = tau * torch.logsumexp(d_s / tau, dim=1, keepdim=True)
        phi_s = a_s + p_s
        z_s = F.conv2d(phi_s, mk.proj.weight, mk.proj.bias)
        hidden = F.gelu(F.conv2d(torch.cat([z_s, x_s], dim=1), mk.down.weight, mk.down.bias))
        residuals.append(F.conv2d(hidden, mk.up.weight, mk.up.bias))
    outputs, loss = [], 0.0
    for x_s, r_s in zip([center] + views, residuals):
        r_proj = F.conv2d(F.conv2d(r_s, sub.down.weight, sub.down.bias), sub.up.weight, sub.up.bias)
        r_tilde = F.dropout(r_proj, sub.drop.p, block.training)
        outputs.append(x_s + sub.gamma * r_tilde)
        loss = loss + (r_s - r_proj).pow(2).sum()
    loss = loss / (len(outputs) * center.numel())
    return outputs[0], torch.stack(outputs[1:], dim=1), loss


def profile_table(fn, rows: int = 8) -> str:
    """Where the time of ``fn()`` goes: the top operators by self CPU time, as a markdown table."""
    fn()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        fn()
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events)
    return markdown_table(["operator", "calls", "self ms", "share"],
                          [[e.key, e.count, f"{e.self_cpu_time_total / 1e3:.2f}", f"{e.self_cpu_time_total / total:.0%}"]
                           for e in events[:rows]])


def train_step(fn, center, aux) -> None:
    out = fn(center, aux)
    (out[0].mean() + out[1].mean() + out[2]).backward()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--views", type=int, default=5, help="S, the center included")
    parser.add_argument("--compile", action="store_true",
                        help="also time torch.compile(block, fullgraph=True) (inductor) in inference")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows, data = [], {"machine": machine(args.threads), "views": args.views, "stages": []}
    for c, h, w in STAGES:
        block = FoPASM(c)
        with torch.no_grad():
            block.gamma.fill_(0.5)  # a trained-looking block: gamma != 0 so the update is really computed
        center, aux = torch.randn(1, c, h, w), torch.randn(1, args.views - 1, c, h, w)
        block.eval()
        with torch.no_grad():
            ours, ref = block(center, aux), literal_fopasm(block, center, aux)
            err = max((a - b).abs().max().item() for a, b in zip(ours, ref))
            candidates = {"fopasm": partial(block, center, aux), "literal": partial(literal_fopasm, block, center, aux)}
            if args.compile:
                compiled = torch.compile(block, fullgraph=True)
                torch.testing.assert_close(compiled(center, aux)[0], ours[0])
                candidates["compiled"] = partial(compiled, center, aux)
            infer = time_alternating(candidates, repeats=args.repeats)
        block.train()
        block.subspace.drop.p = 0.0  # keep the two paths comparable (dropout draws differ otherwise)
        c_req, a_req = center.clone().requires_grad_(), aux.clone().requires_grad_()

        train = time_alternating({"fopasm": partial(train_step, block, c_req, a_req),
                                  "literal": partial(train_step, partial(literal_fopasm, block), c_req, a_req)},
                                 repeats=args.repeats)
        block.subspace.drop.p = 0.1
        r_inf = infer["literal"]["median"] / infer["fopasm"]["median"]
        r_tr = train["literal"]["median"] / train["fopasm"]["median"]
        rows.append([f"{c}x{h}x{w}", f"{infer['fopasm']['median'] * 1e3:.2f}", f"{infer['literal']['median'] * 1e3:.2f}",
                     f"{r_inf:.2f}x", f"{train['fopasm']['median'] * 1e3:.2f}", f"{train['literal']['median'] * 1e3:.2f}",
                     f"{r_tr:.2f}x", f"{err:.1e}"])
        if args.compile:
            rows[-1].insert(4, f"{infer['literal']['median'] / infer['compiled']['median']:.2f}x")
        data["stages"].append({"shape": (c, h, w), "inference": infer, "train": train, "max_abs_diff": err})
        if (c, h, w) == STAGES[0]:
            block.eval()
            with torch.no_grad():
                profiles = {"fopasm": profile_table(partial(block, center, aux)),
                            "literal": profile_table(partial(literal_fopasm, block, center, aux))}
        print(rows[-1], flush=True)
    md = (f"# FoP-ASM block vs the literal per-view equations\n\n{args.views} views (the center and "
          f"{args.views - 1} auxiliary), batch 1, {args.threads} thread(s), medians of {args.repeats} alternating "
          f"runs after 2 warm-up runs. Ratio = literal / fopasm (above 1: fopasm is faster).\n\n"
          + markdown_table(["stage C x H x W", "fopasm fwd ms", "literal fwd ms", "fwd ratio"]
                           + (["fwd ratio, fopasm compiled"] if args.compile else [])
                           + ["fopasm fwd+bwd ms", "literal fwd+bwd ms", "fwd+bwd ratio", "max |diff|"], rows)
          + f"\n\n## Where the time goes (stage 1, {STAGES[0][0]}x{STAGES[0][1]}x{STAGES[0][2]}, inference)\n\n"
          + "fopasm:\n\n" + profiles["fopasm"] + "\n\nliteral:\n\n" + profiles["literal"]
          + f"\n\nMachine: `{data['machine']}`\n")
    print(write_results("block_vs_literal", md, data))


if __name__ == "__main__":
    main()
