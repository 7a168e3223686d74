"""The results study on synthetic camouflage light fields: MiT alone, CMNeXt and LFX, SAI and FS, seeds.

    python examples/study_synthetic.py --seeds 0 1 --jobs 2 [--epochs 40] [--out runs/study]

Every run is ``examples/train_lfx_dutlf.py`` on its synthetic default (the same rendered scenes for
every run: ``--data-seed 0``), at one training budget; only ``--model``, ``--representation`` and
``--seed`` change. Runs go ``--jobs`` at a time, one thread each, and are skipped when their
``metrics.jsonl`` already holds the final epoch (so an interrupted study resumes). Every finished run's
``last.pt`` is then scored again on the test split with the current evaluation code. The table (mean ±
half-range over seeds, with the all-background chance level and the learned gamma per stage) is written to
``<out>/study.md`` and printed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
MODELS = ("center", "cmnext", "lfx")
REPRESENTATIONS = ("sai", "fs")
KEYS = ("MAE", "Sm", "maxF", "maxE")


def last_record(out: Path) -> dict | None:
    path = out / "metrics.jsonl"
    if not path.exists():
        return None
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return lines[-1] if lines else None


def run_one(rep: str, model: str, seed: int, args) -> tuple[str, str, int, dict]:
    out = args.out / f"{rep}_{model}_s{seed}"
    record = last_record(out)
    if record is None or record.get("epoch") != args.epochs:
        cmd = [sys.executable, str(HERE / "train_lfx_dutlf.py"), "--synthetic", "--representation", rep,
               "--model", model, "--seed", str(seed), "--data-seed", "0", "--epochs", str(args.epochs),
               "--out", str(out), "--data-cache", str(args.out / "data")] + args.extra
        log = out.with_suffix(".log")
        out.parent.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        with open(log, "w") as f:
            subprocess.run(cmd, check=True, stdout=f, stderr=subprocess.STDOUT, env=env)
        record = last_record(out)
    print(f"{rep} {model} seed {seed}: " + ", ".join(f"{k} {record[k]:.3f}" for k in KEYS if k in record), flush=True)
    return rep, model, seed, record


def reevaluate(rep: str, model: str, seed: int, args) -> dict:
    """Score a finished run's ``last.pt`` on the test split with the current evaluation code, so every row
    of the table comes from one protocol even when runs were made across code changes."""
    import train_lfx_dutlf
    from lfx import engine
    from torch.utils.data import DataLoader

    out = args.out / f"{rep}_{model}_s{seed}"
    flags = train_lfx_dutlf.parse_args(["--synthetic", "--representation", rep, "--model", model, "--seed", str(seed),
                                        "--data-seed", "0", "--epochs", str(args.epochs), "--out", str(out),
                                        "--data-cache", str(args.out / "data"), *args.extra])
    runtime = engine.setup_runtime("cpu")
    _, test, views = train_lfx_dutlf.build_datasets(flags, runtime)
    net = engine.build_model(flags, "sod", num_views=views, num_classes=None)
    net.load_state_dict(engine.load_checkpoint(out / "last.pt", runtime.device)["model"])
    task = train_lfx_dutlf.SODTask(0)
    metrics = task.evaluate(net, DataLoader(test, batch_size=1), runtime)
    return {**metrics, "gammas": net.gammas(), "chance": task.chance}


def chance_of(out: Path) -> dict:
    """The all-background level the script printed (the same test set for every run)."""
    for log in sorted(out.glob("*.log")):
        for line in log.read_text().splitlines():
            if line.startswith("chance level:"):
                return dict(item.strip().split(" ", 1) for item in line.split(":", 1)[1].split(","))
    return {}


def table(results, args) -> str:
    def fmt(values):
        mean = sum(values) / len(values)
        return f"{mean:.3f} ± {(max(values) - min(values)) / 2:.3f}"

    rows = ["| representation | model | " + " | ".join(KEYS) + " | mean abs(gamma) per stage |", "|---|---|" + "---|" * (len(KEYS) + 1)]
    for rep in REPRESENTATIONS:
        for model in MODELS:
            recs = [r for (p, m, _, r) in results if p == rep and m == model]
            if not recs:
                continue
            cells = [fmt([r[k] for r in recs]) for k in KEYS]
            gammas = [r.get("gammas") for r in recs if r.get("gammas")]
            g = "-"
            if gammas and any(v is not None for v in gammas[0]):
                g = " / ".join(f"{sum(abs(gs[i]) for gs in gammas) / len(gammas):.3f}" for i in range(len(gammas[0]))
                               if gammas[0][i] is not None)
            rows.append(f"| {rep} | {model} | " + " | ".join(cells) + f" | {g} |")
    chance = results[0][3]["chance"] if results and results[0][3].get("chance") else chance_of(args.out)
    seeds = " ".join(map(str, args.seeds))
    return (f"Synthetic camouflage DUTLF-V2-layout set (160 train / 40 test scenes, 64x64, `--data-seed 0`), MiT-B0 "
            f"from random init, {args.epochs} epochs of batch 8, seeds {seeds}; mean ± half-range over seeds. "
            f"All-background chance level: {', '.join(f'{k} {v:.3f}' if isinstance(v, float) else f'{k} {v}' for k, v in chance.items()) or 'see the logs'}.\n\n"
            + "\n".join(rows) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time (one thread each)")
    parser.add_argument("--out", type=Path, default=Path("runs/study"))
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    parser.add_argument("--representations", nargs="+", default=list(REPRESENTATIONS), choices=REPRESENTATIONS)
    parser.add_argument("extra", nargs=argparse.REMAINDER, help="after --: more flags for train_lfx_dutlf.py")
    args = parser.parse_args(argv)
    args.extra = [a for a in args.extra if a != "--"]
    jobs = [(rep, model, seed) for seed in args.seeds for rep in args.representations for model in args.models]
    with ThreadPoolExecutor(args.jobs) as pool:
        results = list(pool.map(lambda j: run_one(*j, args), jobs))
    sys.path.insert(0, str(HERE))
    results = [(rep, model, seed, reevaluate(rep, model, seed, args)) for rep, model, seed, _ in results]
    md = table(results, args)
    (args.out / "study.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
