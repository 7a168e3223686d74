"""Operators dispatched by FoP-ASM: one block and whole models, on each execution path.

    python benchmarks/bench_dispatch.py [--size 480 640] [--views 5] [--variant b2] [--name dispatch]

Counts the aten operators that are not views (a ``TorchDispatchMode``; each is at least one kernel
launch on a GPU and one dispatch on the CPU), for one FoP-ASM block at MiT-B2's stage-1 shape and for
LFX against CMNeXt (FoP-ASM off):

- **forward**: the block in training mode (dropout on); the models in eval mode without gradients;
- **forward + backward**: a training forward, the loss and its backward (no optimizer step).

Both paths of the block are counted: ``flat`` (whole tensors, the CUDA and small-map path) and
``blocked`` (L2-sized pixel blocks, the CPU path for large maps); ``auto`` is what the CPU picks at that
size. On the CPU the flat path takes two steps of its own (the log-sum-exp from ``log_softmax`` and 16-bit
dropout masks, 7 operators more a block); ``flat, CUDA steps`` counts, on the CPU, the steps every other
device takes (``torch.logsumexp``, ``torch.native_dropout``). A CPU forward without gradients on the
flat path takes the CPU's inference form (``fopasm._infer``: 30 operators a block, 45 with the loss, in
place and with the residuals factored, fewer passes over the views for more operators), so the models'
``flat`` forward counts that; the budget is the flat path as every other device runs it. Counts do not
depend on the machine, only on the shapes (the blocked path's loops grow with the map).
Writes results/<name>.{md,json}.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import sys
from collections.abc import Callable
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import fopasm

LABEL = {"flat": "flat", "flat-cuda": "flat, CUDA steps", "blocked": "blocked", "auto": "auto (CPU)"}
BUDGET = {"block forward": 25, "block forward + backward": 75, "model ratio": 1.10}  # issue #17's budget


class OpCounter(TorchDispatchMode):
    """Counts the aten operators dispatched while active, views excluded, by name."""

    def __init__(self) -> None:
        super().__init__()
        self.ops: collections.Counter[str] = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if not func.is_view:
            self.ops[str(func.overloadpacket.__name__)] += 1
        return func(*args, **(kwargs or {}))

    @property
    def total(self) -> int:
        return sum(self.ops.values())


def count_ops(fn: Callable[[], object]) -> int:
    """The number of aten operators, views excluded, that ``fn()`` dispatches."""
    with OpCounter() as counter:
        fn()
    return counter.total


@contextlib.contextmanager
def steps(impl: str):
    """``fopasm.impl`` for ``flat``, ``blocked``, ``auto``, and ``flat-cuda``: the flat path with the steps of
    every device but the CPU, counted on the CPU."""
    from fopasm._flat import cpu_steps

    with cpu_steps(impl != "flat-cuda"), fopasm.impl("flat" if impl == "flat-cuda" else impl):
        yield


def block_counts(channels: int = 64, size: tuple[int, int] = (120, 160), views: int = 5,
                 impl: str = "flat", device: str = "cpu", **options) -> dict[str, int]:
    """Operators of one training-mode block: ``forward`` and ``forward + backward`` (grads of both inputs).

    The loss (a sum of the outputs and ``reg_loss``) is formed outside the count; its backward's seed
    gradient (one ``ones_like``) is inside. ``device="meta"`` counts without computing (every device
    but the CPU takes the same steps).
    """
    block = fopasm.FoPASM(channels, device=device, **options).train()
    with torch.no_grad():
        block.subspace.gamma.fill_(0.1)
    center = torch.randn(1, channels, *size, device=device, requires_grad=True)
    aux = torch.randn(1, views - 1, channels, *size, device=device, requires_grad=True)
    with steps(impl):
        block(center, aux)  # warm-up: one-time work is not the block's

        with OpCounter() as fwd:
            out = block(center, aux)
        loss = out.center.sum() + out.aux.sum() + out.reg_loss
        block.zero_grad(set_to_none=True)
        with OpCounter() as bwd:
            loss.backward()
    return {"forward": fwd.total, "forward + backward": fwd.total + bwd.total}


def model_counts(model: torch.nn.Module, x: torch.Tensor, target: torch.Tensor, impl: str) -> dict[str, int]:
    """Operators of an LFX/CMNeXt model: eval ``forward`` and a training ``forward + backward``."""
    def fwd():
        with torch.no_grad():
            model.eval()(x)

    def fwd_bwd():
        model.train()
        out = model(x)
        loss = torch.nn.functional.cross_entropy(out.logits, target, ignore_index=255) + out.reg_loss
        loss.backward()

    with steps(impl):
        fwd()
        forward = count_ops(fwd)
        model.zero_grad(set_to_none=True)
        total = count_ops(fwd_bwd)
        model.zero_grad(set_to_none=True)
    return {"forward": forward, "forward + backward": total}


def build(variant: str, views: int, with_fopasm: bool) -> torch.nn.Module:
    from lfx.models import build_lfx

    torch.manual_seed(0)
    return build_lfx("seg", variant, num_views=views, num_classes=14, fopasm=with_fopasm)


def main() -> None:
    from _common import machine, markdown_table, write_results

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--variant", default="b2")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--name", default="dispatch", help="results/<name>.{md,json} (default dispatch)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    h, w = args.size
    stage1 = (h // 4, w // 4)
    blocks = {impl: block_counts(64, stage1, args.views, impl) for impl in ("flat", "flat-cuda", "blocked")}
    print("block", blocks, flush=True)
    x = torch.randn(args.batch, args.views, 3, h, w)
    target = torch.randint(0, 14, (args.batch, h, w))
    models = {}
    for name, on in (("cmnext", False), ("lfx", True)):
        model = build(args.variant, args.views, on)
        for impl in (("flat", "flat-cuda", "auto") if on else ("flat",)):
            models[f"{name} {impl}"] = model_counts(model, x, target, impl)
            print(name, impl, models[f"{name} {impl}"], flush=True)
        del model
    base = models["cmnext flat"]
    v = args.variant.upper()
    rows = [[f"one block, stage 1 (64 ch, {stage1[0]}x{stage1[1]}, {args.views - 1} aux views), {LABEL[impl]}",
             c["forward"], c["forward + backward"], "", ""] for impl, c in blocks.items()]
    rows.append([f"CMNeXt-{v}", base["forward"], base["forward + backward"], "", ""])
    for key in ("lfx flat", "lfx flat-cuda", "lfx auto"):
        c = models[key]
        rows.append([f"LFX-{v}, block path {LABEL[key.split()[1]]}", c["forward"], c["forward + backward"],
                     f"x{c['forward'] / base['forward']:.3f}", f"x{c['forward + backward'] / base['forward + backward']:.3f}"])
    md = (f"# Operators dispatched (aten, views excluded)\n\n"
          f"{h}x{w}, {args.views} views, batch {args.batch}; block in training mode (dropout 0.1); models: forward "
          f"in eval mode without gradients, forward + backward a training forward, cross-entropy + reg_loss "
          f"and its backward. `auto` is what the CPU picks at this size (blocked where an aux map holds over "
          f"2^19 elements in training mode or in inference, 2^17 in eval mode with gradients on); CUDA takes "
          f"the flat path at every size. On the CPU the models' `flat` forward (no gradients) is the CPU's "
          f"inference form (`fopasm._infer`), which trades operators for passes; `flat, CUDA steps` is the "
          f"flat path as every other device runs it.\n\n"
          + markdown_table(["", "forward", "forward + backward", "forward vs CMNeXt", "fwd + bwd vs CMNeXt"], rows)
          + f"\n\nBudget (issue #17, the flat path as GPUs run it): one block <= {BUDGET['block forward']} forward and "
          f"<= {BUDGET['block forward + backward']} forward + backward; LFX vs CMNeXt <= x{BUDGET['model ratio']:.2f}."
          f"\n\nMachine: `{machine(1)}`\n")
    print(write_results(args.name, md, {"blocks": blocks, "models": models, "args": vars(args), "budget": BUDGET}))


if __name__ == "__main__":
    main()
