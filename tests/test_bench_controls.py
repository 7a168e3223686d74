"""bench_controls.py end to end at a tiny size: the four models, their per-round ratios and the blocks' share."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_controls.py"


def test_controls_report_every_model_against_cmnext_per_round(tmp_path):
    name = str(tmp_path / "controls")
    subprocess.run([sys.executable, str(BENCH), "--size", "64", "64", "--batch", "1", "--repeats", "6", "--warmup", "1",
                    "--name", name], check=True, capture_output=True, text=True)
    md, data = (tmp_path / "controls.md").read_text(), json.loads((tmp_path / "controls.json").read_text())
    times = data["times"]
    assert set(times) == {"lfx", "cmnext", "lfx_without_blocks", "cmnext_other_seed"}
    for model, r in data["ratios"].items():
        per_round = sorted(a / b for a, b in zip(times[model]["all"], times["cmnext"]["all"]))
        assert len(per_round) == 6 and r["min"] == per_round[0] and r["max"] == per_round[-1], model
        assert f"| {model} |" in md
    share = sorted((a - b) / c for a, b, c in zip(times["lfx"]["all"], times["lfx_without_blocks"]["all"],
                                                  times["cmnext"]["all"]))
    assert data["blocks_share"]["min"] == share[0] and data["blocks_share"]["max"] == share[-1]
    assert "lfx - lfx_without_blocks" in md and "95% interval of the median" in md
