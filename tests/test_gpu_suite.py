"""benchmarks/gpu_suite.py --smoke: the GPU suite's code runs on the CPU and writes every section; its
options; benchmarks/gpu_session.sh, the one device call that runs it on a GPU."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SUITE = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_suite.py"
SECTIONS = ["block", "models_fp32", "ops", "models_bf16", "models_fp16", "compiled_fp32", "compiled_bf16"]


@pytest.mark.slow
def test_smoke_run_writes_every_section(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, str(SUITE), "--smoke", "--device", "cpu", "--out", str(tmp_path)],
                         capture_output=True, text=True, env=env, cwd=SUITE.parent, timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    data = json.loads((tmp_path / "gpu_cpu.json").read_text())
    md = (tmp_path / "gpu_cpu.md").read_text()
    assert list(data["sections"]) == SECTIONS
    for name, sec in data["sections"].items():
        assert sec["status"] == "done" and sec["rows"] and not sec["skipped"] and not sec["failed"], (name, sec)
        assert f"## {name} (done)" in md
    for row in data["sections"]["block"]["rows"]:
        assert row["forward_ratio"] > 0 and row["train_ratio"] > 0
    for name in SECTIONS[3:]:
        for row in data["sections"][name]["rows"]:
            assert row["forward"]["lfx"]["median"] > 0 and row["train"]["cmnext"]["median"] > 0, name
    for row in data["sections"]["models_fp32"]["rows"]:  # the --dry-run estimate beside the measured memory
        assert row["estimate"]["lfx"] > row["estimate"]["lfx-ckpt"] > row["estimate"]["cmnext"] > 0
        assert row["ckpt_train_ratio"] > 0 and row["train"]["lfx-ckpt"]["median"] > 0
    ops = data["sections"]["ops"]["rows"][0]["ops"]
    assert ops["lfx"]["forward"] > ops["cmnext"]["forward"] > 0  # FoP-ASM adds operators, it removes none
    for row in data["sections"]["compiled_fp32"]["rows"]:
        assert max(row["max_abs_diff_vs_eager"].values()) < 1e-3  # compiled logits equal eager's


def test_budget_skips_and_records_what_does_not_fit(tmp_path):
    """With no time at all every unit is skipped, and each skip is written down with its reason."""
    run = subprocess.run([sys.executable, str(SUITE), "--smoke", "--device", "cpu", "--out", str(tmp_path),
                          "--budget-s", "0"], capture_output=True, text=True, cwd=SUITE.parent, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    data = json.loads((tmp_path / "gpu_cpu.json").read_text())
    for name in SECTIONS:
        sec = data["sections"][name]
        assert sec["status"] == "skipped" and not sec["rows"] and sec["skipped"], name
        assert all("over budget" in s["reason"] for s in sec["skipped"])


def test_sections_runs_only_those_named_and_writes_the_rest_as_not_selected(tmp_path):
    run = subprocess.run([sys.executable, str(SUITE), "--smoke", "--device", "cpu", "--out", str(tmp_path),
                          "--sections", "ops", "block", "--jobs", "1"], capture_output=True, text=True,
                         cwd=SUITE.parent, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr[-3000:]
    data = json.loads((tmp_path / "gpu_cpu.json").read_text())
    for name, sec in data["sections"].items():
        if name in ("block", "ops"):
            assert sec["status"] == "done" and sec["rows"], name
        else:
            assert sec["status"] == "not selected" and not sec["rows"] and not sec["skipped"], name
    assert "## models_fp32 (not selected)" in (tmp_path / "gpu_cpu.md").read_text()


def test_more_than_one_job_is_refused_for_a_timed_run(tmp_path):
    cmd = [sys.executable, str(SUITE), "--device", "cpu", "--out", str(tmp_path), "--jobs", "2"]
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=SUITE.parent, timeout=120)
    assert run.returncode == 2 and "--jobs 2" in run.stderr and "--smoke only" in run.stderr, run.stderr
    assert not list(tmp_path.iterdir())  # refused before anything was written


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_gpu_session_script_refuses_without_cuda_and_names_the_smoke_check(tmp_path):
    """benchmarks/gpu_session.sh (one device call: CUDA tests, then the suite) stops before writing anything
    when there is no GPU, rather than running the full suite on the CPU for hours."""
    script = SUITE.parent / "gpu_session.sh"
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"  # this interpreter as `python`
    env = {**os.environ, "OUT": str(tmp_path), "PATH": path}
    run = subprocess.run(["bash", str(script)], capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 2 and "no CUDA device" in run.stderr and "--smoke" in run.stderr, run.stderr
    assert not list(tmp_path.iterdir())
