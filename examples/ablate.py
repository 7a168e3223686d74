"""The LFX paper's ablation tables as one command: paired multi-seed runs with 95% confidence intervals.

    python examples/ablate.py --set core --task sod --representation sai --seeds 0 1 2 3 4 --jobs 2 --out DIR
    python examples/ablate.py --set stages --task seg --data-root data/UrbanLF/Syn --pretrained mit_b2.pth
    python examples/ablate.py --set core --task sod --max-steps 2 --seeds 0 --rows cmnext lfx   # smoke run

A *set* is a table of the paper (Sec. V); each *row* is a configuration of ``build_lfx`` / ``FoPASM``
options (``--list`` prints them all). Every run is the training script of the task
(``train_lfx_dutlf.py`` for ``--task sod``, ``train_lfx_urbanlf.py`` for ``seg``) on its recipe: real data
with ``--data-root``, else its synthetic set; every flag this script does not know is passed through to
it (``--epochs``, ``--size``, ``--num-samples``, ``--lr``, ``--gamma-init``, ``--released-cmnext``, ...).

Paired design: within a seed every row sees the same data order and the same augmentation draws (the
training transform gets its own generator, so FoP-ASM's dropout cannot shift them), and the parts rows
share start from the same weights (each run first builds the full LFX with the seed and copies every
tensor of matching name and shape into its own model). Runs go ``--jobs`` at a time, one thread each
unless ``--threads`` says otherwise, on CPU or GPU (``--device``); a run whose ``result.json`` was written
with the same flags is never rerun, an unfinished one starts again. After every run the results are
written to ``<out>/ablation_<set>_<task>[_<representation>].json`` (per row the seeds and one value per
seed of each metric) and a ``.md`` beside it: per row and metric the mean ± the half-width of its 95%
Student-t interval over seeds, and the paired difference to the row's baseline (``cmnext`` unless
the row names another) with its 95% interval.

``--split test`` (default) scores on the split the training script evaluates on (DUTLF-V2's Test;
UrbanLF's val, as its test split has no labels); ``--split holdout`` trains on the first 80% of the
training split and scores on the rest, for choosing settings without touching the test set (files get
a ``_holdout`` suffix).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # `import lfx` and the training scripts when run as a script

from lfx.stats import mean_ci, paired_ci  # noqa: E402  (torch-free: the parent process stays light)

SCRIPTS = {"sod": "train_lfx_dutlf", "seg": "train_lfx_urbanlf"}
METRICS = {"sod": ("MAE", "Sm", "maxF", "maxE", "meanF", "meanE", "adpF", "adpE"), "seg": ("mIoU", "mAcc", "Acc")}
LOWER_IS_BETTER = {"MAE"}
SPLITS = ("test", "holdout")
HOLDOUT_FRACTION = 0.2
# --scene strong (synthetic SOD only): the depth contrast of examples/wrap_camouflage.py, objects 3-4.5 px/view in
# front of a background at +0.5-1 px/view, which small CPU budgets learn; "default" is the renderer's default.
SCENES = {"default": {}, "strong": {"background_disparity": (0.5, 1.0), "background_sign": 1.0,
                                    "disparity_gap": (3.0, 4.5)}}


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


# ---------------------------------------------------------------------------------------------------
# One run (in a child process)
# ---------------------------------------------------------------------------------------------------


def _holdout(dataset: Any) -> tuple[list[int], list[int]]:
    n = len(dataset)
    k = max(1, round(n * HOLDOUT_FRACTION))
    if n - k < 1:
        raise SystemExit(f"--split holdout needs at least 2 training samples, the split has {n}")
    return list(range(n - k)), list(range(n - k, n))


def _datasets(script: Any, args: argparse.Namespace, runtime: Any, split: str,
              scene: str = "default") -> tuple[Any, Any, int, int | None]:
    """Training and evaluation sets of the script's recipe, the number of views and of classes."""
    from lfx import engine
    from torch.utils.data import Subset

    if script.__name__ == "train_lfx_dutlf" and args.synthetic and SCENES[scene]:
        from lfx.data import DUTLFV2, RandomScaleCropFlip
        from lfx.synthetic import write_dutlf

        size, kwargs = tuple(args.size), SCENES[scene]
        root = engine.synthetic_root(args, runtime, "dutlf", {"train": args.num_samples,
                                                              "test": max(4, args.num_samples // 4)}, size,
                                     lambda r, splits, sz, seed: write_dutlf(r, splits, size=sz, seed=seed, **kwargs),
                                     tag=scene)
        common = {"representation": args.representation, "views": args.views, "size": size}
        train = DUTLFV2(root, "train", transform=RandomScaleCropFlip(scale=(1.0, 1.5), crop=size, label_fill=0),
                        **common)
        evaluation, num_views, num_classes = script.NativeMasks(DUTLFV2(root, "test", **common)), args.views, None
    elif script.__name__ == "train_lfx_dutlf":
        train, evaluation, num_views = script.build_datasets(args, runtime)
        num_classes = None
    else:
        train, evaluation, num_classes = script.build_datasets(args, runtime)
        num_views = len(train.coords)
    if split == "holdout":  # the same files without augmentation, the last fifth held out
        plain = copy.copy(train)
        plain.transform = None
        fit_idx, hold_idx = _holdout(train)
        held = script.NativeMasks(plain) if hasattr(script, "NativeMasks") else plain
        train, evaluation = Subset(train, fit_idx), Subset(held, hold_idx)
    return train, evaluation, num_views, num_classes


def _paired_augmentation(train: Any, seed: int) -> None:
    """Give the training transform a generator of its own: the draws then depend on the seed and the
    data order only, not on how much of torch's global RNG the model's dropout used."""
    import torch

    base = train.dataset if hasattr(train, "indices") else train
    transform = getattr(base, "transform", None)
    if transform is not None and hasattr(transform, "generator"):
        transform.generator = torch.Generator().manual_seed(seed)


def _paired_model(args: argparse.Namespace, task: str, num_views: int, num_classes: int | None,
                  options: dict[str, Any]) -> tuple[Any, int]:
    """The row's model, with every tensor it shares (same name and shape) with the full LFX built from
    the same seed copied from that LFX; returns the model and the number of tensors copied."""
    import torch
    from lfx import engine

    torch.manual_seed(args.seed)
    reference = engine.build_model(argparse.Namespace(**{**vars(args), "model": "lfx", "released_cmnext": False,
                                                         "pretrained": None}), task, num_views, num_classes)
    torch.manual_seed(args.seed)
    if args.model == "lfx" or not options:
        model = engine.build_model(args, task, num_views, num_classes, **options)
    else:  # CMNeXt with FRM/FFM switched: LFX with FoP-ASM at no stage
        plain = argparse.Namespace(**{**vars(args), "model": "lfx"})
        model = engine.build_model(plain, task, num_views, num_classes, fopasm_stages=(False,) * 4, **options)
    ref, own = reference.state_dict(), model.state_dict()
    # gamma is set by the row's gamma_init, not drawn from the seed: it keeps its own value
    shared = {k: v for k, v in ref.items() if k in own and own[k].shape == v.shape and not k.endswith(".gamma")}
    if args.pretrained is not None:  # the checkpoint's tensors win over the reference's random ones
        shared = {k: v for k, v in shared.items() if not k.startswith("camera.")}
    model.load_state_dict(shared, strict=False)
    torch.manual_seed(args.seed)  # dropout and drop-path streams start alike in every row
    return model, len(shared)


def run_one(spec: dict[str, Any]) -> dict[str, Any]:
    """Train and score one row at one seed; write ``<out>/result.json``. ``spec`` from :func:`_spec`."""
    import importlib
    import random

    import numpy as np
    import torch
    from lfx import engine

    script = importlib.import_module(SCRIPTS[spec["task"]])
    args = script.parse_args(spec["flags"])
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    runtime = engine.setup_runtime(args.device, args.amp)
    train, evaluation, num_views, num_classes = _datasets(script, args, runtime, spec["split"],
                                                          spec.get("scene", "default"))
    if spec.get("prepare_only"):
        return {}
    if args.warmup is None:
        args.warmup = (script.SYNTHETIC["warmup"] if args.synthetic
                       else script.REAL["warmup_epochs"] * max(1, len(train) // runtime.world_size // args.batch_size))
    random.seed(args.seed)
    np.random.seed(args.seed)
    _paired_augmentation(train, args.seed)
    model, copied = _paired_model(args, spec["task"], num_views, num_classes, dict(spec["options"]))
    task = (script.SODTask(args.num_figures) if spec["task"] == "sod"
            else script.SegTask(num_classes, args.num_figures))
    t0 = time.time()
    result = engine.fit(args, model, train, evaluation, task, runtime)
    metrics = {k: float(v) for k, v in result["metrics"].items() if isinstance(v, (int, float))}
    records = [json.loads(line) for line in (Path(args.out) / "metrics.jsonl").read_text().splitlines() if line]
    trajectory = [{k: r.get(k) for k in ("epoch", "step", "gammas", "grad_norm", "fopasm_grad_norm", "gamma_grad")}
                  for r in records]
    out = {"spec": spec, "metrics": metrics, "steps": result["step"], "seconds": round(time.time() - t0, 1),
           "gammas": model.gammas() if hasattr(model, "gammas") else None, "copied_tensors": copied,
           "chance": getattr(task, "chance", None), "train_samples": len(train), "eval_samples": len(evaluation),
           "trajectory": trajectory}
    path = Path(args.out) / "result.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(out, indent=1) + "\n")
    os.replace(tmp, path)
    return out


# ---------------------------------------------------------------------------------------------------
# The study (parent process)
# ---------------------------------------------------------------------------------------------------


def _tag(args: argparse.Namespace) -> str:
    """``<set>_<task>[_<representation>][_holdout]``: the results files' name."""
    rep = f"_{args.representation}" if args.task == "sod" and args.set != "representation" else ""
    return f"{args.set}_{args.task}{rep}" + ("_holdout" if args.split == "holdout" else "")


def _run_dir(args: argparse.Namespace, row: str, seed: int) -> Path:
    rep = f"_{args.representation}" if args.task == "sod" and args.set != "representation" else ""
    return args.out / "runs" / f"{args.task}{rep}_{args.split}" / f"{row}_s{seed}"


def _spec(args: argparse.Namespace, name: str, row: Row, seed: int) -> dict[str, Any]:
    out = _run_dir(args, name, seed)
    flags = ["--model", row.model, "--seed", str(seed), "--out", str(out), "--data-cache", str(args.data_cache)]
    if args.task == "sod" and args.set != "representation":
        flags += ["--representation", args.representation]
    if args.data_root is not None:
        flags += ["--data-root", str(args.data_root)]
    if args.max_steps is not None:
        flags += ["--max-steps", str(args.max_steps)]
    flags += [*args.passthrough, *row.flags]
    spec = {"task": args.task, "row": name, "seed": seed, "split": args.split, "model": row.model,
            "options": row.options, "flags": flags}
    if args.scene != "default":
        spec["scene"] = args.scene
    return spec


def _finished(spec: dict[str, Any]) -> dict[str, Any] | None:
    path = Path(spec["flags"][spec["flags"].index("--out") + 1]) / "result.json"
    if not path.is_file():
        return None
    result = json.loads(path.read_text())
    return result if result.get("spec") == spec else None


def _launch(spec: dict[str, Any], threads: int | None) -> dict[str, Any]:
    out = Path(spec["flags"][spec["flags"].index("--out") + 1])
    if out.exists():  # an unfinished or differently configured run starts again
        for name in ("metrics.jsonl", "last.pt", "best.pt", "result.json"):
            (out / name).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ}
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    cmd = [sys.executable, str(Path(__file__).resolve()), "_run", json.dumps(spec)]
    with open(out.with_suffix(".log"), "w") as log:
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"run {spec['row']} seed {spec['seed']} failed (exit {proc.returncode}); "
                           f"see {out.with_suffix('.log')}")
    result = _finished(spec)
    if result is None:
        raise RuntimeError(f"run {spec['row']} seed {spec['seed']} wrote no result.json in {out}")
    return result


def collect(args: argparse.Namespace, rows: dict[str, Row], results: dict[tuple[str, int], dict]) -> dict[str, Any]:
    """The results file's content from the finished runs."""
    keys = METRICS[args.task]
    table: dict[str, Any] = {}
    chance = None
    for name, row in rows.items():
        done = sorted(seed for (r, seed) in results if r == name)
        if not done:
            continue
        recs = [results[(name, s)] for s in done]
        chance = chance or next((r["chance"] for r in recs if r.get("chance")), None)
        table[name] = {
            "seeds": done,
            "metrics": {k: [r["metrics"].get(k) for r in recs] for k in keys},
            "gammas": [r.get("gammas") for r in recs],
            "seconds": [r.get("seconds") for r in recs],
            "trajectory": [r.get("trajectory") for r in recs],
            "model": row.model, "options": row.options, "flags": list(row.flags), "baseline": row.baseline,
            "doc": row.doc,
        }
    return {"set": args.set, "task": args.task,
            "representation": ("sai+fs" if args.set == "representation" else args.representation)
            if args.task == "sod" else None,
            "split": ("holdout" if args.split == "holdout" else "test" if args.task == "sod" else "val"),
            "rows": table, "chance": chance, "command": args.command, "passthrough": args.passthrough,
            "scene": args.scene if args.data_root is None else None}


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


def write_results(args: argparse.Namespace, rows: dict[str, Row], results: dict[tuple[str, int], dict]) -> Path:
    """Write ``<out>/ablation_<tag>.json`` and ``.md`` atomically; return the JSON's path."""
    data = collect(args, rows, results)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"ablation_{_tag(args)}.json"
    for target, text in ((path, json.dumps(data, indent=1) + "\n"), (path.with_suffix(".md"), markdown(data))):
        tmp = target.with_suffix(target.suffix + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, target)
    return path


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--set", choices=sorted(ROW_SETS), default="core", help="which ablation table")
    parser.add_argument("--rows", nargs="+", default=None, help="only these rows of the set (default: all)")
    parser.add_argument("--task", choices=sorted(SCRIPTS), default="sod", help="sod: DUTLF-V2; seg: UrbanLF")
    parser.add_argument("--representation", choices=("sai", "fs"), default="sai", help="SOD input (ignored for seg)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--jobs", type=int, default=1, help="runs at a time")
    parser.add_argument("--out", type=Path, default=Path("runs/ablate"))
    parser.add_argument("--split", choices=SPLITS, default="test",
                        help="test: the script's evaluation split; holdout: 20%% of train held out (for choosing settings)")
    parser.add_argument("--data-root", type=Path, default=None, help="the real dataset (default: the synthetic set)")
    parser.add_argument("--data-cache", type=Path, default=None, help="rendered synthetic sets (default <out>/data)")
    parser.add_argument("--max-steps", type=int, default=None, help="optimizer steps per run (smoke runs)")
    parser.add_argument("--scene", choices=sorted(SCENES), default="default",
                        help="synthetic SOD scenes: the renderer's default depth contrast, or strong (objects "
                             "3-4.5 px/view nearer than a background at +0.5-1 px/view)")
    parser.add_argument("--list", action="store_true", help="print the rows of --set and exit")
    parser.add_argument("--collect", action="store_true",
                        help="write the results files from the runs finished so far and start none")
    args, passthrough = parser.parse_known_args(argv)
    args.passthrough = [a for a in passthrough if a != "--"]
    # the study's command, also when --collect writes its files
    args.command = "python examples/ablate.py " + " ".join(a for a in (sys.argv[1:] if argv is None else argv)
                                                         if a != "--collect")
    args.data_cache = args.data_cache or args.out / "data"
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    rows = rows_of(args.set, args.task, args.representation)
    unknown = sorted(set(args.rows or []) - set(rows))
    if unknown:
        parser.error(f"--rows {' '.join(unknown)} not in --set {args.set}; its rows: {' '.join(rows)}")
    return args


def main(argv: list[str] | None = None) -> Path | None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_run"]:  # a child: one run
        run_one(json.loads(argv[1]))
        return None
    args = parse_args(argv)
    rows = rows_of(args.set, args.task, args.representation)
    if args.list:
        for name, row in rows.items():
            print(f"{name:18s} {row.model:7s} {row.options or ''} {' '.join(row.flags)}  baseline {row.baseline}: {row.doc}")
        return None
    if args.rows:
        rows = {k: v for k, v in rows.items() if k in args.rows}
    specs = [_spec(args, name, row, seed) for seed in args.seeds for name, row in rows.items()]
    threads = None if "--threads" in args.passthrough else 1
    results: dict[tuple[str, int], dict] = {}
    todo = []
    for spec in specs:
        done = _finished(spec)
        if done is None:
            todo.append(spec)
        else:
            results[(spec["row"], spec["seed"])] = done
    print(f"{len(specs)} runs, {len(specs) - len(todo)} already finished, {len(todo)} to go", flush=True)
    if args.collect:
        path = write_results(args, rows, results)
        print(path.with_suffix(".md").read_text())
        return path
    if todo:  # render the synthetic set once, before runs start in parallel
        subprocess.run([sys.executable, str(Path(__file__).resolve()), "_run",
                        json.dumps({**todo[0], "prepare_only": True})], check=True,
                       env={**os.environ, "OMP_NUM_THREADS": str(threads or os.cpu_count())})
    lock = threading.Lock()
    path = write_results(args, rows, results)

    def work(spec: dict[str, Any]) -> None:
        result = _launch(spec, threads)
        with lock:
            results[(spec["row"], spec["seed"])] = result
            write_results(args, rows, results)
            shown = ", ".join(f"{k} {result['metrics'][k]:.3f}" for k in METRICS[args.task][:4] if k in result["metrics"])
            print(f"{spec['row']} seed {spec['seed']}: {shown} ({result['seconds']:.0f} s)", flush=True)

    with ThreadPoolExecutor(args.jobs) as pool:
        for future in [pool.submit(work, spec) for spec in todo]:
            future.result()
    print(path.with_suffix(".md").read_text())
    return path


if __name__ == "__main__":
    main()
