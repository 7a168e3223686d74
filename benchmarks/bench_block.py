"""FoP-ASM block (fopasm) against its GEMM floor and against a literal per-view implementation.

    python benchmarks/bench_block.py [--threads 1] [--repeats 9] [--views 5] [--device cpu|cuda]

At MiT-B2's four stage shapes for 480x640 (strides 4/8/16/32), batch 1, side by side in one process,
medians of alternating runs:

- **floor**: the block's own 1x1 projections alone, as GEMMs at the same shapes (W_q, W_down, W_up on
  the auxiliary views, W_down^S, W_up^S on all S views), on inputs made beforehand; forward, and
  forward+backward (the GEMMs' input and weight gradients).
- **fopasm**: the block; forward in eval mode without gradients, forward+backward in train mode
  (dropout 0.1 on) with gradients of both inputs.
- **literal**: Sec. III-D word for word, a loop over the views with the same weights (outputs checked
  equal in eval mode).

Writes results/block_vs_floor.{md,json}.
"""

from __future__ import annotations

import argparse
from functools import partial

import torch
import torch.nn.functional as F
from _common import machine, markdown_table, sync, time_alternating, write_results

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


class GemmFloor:
    """The block's 1x1 projections as GEMMs ``W @ x`` over ``(views, c_in, n)`` inputs made beforehand."""

    def __init__(self, block: FoPASM, views: int, n: int, device: torch.device, grad: bool) -> None:
        mk, sub = block.marker, block.subspace
        a = views - 1
        weights = [mk.proj.weight, mk.down.weight, mk.up.weight, sub.down.weight, sub.up.weight]
        batches = [a, a, a, views, views]
        self.weights = [w.detach()[:, :, 0, 0].clone().requires_grad_(grad) for w in weights]
        self.inputs = [torch.randn(v, w.shape[1], n, device=device).requires_grad_(grad)
                       for v, w in zip(batches, self.weights)]
        self.grads = [torch.randn(v, w.shape[0], n, device=device) for v, w in zip(batches, self.weights)]

    def forward(self) -> list[torch.Tensor]:
        # bmm with the weight broadcast: torch.matmul would transpose and copy a batched x for a 2-d w
        return [torch.bmm(w.expand(x.shape[0], -1, -1), x) for w, x in zip(self.weights, self.inputs)]

    def train_step(self) -> None:
        torch.autograd.backward(self.forward(), self.grads)


def block_train_step(fn, center, aux, grads) -> None:
    out = fn(center, aux)
    torch.autograd.backward([out[0], out[1], out[2]], [grads[0], grads[1], None])


def profile_table(fn, rows: int = 10) -> str:
    """Where the time of ``fn()`` goes: the top operators by self CPU time, as a markdown table."""
    fn()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        fn()
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events)
    return markdown_table(["operator", "calls", "self ms", "share"],
                          [[e.key, e.count, f"{e.self_cpu_time_total / 1e3:.2f}", f"{e.self_cpu_time_total / total:.0%}"]
                           for e in events[:rows]])


def ms(result: dict, name: str) -> str:
    return f"{result[name]['median'] * 1e3:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--views", type=int, default=5, help="S, the center included")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (the same tables on a GPU)")
    parser.add_argument("--no-literal", action="store_true", help="skip the literal per-view candidate")
    parser.add_argument("--stages", type=int, nargs="*", default=[1, 2, 3, 4], help="which stages (1..4)")
    parser.add_argument("--compile", action="store_true",
                        help="also time torch.compile(block, fullgraph=True) (inductor) in inference")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)
    timing = partial(time_alternating, repeats=args.repeats, device=device)
    rows, data = [], {"machine": machine(args.threads), "views": args.views, "device": args.device, "stages": []}
    profiles = {}
    for c, h, w in [STAGES[i - 1] for i in args.stages]:
        block = FoPASM(c, device=device)
        with torch.no_grad():
            block.gamma.fill_(0.5)  # a trained-looking block: gamma != 0 so the update is really computed
        center = torch.randn(1, c, h, w, device=device)
        aux = torch.randn(1, args.views - 1, c, h, w, device=device)
        block.eval()
        with torch.no_grad():
            ours, ref = block(center, aux), literal_fopasm(block, center, aux)
            err = max((a - b).abs().max().item() for a, b in zip(ours, ref))
            floor = GemmFloor(block, args.views, h * w, device, grad=False)
            fwd = {"fopasm": partial(block, center, aux), "floor": floor.forward}
            if not args.no_literal:
                fwd["literal"] = partial(literal_fopasm, block, center, aux)
            if args.compile:
                compiled = torch.compile(block, fullgraph=True)
                torch.testing.assert_close(compiled(center, aux)[0], ours[0])
                fwd["compiled"] = partial(compiled, center, aux)
            infer = timing(fwd)
        block.train()  # dropout 0.1 on
        c_req, a_req = center.clone().requires_grad_(), aux.clone().requires_grad_()
        grads = (torch.randn_like(center), torch.randn_like(aux))
        floor_t = GemmFloor(block, args.views, h * w, device, grad=True)
        step = {"fopasm": partial(block_train_step, block, c_req, a_req, grads), "floor": floor_t.train_step}
        if not args.no_literal:
            step["literal"] = partial(block_train_step, partial(literal_fopasm, block), c_req, a_req, grads)
        train = timing(step)
        sync(device)
        f_ratio = infer["fopasm"]["median"] / infer["floor"]["median"]
        t_ratio = train["fopasm"]["median"] / train["floor"]["median"]
        row = [f"{c}x{h}x{w}", ms(infer, "floor"), ms(infer, "fopasm"), f"**{f_ratio:.2f}x**",
               ms(train, "floor"), ms(train, "fopasm"), f"**{t_ratio:.2f}x**"]
        if not args.no_literal:
            row += [ms(infer, "literal"), ms(train, "literal")]
        if args.compile:
            row.append(ms(infer, "compiled"))
        rows.append(row + [f"{err:.1e}"])
        data["stages"].append({"shape": (c, h, w), "inference": infer, "train": train, "max_abs_diff": err,
                               "forward_ratio": f_ratio, "train_ratio": t_ratio})
        if (c, h, w) == STAGES[0] and device.type == "cpu":
            block.eval()
            with torch.no_grad():
                profiles["forward"] = profile_table(partial(block, center, aux))
            block.train()
            profiles["train"] = profile_table(partial(block_train_step, block, c_req, a_req, grads))
        print(rows[-1], flush=True)
    header = (["stage C x H x W", "floor fwd ms", "fopasm fwd ms", "fwd / floor (target <= 2)",
               "floor fwd+bwd ms", "fopasm fwd+bwd ms", "fwd+bwd / floor (target <= 3)"]
              + ([] if args.no_literal else ["literal fwd ms", "literal fwd+bwd ms"])
              + (["fopasm compiled fwd ms"] if args.compile else []) + ["max |diff| vs literal"])
    md = (f"# FoP-ASM block vs its GEMM floor\n\n{args.views} views (the center and {args.views - 1} auxiliary), "
          f"batch 1, device {args.device}, {args.threads} thread(s), medians of {args.repeats} alternating runs "
          "after 2 warm-up runs. Floor: the block's five 1x1 projections alone as GEMMs at the same shapes. "
          "Forward: eval mode, no gradients; fwd+bwd: train mode (dropout 0.1), gradients of the inputs and "
          "weights.\n\n" + markdown_table(header, rows))
    for name, table in profiles.items():
        md += f"\n\n## Where the time goes (stage 1, {name})\n\n" + table
    md += f"\n\nMachine: `{data['machine']}`\n"
    print(write_results("block_vs_floor", md, data))


if __name__ == "__main__":
    main()
