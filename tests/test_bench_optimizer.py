"""bench_optimizer.py at a tiny size: four candidates in rotation, its ratios from the rounds it timed."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_optimizer


def test_four_candidates_timed_in_rotation_and_paired(tmp_path, fused_cpu_adamw):
    if not fused_cpu_adamw:
        pytest.skip("this PyTorch has no fused AdamW for the CPU (before 2.4)")
    data = bench_optimizer.main(["--batch", "1", "--repeats", "6", "--warmup", "1", "--name", str(tmp_path / "opt")])
    times, ratios = data["times"], data["ratios"]
    assert set(times) == {"cmnext fused", "cmnext loop", "lfx fused", "lfx loop"}
    assert all(len(t["all"]) == 6 and t["median"] > 0 for t in times.values())
    per_round = sorted(a / b for a, b in zip(times["lfx loop"]["all"], times["cmnext loop"]["all"]))
    assert ratios["lfx/cmnext loop"]["min"] == per_round[0] and ratios["lfx/cmnext loop"]["max"] == per_round[-1]
    assert ratios["lfx/cmnext loop"]["ci95"] == [per_round[0], per_round[-1]]  # 6 rounds: 1st and 6th
    md = (tmp_path / "opt.md").read_text()
    assert "training step, fused (ms)" in md and "training step, loop (ms)" in md and "fused over loop" in md
