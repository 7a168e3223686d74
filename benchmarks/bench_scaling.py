"""How the cost of a wrapped backbone grows with the number of views and the input size.

    python benchmarks/bench_scaling.py [--backbone pvt_v2_b0] [--threads 1] [--repeats 5]

For ``fopasm.wrap(..., aux_path="shared")`` (every view through every stage) and
``aux_path="downsample"`` (the paper's scheme: auxiliary views only through each stage's downsampling
layer), on a timm MiT (PVTv2 with mlp_ratios 4) with random weights: forward latency (eval, no grad)
and peak memory against S in {2, 3, 5, 9, 17, 33} at ``--size``, and against input resolution at
S = 5, beside the plain backbone on one image. The cost of one extra view is the least-squares slope
of latency against S, as a fraction of one plain backbone pass. Writes
results/scaling_<backbone>.{md,json,png}.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import torch
from _common import (
    MEMORY_ENV,
    RESULTS,
    machine,
    markdown_table,
    peak_memory_of,
    time_alternating,
    write_results,
)

from fopasm.wrap import wrap

VIEWS = (2, 3, 5, 9, 17, 33)
SIZES = ((128, 160), (256, 320), (480, 640))


def make_backbone(name: str) -> torch.nn.Module:
    import timm
    torch.manual_seed(0)
    kwargs = {"mlp_ratios": (4, 4, 4, 4)} if name.startswith("pvt_v2") else {}
    return timm.create_model(name, pretrained=False, features_only=True, **kwargs).eval()


def make(name: str, aux_path: str | None, views: int, size: tuple[int, int], device: str = "cpu"):
    """The model and its input: aux_path None is the plain backbone on the center image."""
    backbone = make_backbone(name).to(device)
    if aux_path is None:
        return backbone, torch.randn(1, 3, *size, device=device)
    if aux_path == "downsample-bare":  # what bounds the per-view cost: the downsampling layers alone
        return wrap(backbone, num_views=views, aux_path="downsample", at_stages=(), fusion="none").eval(), \
            torch.randn(1, views, 3, *size, device=device)
    model = wrap(backbone, num_views=views, aux_path=aux_path).eval()
    with torch.no_grad():  # a trained-looking wrap: the blocks' updates are really computed
        for block in model.adapters.blocks.values():
            block.gamma.fill_(0.1)
    return model, torch.randn(1, views, 3, *size, device=device)


def child(args) -> None:
    """In a fresh process: peak memory (bytes) of one forward of one configuration."""
    torch.set_num_threads(args.threads)
    aux_path = None if args.aux_path == "plain" else args.aux_path
    model, x = make(args.backbone, aux_path, args.child_views, tuple(args.child_size), args.device)

    def run():
        with torch.no_grad():
            model(x)
    run()
    print(json.dumps({"peak": peak_memory_of(run, torch.device(args.device))}))


def peak(args, aux_path: str, views: int, size) -> int:
    cmd = [sys.executable, __file__, "--child", "--aux-path", aux_path, "--child-views", str(views),
           "--child-size", *map(str, size), "--backbone", args.backbone, "--threads", str(args.threads),
           "--device", args.device]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env={**os.environ, **MEMORY_ENV}).stdout
    return json.loads(out.strip().splitlines()[-1])["peak"]


def measure(args, configs):
    """configs: {label: (aux_path, views, size)} -> {label: {"latency": s, "peak": bytes}}."""
    built = {label: make(args.backbone, None if a == "plain" else a, v, s, args.device)
             for label, (a, v, s) in configs.items()}

    def run(model, x):
        def f():
            with torch.no_grad():
                model(x)
        return f

    times = time_alternating({k: run(*mx) for k, mx in built.items()}, repeats=args.repeats, warmup=1,
                             device=torch.device(args.device))
    del built
    return {k: {"latency": times[k]["median"], "peak": peak(args, *configs[k])} for k in configs}


def slope(xs, ys) -> float:
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)


def plot(views_res, size_res, plain, path: Path, args) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for aux_path, marker in (("shared", "o"), ("downsample", "s")):
        lat = [views_res[f"{aux_path}/S={s}"]["latency"] * 1e3 for s in VIEWS]
        mem = [views_res[f"{aux_path}/S={s}"]["peak"] / 2**20 for s in VIEWS]
        axes[0].plot(VIEWS, lat, marker=marker, label=f"wrap, aux_path={aux_path!r}")
        axes[1].plot(VIEWS, mem, marker=marker, label=f"wrap, aux_path={aux_path!r}")
        px = [h * w / 1e3 for h, w in SIZES]
        axes[2].plot(px, [size_res[f"{aux_path}/{h}x{w}"]["latency"] * 1e3 for h, w in SIZES], marker=marker,
                     label=f"{aux_path}, S=5")
    axes[0].axhline(plain["latency"] * 1e3, color="gray", ls="--", label="plain backbone, 1 image")
    axes[1].axhline(plain["peak"] / 2**20, color="gray", ls="--", label="plain backbone, 1 image")
    axes[2].plot([h * w / 1e3 for h, w in SIZES], [size_res[f"plain/{h}x{w}"]["latency"] * 1e3 for h, w in SIZES],
                 color="gray", ls="--", marker="^", label="plain backbone")
    axes[0].set(xlabel="views S", ylabel="forward latency (ms)", xscale="log", title=f"latency, {args.size[0]}x{args.size[1]}")
    axes[1].set(xlabel="views S", ylabel="peak memory (MiB)", xscale="log", title="peak memory (forward)")
    axes[2].set(xlabel="input pixels (thousands)", ylabel="forward latency (ms)", title="latency vs resolution")
    for ax in axes:
        if ax is not axes[2]:
            ax.minorticks_off()
            ax.set_xticks(VIEWS, [str(v) for v in VIEWS])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"fopasm.wrap on timm {args.backbone} (random weights), {args.device}, {args.threads} thread(s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backbone", default="pvt_v2_b0", help="timm model name (MiT = pvt_v2_b* with mlp 4)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--size", type=int, nargs=2, default=(256, 320), metavar=("H", "W"),
                        help="input size of the views sweep (default 256 320)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (the same tables on a GPU)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--aux-path", help=argparse.SUPPRESS)
    parser.add_argument("--child-views", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--child-size", type=int, nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args)
    torch.set_num_threads(args.threads)
    size = tuple(args.size)
    configs = {"plain": ("plain", 1, size)}
    configs.update({f"{a}/S={s}": (a, s, size) for a in ("shared", "downsample", "downsample-bare") for s in VIEWS})
    views_res = measure(args, configs)
    plain = views_res.pop("plain")
    print("views", {k: round(v["latency"] * 1e3, 1) for k, v in views_res.items()}, flush=True)
    size_configs = {f"{a}/{h}x{w}": (a, 1 if a == "plain" else 5, (h, w))
                    for a in ("plain", "shared", "downsample") for h, w in SIZES}
    size_res = measure(args, size_configs)
    print("sizes", {k: round(v["latency"] * 1e3, 1) for k, v in size_res.items()}, flush=True)

    per_view = {a: slope(VIEWS, [views_res[f"{a}/S={s}"]["latency"] for s in VIEWS])
                for a in ("shared", "downsample", "downsample-bare")}
    rows = [[f"{s}"] + [f"{views_res[f'{a}/S={s}'][k] * (1e3 if k == 'latency' else 2**-20):.1f}"
                        for a in ("shared", "downsample") for k in ("latency", "peak")] for s in VIEWS]
    size_rows = [[f"{h}x{w}"] + [f"{size_res[f'{a}/{h}x{w}']['latency'] * 1e3:.1f}" for a in ("plain", "shared", "downsample")]
                 for h, w in SIZES]
    info = machine(args.threads)
    md = (f"# Scaling of fopasm.wrap with views and resolution\n\ntimm `{args.backbone}` (MiT, random weights), "
          f"batch 1, forward in eval mode without gradients, {args.device}, {args.threads} thread(s); latencies are medians "
          f"of {args.repeats} alternating runs; peak memory is measured for each configuration in a fresh process "
          f"after a warm-up forward (see `benchmarks/_common.py`).\n\n"
          f"## Against the number of views S ({size[0]}x{size[1]})\n\nPlain backbone on one image: "
          f"{plain['latency'] * 1e3:.1f} ms, {plain['peak'] / 2**20:.1f} MiB.\n\n"
          + markdown_table(["S", "shared ms", "shared MiB", "downsample ms", "downsample MiB"], rows)
          + "\n\nCost of one extra view (least-squares slope of latency against S), as a fraction of one plain "
          "backbone pass:\n\n"
          + markdown_table(["aux_path", "ms per extra view", "fraction of a backbone pass"],
                           [[a, f"{per_view[a] * 1e3:.2f}", f"{per_view[a] / plain['latency']:.1%}"] for a in per_view])
          + "\n\n`downsample-bare` is the downsample path without FoP-ASM blocks and fusion (`at_stages=()`, "
          "`fusion='none'`): the cost of running an extra view through the four downsampling layers alone; the "
          "rest of the downsample path's per-view cost is the FoP-ASM block and the fusion on that view."
          + "\n\n## Against input resolution (S = 5)\n\n"
          + markdown_table(["size", "plain backbone ms (1 image)", "shared ms", "downsample ms"], size_rows)
          + f"\n\n![scaling](scaling.png)\n\nMachine: `{info}`\n")
    name = f"scaling_{args.backbone}"
    md = md.replace("](scaling.png)", f"]({name}.png)")
    plot(views_res, size_res, plain, RESULTS / f"{name}.png", args)
    print(write_results(name, md, {"machine": info, "views": views_res, "sizes": size_res, "plain": plain,
                                        "per_view_seconds": per_view}))


if __name__ == "__main__":
    main()
