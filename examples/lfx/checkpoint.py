"""Checkpoints that survive a crash and load with ``torch.load(..., weights_only=True)``: atomic writes,
the RNG states a resumed run needs to continue exactly, the run's defining arguments that ``--resume`` checks
(:data:`RUN_KEYS`), and what the model takes (:func:`inference_config`), which ``predict_lfx.py`` reads."""

from __future__ import annotations

import argparse
import math
import os
import random
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from .data.common import IMAGENET_MEAN, IMAGENET_STD

if TYPE_CHECKING:
    from .runtime import Runtime

__all__ = ["RUN_KEYS", "RUN_KEY_DEFAULTS", "atomic_save", "inference_config", "load_checkpoint"]

# Arguments that define a run: resuming with a different value would not continue the same run.
RUN_KEYS = (
    "model", "variant", "views", "epochs", "batch_size", "lr", "weight_decay", "warmup", "seed",
    "size", "gamma_init", "gamma_lr_mult", "reg_weight", "amp", "synthetic", "num_samples",
    "data_seed", "representation", "world_size", "data_root", "pretrained", "released_cmnext", "gamma_warmup",
    "accumulate",
)
#: What a run key meant in checkpoints written before it existed.
RUN_KEY_DEFAULTS = {"accumulate": 1}


def atomic_save(obj: dict[str, Any], path: Path) -> None:
    """``torch.save`` to a temporary file in the same folder, fsync, then ``os.replace``: a crash at any
    moment leaves either the old file or the new one, never a torn one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    if hasattr(os, "O_DIRECTORY"):  # make the rename itself durable
        fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _rng_state() -> dict[str, Any]:
    """Python, numpy and torch RNG states as tensors and numbers (weights_only-loadable)."""
    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "python": torch.tensor(internal, dtype=torch.int64), "python_version": version,
        "python_gauss": gauss if gauss is not None else float("nan"),
        "numpy": torch.from_numpy(keys.astype(np.int64)), "numpy_pos": int(pos),
        "numpy_has_gauss": int(has_gauss), "numpy_cached": float(cached), "numpy_kind": kind,
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    gauss = state["python_gauss"]
    random.setstate((state["python_version"], tuple(int(v) for v in state["python"].tolist()),
                     None if math.isnan(gauss) else gauss))
    np.random.set_state((state["numpy_kind"], state["numpy"].numpy().astype(np.uint32), state["numpy_pos"],
                         state["numpy_has_gauss"], state["numpy_cached"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint of :func:`fit` safely (``weights_only=True``).

    Raises:
        FileNotFoundError: no file at ``path``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}; train first or pass --resume PATH to an existing last.pt")
    return torch.load(path, map_location=map_location, weights_only=True)


def inference_config(
    task: str,
    class_names: Sequence[str],
    representation: str,
    *,
    coords: Sequence[tuple[int, int]] | None = None,
    angular: tuple[int, int] = (9, 9),
    slices: Sequence[int] | None = None,
    input_size: Sequence[int] | None = None,
    mean: Sequence[float] = IMAGENET_MEAN,
    std: Sequence[float] = IMAGENET_STD,
    aux_norm: str = "imagenet",
) -> dict[str, Any]:
    """What a trained model takes, stored as ``config["inference"]`` of its checkpoints.

    Args:
        task: ``"seg"`` or ``"sod"``.
        class_names: the classes in the model's output order (SOD: one, the salient object).
        representation: ``"sai"`` (views ``coords``, 0-based ``(u, v)`` on ``angular``, center first) or
            ``"fs"`` (the all-in-focus image, then the focal ``slices``).
        input_size: ``(H, W)`` the views are resized to (SOD, as ``DUTLFV2(size=...)``); None: the
            native size (segmentation, as UrbanLF is evaluated).
        mean, std, aux_norm: the normalisation of views in [0, 1] (``lfx.data.normalize_views``):
            ``(x - mean) / std`` on every view (``"imagenet"``) or on the center only (``"unit"``).
    """
    return {
        "task": task, "num_classes": len(class_names), "class_names": list(class_names),
        "representation": representation, "angular": list(angular),
        "coords": [list(c) for c in coords] if coords is not None else None,
        "slices": list(slices) if slices is not None else None,
        "input_size": list(input_size) if input_size is not None else None,
        "normalization": {"scale": "stored bit depth to [0, 1]", "mean": list(mean), "std": list(std),
                          "aux_norm": aux_norm},
    }


def _jsonable(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (tuple, list)):
        return [_jsonable(v) for v in value]
    return value


def _run_config(args: argparse.Namespace, runtime: Runtime) -> dict[str, Any]:
    cfg = {k: _jsonable(getattr(args, k, None)) for k in RUN_KEYS}
    cfg["world_size"] = runtime.world_size
    return cfg


def _check_resume_config(saved: dict[str, Any], current: dict[str, Any], path: Path) -> None:
    saved = {**RUN_KEY_DEFAULTS, **saved}
    diff = {k: (saved.get(k), v) for k, v in current.items() if saved.get(k) != v}
    if diff:
        listed = ", ".join(f"{k}: saved {a!r} vs now {b!r}" for k, (a, b) in diff.items())
        raise ValueError(f"--resume {path} was written by a different run ({listed}); pass the same flags "
                         "(only --max-steps, --out, --device, --workers and --eval-every may change)")
