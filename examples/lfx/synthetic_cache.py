"""Rendered synthetic sets cached on disk by their parameters, for the training scripts and ``ablate.py``."""

from __future__ import annotations

import argparse
import hashlib
import os
import time
from pathlib import Path
from typing import Any

from .runtime import Runtime
from .synthetic import RENDER_VERSION

__all__ = ["scene_tag", "synthetic_root"]


def synthetic_root(args: argparse.Namespace, runtime: Runtime, layout: str, splits: dict[str, int],
                   size: tuple[int, int], writer: Any, tag: str = "") -> Path:
    """A rendered synthetic set, cached under ``--data-cache`` (default ``<out>/../data``) by its parameters.

    Rank 0 renders into a temporary folder and renames it into place, so an interrupted render is never
    mistaken for a finished one; the other ranks wait at a barrier.

    Args:
        layout: ``"urbanlf"`` or ``"dutlf"``, part of the cache key.
        splits: samples per split.
        size: ``(H, W)`` of the views.
        writer: ``lfx.synthetic.write_urbanlf`` or ``write_dutlf``, called as ``writer(root, splits, size, seed)``.
        tag: the writer's other settings (e.g. ``"types2"``), part of the cache key with the renderer's
            ``RENDER_VERSION``, so a changed setting never reuses a stale set.

    Returns:
        The dataset root.
    """
    cache = Path(args.data_cache) if args.data_cache else Path(args.out).resolve().parent / "data"
    counts = "-".join(f"{k}{v}" for k, v in splits.items())
    extra = f"-{tag}" if tag else ""
    root = cache / f"{layout}-syn-v{RENDER_VERSION}-{size[0]}x{size[1]}-{counts}{extra}-seed{args.data_seed}"
    if runtime.is_main and not root.is_dir():
        cache.mkdir(parents=True, exist_ok=True)
        tmp = cache / f".{root.name}.{os.getpid()}.tmp"
        t0 = time.time()
        print(f"rendering a synthetic {layout} set ({counts}, {size[0]}x{size[1]}) to {root} ...", flush=True)
        writer(tmp, splits, size, args.data_seed)
        os.replace(tmp, root)
        print(f"rendered in {time.time() - t0:.1f} s", flush=True)
    runtime.barrier()
    return root


def scene_tag(scene: dict[str, Any]) -> str:
    """A short, stable cache-key part for a synthetic scene's settings (a hash of their repr)."""
    return "s" + hashlib.sha1(repr(sorted(scene.items())).encode()).hexdigest()[:8]
