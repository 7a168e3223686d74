"""What a run leaves for a person: ``summary.json``, the closing report, and the figure helpers' choices
(which auxiliary view to show, the titles)."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from torch.utils.data import Dataset

__all__ = ["figure_view", "format_metrics", "report", "tag_title", "write_summary"]


def _scalars(metrics: dict[str, Any]) -> dict[str, Any]:
    """The JSON- and weights_only-friendly part of a metrics dict (numbers and lists of numbers); NaN
    (an absent class) becomes None so metrics.jsonl stays strict JSON."""

    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return [clean(x) for x in v] if isinstance(v, list) else v

    return {k: clean(v) for k, v in metrics.items() if isinstance(v, (int, float, str, list))}


def format_metrics(metrics: dict[str, Any], keys: Sequence[str]) -> str:
    """``"mIoU 71.20 | mAcc 80.12"`` for the keys present."""
    return " | ".join(f"{k} {metrics[k]:.4g}" for k in keys if k in metrics)


def tag_title(tag: str) -> str:
    """``"epoch007"`` -> ``"after epoch 7"`` (figure titles); other tags as they are."""
    return f"after epoch {int(tag[5:])}" if tag.startswith("epoch") and tag[5:].isdigit() else tag


def figure_view(dataset: Dataset) -> tuple[int, str]:
    """Which auxiliary input the figures show (its index among the views, >= 1) and its name: the view
    farthest from the center (largest parallax), or the first focal slice."""
    base = getattr(dataset, "dataset", dataset)  # through wrappers such as NativeMasks
    coords = getattr(base, "coords", None)
    if getattr(base, "representation", "sai") == "fs" or not coords or len(coords) < 2:
        return 1, "focal slice 1" if getattr(base, "representation", "sai") == "fs" else "aux view 1"
    (cu, cv) = coords[0]
    far = max(range(1, len(coords)), key=lambda i: (abs(coords[i][0] - cu) + abs(coords[i][1] - cv), -i))
    u, v = coords[far]
    return far, f"view ({u + 1},{v + 1})"


def write_summary(result: dict[str, Any], keys: Sequence[str], chance: dict[str, Any] | None,
                  seconds: float, **extra: Any) -> dict[str, Any]:
    """Write ``<out>/summary.json``: the final metrics ``keys``, the all-background ``chance_*`` levels on
    the same split, ``steps`` and ``seconds`` (the whole run), and ``extra`` (e.g. the model); return it."""
    metrics = result["metrics"]
    summary = {k: metrics.get(k) for k in keys}
    summary.update(chance or {})
    summary.update({"steps": result["step"], "seconds": round(seconds, 1), "best": result["best"], **extra})
    summary = _scalars(summary)
    path = Path(result["out"]) / "summary.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, path)
    return summary


def report(result: dict[str, Any], keys: Sequence[str], chance: dict[str, Any] | None = None) -> str:
    """The closing lines a script prints: final metrics, the chance level and where the files are."""
    out = Path(result["out"])
    lines = [f"final ({result['step']} steps): {format_metrics(result['metrics'], keys)}"]
    if chance:
        lines.append("chance level: " + format_metrics(chance, list(chance)))
    lines.append(f"checkpoints: {out / 'last.pt'}, {out / 'best.pt'} (best {result['best']})")
    lines.append(f"metrics: {out / 'metrics.jsonl'}, summary: {out / 'summary.json'}")
    lines.append("figures: " + (", ".join(str(p) for p in result["figures"]) or "none"))
    return "\n".join(lines)
