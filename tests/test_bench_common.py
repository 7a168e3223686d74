"""The benchmarks' timing helpers: page faults counted per run, and the allocator kept steady."""

from __future__ import annotations

import mmap
import random
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))
from _common import median_interval, minor_faults, time_alternating


def _touch_fresh_pages() -> None:
    """Write to every page of a fresh 16 MiB anonymous mapping: 4096 minor faults of 4 KiB pages."""
    with mmap.mmap(-1, 16 << 20) as m:
        for i in range(0, len(m), mmap.PAGESIZE):
            m[i] = 1


def test_minor_faults_count_fresh_pages():
    before = minor_faults()
    _touch_fresh_pages()
    assert minor_faults() - before >= 8  # 4096 pages of 4 KiB, or 8 huge pages of 2 MiB


def test_time_alternating_reports_faults_per_run():
    out = time_alternating({"touch": _touch_fresh_pages, "none": lambda: None}, repeats=3, warmup=1)
    assert out["touch"]["faults"] >= 8 and out["none"]["faults"] == 0
    assert len(out["touch"]["all"]) == 3 and out["touch"]["min"] <= out["touch"]["median"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_steady_allocator_stops_a_lone_block_faulting_its_temporaries_in():
    # In a child process (mallopt is process-wide), one thread as the benchmarks run: a block at the main
    # job's stage 1 on the flat path, alone in a small process. With glibc's defaults most such processes
    # on this project's machine fault 100-2500 pages in per call, and a few settle at none by chance
    # (4 of 6 faulted, 2 did not); inside LFX none. With the heap kept it settles at none. A one-off of
    # ~130 faults can still land on any call (in CI, and in 2 of 15 processes here), so the least of four
    # 10-call windows is what must be near zero.
    code = (
        f"import sys, torch, fopasm; sys.path.insert(0, {str(BENCH)!r})\n"
        "from _common import machine, minor_faults, steady_allocator\n"
        "assert steady_allocator()\n"
        "torch.set_num_threads(1)\n"
        "block = fopasm.FoPASM(32, gamma_init=0.1).eval()\n"
        "center, aux = torch.randn(8, 32, 16, 16), torch.randn(8, 4, 16, 16, 32).permute(0, 1, 4, 2, 3)\n"
        "windows = []\n"
        "with torch.no_grad(), fopasm.impl('flat'):\n"
        "    for _ in range(30): block(center, aux)\n"
        "    for _ in range(4):\n"
        "        f = minor_faults()\n"
        "        for _ in range(10): block(center, aux)\n"
        "        windows.append(minor_faults() - f)\n"
        "print(min(windows), machine(1)['allocator'])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split(maxsplit=1)
    assert int(out[0]) < 20, out
    assert "M_TRIM_THRESHOLD" in out[1]


def test_median_interval_is_the_binomial_order_statistics():
    # The tables' ranks for 95%: n = 10 -> 2nd and 9th, n = 6 -> 1st and 6th; n = 5 has none
    assert median_interval(list(range(10, 0, -1))) == (2, 9)
    assert median_interval([3, 1, 2, 6, 5, 4]) == (1, 6)
    assert median_interval([1, 2, 3, 4, 5]) is None
    # and it holds the true median at least 95% of the time, here for a skewed distribution
    rng = random.Random(0)
    hits = 0
    for _ in range(2000):
        lo, hi = median_interval([rng.expovariate(1.0) for _ in range(15)])
        hits += lo <= 0.6931 <= hi  # the median of Exp(1) is ln 2
    assert hits / 2000 >= 0.94
