"""The README's Python examples run as written, its cost table matches what block_cost.py prints, its
"Does FoP-ASM help?" table is what the committed results files say, and .ci/run runs its test command."""

import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_readme_python_blocks_run():
    blocks = re.findall(r"```python\n(.*?)```", README, flags=re.S)
    assert blocks, "the README has no python example"
    for code in blocks:
        exec(compile(code, "README.md", "exec"), {})


def test_readme_cost_table_is_what_the_command_prints():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "block_cost.py")], capture_output=True,
                         text=True, check=True).stdout
    for line in out.splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        stage, params, macs = cells[0], cells[3], cells[5].split()[0]
        row = next((r for r in README.splitlines() if r.startswith(f"| {stage} |")), None)
        assert row is not None, f"README has no cost row for stage {stage}"
        assert params in row and macs in row, (row, params, macs)


#: the regimes of the README's "Does FoP-ASM help?", in its order (issue #18's core tables)
CORE_RESULTS = ("ablation_core_seg.json", "ablation_core_seg_bands.json", "ablation_core_sod_sai_strong.json",
                "ablation_core_sod_fs.json")


def test_readme_core_effects_table_is_what_the_results_files_say():
    sys.path.insert(0, str(ROOT / "examples"))
    import plot_core_effects

    files = [ROOT / "examples" / "results" / name for name in CORE_RESULTS]
    table = plot_core_effects.summary(files)
    assert table in README, "README's core-effects table differs from plot_core_effects.py --markdown:\n" + table
    for path in files:  # each regime is one a comparison can read: CMNeXt clearly learns the task
        data = json.loads(path.read_text())
        metric = plot_core_effects.HEADLINE[data["task"]]
        base = data["rows"]["cmnext"]["metrics"]
        chance = data["chance"]
        if metric == "mIoU":
            miou = sum(base["mIoU"]) / len(base["mIoU"])
            assert miou > chance["chance_mIoU"] + 10, path.name
            if data["scene"] == "bands":  # the harder set: CMNeXt between 50 and 80, room to improve
                assert 50 < miou < 80, (path.name, miou)
        else:
            assert sum(base["MAE"]) / len(base["MAE"]) <= 0.6 * chance["chance_MAE"], path.name
            assert sum(base["maxF"]) / len(base["maxF"]) >= chance["chance_maxF"] + 0.2, path.name
        assert all(len(data["rows"][r]["seeds"]) >= 5 for r in plot_core_effects.ROWS + ("cmnext",)), path.name


def test_ci_runs_the_readme_test_command():
    """.ci/run installs and tests exactly as the README's set-up command does (after creating its venv)."""
    setup = next(line for block in re.findall(r"```bash\n(.*?)```", README, flags=re.S)
                 for line in block.splitlines() if "python -m pytest" in line)
    command = setup.split(" && ", 2)[-1]  # what follows creating and activating the venv
    assert command.startswith("pip install") and "python -m pytest" in command, setup
    assert command in (ROOT / ".ci" / "run").read_text(), f".ci/run does not run the README's {command!r}"
