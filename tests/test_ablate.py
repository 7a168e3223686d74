"""examples/ablate.py: the results files' shape on smoke runs (synthetic and real layouts, both tasks), resuming,
the paired design, the confidence intervals against hand-computed cases, and --released-cmnext."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import ablate
import pytest
import torch
import train_lfx_dutlf
import train_lfx_urbanlf
from fopasm.lightfield import view_set
from lfx import engine
from lfx.data import URBANLF_CLASSES
from lfx.stats import mean_ci, paired_ci
from lfx.synthetic import write_dutlf, write_urbanlf

TINY = ["--size", "32", "32", "--num-samples", "6", "--batch-size", "2", "--epochs", "1", "--num-figures", "1"]


def check_shape(path: Path, rows: list[str], seeds: list[int], keys: tuple[str, ...]) -> dict:
    data = json.loads(path.read_text())
    assert {"set", "task", "representation", "split", "rows"} <= set(data)
    assert list(data["rows"]) == rows
    for row in data["rows"].values():
        assert row["seeds"] == seeds
        assert set(keys) <= set(row["metrics"])
        assert all(len(v) == len(seeds) and all(math.isfinite(x) for x in v) for v in row["metrics"].values())
    md = path.with_suffix(".md").read_text()
    assert all(f"| {r} |" in md for r in rows)
    return data


def test_smoke_two_rows_one_seed_writes_both_files_and_resumes(tmp_path, capsys):
    argv = ["--set", "core", "--task", "sod", "--representation", "sai", "--seeds", "0", "--rows", "cmnext", "lfx",
            "--max-steps", "2", "--out", str(tmp_path), *TINY]
    path = ablate.main(argv)
    assert path == tmp_path / "ablation_core_sod_sai.json"
    data = check_shape(path, ["cmnext", "lfx"], [0], ablate.METRICS["sod"])
    assert (data["set"], data["task"], data["representation"], data["split"]) == ("core", "sod", "sai", "test")
    assert "Δ MAE" in path.with_suffix(".md").read_text()
    run = tmp_path / "runs" / "sod_sai_test" / "lfx_s0"
    record = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
    assert len(record["gammas"]) == 4 and len(record["fopasm_grad_norm"]) == 4 and len(record["gamma_grad"]) == 4
    assert record["grad_norm"] > 0 and all(g >= 0 for g in record["fopasm_grad_norm"])
    result = json.loads((run / "result.json").read_text())
    assert result["steps"] == 2 and result["copied_tensors"] > 0
    # a run's checkpoint says what the model takes, so predict_lfx.py reads it like a training script's
    inference = torch.load(run / "last.pt", weights_only=True)["config"]["inference"]
    assert (inference["task"], inference["representation"], len(inference["coords"])) == ("sod", "sai", 5), inference

    stamp = (run / "result.json").stat().st_mtime_ns
    capsys.readouterr()
    ablate.main(argv)  # finished runs are not rerun
    assert "0 to go" in capsys.readouterr().out
    assert (run / "result.json").stat().st_mtime_ns == stamp
    # --collect writes the files from what finished and starts nothing (seed 1 never ran)
    (tmp_path / "ablation_core_sod_sai.json").unlink()
    ablate.main([*argv[:7], "0", "1", *argv[8:], "--collect"])
    check_shape(path, ["cmnext", "lfx"], [0], ablate.METRICS["sod"])
    assert not (tmp_path / "runs" / "sod_sai_test" / "lfx_s1").exists()


def test_holdout_split_trains_on_four_fifths_and_scores_the_rest(tmp_path):
    path = ablate.main(["--set", "marker", "--task", "sod", "--representation", "fs", "--seeds", "1", "--rows", "cat",
                        "--split", "holdout", "--max-steps", "1", "--out", str(tmp_path), *TINY, "--num-samples", "10"])
    assert path.name == "ablation_marker_sod_fs_holdout.json"
    data = check_shape(path, ["cat"], [1], ablate.METRICS["sod"])
    assert data["split"] == "holdout"
    result = json.loads((tmp_path / "runs" / "sod_fs_holdout" / "cat_s1" / "result.json").read_text())
    assert (result["train_samples"], result["eval_samples"]) == (8, 2)


def test_real_layouts_both_tasks(tmp_path):
    """--data-root on folders in the published layouts (rendered here), so the real-data recipe runs."""
    write_urbanlf(tmp_path / "UrbanLF", {"train": 4, "val": 2}, size=(32, 32), seed=0)
    write_dutlf(tmp_path / "DUTLF", {"train": 4, "test": 2}, size=(32, 32), seed=0)
    small = ["--variant", "b0", "--size", "32", "32", "--batch-size", "2", "--epochs", "1", "--num-figures", "1",
             "--max-steps", "1", "--seeds", "0"]
    seg = ablate.main(["--set", "stages", "--task", "seg", "--rows", "cmnext", "s1", "--data-root",
                       str(tmp_path / "UrbanLF"), "--out", str(tmp_path / "seg"), *small])
    data = check_shape(seg, ["cmnext", "s1"], [0], ablate.METRICS["seg"])
    assert (data["task"], data["representation"], data["split"]) == ("seg", None, "val")
    inference = torch.load(tmp_path / "seg" / "runs" / "seg_test" / "s1_s0" / "last.pt",
                           weights_only=True)["config"]["inference"]
    assert (inference["task"], inference["class_names"]) == ("seg", list(URBANLF_CLASSES)), inference
    sod = ablate.main(["--set", "representation", "--task", "sod", "--rows", "lfx_fs", "--data-root",
                       str(tmp_path / "DUTLF"), "--out", str(tmp_path / "sod"), *small])
    assert sod.name == "ablation_representation_sod.json"
    check_shape(sod, ["lfx_fs"], [0], ablate.METRICS["sod"])


def test_confidence_intervals_match_hand_computed_cases():
    # n = 5: mean 3, s = sqrt(2.5), t_{0.975, 4} = 2.7764 (t table): 2.7764 * 1.5811 / sqrt(5) = 1.9632
    ci = mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    assert ci.mean == pytest.approx(3.0) and ci.half_width == pytest.approx(1.9632, abs=1e-4) and ci.n == 5
    # paired: differences 0.05, 0.05, 0.02 -> mean 0.04, s = sqrt(0.0003) = 0.017321, t_{0.975, 2} = 4.3027
    d = paired_ci([0.30, 0.35, 0.28], [0.25, 0.30, 0.26])
    assert d.mean == pytest.approx(0.04) and d.half_width == pytest.approx(4.3027 * 0.017321 / math.sqrt(3), abs=1e-4)
    assert d.format(3, signed=True) == "+0.040 ± 0.043"
    assert math.isnan(mean_ci([0.5]).half_width) and mean_ci([0.5]).format() == "0.500"
    with pytest.raises(ValueError, match="matched seeds"):
        paired_ci([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="at least one"):
        mean_ci([])


def test_rows_share_initialisation_within_a_seed():
    args = train_lfx_dutlf.parse_args([*TINY, "--seed", "3"])
    rows = ablate.rows_of("core", "sod", "sai")
    models = {}
    for name in ("cmnext", "manifold_reg", "lfx"):
        args.model = rows[name].model
        models[name] = ablate._paired_model(args, "sod", 5, None, dict(rows[name].options))[0].state_dict()
    lfx = models["lfx"]
    for name in ("cmnext", "manifold_reg"):
        for key, value in models[name].items():
            assert torch.equal(value, lfx[key]), (name, key)
    assert any(k.startswith("fopasm.0.subspace") for k in models["manifold_reg"])
    args.model = "lfx"  # a row's gamma_init is its own, not copied from the reference
    started = ablate._paired_model(args, "sod", 5, None, {"gamma_init": 0.5})[0]
    assert started.gammas() == [0.5] * 4
    # a different seed gives different weights, so the equality above is not vacuous
    other = ablate._paired_model(train_lfx_dutlf.parse_args([*TINY, "--seed", "4"]), "sod", 5, None, {})[0]
    key = "camera.patch_embed.proj.weight"
    assert not torch.equal(other.state_dict()[key], lfx[key])


def test_every_set_builds(tmp_path):
    for name in ablate.ROW_SETS:
        tasks = ("sod",) if name == "representation" else ("sod", "seg")
        for task in tasks:
            script = train_lfx_dutlf if task == "sod" else train_lfx_urbanlf
            for row in ablate.rows_of(name, task, "sai").values():
                args = script.parse_args([*TINY, "--model", row.model, *row.flags])
                views = args.views if isinstance(args.views, int) else len(view_set(args.views))
                ablate._paired_model(args, task, views, None if task == "sod" else 3, dict(row.options))


def test_released_cmnext_flag():
    def camera_eps(model: torch.nn.Module) -> set[float]:
        return {m.eps for m in model.camera.modules() if isinstance(m, torch.nn.LayerNorm)}

    default = engine.build_model(train_lfx_dutlf.parse_args(TINY), "sod", 5, None)
    released = engine.build_model(train_lfx_dutlf.parse_args([*TINY, "--released-cmnext"]), "sod", 5, None)
    assert camera_eps(default) == {1e-5, 1e-6} and not default.bug_compat
    assert camera_eps(released) == {1e-5} and released.bug_compat
    assert isinstance(train_lfx_dutlf.parse_args(["--released-cmnext"]), argparse.Namespace)


def test_gamma_warmup_holds_gamma_at_its_initial_value(tmp_path):
    common = [*TINY, "--gamma-init", "0.5", "--max-steps", "2", "--data-cache", str(tmp_path / "data")]
    train_lfx_dutlf.main([*common, "--gamma-warmup", "2", "--out", str(tmp_path / "held")])
    train_lfx_dutlf.main([*common, "--out", str(tmp_path / "free")])
    held, free = (json.loads((tmp_path / n / "metrics.jsonl").read_text().splitlines()[-1])["gammas"]
                  for n in ("held", "free"))
    assert held == [0.5] * 4 and all(g != 0.5 for g in free)


def test_named_scenes_reach_the_scripts_and_name_the_files(tmp_path):
    """--scene renders the named scenes (seg: bands has 3 classes), names the results files and run folders
    after them, and an unknown scene for the task is refused before anything runs."""
    argv = ["--set", "core", "--task", "seg", "--scene", "bands", "--seeds", "0", "--rows", "cmnext", "center",
            "--max-steps", "1", "--out", str(tmp_path), *TINY]
    path = ablate.main(argv)
    assert path == tmp_path / "ablation_core_seg_bands.json"
    data = check_shape(path, ["cmnext", "center"], [0], ablate.METRICS["seg"])
    assert data["scene"] == "bands"
    result = json.loads((tmp_path / "runs" / "seg_bands_test" / "cmnext_s0" / "result.json").read_text())
    assert "--scene" in result["spec"]["flags"]
    rendered = [p.name for p in (tmp_path / "data").iterdir()]
    assert len(rendered) == 1 and "types2-" in rendered[0]
    record = json.loads((tmp_path / "runs" / "seg_bands_test" / "cmnext_s0" / "metrics.jsonl").read_text().splitlines()[-1])
    assert len(record["IoU"]) == 3  # background + the scene's two object types
    with pytest.raises(SystemExit):
        ablate.parse_args(["--task", "seg", "--scene", "strong"])
    sod = ablate.main(["--set", "core", "--task", "sod", "--representation", "fs", "--scene", "strong", "--seeds", "0",
                       "--rows", "cmnext", "--max-steps", "1", "--out", str(tmp_path / "sod"), *TINY])
    assert sod.name == "ablation_core_sod_fs_strong.json"
    assert (tmp_path / "sod" / "runs" / "sod_fs_strong_test" / "cmnext_s0" / "result.json").is_file()


def test_scene_option_of_the_training_scripts():
    assert train_lfx_urbanlf.parse_args([]).scene == "default"
    assert train_lfx_urbanlf.SCENE == {k: v for k, v in ablate.SEG_SCENES["default"].render.items() if k != "num_types"}
    with pytest.raises(SystemExit):
        train_lfx_urbanlf.parse_args(["--scene", "strong"])
    assert train_lfx_dutlf.parse_args(["--scene", "strong"]).scene == "strong"
    for script, scenes in ((train_lfx_urbanlf, ablate.SEG_SCENES), (train_lfx_dutlf, ablate.SOD_SCENES)):
        epilog = script.EPILOG
        assert all(f"    {name}: " in epilog for name in scenes)
