"""bench_in_model.py end to end at a tiny size: each stage's block timed inside LFX, alone, alone flushed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_in_model.py"


def test_each_stage_is_timed_inside_the_model_alone_and_flushed(tmp_path):
    name = str(tmp_path / "in_model")
    subprocess.run([sys.executable, str(BENCH), "--size", "32", "32", "--batch", "1", "--repeats", "3",
                    "--flush-mib", "4", "--name", name], check=True, capture_output=True, text=True)
    md, data = (tmp_path / "in_model.md").read_text(), json.loads((tmp_path / "in_model.json").read_text())
    stages = data["stages"]
    assert [s["stage"] for s in stages] == [1, 2, 3, 4]
    assert [s["channels"] for s in stages] == [32, 64, 160, 256]  # MiT-B0
    assert [tuple(s["size"]) for s in stages] == [(8, 8), (4, 4), (2, 2), (1, 1)]
    for s in stages:
        assert min(s["inside_us"], s["alone_us"], s["flushed_us"]) > 0
        row = f"| {s['stage']} | {s['channels']}, {s['size'][0]}x{s['size'][1]} | {s['inside_us']:.0f} |"
        assert row in md


def test_bad_counts_are_named():
    out = subprocess.run([sys.executable, str(BENCH), "--repeats", "0"], capture_output=True, text=True)
    assert out.returncode == 2 and "--repeats and --flush-mib must be >= 1, got 0 and 64" in out.stderr
