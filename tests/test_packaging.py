"""`python -m build` makes an sdist and a wheel of the single-sourced version with the LICENSE in both, and
the wheel works in a fresh virtual environment that holds only its hard dependencies: the README's first
usage snippet runs there.

Installing torch into the fresh environment would take a minute, so the environment gets torch, einops and
their own requirements (found from their metadata, recursively) from this one instead, as links to exactly
those distributions and nothing else; the wheel is installed with ``--no-deps`` and ``pip check`` then
confirms every requirement in the new environment is met."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tarfile
import zipfile
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
HARD_DEPENDENCIES = {"torch", "einops"}


def readme_usage_snippet() -> str:
    """The first ```python block under the README's "## Usage" heading."""
    readme = (ROOT / "README.md").read_text()
    section = re.search(r"^## Usage\n(.*?)(?=^## )", readme, flags=re.S | re.M)
    assert section, "README.md has no '## Usage' section"
    block = re.search(r"```python\n(.*?)```", section.group(1), flags=re.S)
    assert block, "README.md's Usage section has no python block"
    return block.group(1)


def source_version() -> str:
    text = (ROOT / "src" / "fopasm" / "__init__.py").read_text()
    return re.search(r'^__version__ = "([^"]+)"', text, flags=re.M).group(1)


def requirement_closure(names: set[str]) -> list[metadata.Distribution]:
    """The installed distributions ``names`` need, with their requirements (markers and extras honoured)."""
    found: dict[str, metadata.Distribution] = {}
    todo = [Requirement(n) for n in names]
    while todo:
        req = todo.pop()
        key = canonicalize_name(req.name)
        try:
            dist = metadata.distribution(req.name)
        except metadata.PackageNotFoundError:
            pytest.fail(f"{req.name} (required) is not installed in the test environment")
        if key in found and not req.extras:
            continue
        found[key] = dist
        for line in dist.requires or []:
            sub = Requirement(line)
            if sub.marker is None or any(sub.marker.evaluate({"extra": e}) for e in {"", *req.extras}):
                todo.append(sub)
    return list(found.values())


def link_distributions(dists: list[metadata.Distribution], folder: Path) -> None:
    """Symlink each distribution's top-level packages, modules and metadata folder into ``folder``."""
    folder.mkdir()
    for dist in dists:
        site = Path(dist.locate_file(""))
        assert dist.files, f"{dist.metadata['Name']} has no RECORD: cannot tell its files"
        for top in {f.parts[0] for f in dist.files if f.parts[0] not in ("..", "__pycache__")}:
            if (site / top).exists() and not (folder / top).exists():
                (folder / top).symlink_to(site / top)


def run(*cmd: str | Path, cwd: Path | None = None) -> str:
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, cwd=cwd, timeout=600,
                          env={k: v for k, v in os.environ.items() if not k.startswith("PYTHON")})
    assert proc.returncode == 0, f"{cmd} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


@pytest.mark.slow
def test_built_wheel_runs_the_readme_snippet_in_a_fresh_venv(tmp_path):
    version = source_version()
    dist = tmp_path / "dist"
    run(sys.executable, "-m", "build", "--sdist", "--wheel", "--outdir", dist, ROOT)
    wheel = dist / f"fopasm-{version}-py3-none-any.whl"
    sdist = dist / f"fopasm-{version}.tar.gz"
    assert wheel.is_file() and sdist.is_file(), sorted(p.name for p in dist.iterdir())
    license_text = (ROOT / "LICENSE").read_text()
    with zipfile.ZipFile(wheel) as zf:
        assert zf.read(f"fopasm-{version}.dist-info/licenses/LICENSE").decode() == license_text
        meta = zf.read(f"fopasm-{version}.dist-info/METADATA").decode()
        assert "fopasm/py.typed" in zf.namelist()
    with tarfile.open(sdist) as tf:
        assert tf.extractfile(f"fopasm-{version}/LICENSE").read().decode() == license_text
    assert re.search(r"^License-File: LICENSE$", meta, flags=re.M)
    hard = {Requirement(line.split(":", 1)[1].strip()) for line in meta.splitlines() if line.startswith("Requires-Dist:")}
    assert {r.name for r in hard if r.marker is None} == HARD_DEPENDENCIES

    venv = tmp_path / "venv"
    run(sys.executable, "-m", "venv", "--without-pip", venv)
    python = venv / "bin" / "python"
    site = Path(run(python, "-I", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])").strip())
    link_distributions(requirement_closure(HARD_DEPENDENCIES), tmp_path / "deps")
    (site / "hard_dependencies.pth").write_text(f"{tmp_path / 'deps'}\n")
    run(sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "--no-index", "--quiet", wheel)
    assert "No broken requirements found" in run(sys.executable, "-m", "pip", "--python", python, "check")

    probe = (
        "import importlib.util, fopasm\n"
        f"assert fopasm.__version__ == {version!r}, fopasm.__version__\n"
        f"assert fopasm.__file__.startswith({str(site)!r}), fopasm.__file__\n"
        "others = [m for m in ('timm', 'torchvision', 'pytest', 'hypothesis', 'numpy', 'lfx')"
        " if importlib.util.find_spec(m)]\n"
        "assert not others, f'the fresh venv sees {others}'\n"
    )
    work = tmp_path / "work"  # not the repository: its src/ must not be importable
    work.mkdir()
    run(python, "-I", "-c", probe + readme_usage_snippet(), cwd=work)
