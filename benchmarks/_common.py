"""Shared benchmark helpers: machine description, alternating timed runs, markdown tables."""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import torch

RESULTS = Path(__file__).resolve().parent / "results"


def machine(threads: int) -> dict:
    """What the numbers were measured on."""
    info = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "threads": threads,
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }
    for name in ("timm", "torchvision"):
        try:
            info[name] = __import__(name).__version__
        except ImportError:
            pass
    try:
        info["load_average"] = os.getloadavg()
    except OSError:
        pass
    info["other_heavy_processes"] = heavy_processes()
    # glibc's allocator settings change how often fresh tensors fault their pages in: record them if set
    allocator = {k: v for k, v in os.environ.items() if k.startswith("MALLOC_") or k == "LD_PRELOAD"}
    if allocator:
        info["allocator_env"] = allocator
    if _STEADY_ALLOCATOR:
        info["allocator"] = _STEADY_ALLOCATOR
    return info


_STEADY_ALLOCATOR: list[str] = []


def steady_allocator() -> bool:
    """Keep glibc from handing freed memory back to the system, as it settles inside a whole model.

    A block timed on its own, in a small process, frees its few large temporaries at the top of the
    heap; glibc trims them and the next call faults every page in again (about 800 minor page faults
    per call of a block at the main job's stage 1 on the flat path). Inside LFX or CMNeXt the heap is
    larger and glibc's dynamic thresholds settle: a warm forward or training step faults no pages
    (``minor_faults`` in the results). This sets the trim threshold to 1 GiB and the mmap threshold to
    its maximum, 32 MiB (``mallopt``, process-wide), so a block alone runs as it does in a model.
    Returns False where there is no glibc.
    """
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt if name else None
    except (OSError, AttributeError):  # a libc without mallopt: not glibc
        mallopt = None
    if mallopt is None:
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    ok = bool(mallopt(m_trim_threshold, 1 << 30)) and bool(mallopt(m_mmap_threshold, 32 << 20))
    if ok and not _STEADY_ALLOCATOR:
        _STEADY_ALLOCATOR.append("glibc mallopt: M_TRIM_THRESHOLD 1 GiB, M_MMAP_THRESHOLD 32 MiB")
    return ok


def minor_faults() -> int:
    """Minor page faults of this process so far (``getrusage``): pages faulted in, e.g. by fresh tensors."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def heavy_processes(min_cpu: float = 20.0) -> list[str]:
    """What else was running: processes above ``min_cpu`` % CPU (``ps``), this one excluded."""
    try:
        out = subprocess.run(["ps", "-eo", "pid=,pcpu=,args="], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return []
    rows = []
    for line in out.splitlines():
        pid, cpu, *args = line.split(None, 2)
        if int(pid) != os.getpid() and float(cpu) >= min_cpu:
            rows.append(f"{cpu}% {' '.join(args)[:120]}")
    return rows


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_alternating(fns: dict[str, Callable[[], object]], *, repeats: int = 5, warmup: int = 2,
                     device: torch.device | None = None) -> dict[str, dict]:
    """Run the candidates in turn, rotating the order each round (a, b, c; b, c, a; ...), so machine
    noise and cache state hit all of them alike.

    Returns per name the median, min and all timings in seconds, and ``faults``, the median number of
    minor page faults per run (:func:`minor_faults`).
    """
    device = device or torch.device("cpu")
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    faults: dict[str, list[int]] = {name: [] for name in fns}
    names = list(fns)
    for r in range(repeats):
        for name in names[r % len(names):] + names[:r % len(names)]:
            fn = fns[name]
            sync(device)
            f0, t0 = minor_faults(), time.perf_counter()
            fn()
            sync(device)
            times[name].append(time.perf_counter() - t0)
            faults[name].append(minor_faults() - f0)
    return {name: {"median": statistics.median(t), "min": min(t), "all": t, "faults": statistics.median(faults[name])}
            for name, t in times.items()}


def median_interval(values: list[float], level: float = 0.95) -> tuple[float, float] | None:
    """A distribution-free interval for the median of ``values``: order statistics ``(k, n + 1 - k)``.

    ``k`` is the largest rank with ``P(Binomial(n, 1/2) < k) <= (1 - level) / 2``, so the interval
    holds the true median at least ``level`` of the time for independent draws whatever their
    distribution. None when there are too few values for that level (fewer than 6 at 95%).
    """
    v, n = sorted(values), len(values)
    tail, k, below = (1 - level) / 2, 0, 1 / 2**n  # below: P(Binomial(n, 1/2) <= k)
    while k < n // 2 and below <= tail:
        k += 1
        below += math.comb(n, k) / 2**n
    return (v[k - 1], v[n - k]) if k else None


def per_round_summary(values: Iterable[float]) -> dict:
    """Median, range and 95% interval of the median (:func:`median_interval`) of per-round values, such as
    the ratios of the runs of one round of :func:`time_alternating` (adjacent runs, so slow drift cancels)."""
    v = sorted(values)
    return {"median": statistics.median(v), "min": v[0], "max": v[-1], "ci95": median_interval(v)}


def percent_summary(r: dict, share: bool = False) -> str:
    """A :func:`per_round_summary` as percentages: ``+5.42% (range ... to ..., 95% interval of the median ... to ...)``.

    Each value is a ratio's excess over 1, or with ``share`` the value itself (a fraction of something).
    """
    def p(v: float) -> str:
        return f"{100 * (v if share else v - 1):+.2f}%"
    ci = "" if r["ci95"] is None else f", 95% interval of the median {p(r['ci95'][0])} to {p(r['ci95'][1])}"
    return f"{p(r['median'])} (range {p(r['min'])} to {p(r['max'])}{ci})"


def markdown_table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def write_results(name: str, markdown: str, data: dict) -> Path:
    """Write ``results/<name>.md`` and ``results/<name>.json``; return the markdown path."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    md = RESULTS / f"{name}.md"
    md.write_text(markdown + "\n")
    (RESULTS / f"{name}.json").write_text(json.dumps(data, indent=2, default=str) + "\n")
    return md


# Peak memory on CPU. PyTorch's CPU allocator keeps no statistics, so a measuring child process runs with
# glibc's mmap threshold at 64 KiB: every tensor of that size or more is its own mapping, returned to the
# system when freed, so the resident set follows the memory in use and its high-water mark (VmHWM,
# resettable through /proc/self/clear_refs) is the peak.
MEMORY_ENV = {"MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_TRIM_THRESHOLD_": "0"}


def _status_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def peak_memory_of(fn: Callable[[], object], device: torch.device | None = None) -> int:
    """Bytes above the memory in use before ``fn()``, at its peak (run a warm-up call first)."""
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        fn()
        torch.cuda.synchronize(device)
        return torch.cuda.max_memory_allocated(device) - base
    Path("/proc/self/clear_refs").write_text("5")
    base = _status_kib("VmRSS")
    fn()
    return (_status_kib("VmHWM") - base) * 1024
