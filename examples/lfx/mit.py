"""MiT-B0..B5, the camera branch of SegFormer/CMNeXt/LFX, as timm's PVTv2, and the official checkpoint loader.

architecture.md Part B §1. timm's ``PyramidVisionTransformerV2`` built with ``mlp_ratios=(4, 4, 4, 4)`` is
MiT exactly (same layers, same parameter count: 24,196,288 for B2), so the camera branch is a maintained
library model rather than a copy. The official SegFormer ``mit_b*.pth`` files name their tensors after the
original modules (§1.3); :func:`load_mit_checkpoint` maps those names onto timm's:

    patch_embed1.*            -> patch_embed.*
    patch_embed{s}.*, s > 1   -> stages.{s-1}.downsample.*
    block{s}.{j}.*            -> stages.{s-1}.blocks.{j}.*   (mlp.dwconv.dwconv -> mlp.dwconv)
    norm{s}.*                 -> stages.{s-1}.norm.*
"""

from __future__ import annotations

import os
import re
from typing import Any, NamedTuple

import torch
from timm.models.pvt_v2 import PyramidVisionTransformerV2
from torch import Tensor, nn

from fopasm import FoPASMError

__all__ = [
    "MIT_VARIANTS",
    "MiTLoadReport",
    "MiTVariant",
    "build_mit",
    "load_mit_checkpoint",
    "mit_stage",
    "official_to_timm_key",
]


class MiTVariant(NamedTuple):
    """One row of the MiT table (§1.1); heads (1, 2, 5, 8), sr ratios (8, 4, 2, 1), MLP ratio 4 are shared."""

    embed_dims: tuple[int, int, int, int]
    depths: tuple[int, int, int, int]


MIT_VARIANTS: dict[str, MiTVariant] = {
    "b0": MiTVariant((32, 64, 160, 256), (2, 2, 2, 2)),
    "b1": MiTVariant((64, 128, 320, 512), (2, 2, 2, 2)),
    "b2": MiTVariant((64, 128, 320, 512), (3, 4, 6, 3)),
    "b3": MiTVariant((64, 128, 320, 512), (3, 4, 18, 3)),
    "b4": MiTVariant((64, 128, 320, 512), (3, 8, 27, 3)),
    "b5": MiTVariant((64, 128, 320, 512), (3, 6, 40, 3)),
}
MIT_HEADS = (1, 2, 5, 8)
MIT_SR_RATIOS = (8, 4, 2, 1)


def check_variant(variant: str) -> MiTVariant:
    """The table row of ``variant`` ("b0".."b5", case-insensitive), or a clear error."""
    key = variant.lower() if isinstance(variant, str) else variant
    if key not in MIT_VARIANTS:
        raise FoPASMError(f"variant must be one of {sorted(MIT_VARIANTS)}, got variant={variant!r}")
    return MIT_VARIANTS[key]


def build_mit(variant: str = "b2", *, drop_path_rate: float = 0.1) -> PyramidVisionTransformerV2:
    """MiT-``variant`` as a timm PVTv2 without classifier (random weights).

    Stochastic-depth rates rise linearly over all blocks, 0 to ``drop_path_rate`` (the official rule, §1.3).

    Args:
        variant: "b0".."b5".
        drop_path_rate: the last block's stochastic-depth rate (0.1 in SegFormer and CMNeXt).

    Returns:
        The backbone; its ``stages[k]`` give ``(b, C_k, H/2^(k+2), W/2^(k+2))`` maps (see :func:`mit_stage`).

    Raises:
        FoPASMError: an unknown variant or a negative ``drop_path_rate``.

    Example:
        >>> sum(p.numel() for p in build_mit("b2").parameters())
        24196288
    """
    row = check_variant(variant)
    if not 0.0 <= drop_path_rate < 1.0:
        raise FoPASMError(f"drop_path_rate must be in [0, 1), got drop_path_rate={drop_path_rate!r}")
    return PyramidVisionTransformerV2(
        depths=row.depths,
        embed_dims=row.embed_dims,
        num_heads=MIT_HEADS,
        sr_ratios=MIT_SR_RATIOS,
        mlp_ratios=(4, 4, 4, 4),
        qkv_bias=True,
        drop_path_rate=drop_path_rate,
        num_classes=0,
    )


def mit_stage(mit: PyramidVisionTransformerV2, index: int, x: Tensor) -> Tensor:
    """Run camera stage ``index`` (0..3): patch embedding, blocks and stage norm.

    timm keeps stage 0's patch embedding outside ``stages`` (it hands the stage channels-last tokens), so
    stage 0 reads the image and the later stages read the previous NCHW map; every stage returns NCHW.

    Args:
        mit: a backbone from :func:`build_mit`.
        index: the stage, 0..3.
        x: ``(b, 3, H, W)`` for stage 0, ``(b, C_{k-1}, h, w)`` otherwise.

    Returns:
        ``(b, C_k, h_k, w_k)``.
    """
    if index == 0:
        x = mit.patch_embed(x)
    return mit.stages[index](x)


_BLOCK = re.compile(r"^block(\d)\.(\d+)\.(.+)$")
_NORM = re.compile(r"^norm(\d)\.(.+)$")
_EMBED = re.compile(r"^patch_embed(\d)\.(.+)$")


def official_to_timm_key(key: str) -> str | None:
    """timm's name for an official MiT key (§1.3), or None for a non-encoder key (e.g. ``head.*``).

    Example:
        >>> official_to_timm_key("block3.5.mlp.dwconv.dwconv.weight")
        'stages.2.blocks.5.mlp.dwconv.weight'
    """
    if m := _EMBED.match(key):
        stage, rest = int(m[1]), m[2]
        return f"patch_embed.{rest}" if stage == 1 else f"stages.{stage - 1}.downsample.{rest}"
    if m := _BLOCK.match(key):
        rest = m[3].replace("mlp.dwconv.dwconv.", "mlp.dwconv.")
        return f"stages.{int(m[1]) - 1}.blocks.{m[2]}.{rest}"
    if m := _NORM.match(key):
        return f"stages.{int(m[1]) - 1}.norm.{m[2]}"
    return None


class MiTLoadReport(NamedTuple):
    """What :func:`load_mit_checkpoint` did; every list holds checkpoint (official) names unless noted."""

    loaded: list[str]  #: official keys copied into the backbone
    missing: list[str]  #: timm keys of the backbone that the checkpoint did not fill
    unexpected: list[str]  #: official keys with no backbone tensor (e.g. the ImageNet classifier ``head.*``)
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]]  #: (key, checkpoint shape, backbone shape)

    def __str__(self) -> str:
        return (
            f"MiT checkpoint: {len(self.loaded)} tensors loaded, {len(self.missing)} missing, "
            f"{len(self.unexpected)} unexpected, {len(self.mismatched)} shape-mismatched"
        )


def _read_state_dict(path_or_state_dict: str | os.PathLike | dict[str, Any]) -> dict[str, Tensor]:
    if isinstance(path_or_state_dict, (str, os.PathLike)):
        path = os.fspath(path_or_state_dict)
        if not os.path.isfile(path):
            raise FileNotFoundError(
                f"MiT checkpoint not found: {path!r} (expected an official mit_b*.pth file)"
            )
        state = torch.load(path, map_location="cpu", weights_only=True)
    elif isinstance(path_or_state_dict, dict):
        state = path_or_state_dict
    else:
        raise TypeError(
            f"path_or_state_dict must be a path or a dict of tensors, got {type(path_or_state_dict)}"
        )
    # Released files are a bare state dict; re-saved ones often wrap it.
    for wrapper in ("state_dict", "model"):
        if wrapper in state and isinstance(state[wrapper], dict):
            state = state[wrapper]
    bad = [k for k, v in state.items() if not isinstance(v, Tensor)]
    if bad:
        raise TypeError(
            f"the MiT checkpoint must map names to tensors; these entries are not tensors: {bad[:5]}"
        )
    return state


def _find_mit(model_or_backbone: nn.Module) -> PyramidVisionTransformerV2:
    if isinstance(model_or_backbone, PyramidVisionTransformerV2):
        return model_or_backbone
    camera = getattr(model_or_backbone, "camera", None)
    if isinstance(camera, PyramidVisionTransformerV2):
        return camera
    raise TypeError(
        f"expected a timm PyramidVisionTransformerV2 or a model with one as .camera (an LFX), "
        f"got {type(model_or_backbone).__name__}"
    )


def load_mit_checkpoint(
    model_or_backbone: nn.Module,
    path_or_state_dict: str | os.PathLike | dict[str, Any],
    strict: bool = False,
) -> MiTLoadReport:
    """Load an official SegFormer ``mit_b*.pth`` (official key names, §1.3) into a timm MiT.

    Tensors whose shape differs from the backbone's are not copied (and reported); with ``strict=True``
    any missing, unexpected or mismatched key raises before a single tensor is copied.

    Args:
        model_or_backbone: a backbone from :func:`build_mit`, or an ``LFX`` (its ``.camera`` is loaded).
        path_or_state_dict: path of the ``.pth`` file, or the state dict itself (possibly wrapped in
            ``{"state_dict": ...}`` or ``{"model": ...}``).
        strict: fail on any missing, unexpected or mismatched key.

    Returns:
        A :class:`MiTLoadReport`.

    Raises:
        FileNotFoundError: the path does not exist.
        TypeError: not a MiT/LFX, or the file does not hold a dict of tensors.
        FoPASMError: ``strict=True`` and the checkpoint does not match exactly.

    Example:
        >>> mit = build_mit("b0")
        >>> official = {"patch_embed1.proj.weight": torch.zeros(32, 3, 7, 7), "head.bias": torch.zeros(9)}
        >>> report = load_mit_checkpoint(mit, official)
        >>> report.loaded, report.unexpected, len(report.missing)
        (['patch_embed1.proj.weight'], ['head.bias'], 175)
    """
    mit = _find_mit(model_or_backbone)
    state = _read_state_dict(path_or_state_dict)
    own = mit.state_dict()
    to_copy: dict[str, Tensor] = {}
    loaded, unexpected, mismatched = [], [], []
    for key, value in state.items():
        target = official_to_timm_key(key)
        if target is None or target not in own:
            unexpected.append(key)
        elif tuple(value.shape) != tuple(own[target].shape):
            mismatched.append((key, tuple(value.shape), tuple(own[target].shape)))
        else:
            to_copy[target] = value
            loaded.append(key)
    missing = [k for k in own if k not in to_copy]
    report = MiTLoadReport(loaded, missing, unexpected, mismatched)
    if strict and (missing or unexpected or mismatched):
        raise FoPASMError(
            f"{report} (strict=True); missing e.g. {missing[:3]}, unexpected e.g. {unexpected[:3]}, "
            f"mismatched e.g. {mismatched[:2]}; pass strict=False to load what matches"
        )
    with torch.no_grad():
        for target, value in to_copy.items():
            own[target].copy_(value)
    return report
