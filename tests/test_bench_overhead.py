"""bench_overhead.py end to end at a tiny size: its flags, its table and the interval of the per-round median."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_overhead.py"


def _run(tmp_path: Path, *flags: str) -> tuple[str, dict]:
    name = str(tmp_path / "overhead")  # an absolute name: the results land in tmp_path
    subprocess.run([sys.executable, str(BENCH), "--variant", "b0", "--size", "64", "64", "--batch", "2", "--repeats", "6",
                    "--warmup", "1", "--no-memory", "--name", name, *flags], check=True, capture_output=True, text=True)
    return (tmp_path / "overhead.md").read_text(), json.loads((tmp_path / "overhead.json").read_text())


def test_training_only_run_reports_the_interval_of_the_per_round_median(tmp_path):
    md, data = _run(tmp_path, "--no-forward")
    assert data["forward"] is None and "forward (ms)" not in md and "training step (ms)" in md
    r = data["ratios"]["train"]
    ratios = sorted(a / b for a, b in zip(data["train"]["lfx"]["all"], data["train"]["cmnext"]["all"]))
    assert len(ratios) == 6 and r["min"] == ratios[0] and r["max"] == ratios[-1]
    assert r["ci95"] == [ratios[0], ratios[-1]]  # 6 rounds: the 95% interval is the 1st and 6th order statistics
    assert "95% interval of the median" in md
    assert "training step with the main job's AdamW (build_optimizer, fused where available)" in md
    assert "forward with need_loss" not in md


def test_plain_adamw_run_records_it(tmp_path):
    md, data = _run(tmp_path, "--no-forward", "--plain-adamw", "--repeats", "6")
    assert data["args"]["plain_adamw"] and "training step with torch.optim.AdamW(model.parameters())" in md
    assert len(data["train"]["lfx"]["all"]) == 6


def test_forward_only_run_has_no_training_rows(tmp_path):
    md, data = _run(tmp_path, "--no-train")
    assert data["train"] is None and "training step" not in md and "forward (ms)" in md
    assert set(data["ratios"]) == {"forward"}
    assert "forward with need_loss=False" in md  # inference: the default
    assert "training step with" not in md


def test_block_share_times_the_blocks_inside_lfx_forward(tmp_path):
    md, data = _run(tmp_path, "--no-train", "--block-share", "--need-loss")
    assert "forward with need_loss=True" in md
    blocks, lfx, cmnext = data["forward"]["lfx"]["blocks"], data["forward"]["lfx"]["all"], data["forward"]["cmnext"]["all"]
    assert len(blocks) == len(lfx) == 6  # one per timed forward, the warm-up's dropped
    assert all(0 < b < t for b, t in zip(blocks, lfx))  # the blocks ran, inside the forward they were timed in
    share = sorted(b / c for b, c in zip(blocks, cmnext))
    rest = sorted((t - b) / c for t, b, c in zip(lfx, blocks, cmnext))
    assert data["ratios"]["blocks_share"]["ci95"] == [share[0], share[-1]]
    assert data["ratios"]["forward_without_blocks"]["min"] == rest[0]
    assert "FoP-ASM blocks inside LFX's forward" in md and "without its blocks" in md


def test_block_share_refuses_a_compiled_or_forwardless_run(tmp_path):
    for flag in ("--compile", "--no-forward"):
        run = subprocess.run([sys.executable, str(BENCH), "--block-share", flag, "--name", str(tmp_path / "x")],
                             check=False, capture_output=True, text=True)
        assert run.returncode == 2 and "--block-share" in run.stderr and flag in run.stderr, run.stderr
        assert not (tmp_path / "x.md").exists()


def test_steady_allocator_run_records_it_and_counts_page_faults(tmp_path):
    md, data = _run(tmp_path, "--no-train", "--steady-allocator")
    assert data["machine"]["allocator"] == ["glibc mallopt: M_TRIM_THRESHOLD 1 GiB, M_MMAP_THRESHOLD 32 MiB"]
    row = next(line for line in md.splitlines() if line.startswith("| minor page faults per forward"))
    cells = [c.strip() for c in row.split("|")[2:4]]
    assert cells == [str(data["forward"]["cmnext"]["faults"]), str(data["forward"]["lfx"]["faults"])]
