"""An ablation study's results as Markdown: per row and metric the mean ± the half-width of its 95%
Student-t interval over seeds, the paired difference to the row's baseline with its interval, and gamma's
dynamics. Torch-free.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from .ablations import LOWER_IS_BETTER
from .stats import mean_ci, paired_ci

__all__ = ["markdown"]


def markdown(data: dict[str, Any]) -> str:
    """Mean ± 95% CI half-width per row and metric, and the paired difference to each row's baseline."""
    rows = data["rows"]
    keys = list(next(iter(rows.values()))["metrics"]) if rows else []

    def cells(values: Sequence[float]) -> str:
        return mean_ci(values).format(3)

    lines = [f"# Ablation `{data['set']}`: task {data['task']}"
             + (f", {data['representation']}" if data["representation"] else "") + f", split {data['split']}", "",
             f"`{data['command']}`", "",
             "Mean ± half-width of the 95% Student-t confidence interval over seeds. "
             + ("Lower is better for " + ", ".join(k for k in keys if k in LOWER_IS_BETTER) + "; higher for the rest."
                if any(k in LOWER_IS_BETTER for k in keys) else "Higher is better."), ""]
    if data.get("chance"):
        lines += ["All-background / majority-class level: "
                  + ", ".join(f"{k.removeprefix('chance_')} {v:.3f}" for k, v in data["chance"].items()), ""]
    lines += ["| row | seeds | " + " | ".join(keys) + " | mean gamma per stage | s per run |",
              "|---|---|" + "---|" * (len(keys) + 2)]
    for name, row in rows.items():
        gammas = [g for g in row["gammas"] if g and any(x is not None for x in g)]
        gam = " / ".join("-" if gammas[0][i] is None else f"{sum(g[i] for g in gammas) / len(gammas):.3f}"
                         for i in range(4)) if gammas else "-"
        secs = [s for s in row["seconds"] if s is not None]
        per_run = f"{sum(secs) / len(secs):.0f}" if secs else "-"
        lines.append(f"| {name} | {len(row['seeds'])} | " + " | ".join(cells(row["metrics"][k]) for k in keys)
                     + f" | {gam} | {per_run} |")
    lines += ["", "Paired difference to the baseline row (row − baseline, over the seeds both have; 95% CI). "
              "An interval that excludes 0 is a difference these seeds resolve.", "",
              "| row | baseline | seeds | " + " | ".join(f"Δ {k}" for k in keys) + " |",
              "|---|---|---|" + "---|" * len(keys)]
    for name, row in rows.items():
        base = rows.get(row["baseline"])
        if base is None or row["baseline"] == name:
            continue
        seeds = [s for s in row["seeds"] if s in base["seeds"]]
        if not seeds:
            continue

        def pick(r: dict[str, Any], k: str) -> list[float]:
            return [r["metrics"][k][r["seeds"].index(s)] for s in seeds]

        lines.append(f"| {name} | {row['baseline']} | {len(seeds)} | "
                     + " | ".join(paired_ci(pick(row, k), pick(base, k)).format(3, signed=True) for k in keys) + " |")
    lines += _gamma_dynamics(rows)
    lines += ["", "Rows:", ""] + [f"- `{name}`: {row['doc']}" + (f" (options {row['options']})" if row["options"] else "")
                                  + (f" (flags {' '.join(row['flags'])})" if row["flags"] else "")
                                  for name, row in rows.items()]
    return "\n".join(lines) + "\n"


def _gamma_dynamics(rows: dict[str, Any]) -> list[str]:
    """Per FoP-ASM row: gamma (mean over stages and seeds) and the FoP-ASM blocks' share of the gradient norm
    (sum over stages of the block norm / the whole model's norm) at the first, middle and last epoch."""
    out = []
    for name, row in rows.items():
        trajs = [t for t in row.get("trajectory") or [] if t and t[0].get("fopasm_grad_norm")]
        if not trajs:
            continue
        n = min(len(t) for t in trajs)
        picks = sorted({0, n // 2, n - 1})
        cells = []
        for i in picks:
            recs = [t[i] for t in trajs]
            gamma = [sum(g for g in r["gammas"] if g is not None) / sum(g is not None for g in r["gammas"]) for r in recs]
            share = [sum(g for g in r["fopasm_grad_norm"] if g is not None) / max(r["grad_norm"], 1e-30) for r in recs]
            cells.append(f"epoch {recs[0]['epoch']}: gamma {sum(gamma) / len(gamma):+.3f}, "
                         f"block grad share {sum(share) / len(share):.4f}")
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    if not out:
        return []
    return ["", "Gamma's dynamics (mean over stages and seeds; block grad share = sum over stages of the FoP-ASM "
            "block's gradient norm without gamma / the whole model's gradient norm, mean over the epoch's steps):",
            "", "| row | first epoch | middle | last |", "|---|---|---|---|", *out]
