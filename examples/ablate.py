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
written to ``<out>/ablation_<set>_<task>[_<representation>][_<scene>].json`` (per row the seeds and one value per
seed of each metric) and a ``.md`` beside it: per row and metric the mean ± the half-width of its 95%
Student-t interval over seeds, and the paired difference to the row's baseline (``cmnext`` unless
the row names another) with its 95% interval.

``--split test`` (default) scores on the split the training script evaluates on (DUTLF-V2's Test;
UrbanLF's val, as its test split has no labels); ``--split holdout`` trains on the first 80% of the
training split and scores on the rest, for choosing settings without touching the test set (files get
a ``_holdout`` suffix). ``--scene NAME`` picks the synthetic scenes (``lfx.scenes``; the training scripts'
``--help`` lists them with their parameters) and is passed through to the script.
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
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # `import lfx` and the training scripts when run as a script

# torch-free modules: the parent process stays light
from lfx.ablation_tables import markdown  # noqa: E402
from lfx.ablations import METRICS, ROW_SETS, Row, rows_of  # noqa: E402
from lfx.scenes import SEG_SCENES, SOD_SCENES  # noqa: E402

SCRIPTS = {"sod": "train_lfx_dutlf", "seg": "train_lfx_urbanlf"}
SPLITS = ("test", "holdout")
HOLDOUT_FRACTION = 0.2
SCENES = {"seg": SEG_SCENES, "sod": SOD_SCENES}


# ---------------------------------------------------------------------------------------------------
# One run (in a child process)
# ---------------------------------------------------------------------------------------------------


def _holdout(dataset: Any) -> tuple[list[int], list[int]]:
    n = len(dataset)
    k = max(1, round(n * HOLDOUT_FRACTION))
    if n - k < 1:
        raise SystemExit(f"--split holdout needs at least 2 training samples, the split has {n}")
    return list(range(n - k)), list(range(n - k, n))


def _datasets(script: Any, args: argparse.Namespace, runtime: Any, split: str) -> tuple[Any, Any, int, int | None]:
    """Training and evaluation sets of the script's recipe, the number of views and of classes."""
    from torch.utils.data import Subset

    if script.__name__ == "train_lfx_dutlf":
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


def _base(dataset: Any) -> Any:
    """The dataset itself, or the one a holdout ``Subset`` takes its samples from."""
    return dataset.dataset if hasattr(dataset, "indices") else dataset


def _paired_augmentation(train: Any, seed: int) -> None:
    """Give the training transform a generator of its own: the draws then depend on the seed and the
    data order only, not on how much of torch's global RNG the model's dropout used."""
    import torch

    transform = getattr(_base(train), "transform", None)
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
    train, evaluation, num_views, num_classes = _datasets(script, args, runtime, spec["split"])
    if spec.get("prepare_only"):
        return {}
    if args.warmup is None:
        args.warmup = (script.SYNTHETIC["warmup"] if args.synthetic
                       else script.REAL["warmup_epochs"] * engine.steps_per_epoch(len(train), args, runtime))
    random.seed(args.seed)
    np.random.seed(args.seed)
    _paired_augmentation(train, args.seed)
    model, copied = _paired_model(args, spec["task"], num_views, num_classes, dict(spec["options"]))
    task = (script.SODTask(args.num_figures) if spec["task"] == "sod"
            else script.SegTask(num_classes, args.num_figures))
    t0 = time.time()
    inference = script.inference_config(args, _base(train))
    result = engine.fit(args, model, train, evaluation, task, runtime, inference)  # what predict_lfx.py reads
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
    """``<set>_<task>[_<representation>][_<scene>][_holdout]``: the results files' name (the scene unless
    it is the default)."""
    return f"{args.set}_{_study(args)}" + ("_holdout" if args.split == "holdout" else "")


def _study(args: argparse.Namespace) -> str:
    rep = f"_{args.representation}" if args.task == "sod" and args.set != "representation" else ""
    scene = f"_{args.scene}" if args.scene != "default" and args.data_root is None else ""
    return f"{args.task}{rep}{scene}"


def _run_dir(args: argparse.Namespace, row: str, seed: int) -> Path:
    return args.out / "runs" / f"{_study(args)}_{args.split}" / f"{row}_s{seed}"


def _spec(args: argparse.Namespace, name: str, row: Row, seed: int) -> dict[str, Any]:
    out = _run_dir(args, name, seed)
    flags = ["--model", row.model, "--seed", str(seed), "--out", str(out), "--data-cache", str(args.data_cache)]
    if args.task == "sod" and args.set != "representation":
        flags += ["--representation", args.representation]
    if args.data_root is not None:
        flags += ["--data-root", str(args.data_root)]
    if args.max_steps is not None:
        flags += ["--max-steps", str(args.max_steps)]
    if args.scene != "default":
        flags += ["--scene", args.scene]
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
    parser.add_argument("--scene", default="default",
                        help="synthetic scenes, passed to the training script as --scene: seg "
                             f"{', '.join(SEG_SCENES)}; sod {', '.join(SOD_SCENES)} (the scripts' --help says what they are)")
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
    if args.scene not in SCENES[args.task]:
        parser.error(f"--scene {args.scene} is not a --task {args.task} scene; those are: {' '.join(SCENES[args.task])}")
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
