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
import re
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ._errors import FoPASMError
from ._layouts import first_tensor, to_nchw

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
        downsample_input_layout: the layout the first ``downsample`` module reads (usually the previous
            stage's; ``NCHW`` where the backbone reshapes tokens between modules, as transformers 4.x SegFormer).
    """

    name: str
    channels: int
    stride: int
    layout: str
    downsample: tuple[str, ...] | None = None
    downsample_layout: str | None = None
    downsample_input_layout: str | None = None


@dataclass
class _Record:
    name: str
    inp: Tensor | None
    out: Tensor
    layout: str | None
    stride: int | None
    channels: int | None
    order: int
    params: int = 0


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
            out = first_tensor(output)  # a bare map, or the first item of a tuple / ModelOutput
            if out is not None and out.dim() in (3, 4):
                inp = args[0] if args and isinstance(args[0], Tensor) else None
                read = read_layout(tuple(out.shape), size, prefer)
                layout, stride, channels = read if read else (None, None, None)
                params = sum(p.numel() for p in module.parameters())
                records[name] = _Record(name, inp, out, layout, stride, channels, next(counter), params)
        return fn

    # random, not zeros: with zeros many maps are constant, and maps are matched by value across reshapes
    image = torch.rand(1, _in_chans(backbone), *size, generator=torch.Generator().manual_seed(0))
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


_INDEX = re.compile(r"\.\d+(?=\.|$)")
# direct children of a stage that downsample its input: timm (ConvNeXt, PVTv2, Swin, MetaFormer),
# transformers ConvNeXt (``downsampling_layer``) and SegFormer 5.x (``patch_embeddings``)
_INNER_DOWNSAMPLE = ("downsample", "downsampling_layer", "patch_embeddings")


def _candidates(records: dict[str, _Record], key=_parent) -> dict[str, dict[int, _Record]]:
    """Per ``key`` (the parent module): stride -> last member (in execution order) producing a map at it."""
    groups: dict[str, dict[int, _Record]] = {}
    for r in sorted(records.values(), key=lambda r: r.order):
        if r.layout is None or _is_passthrough(r):
            continue
        groups.setdefault(key(r.name), {})[r.stride] = r
    return groups


def _pattern(name: str) -> str:
    """``encoder.layers.2.blocks.1`` -> ``encoder.layers.#.blocks.#``: stages spread over several parents."""
    return _INDEX.sub(".#", name)


def _as_nchw(t: Tensor, size: tuple[int, int]) -> Tensor | None:
    read = read_layout(tuple(t.shape), size)
    return to_nchw(t, read[0], size, read[1]) if read else None


def _same_map(a: Tensor, b: Tensor, size: tuple[int, int]) -> bool:
    """``a`` is ``b``, or the same map in another layout (a backbone that reshapes between modules)."""
    if a is b:
        return True
    if a.numel() != b.numel() or a.dim() not in (3, 4) or b.dim() not in (3, 4):
        return False
    na, nb = _as_nchw(a, size), _as_nchw(b, size)
    return na is not None and nb is not None and na.shape == nb.shape and torch.equal(na, nb)


def _feeds(r: _Record, records: dict[str, _Record], size: tuple[int, int]) -> bool:
    """Whether a later module reads ``r``'s output: a stage must feed the next (a backbone's output norms do not)."""
    later = [q for q in records.values() if q.order > r.order and q.inp is not None]
    return any(q.inp is r.out for q in later) or any(_same_map(q.inp, r.out, size) for q in later)


def _pick(found: list[tuple[str, dict[int, _Record]]], depth) -> dict[int, _Record]:
    """The shallowest group; at equal depth the one whose stages run last at every stride, interleaved with
    the first (SegFormer 4.x: ``encoder.layer_norm.k`` after ``encoder.patch_embeddings.k``)."""
    found = sorted(found, key=lambda pg: (depth(pg[0]), min(r.order for r in pg[1].values())))
    best_key, best = found[0]
    for key, g in found[1:]:
        if depth(key) != depth(best_key):
            break
        if all(best[s].order < g[s].order for s in STRIDES) and all(
                g[a].order < best[b].order for a, b in itertools.pairwise(STRIDES)):
            best_key, best = key, g
    return best


def _describe(groups: dict[str, dict[int, _Record]]) -> str:
    lines = []
    for parent, by_stride in groups.items():
        if len(by_stride) < 2:
            continue
        items = ", ".join(f"stride {s}: {r.name} ({r.channels} ch, {r.layout})" for s, r in sorted(by_stride.items()))
        lines.append(f"  {parent or '<root>'}: {items}")
    return "\n".join(lines[:20]) or "  (no module produced a feature map)"


def _within(name: str, scope: str) -> bool:
    return name.startswith(scope + ".")


def _downsample_chain(stage: _Record, prev: Tensor, prev_name: str, prev_layout: str, records: dict[str, _Record],
                      size: tuple[int, int]) -> tuple[tuple[str, ...], str, str] | None:
    """The modules that map ``prev`` (the previous stage's output or the image) to a ``stage``-shaped map.

    Walks back from the stage's input to ``prev``, then keeps the modules up to the one that reaches the
    stage's stride and channels and the parameter-light ones (norms) right after it; heavier modules after it
    are the stage's body (the blocks before a stage end such as transformers' ``layers.k.blocks.-1``).
    Returns ``(names, output layout, input layout)``.
    """
    if stage.inp is None:
        return None
    steps: list[_Record] = []
    target = stage.inp
    for _ in range(64):
        if _same_map(target, prev, size):
            break
        producers = [r for r in records.values() if r.out is target and r.inp is not None
                     and not _within(stage.name, r.name) and not _within(r.name, stage.name)
                     and not _within(prev_name, r.name) and r.name != prev_name]
        # a pass-through inside a producer (an Identity norm of a stem) is part of it; any other
        # in-place module (its output is its input) would be silently skipped: not separable
        producers = [r for r in producers if not (_is_passthrough(r) and any(
            _within(r.name, q.name) and not _is_passthrough(q) for q in producers))]
        if not producers or any(_is_passthrough(r) for r in producers):
            return None
        step = min(producers, key=lambda r: r.name.count("."))
        steps.insert(0, step)
        target = step.inp
    else:
        return None
    for child in _INNER_DOWNSAMPLE:
        scope = f"{stage.name}.{child}"  # a module, or a ModuleList run item by item (transformers ConvNeXt)
        inner = [records[scope]] if scope in records else sorted(
            (r for n, r in records.items() if n.startswith(scope + ".") and n[len(scope) + 1:].isdigit()),
            key=lambda r: r.order)
        inner = [r for r in inner if not _is_passthrough(r)]
        if inner:
            steps.extend(inner)
            break
    reach = next((i for i, r in enumerate(steps) if r.layout is not None
                  and (r.channels, r.stride) == (stage.channels, stage.stride)), None)
    if reach is None:
        return None
    chain = steps[:reach + 1]
    for r in steps[reach + 1:]:
        if r.params > 2 * stage.channels or r.layout is None or (r.channels, r.stride) != (stage.channels,
                                                                                           stage.stride):
            break
        chain.append(r)
    if len(chain) > 3:
        return None
    first = chain[0].inp
    in_layout = prev_layout if first is prev else (read_layout(tuple(first.shape), size) or (prev_layout,))[0]
    return tuple(r.name for r in chain), chain[-1].layout, in_layout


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
        # stage ends spread over several parents (transformers Swin: encoder.layers.k.blocks.-1)
        spread = [(p, g) for p, g in _candidates(records, key=_pattern).items()
                  if all(s in g for s in STRIDES) and all(_feeds(g[s], records, size) for s in STRIDES[:-1])]
        if not found and not spread:
            raise FoPASMError(
                f"could not find four stages at strides {STRIDES} (probe input {size[0]}x{size[1]}). "
                f"Candidates by parent module:\n{_describe(groups)}\n"
                "Pass them yourself, e.g. fopasm.wrap(backbone, num_views=5, "
                "stages=['layer1', 'layer2', 'layer3', 'layer4'], layout='NCHW') with names from "
                "backbone.named_modules(); fopasm.discovery.find_stages(backbone, stages=[...]) checks them."
            )
        feeding = [(p, g) for p, g in found if all(_feeds(g[s], records, size) for s in STRIDES[:-1])]
        if feeding:
            by_stride = _pick(feeding, lambda p: p.count(".") if p else -1)
        else:
            by_stride = _pick(spread, lambda p: p.count(".")) if spread else _pick(
                found, lambda p: p.count(".") if p else -1)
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
    prev, prev_name, prev_layout = image, "", "NCHW"
    for k, r in enumerate(picked):
        lay = layouts[k] if layout is not None else r.layout
        if lay != r.layout:  # the user's layout: re-read channels and stride under it
            shape = tuple(r.out.shape)
            ch = shape[1] if lay == "NCHW" else shape[-1]
            hw = shape[2] if lay == "NCHW" else shape[1]
            stride = round(size[0] / hw) if lay != "NLC" else round(math.sqrt(size[0] * size[1] / shape[1]))
        else:
            ch, stride = r.channels, r.stride
        chain = _downsample_chain(r, prev, prev_name, prev_layout, records, size)
        infos.append(StageInfo(r.name, int(ch), int(stride), lay, *(chain or (None, None, None))))
        prev, prev_name, prev_layout = r.out, r.name, lay
    strides = [i.stride for i in infos]
    if any(b <= a for a, b in itertools.pairwise(strides)):
        raise FoPASMError(f"stages {[i.name for i in infos]} have strides {strides}; they must increase")
    return infos
