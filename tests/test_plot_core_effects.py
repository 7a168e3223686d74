"""examples/plot_core_effects.py: the paired differences it draws, their orientation (right is better, so
MAE is flipped), and the PNG, from results files in ablate.py's own shape (``ablate.write_results``)."""

from __future__ import annotations

import json
from pathlib import Path

import ablate
import matplotlib.image
import plot_core_effects
import pytest
from lfx.stats import paired_ci

ROWS = ("cmnext", "marker", "manifold", "manifold_reg", "lfx", "center")


def results_file(tmp_path: Path, task: str, values: dict[str, list[float]], scene: str = "default") -> Path:
    """Write a results file as ablate.py writes it, from per-row, per-seed values of the headline metric."""
    argv = ["--set", "core", "--task", task, "--out", str(tmp_path / f"{task}_{scene}"), "--scene", scene]
    if task == "sod":
        argv += ["--representation", "fs"]
    args = ablate.parse_args(argv)
    rows = {k: v for k, v in ablate.rows_of("core", task, "fs").items() if k in ROWS}
    metric = plot_core_effects.HEADLINE[task]
    chance = {"chance_mIoU": 30.0} if task == "seg" else {"chance_MAE": 0.2}
    results = {}
    for name, per_seed in values.items():
        for seed, v in enumerate(per_seed):
            metrics = {k: 0.5 for k in ablate.METRICS[task]} | {metric: v}
            results[(name, seed)] = {"metrics": metrics, "chance": chance, "gammas": None, "seconds": 1.0}
    return ablate.write_results(args, rows, results)


def test_differences_are_paired_and_oriented_so_right_is_better(tmp_path):
    seg = results_file(tmp_path, "seg", {"cmnext": [70.0, 72.0, 74.0], "lfx": [71.0, 74.0, 74.5],
                                         "marker": [69.0, 70.0, 73.0]})
    sod = results_file(tmp_path, "sod", {"cmnext": [0.10, 0.12, 0.08], "lfx": [0.09, 0.13, 0.07]})
    got = {name: (m, h, n) for name, m, h, n in plot_core_effects.effects(json.loads(seg.read_text()), "mIoU")}
    assert list(got) == ["marker", "lfx"]  # the drawn order, absent rows left out
    want = paired_ci([71.0, 74.0, 74.5], [70.0, 72.0, 74.0])
    assert got["lfx"] == pytest.approx((want.mean, want.half_width, 3))
    (name, mean, half, n), = plot_core_effects.effects(json.loads(sod.read_text()), "MAE")
    want = paired_ci([0.09, 0.13, 0.07], [0.10, 0.12, 0.08])
    assert name == "lfx" and mean == pytest.approx(-want.mean) and mean > 0  # a lower MAE is drawn to the right
    assert half == pytest.approx(want.half_width)


def test_chart_has_one_panel_per_regime_and_clear_errors(tmp_path, capsys):
    files = [results_file(tmp_path, "seg", {"cmnext": [80.0, 82.0], "lfx": [81.0, 81.5], "center": [30.0, 31.0]}),
             results_file(tmp_path, "seg", {"cmnext": [50.0, 55.0], "lfx": [52.0, 54.0]}, scene="bands"),
             results_file(tmp_path, "sod", {"cmnext": [0.1, 0.2], "manifold": [0.1, 0.1]})]
    assert files[1].name == "ablation_core_seg_bands.json"
    out = plot_core_effects.main([*map(str, files), "--out", str(tmp_path / "fig" / "core_effects.png")])
    image = matplotlib.image.imread(out)
    assert image.shape[1] > 1.3 * image.shape[0]  # three panels on a grid of two columns and two rows
    assert not list(out.parent.glob(".*tmp*"))  # written atomically
    assert plot_core_effects.regime_label(json.loads(files[1].read_text())) == "seg, bands scene"
    with pytest.raises(SystemExit):
        plot_core_effects.main([str(tmp_path / "missing.json")])
    assert "missing.json does not exist" in capsys.readouterr().err
    no_base = results_file(tmp_path / "x", "seg", {"lfx": [1.0, 2.0]})
    with pytest.raises(SystemExit, match="no 'cmnext' row"):
        plot_core_effects.main([str(no_base), "--out", str(tmp_path / "y.png")])
    with pytest.raises(SystemExit, match="metric 'Sm' not in"):
        plot_core_effects.main([str(files[0]), "--metric", "Sm", "--out", str(tmp_path / "z.png")])


def test_markdown_summary_gives_levels_and_marks_resolved_differences(tmp_path):
    seg = results_file(tmp_path, "seg", {"cmnext": [70.0, 72.0, 74.0], "lfx": [71.0, 73.0, 75.1],
                                         "center": [30.0, 30.5, 31.0]})
    sod = results_file(tmp_path, "sod", {"cmnext": [0.10, 0.12, 0.08], "marker": [0.12, 0.11, 0.10]})
    table = plot_core_effects.summary([seg, sod]).splitlines()
    assert len(table) == 4
    lfx = paired_ci([71.0, 73.0, 75.1], [70.0, 72.0, 74.0])  # +1.033, a small spread: resolved
    assert f"**{lfx.mean:+.3f} ± {lfx.half_width:.3f}**" in table[2]
    assert "| 30.000 |" in table[2] and table[2].startswith("| seg, default scene (3 seeds) | mIoU | 30.000 | 30.500")
    marker = paired_ci([0.12, 0.11, 0.10], [0.10, 0.12, 0.08])  # as the tables write it: row − CMNeXt
    assert f"| {marker.mean:+.3f} ± {marker.half_width:.3f} |" in table[3] and "**" not in table[3]
