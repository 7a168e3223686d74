"""Training helpers for a wrapped backbone: freeze it, count parameters, save and load adapter-only weights.

Adapter files hold only ``model.adapters``' state dict (the FoP-ASM blocks and the fusion) and, beside
it, the stage names, channels and strides, the view count, the aux path and the block options, so a
load into a differently wrapped backbone fails with a readable diff instead of a silent mismatch.
Files are safetensors when the package is installed, else ``torch.save`` (loaded with
``weights_only=True``, so loading runs no pickled code).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import Tensor, nn

from ._errors import FoPASMError
from .wrap import LightFieldBackbone

__all__ = [
    "adapter_parameter_counts",
    "freeze_backbone",
    "load_adapter",
    "print_trainable_parameters",
    "save_adapter",
]

_META_KEY = "fopasm"
# what must agree between a file and the model it is loaded into
_CHECKED = ("stages", "channels", "strides", "num_views", "aux_path", "at_stages", "block_options", "fusion")

try:
    import safetensors.torch as _st
except ImportError:  # pragma: no cover - safetensors is an optional extra
    _st = None


def _check_model(model: object) -> LightFieldBackbone:
    if not isinstance(model, LightFieldBackbone):
        raise TypeError(f"model must be a wrapped backbone from fopasm.wrap, got {type(model).__name__}")
    return model


def freeze_backbone(model: LightFieldBackbone, *, norm_stats: bool = True) -> LightFieldBackbone:
    """Stop gradients into the backbone; with ``norm_stats`` its BatchNorm statistics stay frozen too.

    ``model.train()`` keeps the backbone's BatchNorm layers in eval mode from then on, so their running
    mean and variance do not move (``requires_grad=False`` alone does not stop them).

    Returns:
        ``model``, for chaining.

    Example:
        >>> import torchvision
        >>> from fopasm.wrap import wrap
        >>> model = freeze_backbone(wrap(torchvision.models.resnet18(), num_views=2)).train()
        >>> model.backbone.bn1.training, model.adapters.training
        (False, True)
    """
    model = _check_model(model)
    for p in model.backbone.parameters():
        p.requires_grad_(False)
    model._freeze_norms = norm_stats
    return model.train(model.training)


def adapter_parameter_counts(model: LightFieldBackbone) -> dict[str, int]:
    """Parameter counts: ``{"fopasm": ..., "fusion": ..., "backbone": ...}``."""
    model = _check_model(model)
    blocks = sum(p.numel() for p in model.adapters.blocks.parameters())
    fusion = sum(p.numel() for p in model.adapters.fusion.parameters()) if hasattr(model.adapters, "fusion") else 0
    return {"fopasm": blocks, "fusion": fusion, "backbone": sum(p.numel() for p in model.backbone.parameters())}


def print_trainable_parameters(model: nn.Module) -> str:
    """Print and return ``trainable params: X || all params: Y || trainable%: Z`` (peft's format)."""
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    total = sum(p.numel() for p in model.parameters())
    line = f"trainable params: {trainable:,d} || all params: {total:,d} || trainable%: {100 * trainable / max(total, 1):.4f}"
    print(line)
    return line


def save_adapter(model: LightFieldBackbone, path: str | Path) -> Path:
    """Write ``model.adapters``' weights and the wrap's configuration to ``path``.

    Returns:
        The path written.

    Example:
        >>> import tempfile, torchvision
        >>> from fopasm.wrap import wrap
        >>> model = wrap(torchvision.models.resnet18(), num_views=2)
        >>> path = save_adapter(model, tempfile.mkdtemp() + "/adapter.safetensors")
        >>> load_adapter(model, path)["channels"]
        [64, 128, 256, 512]
    """
    model = _check_model(model)
    path = Path(path)
    state = {k: v.detach().contiguous() for k, v in model.adapters.state_dict().items()}
    meta = json.dumps(model.config, sort_keys=True)
    if _st is not None:
        _st.save_file(state, str(path), metadata={_META_KEY: meta})
    else:  # pragma: no cover - exercised where safetensors is missing
        torch.save({"state_dict": state, "metadata": meta}, path)
    return path


def _read(path: Path) -> tuple[dict[str, Tensor], dict]:
    if not path.is_file():
        raise FileNotFoundError(f"adapter file {str(path)!r} does not exist")
    with path.open("rb") as f:
        magic = f.read(8)
    is_zip = magic[:2] == b"PK"  # torch.save writes a zip archive; safetensors starts with a length
    if not is_zip and _st is not None:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            meta = (f.metadata() or {}).get(_META_KEY)
        state = _st.load_file(str(path))
    else:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        state, meta = blob.get("state_dict"), blob.get("metadata")
    if meta is None:
        raise FoPASMError(f"{str(path)!r} is not a fopasm adapter file (no {_META_KEY!r} metadata)")
    return state, json.loads(meta)


def load_adapter(model: LightFieldBackbone, path: str | Path, *, strict: bool = True) -> dict:
    """Load adapter weights written by :func:`save_adapter` into ``model.adapters``.

    Args:
        model: a wrapped backbone.
        path: the file.
        strict: require the same configuration (stages, channels, views, options) and exactly the same keys
            and shapes; otherwise load what matches by name and shape.

    Returns:
        The configuration stored in the file.

    Raises:
        FileNotFoundError: no such file.
        FoPASMError: the configuration differs, or (strict) keys are missing, unexpected or mismatched;
            the message names each. Nothing is loaded then.
    """
    model = _check_model(model)
    state, meta = _read(Path(path))
    own = model.adapters.state_dict()
    if strict:
        diff = [f"{k}: file {meta.get(k)!r}, model {model.config.get(k)!r}"
                for k in _CHECKED if meta.get(k) != model.config.get(k)]
        if diff:
            raise FoPASMError(f"adapter file {str(path)!r} was saved for another wrap:\n  " + "\n  ".join(diff))
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    mismatched = sorted(f"{k}: file {tuple(state[k].shape)}, model {tuple(own[k].shape)}"
                        for k in set(own) & set(state) if state[k].shape != own[k].shape)
    if strict and (missing or unexpected or mismatched):
        raise FoPASMError(f"adapter file {str(path)!r} does not match the model: missing keys {missing}, "
                          f"unexpected keys {unexpected}, mismatched shapes {mismatched}")
    keep = {k: v for k, v in state.items() if k in own and v.shape == own[k].shape}
    model.adapters.load_state_dict(keep, strict=strict)
    return meta
