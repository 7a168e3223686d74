"""Synthetic light fields: layered scenes with true parallax and occlusion, written as UrbanLF or DUTLF-V2.

A scene is a stack of fronto-parallel layers, back to front: a textured background plane and 1-3
foreground objects (smooth random blobs, one shape family per object type). Each layer has one
disparity ``d`` (pixels per view step, the convention of ``fopasm.lightfield``): view ``(u, v)`` shows the
layer point seen at ``(y, x)`` in the center view at ``(y + d (u - u_c), x + d (v - v_c))``. Nearer layers
have larger ``d`` and occlude the ones behind; the background sits at a non-zero disparity so "pixels
that change between views" is no cue. Views are rendered by backward warping each layer's texture and
soft mask (bilinear ``grid_sample``) and compositing back to front, so disoccluded background is real
background texture.

``camouflage=True``: every layer samples the *same* texture field (defined in center-view coordinates),
so the center view is exactly that texture, independent of the objects: it carries no information
about them. Only the parallax between views (and the defocus across refocused slices) reveals them, as
in a random-dot stereogram. With ``camouflage=False`` each object type has its own colour and contrast.

Labels are for the center view: ``segmentation`` 0 = background, ``k`` = object type ``k``
(``num_classes = 1 + num_types``); ``mask`` = any object (saliency). The all-in-focus image of this
pinhole world is the center view itself; focal stacks come from ``fopasm.lightfield.refocus``.

CLI (run from ``examples/``)::

    python -m lfx.synthetic urbanlf out/urbanlf --train 8 --val 4 --size 96 96
    python -m lfx.synthetic dutlf out/dutlf --train 8 --test 4
"""

from __future__ import annotations

import argparse
import io
import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.io
import torch
import torch.nn.functional as F
from PIL import Image
from scipy.ndimage import gaussian_filter

from fopasm.lightfield import refocus

__all__ = [
    "Layer",
    "LightField",
    "Scene",
    "render",
    "render_light_field",
    "sample_scene",
    "scene_focal_stack",
    "write_dutlf",
    "write_urbanlf",
]

ANGULAR = (9, 9)  # both datasets are 9x9
#: Bumped whenever the renderer's output changes, so cached sets keyed by it are re-rendered.
RENDER_VERSION = 1


@dataclass
class Layer:
    """One fronto-parallel layer on a canvas padded by ``margin`` around the center view.

    ``texture``: (3, Hp, Wp) float32 in [0, 1]; ``alpha``: (Hp, Wp) float32 soft coverage;
    ``class_id``: 0 for the background, ``k >= 1`` for object type ``k``.
    """

    disparity: float
    texture: np.ndarray
    alpha: np.ndarray
    class_id: int


@dataclass
class Scene:
    """Layers back to front, the center-view size ``(H, W)`` and the canvas margin in pixels."""

    layers: list[Layer]
    size: tuple[int, int]
    margin: int
    num_classes: int


@dataclass
class LightField:
    """A rendered scene.

    ``views``: (U, V, 3, H, W) float32 in [0, 1]; ``segmentation``: (H, W) int64 in 0..num_classes-1;
    ``mask``: (H, W) bool; ``disparity``: (H, W) float32 of the center view; ``disparity_range``: the
    smallest and largest layer disparity.
    """

    views: torch.Tensor
    segmentation: torch.Tensor
    mask: torch.Tensor
    disparity: torch.Tensor
    disparity_range: tuple[float, float]
    num_classes: int


def _texture(
    rng: np.random.Generator, shape: tuple[int, int], colour: np.ndarray, contrast: float
) -> np.ndarray:
    """Band-pass noise at 1-4 px scales, enough high frequencies for a small CNN to match views."""
    lum = sum(
        w * _unit(gaussian_filter(rng.standard_normal(shape), s))
        for s, w in ((0.7, 0.6), (1.5, 0.6), (3.5, 0.5))
    )
    chroma = np.stack([_unit(gaussian_filter(rng.standard_normal(shape), 2.0)) for _ in range(3)])
    tex = colour[:, None, None] + contrast * (0.16 * lum[None] + 0.05 * chroma)
    return np.clip(tex, 0.0, 1.0).astype(np.float32)


def _unit(x: np.ndarray) -> np.ndarray:
    return (x - x.mean()) / (x.std() + 1e-8)


def _blob(rng: np.random.Generator, shape: tuple[int, int], center, area: float, kind: int) -> np.ndarray:
    """Soft mask of a smooth closed shape of about ``area`` pixels; ``kind`` picks the shape family.

    kind 1: a round blob; kind 2: an elongated blob (aspect 2-2.6); kind k >= 3: a star with k + 2 lobes.
    """
    yy, xx = np.mgrid[: shape[0], : shape[1]].astype(np.float64)
    dy, dx = yy - center[0], xx - center[1]
    rot = rng.uniform(0, 2 * np.pi)
    ry, rx = np.cos(rot) * dy - np.sin(rot) * dx, np.sin(rot) * dy + np.cos(rot) * dx
    aspect = rng.uniform(2.0, 2.6) if kind == 2 else 1.0
    ry, rx = ry * math.sqrt(aspect), rx / math.sqrt(aspect)
    dist, theta = np.hypot(ry, rx), np.arctan2(ry, rx)
    wobble = sum(rng.uniform(0, 0.12) * np.cos(k * theta + rng.uniform(0, 2 * np.pi)) for k in (2, 3))
    if kind >= 3:
        wobble = wobble + 0.3 * np.cos((kind + 2) * theta + rng.uniform(0, 2 * np.pi))
    r0 = math.sqrt(area / math.pi) / (1.0 + (0.045 if kind >= 3 else 0.0))
    return np.clip(r0 * (1.0 + wobble) - dist + 0.5, 0.0, 1.0).astype(np.float32)


def sample_scene(
    rng: np.random.Generator,
    size: tuple[int, int] = (96, 96),
    *,
    camouflage: bool = True,
    num_types: int = 2,
    num_objects: tuple[int, int] = (1, 3),
    area: tuple[float, float] = (0.12, 0.30),
    background_disparity: tuple[float, float] = (1.0, 1.5),
    disparity_gap: tuple[float, float] = (1.5, 2.5),
    background_sign: float | None = None,
    type_gaps: Sequence[tuple[float, float]] | None = None,
) -> Scene:
    """Draw a random layered scene.

    Args:
        rng: the random generator (the scene is a function of its state).
        size: ``(H, W)`` of the views.
        camouflage: one shared texture field for all layers (see the module docstring).
        num_types: object types, i.e. ``num_classes = 1 + num_types``.
        num_objects: inclusive range of the number of objects.
        area: range of the fraction of the image the objects cover together (before occlusion).
        background_disparity: range of ``|d|`` of the background; its sign is random.
        background_sign: +1 or -1 to fix the background's sign (the objects are always nearer).
        disparity_gap: range of how much nearer (larger ``d``) each object is than the background.
        type_gaps: per object type ``k`` (1-based, ``type_gaps[k - 1]``) its own range of the gap to the
            background, instead of ``disparity_gap``: the types then differ in depth as well as in shape,
            a difference only the light field shows. None: every type draws from ``disparity_gap``.

    Returns:
        A ``Scene``.
    """
    if num_types < 1 or num_objects[0] < 1 or num_objects[0] > num_objects[1]:
        raise ValueError(f"need num_types >= 1 and 1 <= min <= max objects, got {num_types=}, {num_objects=}")
    if type_gaps is not None and len(type_gaps) != num_types:
        raise ValueError(f"type_gaps needs one (low, high) range per object type ({num_types}), got {type_gaps!r}")
    h, w = size
    sign = float(rng.choice([-1.0, 1.0]))  # drawn even when fixed, so the other draws stay the same
    if background_sign is not None:
        if background_sign not in (-1, 1):
            raise ValueError(f"background_sign must be +1, -1 or None, got {background_sign!r}")
        sign = float(background_sign)
    d_bg = sign * float(rng.uniform(*background_disparity))
    n = int(rng.integers(num_objects[0], num_objects[1] + 1))
    gaps = rng.uniform(*disparity_gap, size=n)
    kinds = None
    if type_gaps is not None:  # each object's type first, then its gap from that type's range
        kinds = rng.integers(1, num_types + 1, size=n)
        gaps = np.array([rng.uniform(*type_gaps[k - 1]) for k in kinds])
    order = np.argsort(gaps, kind="stable")  # back to front
    d_obj = d_bg + gaps[order]
    if kinds is not None:
        kinds = kinds[order]
    reach = max(abs(d_bg), *np.abs(d_obj)) * max(ANGULAR[0] // 2, ANGULAR[1] // 2)
    margin = math.ceil(reach) + 2
    shape = (h + 2 * margin, w + 2 * margin)
    colour = rng.uniform(0.35, 0.65, size=3)
    shared = _texture(rng, shape, colour, contrast=1.0)
    layers = [Layer(d_bg, shared, np.ones(shape, np.float32), 0)]
    fractions = rng.dirichlet(np.full(n, 2.0)) * rng.uniform(*area)
    for i, (d, frac) in enumerate(zip(d_obj, fractions)):
        kind = int(rng.integers(1, num_types + 1)) if kinds is None else int(kinds[i])
        px = max(frac, 0.04) * h * w
        r = math.sqrt(px / math.pi)
        center = (margin + rng.uniform(0.8 * r, h - 0.8 * r), margin + rng.uniform(0.8 * r, w - 0.8 * r))
        alpha = _blob(rng, shape, center, px, kind)
        if camouflage:
            tex = shared
        else:  # a per-type colour shift and contrast, so the center view shows the object
            hue = np.roll(np.array([0.25, -0.15, -0.1]), kind - 1)
            tex = _texture(rng, shape, np.clip(colour + hue, 0.1, 0.9), contrast=0.5 + 0.4 * (kind % 2))
        layers.append(Layer(float(d), tex, alpha, kind))
    return Scene(layers, (h, w), margin, 1 + num_types)


def render(scene: Scene, angular: tuple[int, int] = ANGULAR) -> LightField:
    """Render all views of ``scene`` with parallax and occlusion, and its center-view labels."""
    h, w = scene.size
    m = scene.margin
    nu, nv = angular
    hp, wp = h + 2 * m, w + 2 * m
    du = torch.arange(nu, dtype=torch.float32) - (nu - 1) / 2
    dv = torch.arange(nv, dtype=torch.float32) - (nv - 1) / 2
    off_y, off_x = torch.meshgrid(du, dv, indexing="ij")
    ys = torch.arange(h, dtype=torch.float32)[:, None] + m
    xs = torch.arange(w, dtype=torch.float32)[None, :] + m
    views = torch.zeros(nu * nv, 3, h, w)
    for layer in scene.layers:
        # view pixel (y, x) sees the layer's center-view point (y - d du, x - d dv)
        py = ys[None] - layer.disparity * off_y.reshape(-1, 1, 1)
        px = xs[None] - layer.disparity * off_x.reshape(-1, 1, 1)
        py, px = torch.broadcast_tensors(py, px)
        grid = torch.stack([(2 * px + 1) / wp - 1, (2 * py + 1) / hp - 1], dim=-1)  # (UV, h, w, 2)
        rgba = torch.from_numpy(np.concatenate([layer.texture, layer.alpha[None]]))[None]
        out = F.grid_sample(rgba, grid.reshape(1, -1, w, 2), mode="bilinear", align_corners=False)
        out = out.reshape(4, nu * nv, h, w).transpose(0, 1)
        a = out[:, 3:]
        views = views * (1 - a) + out[:, :3] * a
    seg = torch.zeros(h, w, dtype=torch.int64)
    disp = torch.full((h, w), scene.layers[0].disparity)
    for layer in scene.layers[1:]:
        inside = torch.from_numpy(layer.alpha[m : m + h, m : m + w] >= 0.5)
        seg[inside] = layer.class_id
        disp[inside] = layer.disparity
    ds = [layer.disparity for layer in scene.layers]
    return LightField(
        views.clamp(0, 1).reshape(nu, nv, 3, h, w), seg, seg > 0, disp, (min(ds), max(ds)), scene.num_classes
    )


def render_light_field(seed: int | list[int], size: tuple[int, int] = (96, 96), **kwargs) -> LightField:
    """``render(sample_scene(np.random.default_rng(seed), size, **kwargs))``: one scene per seed."""
    return render(sample_scene(np.random.default_rng(seed), size, **kwargs))


def scene_focal_stack(lf: LightField, n: int = 12) -> torch.Tensor:
    """``n`` slices (n, 3, H, W) refocused evenly over the scene's disparity range: slice 0 focuses the
    smallest disparity (the background), slice n - 1 the largest (the nearest object)."""
    lo, hi = lf.disparity_range
    return refocus(lf.views, torch.linspace(lo, hi, n)).clamp(0, 1)


def _to_uint8(x: torch.Tensor) -> np.ndarray:
    """(3, H, W) float in [0, 1] -> (H, W, 3) uint8."""
    return (x.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)


def _savemat(path: Path, img: np.ndarray) -> None:
    """``scipy.io.savemat`` with a fixed header text (it holds the creation time), so files repeat."""
    buf = io.BytesIO()
    scipy.io.savemat(buf, {"img": img}, do_compression=True)
    data = bytearray(buf.getvalue())
    data[:116] = b"MATLAB 5.0 MAT-file, written by lfx.synthetic".ljust(116)
    path.write_bytes(bytes(data))


def _sample_rng(seed: int, split: str, k: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(split.encode()), k])


def write_urbanlf(
    root: str | Path,
    splits: dict[str, int] | None = None,
    size: tuple[int, int] = (96, 96),
    seed: int = 0,
    camouflage: bool = True,
    kind: str = "syn",
    **scene_kwargs,
) -> Path:
    """Write a synthetic set in the raw UrbanLF layout.

    ``<root>/<split>/Image<k>/<u>_<v>.png`` for u, v in 1..9 (``5_5.png`` the center) and the center
    label: ``5_5_label.npy`` (``kind="syn"``) or ``label.npy`` (``kind="real"``), uint8 ids
    ``1..num_classes`` (background = 1, object type k = k + 1; 0 would be unlabelled). ``k`` counts from 1.

    Args:
        root: output folder (created).
        splits: samples per split, default ``{"train": 8, "val": 4}``.
        size: ``(H, W)`` of the views.
        seed: same seed, same files.
        camouflage: see the module docstring.
        kind: ``"syn"`` or ``"real"``, which label file to write.
        **scene_kwargs: passed to ``sample_scene`` (e.g. ``num_types``).

    Returns:
        ``Path(root)``.
    """
    if kind not in ("syn", "real"):
        raise ValueError(f"kind must be 'syn' or 'real', got kind={kind!r}")
    root = Path(root)
    for split, count in (splits or {"train": 8, "val": 4}).items():
        for k in range(1, count + 1):
            lf = render(
                sample_scene(_sample_rng(seed, split, k), size, camouflage=camouflage, **scene_kwargs)
            )
            folder = root / split / f"Image{k}"
            folder.mkdir(parents=True, exist_ok=True)
            for u in range(ANGULAR[0]):
                for v in range(ANGULAR[1]):
                    Image.fromarray(_to_uint8(lf.views[u, v])).save(folder / f"{u + 1}_{v + 1}.png")
            name = "5_5_label.npy" if kind == "syn" else "label.npy"
            np.save(folder / name, (lf.segmentation + 1).numpy().astype(np.uint8))
    return root


def write_dutlf(
    root: str | Path,
    splits: dict[str, int] | None = None,
    size: tuple[int, int] = (96, 96),
    seed: int = 0,
    camouflage: bool = True,
    num_slices: int = 12,
    **scene_kwargs,
) -> Path:
    """Write a synthetic set in the DUTLF-V2 layout.

    ``<root>/Train|Test/<split>_images/<name>.jpg`` (all-in-focus = center view), ``<split>_masks/<name>.png``
    (0/255), ``<split>_focals/<name>.mat`` (key ``img``, H x W x 36 uint8, slice k in channels 3k..3k+2,
    refocused over the scene's disparity range), ``<split>_array/<name>.jpg`` (9x9 mosaic, view (u, v)
    the tile at row u, column v). Names are ``0001``, ``0002``, ...

    Args:
        root: output folder (created).
        splits: samples per split (``"train"``, ``"test"``), default ``{"train": 8, "test": 4}``.
        size: ``(H, W)`` of each view; multiples of 16 keep JPEG blocks inside the mosaic's tiles.
        seed: same seed, same files.
        camouflage: see the module docstring.
        num_slices: focal slices per sample (DUTLF-V2 has 12).
        **scene_kwargs: passed to ``sample_scene``.

    Returns:
        ``Path(root)``.
    """
    root = Path(root)
    h, w = size
    for split, count in (splits or {"train": 8, "test": 4}).items():
        if split not in ("train", "test"):
            raise ValueError(f"DUTLF-V2 splits are 'train' and 'test', got {split!r}")
        top = root / split.capitalize()
        dirs = {part: top / f"{split}_{part}" for part in ("images", "masks", "focals", "array")}
        for d in dirs.values():
            d.mkdir(parents=True, exist_ok=True)
        for k in range(1, count + 1):
            lf = render(
                sample_scene(_sample_rng(seed, split, k), size, camouflage=camouflage, **scene_kwargs)
            )
            name = f"{k:04d}"
            jpeg = {"quality": 95, "subsampling": 0}  # 4:4:4 keeps the fine texture parallax intact
            Image.fromarray(_to_uint8(lf.views[4, 4])).save(dirs["images"] / f"{name}.jpg", **jpeg)
            Image.fromarray(lf.mask.numpy().astype(np.uint8) * 255).save(dirs["masks"] / f"{name}.png")
            stack = scene_focal_stack(lf, num_slices)
            img = np.concatenate([_to_uint8(s) for s in stack], axis=2)  # (H, W, 3 n)
            _savemat(dirs["focals"] / f"{name}.mat", img)
            mosaic = lf.views.permute(0, 3, 1, 4, 2).reshape(ANGULAR[0] * h, ANGULAR[1] * w, 3)
            Image.fromarray((mosaic.numpy() * 255 + 0.5).astype(np.uint8)).save(
                dirs["array"] / f"{name}.jpg", **jpeg
            )
    return root


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m lfx.synthetic", description=__doc__.split("\n\n")[0])
    parser.add_argument("layout", choices=["urbanlf", "dutlf"])
    parser.add_argument("root")
    parser.add_argument("--train", type=int, default=8)
    parser.add_argument("--val", type=int, default=4, help="UrbanLF val samples")
    parser.add_argument("--test", type=int, default=4, help="DUTLF-V2 test samples")
    parser.add_argument("--size", type=int, nargs=2, default=(96, 96), metavar=("H", "W"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kind", choices=["syn", "real"], default="syn", help="UrbanLF label file")
    parser.add_argument("--num-types", type=int, default=2, help="object types (num_classes = 1 + this)")
    parser.add_argument("--no-camouflage", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    common = {"size": tuple(args.size), "seed": args.seed, "camouflage": not args.no_camouflage}
    common["num_types"] = args.num_types
    if args.layout == "urbanlf":
        write_urbanlf(args.root, {"train": args.train, "val": args.val}, kind=args.kind, **common)
    else:
        write_dutlf(args.root, {"train": args.train, "test": args.test}, **common)
    print(f"wrote a synthetic {args.layout} set to {args.root}")


if __name__ == "__main__":
    main()
