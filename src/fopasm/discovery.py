"""Find the four stages of a backbone: names, channels, strides, layout and downsampling layers.

One probe forward on a non-square dummy image hooks every submodule. Each tensor output is read as
``NCHW`` ``(b, c, h, w)``, ``NHWC`` ``(b, h, w, c)`` or tokens ``NLC`` ``(b, h*w, c)`` from where the
dummy's height and width show up, which also gives its stride. Outputs are grouped by parent module;
the shallowest parent whose children reach strides 4, 8, 16 and 32 holds the stages, and the last
child at each stride is the stage (a naive "shallowest module per stride" rule picks stems and
downsamplers on torchvision ConvNeXt and Swin). Modules that hand back their input (``Identity``,
in-place activations) are skipped.

For ``aux_path="downsample"`` (LFX, Sec. III-D: "the auxiliary branch features are processed by the
corresponding downsampling layer") each stage also gets the chain of modules that maps the previous
stage's output (the image for stage 0) to the stage's first feature map: the stem or patch embedding,
a ``downsample`` child (timm ConvNeXt, PVTv2, Swin) or the sibling in between (torchvision
``features.0/2/4/6``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ._errors import FoPASMError

__all__ = ["LAYOUTS", "StageInfo", "find_stages"]

LAYOUTS = ("NCHW", "NHWC", "NLC")
STRIDES = (4, 8, 16, 32)
_PROBE_SIZE = (192, 128)  # non-square and divisible by 32, so the layout and every stride are unambiguous


@dataclass(frozen=True)
class StageInfo:
    """One backbone stage as discovery sees it.

    Attributes:
        name: the module's name in ``backbone.named_modules()``.
        channels: ``c`` of its output.
        stride: its output stride (4, 8, 16, 32 for a four-stage backbone).
        layout: ``"NCHW"``, ``"NHWC"`` or ``"NLC"`` (tokens ``(b, h*w, c)``).
        downsample: modules mapping the previous stage's output (the image for stage 0) to this stage's
            first feature map, applied in order; ``None`` when the backbone has no separable one.
        downsample_layout: the layout of the last ``downsample`` module's output.
    """

    name: str
    channels: int
    stride: int
    layout: str
    downsample: tuple[str, ...] | None = None
    downsample_layout: str | None = None


@dataclass
class _Record:
    name: str
    inp: Tensor | None
    out: Tensor
    layout: str | None
    stride: int | None
    channels: int | None
    order: int


def _spatial_ok(n: int, size: int, stride: int) -> bool:
    return n in (size // stride, math.ceil(size / stride))


def read_layout(shape: Sequence[int], size: tuple[int, int], prefer: str | None = None) -> tuple[str, int, int] | None:
    """The ``(layout, stride, channels)`` of an output ``shape`` for an input of ``size`` = (h, w), or None."""
    h, w = size
    found = []
    for s in (2, 4, 8, 16, 32, 64):
        if len(shape) == 4:
            if _spatial_ok(shape[2], h, s) and _spatial_ok(shape[3], w, s):
                found.append(("NCHW", s, shape[1]))
            if _spatial_ok(shape[1], h, s) and _spatial_ok(shape[2], w, s):
                found.append(("NHWC", s, shape[3]))
        elif len(shape) == 3 and shape[1] > 1 and any(
                shape[1] == a * b for a in {h // s, math.ceil(h / s)} for b in {w // s, math.ceil(w / s)}):
            found.append(("NLC", s, shape[2]))
    if not found:
        return None
    for cand in found:  # an ambiguous shape (c == h == w) follows the backbone's declared format
        if cand[0] == prefer:
            return cand
    return found[0]


def _configured_size(backbone: nn.Module) -> tuple[int, int] | None:
    """The fixed input size of backbones that accept only one (timm Swin, ViT-like patch embeddings)."""
    img_size = getattr(getattr(backbone, "patch_embed", None), "img_size", None)
    if img_size is None:
        cfg = getattr(backbone, "pretrained_cfg", None) or {}
        img_size = cfg.get("input_size", (None,))[1:] or None
    if isinstance(img_size, int):
        return (img_size, img_size)
    return tuple(int(v) for v in img_size) if img_size else None


def _in_chans(backbone: nn.Module) -> int:
    for m in backbone.modules():
        if isinstance(m, nn.Conv2d):
            return m.in_channels
    return 3


def _probe(backbone: nn.Module, size: tuple[int, int], prefer: str | None) -> tuple[Tensor, dict[str, _Record]]:
    records: dict[str, _Record] = {}
    counter = iter(range(1 << 30))

    def hook(name: str):
        def fn(module: nn.Module, args: tuple, output: object) -> None:
            if isinstance(output, Tensor) and output.dim() in (3, 4):
                inp = args[0] if args and isinstance(args[0], Tensor) else None
                read = read_layout(tuple(output.shape), size, prefer)
                layout, stride, channels = read if read else (None, None, None)
                records[name] = _Record(name, inp, output, layout, stride, channels, next(counter))
        return fn

    image = torch.zeros(1, _in_chans(backbone), *size)
    param = next(iter(backbone.parameters()), None)
    if param is not None:
        image = image.to(device=param.device, dtype=param.dtype)
    handles = [m.register_forward_hook(hook(n)) for n, m in backbone.named_modules() if n]
    was_training = backbone.training
    try:
        backbone.eval()  # BatchNorm running statistics must not move
        with torch.no_grad():
            backbone(image)
    finally:
        for h in handles:
            h.remove()
        backbone.train(was_training)
    return image, records


def _run_probe(backbone: nn.Module, input_size: tuple[int, int] | None) -> tuple[tuple[int, int], Tensor, dict]:
    prefer = str(getattr(backbone, "output_fmt", "")).replace("Format.", "") or None
    sizes = [input_size] if input_size is not None else [_PROBE_SIZE, _configured_size(backbone)]
    errors = []
    for size in sizes:
        if size is None:
            continue
        try:
            image, records = _probe(backbone, size, prefer)
            return size, image, records
        except Exception as e:  # noqa: BLE001 - a backbone may reject a size in many ways; try the next
            errors.append(f"{size}: {type(e).__name__}: {e}")
    raise FoPASMError(
        "the probe forward of the backbone failed for every input size tried ("
        + "; ".join(errors) + "); pass input_size=(h, w) with a size the backbone accepts"
    )


def _parent(name: str) -> str:
    return name.rpartition(".")[0]


def _is_passthrough(r: _Record) -> bool:
    return r.inp is not None and r.out is r.inp


def _candidates(records: dict[str, _Record]) -> dict[str, dict[int, _Record]]:
    """Per parent module: stride -> last child (in execution order) producing a feature map at it."""
    groups: dict[str, dict[int, _Record]] = {}
    for r in sorted(records.values(), key=lambda r: r.order):
        if r.layout is None or _is_passthrough(r):
            continue
        groups.setdefault(_parent(r.name), {})[r.stride] = r
    return groups


def _describe(groups: dict[str, dict[int, _Record]]) -> str:
    lines = []
    for parent, by_stride in groups.items():
        if len(by_stride) < 2:
            continue
        items = ", ".join(f"stride {s}: {r.name} ({r.channels} ch, {r.layout})" for s, r in sorted(by_stride.items()))
        lines.append(f"  {parent or '<root>'}: {items}")
    return "\n".join(lines[:20]) or "  (no module produced a feature map)"


def _downsample_chain(stage: _Record, prev: Tensor, records: dict[str, _Record]) -> tuple[tuple[str, ...], str] | None:
    """The modules that map ``prev`` (the previous stage's output or the image) to ``stage``'s first map."""
    chain: list[_Record] = []
    if stage.inp is None:
        return None
    target = stage.inp
    while target is not prev:  # walk back from the stage's input to prev through at most 3 modules
        producers = [r for r in records.values() if r.out is target and r.inp is not None
                     and not stage.name.startswith(r.name + ".") and not r.name.startswith(stage.name + ".")]
        # an in-place module (its output is its input) would be silently skipped: not separable
        if not producers or len(chain) == 3 or any(_is_passthrough(r) for r in producers):
            return None
        step = min(producers, key=lambda r: r.name.count("."))
        chain.insert(0, step)
        target = step.inp
    inner = records.get(f"{stage.name}.downsample")
    if inner is not None and not _is_passthrough(inner):
        chain.append(inner)
    if not chain or chain[-1].layout is None:
        return None
    last = chain[-1]
    if (last.channels, last.stride) != (stage.channels, stage.stride):
        return None
    return tuple(r.name for r in chain), last.layout


def find_stages(
    backbone: nn.Module,
    stages: Sequence[str] | str = "auto",
    *,
    layout: str | Sequence[str] | None = None,
    input_size: tuple[int, int] | None = None,
) -> list[StageInfo]:
    """Find (or check) the four stages of ``backbone`` with one probe forward on a dummy image.

    The backbone is run once in eval mode under ``no_grad`` and left as it was (mode included).

    Args:
        backbone: any ``nn.Module`` taking ``(b, 3, h, w)`` images.
        stages: ``"auto"``, or four module names (``backbone.named_modules()`` names) in order.
        layout: override the detected layout, one for all stages or four (``"NCHW"``, ``"NHWC"``, ``"NLC"``).
        input_size: ``(h, w)`` of the probe image; default 192x128, then the backbone's configured size.

    Returns:
        Four :class:`StageInfo`, shallow to deep.

    Raises:
        FoPASMError: no four stages found (the message lists the candidates seen and how to pass
            ``stages=``), an unknown stage name, or a stage whose output is not a feature map.

    Example:
        >>> import torchvision
        >>> [(s.name, s.channels, s.stride) for s in find_stages(torchvision.models.resnet18())]
        [('layer1', 64, 4), ('layer2', 128, 8), ('layer3', 256, 16), ('layer4', 512, 32)]
    """
    if layout is not None:
        layouts = [layout] * 4 if isinstance(layout, str) else list(layout)
        if len(layouts) != 4 or any(v not in LAYOUTS for v in layouts):
            raise FoPASMError(f"layout must be one of {LAYOUTS} or four of them, got layout={layout!r}")
    names = dict(backbone.named_modules())
    if not isinstance(stages, str):
        stages = list(stages)
        if len(stages) != 4 or not all(isinstance(s, str) for s in stages):
            raise FoPASMError(f"stages must be 'auto' or four module names, got stages={stages!r}")
        unknown = [s for s in stages if s not in names or not s]
        if unknown:
            close = [n for n in names if n and n.count(".") <= 1][:30]
            raise FoPASMError(f"stages {unknown} are not modules of the backbone; some of its modules: {close}")
    elif stages != "auto":
        raise FoPASMError(f"stages must be 'auto' or four module names, got stages={stages!r}")

    size, image, records = _run_probe(backbone, input_size)
    groups = _candidates(records)
    if stages == "auto":
        found = [(p, g) for p, g in groups.items() if all(s in g for s in STRIDES)]
        if not found:
            raise FoPASMError(
                f"could not find four stages at strides {STRIDES} (probe input {size[0]}x{size[1]}). "
                f"Candidates by parent module:\n{_describe(groups)}\n"
                "Pass them yourself, e.g. fopasm.wrap(backbone, num_views=5, "
                "stages=['layer1', 'layer2', 'layer3', 'layer4'], layout='NCHW') with names from "
                "backbone.named_modules(); fopasm.discovery.find_stages(backbone, stages=[...]) checks them."
            )
        _, by_stride = min(found, key=lambda pg: (pg[0].count(".") if pg[0] else -1, min(
            r.order for r in pg[1].values())))
        picked = [by_stride[s] for s in STRIDES]
    else:
        picked = []
        for s in stages:
            r = records.get(s)
            if r is None:
                raise FoPASMError(f"stage {s!r} did not return a tensor in the probe forward (input {size})")
            if r.layout is None and layout is None:
                raise FoPASMError(
                    f"stage {s!r} returned shape {tuple(r.out.shape)} for a {size[0]}x{size[1]} input, which reads "
                    "as no feature map layout; pass layout= ('NCHW', 'NHWC' or 'NLC') if it is one")
            picked.append(r)

    infos = []
    prev = image
    for k, r in enumerate(picked):
        lay = layouts[k] if layout is not None else r.layout
        if lay != r.layout:  # the user's layout: re-read channels and stride under it
            shape = tuple(r.out.shape)
            ch = shape[1] if lay == "NCHW" else shape[-1]
            hw = shape[2] if lay == "NCHW" else shape[1]
            stride = round(size[0] / hw) if lay != "NLC" else round(math.sqrt(size[0] * size[1] / shape[1]))
        else:
            ch, stride = r.channels, r.stride
        chain = _downsample_chain(r, prev, records)
        infos.append(StageInfo(r.name, int(ch), int(stride), lay, chain[0] if chain else None,
                               chain[1] if chain else None))
        prev = r.out
    strides = [i.stride for i in infos]
    if any(b <= a for a, b in itertools.pairwise(strides)):
        raise FoPASMError(f"stages {[i.name for i in infos]} have strides {strides}; they must increase")
    return infos
