"""The LFX paper's ablation tables as named row sets (Sec. V): each row a configuration of ``build_lfx`` /
``fopasm.FoPASM`` options or training-script flags, with the baseline its paired difference is taken
against. Torch-free, so ``examples/ablate.py``'s parent process stays light.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["LOWER_IS_BETTER", "METRICS", "ROW_SETS", "Row", "rows_of"]

METRICS = {"sod": ("MAE", "Sm", "maxF", "maxE", "meanF", "meanE", "adpF", "adpE"), "seg": ("mIoU", "mAcc", "Acc")}
LOWER_IS_BETTER = {"MAE"}


@dataclass(frozen=True)
class Row:
    """One configuration: ``model`` ("lfx" or "cmnext"), FoP-ASM / ``build_lfx`` ``options``, extra
    script ``flags``, the ``baseline`` row its paired difference is taken against, and what it is."""

    model: str = "lfx"
    options: dict[str, Any] = field(default_factory=dict)
    flags: tuple[str, ...] = ()
    baseline: str = "cmnext"
    doc: str = ""


def _core(task: str, representation: str | None) -> dict[str, Row]:
    return {
        "cmnext": Row("cmnext", doc="CMNeXt: FoP-ASM off (paper Tab. core, Exp.3)"),
        "marker": Row(options={"manifold": False},
                      doc="FoP marker only: the marked residuals added to the views, no subspace, no L_reg"),
        "manifold": Row(options={"marker": False, "regularization": False},
                        doc="manifold subspace only, no marker, no L_reg (Exp.2)"),
        "manifold_reg": Row(options={"marker": False}, doc="manifold subspace + L_reg, no marker (Exp.1)"),
        "lfx": Row(doc="full LFX: marker + manifold + L_reg"),
        "center": Row("center", doc="MiT on the center view alone: the control that cannot see the camouflaged objects"),
        "cmnext_released": Row("cmnext", flags=("--released-cmnext",),
                               doc="CMNeXt as DELIVER released it: restore-step reshape, camera LN eps 1e-5"),
        "lfx_released": Row(flags=("--released-cmnext",), baseline="cmnext_released",
                            doc="full LFX on the released CMNeXt"),
        "cmnext_no_frm": Row("cmnext", options={"frm": False}, doc="CMNeXt without FRM (Exp.4)"),
        "cmnext_no_fusion": Row("cmnext", options={"frm": False, "ffm": False},
                                doc="CMNeXt without FRM and FFM (Exp.5)"),
    }


def _marker(task: str, representation: str | None) -> dict[str, Row]:
    return {
        "cmnext": Row("cmnext", doc="CMNeXt: FoP-ASM off"),
        "lfx": Row(doc="LFX: difference map, mean + log-sum-exp pooling, add"),
        "cat": Row(options={"merge": "cat"}, doc="concat instead of add (marker Exp.1)"),
        "lse_only": Row(options={"mean_pool": False}, doc="log-sum-exp pooling only (Exp.2: Ch.P x)"),
        "mean_only": Row(options={"lse_pool": False}, doc="mean pooling only (Exp.3: So.P x)"),
        "lowpass": Row(options={"marker_lowpass": 3}, doc="3x3 low-pass on the difference map"),
        "manifold_reg": Row(options={"marker": False}, doc="no marker at all (Exp.5)"),
    }


def _stages(task: str, representation: str | None) -> dict[str, Row]:
    rows = {"cmnext": Row("cmnext", doc="no stage (Exp.4)")}
    for name, stages, doc in (("s1", (1, 0, 0, 0), "stage 1 (Exp.3)"), ("s12", (1, 1, 0, 0), "stages 1-2 (Exp.2)"),
                              ("s123", (1, 1, 1, 0), "stages 1-3 (Exp.1)")):
        rows[name] = Row(options={"fopasm_stages": [bool(s) for s in stages]}, doc=f"FoP-ASM at {doc}")
    rows["lfx"] = Row(doc="all four stages")
    return rows


def _views(task: str, representation: str | None) -> dict[str, Row]:
    if task == "seg":
        sets, what = ("2x2", "cross5", "3x3", "lf8"), "view set"
    elif representation == "fs":
        sets, what = ("3", "5", "9", "13"), "inputs (all-in-focus + slices)"
    else:
        sets, what = ("5", "9", "33"), "views (center + cross/3x3/lf33 from the mosaic)"
    rows: dict[str, Row] = {}
    for v in sets:
        rows[f"cmnext_{v}"] = Row("cmnext", flags=("--views", v), baseline=f"cmnext_{v}", doc=f"CMNeXt, {what} {v}")
        rows[f"lfx_{v}"] = Row(flags=("--views", v), baseline=f"cmnext_{v}", doc=f"LFX, {what} {v}")
    return rows


def _representation(task: str, representation: str | None) -> dict[str, Row]:
    if task != "sod":
        raise SystemExit("--set representation compares SAI with FS, which exist for --task sod only")
    rows: dict[str, Row] = {}
    for rep in ("sai", "fs"):
        rows[f"cmnext_{rep}"] = Row("cmnext", flags=("--representation", rep), baseline=f"cmnext_{rep}",
                                    doc=f"CMNeXt on {rep.upper()}")
        rows[f"lfx_{rep}"] = Row(flags=("--representation", rep), baseline=f"cmnext_{rep}", doc=f"LFX on {rep.upper()}")
    return rows


def _gamma(task: str, representation: str | None) -> dict[str, Row]:
    return {
        "cmnext": Row("cmnext", doc="CMNeXt: FoP-ASM off"),
        "lfx": Row(doc="LFX, gamma from 0 (identity at init)"),
        "gamma_init_0.1": Row(options={"gamma_init": 0.1}, doc="gamma starts at 0.1"),
        "gamma_init_0.5": Row(options={"gamma_init": 0.5}, doc="gamma starts at 0.5"),
        "gamma_lr_x10": Row(flags=("--gamma-lr-mult", "10"), doc="gamma from 0 with 10x the learning rate"),
        "no_dropout": Row(options={"drop": 0.0}, doc="gamma from 0, no dropout on r^S"),
        "gamma_init_0.5_hold50": Row(options={"gamma_init": 0.5}, flags=("--gamma-warmup", "50"),
                                     doc="gamma held at 0.5 for the first 50 steps, then learned"),
    }


ROW_SETS = {"core": _core, "gamma": _gamma, "marker": _marker, "stages": _stages, "views": _views, "representation": _representation}


def rows_of(name: str, task: str, representation: str | None) -> dict[str, Row]:
    """The rows of set ``name`` for a task (and SOD representation)."""
    return ROW_SETS[name](task, representation)
