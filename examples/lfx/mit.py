"""MiT-B0..B5, the camera branch of SegFormer/CMNeXt/LFX, as timm's PVTv2, and the official checkpoint loader.

architecture.md Part B §1. timm's ``PyramidVisionTransformerV2`` built with ``mlp_ratios=(4, 4, 4, 4)`` is
MiT exactly (same layers, same parameter count: 24,196,288 for B2), so the camera branch is a maintained
library model rather than a copy. The official SegFormer ``mit_b*.pth`` files name their tensors after the
original modules (§1.3); :func:`load_mit_checkpoint` maps those names onto timm's:

    patch_embed1.*            -> patch_embed.*
    patch_embed{s}.*, s > 1   -> stages.{s-1}.downsample.*
    block{s}.{j}.*            -> stages.{s-1}.blocks.{j}.*   (mlp.dwconv.dwconv -> mlp.dwconv)
    norm{s}.*                 -> stages.{s-1}.norm.*

It also reads MiT weights in transformers' names (:func:`hf_to_timm_state`): the hub's ``nvidia/mit-b*``
files and ``save_pretrained`` folders (4.x names, ``[segformer.]encoder.block.k.j.*``, key and value as two
linears that timm keeps as one ``kv``: concatenated, key first) and a 5.x ``state_dict()``
(``[segformer.]stages.k.*``). transformers runs every SegFormer LayerNorm with eps 1e-5; MiT (and this
camera branch) uses 1e-6 in the blocks' and stages' norms, so features differ slightly (~1e-4 relative).
"""

from __future__ import annotations

import json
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
    "hf_to_timm_state",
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


# transformers' block-local names -> timm's (4.x first, then 5.x)
_HF_BLOCK = {
    "layer_norm_1": "norm1", "attention.self.query": "attn.q", "attention.self.sr": "attn.sr",
    "attention.self.layer_norm": "attn.norm", "attention.output.dense": "attn.proj", "layer_norm_2": "norm2",
    "mlp.dense1": "mlp.fc1", "mlp.dwconv.dwconv": "mlp.dwconv", "mlp.dense2": "mlp.fc2",
    "layernorm_before": "norm1", "attention.q_proj": "attn.q", "attention.sequence_reduction.sequence_reduction":
    "attn.sr", "attention.sequence_reduction.layer_norm": "attn.norm", "attention.o_proj": "attn.proj",
    "layernorm_after": "norm2", "mlp.fc1": "mlp.fc1", "mlp.fc2": "mlp.fc2",
}
_HF_KV = {"attention.self.key": 0, "attention.self.value": 1, "attention.k_proj": 0, "attention.v_proj": 1}
_HF4 = re.compile(r"^(?:segformer\.)?encoder\.(?:(patch_embeddings)\.(\d)|(block)\.(\d)\.(\d+)|(layer_norm)\.(\d))\.(.+)$")
_HF5 = re.compile(r"^(?:segformer\.)?stages\.(\d)\.(?:(patch_embeddings)|(blocks)\.(\d+)|(layer_norm))\.(.+)$")


def _hf_target(key: str) -> tuple[str, int | None] | None:
    """timm's name for a transformers MiT key, and 0/1 for the key/value half of ``kv``; None if not MiT's."""
    if m := _HF4.match(key):
        embed, block, norm = (m[1], m[2]), (m[3], m[4], m[5]), (m[6], m[7])
        stage, rest = int(embed[1] or block[1] or norm[1]), m[8]
        kind = "embed" if embed[0] else "block" if block[0] else "norm"
        index = block[2]
    elif m := _HF5.match(key):
        stage, rest = int(m[1]), m[6]
        kind = "embed" if m[2] else "block" if m[3] else "norm"
        index = m[4]
    else:
        return None
    if kind == "embed":
        rest = rest.replace("layer_norm.", "norm.")
        return (f"patch_embed.{rest}" if stage == 0 else f"stages.{stage}.downsample.{rest}"), None
    if kind == "norm":
        return f"stages.{stage}.norm.{rest}", None
    local, _, leaf = rest.rpartition(".")
    prefix = f"stages.{stage}.blocks.{index}."
    if local in _HF_KV:
        return f"{prefix}attn.kv.{leaf}", _HF_KV[local]
    return (f"{prefix}{_HF_BLOCK[local]}.{leaf}", None) if local in _HF_BLOCK else None


def _is_hf(state: dict[str, Tensor]) -> bool:
    return any(_HF4.match(k) or _HF5.match(k) for k in state)


def hf_to_timm_state(state: dict[str, Tensor]) -> tuple[dict[str, Tensor], dict[str, list[str]], list[str]]:
    """A transformers MiT state dict (4.x or 5.x names, with or without ``segformer.``) in timm's names.

    Returns:
        ``(timm state, timm key -> the checkpoint keys it came from, checkpoint keys with no MiT tensor)``;
        a key or value linear without its partner is among the latter.

    Example:
        >>> import torch
        >>> sd = {"encoder.block.0.0.attention.self.key.bias": torch.zeros(2),
        ...       "encoder.block.0.0.attention.self.value.bias": torch.ones(2), "classifier.bias": torch.zeros(3)}
        >>> out, sources, unexpected = hf_to_timm_state(sd)
        >>> out["stages.0.blocks.0.attn.kv.bias"].tolist(), unexpected
        ([0.0, 0.0, 1.0, 1.0], ['classifier.bias'])
    """
    out: dict[str, Tensor] = {}
    sources: dict[str, list[str]] = {}
    halves: dict[str, dict[int, tuple[str, Tensor]]] = {}
    unexpected = []
    for key, value in state.items():
        target = _hf_target(key)
        if target is None:
            unexpected.append(key)
        elif target[1] is None:
            out[target[0]], sources[target[0]] = value, [key]
        else:
            halves.setdefault(target[0], {})[target[1]] = (key, value)
    for target, parts in halves.items():
        if set(parts) != {0, 1}:
            unexpected.extend(k for k, _ in parts.values())
            continue
        out[target] = torch.cat([parts[0][1], parts[1][1]], dim=0)
        sources[target] = [parts[0][0], parts[1][0]]
    return out, sources, unexpected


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
        if os.path.isdir(path):
            return _read_folder(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(
                f"MiT checkpoint not found: {path!r} (expected an official mit_b*.pth file, a transformers "
                "model.safetensors / pytorch_model.bin, or a save_pretrained folder)"
            )
        state = _read_file(path)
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


def _read_file(path: str) -> dict[str, Tensor]:
    if path.endswith(".safetensors"):
        from safetensors.torch import load_file

        return load_file(path)
    return torch.load(path, map_location="cpu", weights_only=True)


def _read_folder(path: str) -> dict[str, Tensor]:
    """A ``save_pretrained`` folder: one file or shards listed in the ``*.index.json``."""
    for name in ("model.safetensors", "pytorch_model.bin"):
        if os.path.isfile(os.path.join(path, name)):
            return _read_file(os.path.join(path, name))
        index = os.path.join(path, name + ".index.json")
        if os.path.isfile(index):
            with open(index) as f:
                shards = sorted(set(json.load(f)["weight_map"].values()))
            state: dict[str, Tensor] = {}
            for shard in shards:
                state.update(_read_file(os.path.join(path, shard)))
            return state
    raise FileNotFoundError(
        f"no MiT weights in folder {path!r}: expected model.safetensors, pytorch_model.bin or their "
        f".index.json (a transformers save_pretrained folder), found {sorted(os.listdir(path))[:10]}"
    )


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
    """Load MiT weights (official ``mit_b*.pth`` names, §1.3, or transformers' names) into a timm MiT.

    The format is told from the keys: official (``block1.0.*``), transformers 4.x (``[segformer.]encoder.*``,
    as in the hub's ``nvidia/mit-b*`` and ``save_pretrained`` files) or 5.x (``[segformer.]stages.*``).

    Tensors whose shape differs from the backbone's are not copied (and reported); with ``strict=True``
    any missing, unexpected or mismatched key raises before a single tensor is copied.

    Args:
        model_or_backbone: a backbone from :func:`build_mit`, or an ``LFX`` (its ``.camera`` is loaded).
        path_or_state_dict: path of a ``.pth`` / ``.bin`` / ``.safetensors`` file, a ``save_pretrained``
            folder (sharded or not), or the state dict itself (possibly wrapped in ``{"state_dict": ...}`` or
            ``{"model": ...}``).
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
    if _is_hf(state):  # transformers' names (hub nvidia/mit-b*, save_pretrained, 5.x state_dict)
        converted, sources, unexpected = hf_to_timm_state(state)
    else:  # the official SegFormer names
        converted, sources, unexpected = {}, {}, []
        for key, value in state.items():
            target = official_to_timm_key(key)
            if target is None:
                unexpected.append(key)
            else:
                converted[target], sources[target] = value, [key]
    to_copy: dict[str, Tensor] = {}
    loaded, mismatched = [], []
    for target, value in converted.items():
        keys = sources[target]
        if target not in own:
            unexpected.extend(keys)
        elif tuple(value.shape) != tuple(own[target].shape):
            mismatched.append((" + ".join(keys), tuple(value.shape), tuple(own[target].shape)))
        else:
            to_copy[target] = value
            loaded.extend(keys)
    missing = [k for k in own if k not in to_copy]
    report = MiTLoadReport(loaded, missing, unexpected, mismatched)
    if strict and (missing or unexpected or mismatched):
        where = f"{os.fspath(path_or_state_dict)!r}: " if isinstance(path_or_state_dict, (str, os.PathLike)) else ""
        raise FoPASMError(
            f"{where}{report} (strict=True); missing e.g. {missing[:3]}, unexpected e.g. {unexpected[:3]}, "
            f"mismatched e.g. {mismatched[:2]}; pass strict=False to load what matches"
        )
    with torch.no_grad():
        for target, value in to_copy.items():
            own[target].copy_(value)
    return report
