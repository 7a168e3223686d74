"""One chart of the paper's core ablation across regimes: per regime, each row's paired difference to CMNeXt
on the headline metric with its 95% interval.

    python examples/plot_core_effects.py examples/results/ablation_core_seg.json \\
        examples/results/ablation_core_seg_bands.json examples/results/ablation_core_sod_sai_strong.json \\
        --out examples/results/core_effects.png

Each input is a results file of ``examples/ablate.py --set core``. The headline metric is mIoU for
segmentation and MAE for SOD (``--metric`` picks another); every panel is drawn so that right is better
(for MAE the axis shows CMNeXt's MAE minus the row's). A row's interval is the Student-t interval of its
per-seed differences to ``cmnext`` (the paired design of ``ablate.py``), so an interval clear of 0 is a
difference those seeds resolve. The panel's title gives CMNeXt's level and the all-background level,
which say whether the regime learns the task at all.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # `import lfx` when run as a script

from lfx.ablations import LOWER_IS_BETTER  # noqa: E402
from lfx.stats import mean_ci, paired_ci  # noqa: E402

HEADLINE = {"seg": "mIoU", "sod": "MAE"}
ROWS = ("marker", "manifold", "manifold_reg", "lfx")  # FoP-ASM's parts, then the whole; drawn bottom-up
BASELINE = "cmnext"


def regime_label(data: dict[str, Any]) -> str:
    """``"seg, bands scene"`` / ``"SOD SAI, strong scene"``: what a results file measured."""
    task = "seg" if data["task"] == "seg" else f"SOD {str(data['representation']).upper()}"
    scene = data.get("scene")
    return f"{task}, {scene or 'real data'}" + (" scene" if scene else "")


def effects(data: dict[str, Any], metric: str) -> list[tuple[str, float, float, int]]:
    """Per row of ``ROWS`` present: (row, paired mean, CI half-width, seeds), signed so that + is better."""
    rows = data["rows"]
    if BASELINE not in rows:
        raise SystemExit(f"the results file has no {BASELINE!r} row to compare with (rows: {', '.join(rows)})")
    base = rows[BASELINE]
    if metric not in base["metrics"]:
        raise SystemExit(f"metric {metric!r} not in the results (metrics: {', '.join(base['metrics'])})")
    sign = -1.0 if metric in LOWER_IS_BETTER else 1.0
    out = []
    for name in ROWS:
        row = rows.get(name)
        if row is None:
            continue
        seeds = [s for s in row["seeds"] if s in base["seeds"]]
        if not seeds:
            continue
        mine = [row["metrics"][metric][row["seeds"].index(s)] for s in seeds]
        theirs = [base["metrics"][metric][base["seeds"].index(s)] for s in seeds]
        ci = paired_ci(mine, theirs)
        out.append((name, sign * ci.mean, ci.half_width, len(seeds)))
    return out


def summary(paths: list[Path], metric: str | None = None) -> str:
    """A Markdown table, one line per regime: the all-background, center-only and CMNeXt levels of the
    headline metric, then each FoP-ASM row's paired difference to CMNeXt (row − CMNeXt, as the tables
    write it, so for MAE negative is better) with its 95% interval; ``**`` marks an interval clear of 0."""
    lines = ["| regime | metric | all-background | center only | CMNeXt | "
             + " | ".join(f"Δ {r}" for r in ROWS) + " |", "|---|---|---|---|---|" + "---|" * len(ROWS)]
    for path in paths:
        data = json.loads(Path(path).read_text())
        key = metric or HEADLINE[data["task"]]
        rows = data["rows"]
        chance = (data.get("chance") or {}).get(f"chance_{key}")
        center = mean_ci(rows["center"]["metrics"][key]).format(3) if "center" in rows else "-"
        cells = []
        drawn = {name: (mean, half) for name, mean, half, _ in effects(data, key)}
        sign = -1.0 if key in LOWER_IS_BETTER else 1.0
        for name in ROWS:
            if name not in drawn:
                cells.append("-")
                continue
            mean, half = drawn[name]
            text = f"{sign * mean:+.3f} ± {half:.3f}"
            cells.append(f"**{text}**" if abs(mean) > half else text)
        seeds = len(rows[BASELINE]["seeds"])
        lines.append(f"| {regime_label(data)} ({seeds} seeds) | {key} | "
                     + ("-" if chance is None else f"{chance:.3f}") + f" | {center} | "
                     + mean_ci(rows[BASELINE]["metrics"][key]).format(3) + " | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(paths: list[Path], out: Path, metric: str | None = None) -> Path:
    """Draw one panel per results file into ``out`` (PNG, written atomically); returns ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datas = [json.loads(Path(p).read_text()) for p in paths]
    cols = min(2, len(datas))
    rows_ = -(-len(datas) // cols)
    fig, axes = plt.subplots(rows_, cols, figsize=(5.0 * cols, 2.9 * rows_ + 0.4), squeeze=False)
    for ax in axes.flat[len(datas):]:
        ax.set_visible(False)
    for ax, data, path in zip(axes.flat, datas, paths):
        key = metric or HEADLINE[data["task"]]
        rows = effects(data, key)
        if not rows:
            raise SystemExit(f"{path}: no row of {', '.join(ROWS)} shares a seed with {BASELINE!r}")
        ys = range(len(rows))
        for y, (name, mean, half, n) in zip(ys, rows):
            colour = "tab:red" if name == "lfx" else "tab:blue"
            err = None if math.isnan(half) else half  # NaN with one seed: no interval
            ax.errorbar(mean, y, xerr=err, fmt="o", color=colour, capsize=4, lw=2 if name == "lfx" else 1.2)
        ax.axvline(0.0, color="black", lw=0.8)
        reach = max(abs(m) + (0.0 if math.isnan(h) else h) for _, m, h, _ in rows) or 1.0
        ax.set_xlim(-1.15 * reach, 1.15 * reach)  # symmetric: left of 0 is worse than CMNeXt, right better
        ax.set_yticks(list(ys), [f"{name} ({n} seeds)" for name, _, _, n in rows])
        ax.set_ylim(-0.6, len(rows) - 0.4)
        what = f"CMNeXt − row {key}" if key in LOWER_IS_BETTER else f"row − CMNeXt {key}"
        ax.set_xlabel(f"{what}  (better →)", fontsize=8)
        base = mean_ci(data["rows"][BASELINE]["metrics"][key])
        chance = (data.get("chance") or {}).get(f"chance_{key}")
        level = f"CMNeXt {key} {base.mean:.3g}" + (f", all-background {chance:.3g}" if chance is not None else "")
        ax.set_title(f"{regime_label(data)}\n{level}", fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle("FoP-ASM's parts vs CMNeXt: paired difference, 95% interval over seeds", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(out)
    return out


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, nargs="+", help="ablation_core_*.json files of ablate.py, one per regime")
    parser.add_argument("--out", type=Path, default=Path("core_effects.png"), help="the PNG to write")
    parser.add_argument("--metric", default=None, help="the metric to draw (default: mIoU for seg, MAE for SOD)")
    parser.add_argument("--markdown", action="store_true", help="also print the chart's numbers as a Markdown table")
    args = parser.parse_args(argv)
    for p in args.results:
        if not p.is_file():
            parser.error(f"results file {p} does not exist")
    path = plot(args.results, args.out, args.metric)
    if args.markdown:
        print(summary(args.results, args.metric))
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    main()
