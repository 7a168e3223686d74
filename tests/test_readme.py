"""The README's Python examples run as written, and its cost table matches what block_cost.py prints."""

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
