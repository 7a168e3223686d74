"""Light fields as tensors: view sets, shift-and-add refocusing and angular-correct flips.

LFX paper, Sec. III-A, "LF refocusing", Eq. (1)-(2): a focal slice is the average over the aperture of
the views sheared by ``alpha * (u - u_c, v - v_c)``.

Conventions (used by every function here and by the loaders in ``examples/lfx``):

* A light field is a tensor ``lf: (..., U, V, C, H, W)``. ``u`` is the row index of the view on the
  aperture (vertical position), ``v`` the column (horizontal position); both are 0-based here. The
  center view is ``(u_c, v_c) = ((U - 1) / 2, (V - 1) / 2)``, i.e. ``(4, 4)`` on a 9x9 grid (UrbanLF's
  file ``5_5.png``).
* Disparity ``d`` (pixels per view step): a scene point seen at ``(y, x)`` in the center view is seen at
  ``(y + d * (u - u_c), x + d * (v - v_c))`` in view ``(u, v)``. ``refocus`` at ``alpha = d`` brings that
  point into focus (all views agree on it).
* A list of views, as the models consume it, is ``views: (..., S, C, H, W)`` with ``coords`` the 0-based
  ``(u, v)`` of each slot, the center first.

Against the benchmarks:

* Orientation. UrbanLF's ``u_v.png`` is view ``(u - 1, v - 1)`` (u the row from the top, v the column
  from the left, ``5_5`` the center); DUTLF-V2's 9x9 mosaic (``*_array``) holds view ``(u, v)`` in the
  tile at row ``u``, column ``v``; the HCI 4D benchmark's ``input_CamNNN.png`` is view
  ``divmod(NNN, 9)``, row-major from the top-left camera (``Cam040`` the center). All three index the
  aperture as ``(row, column)`` the way this module does; the loaders in ``examples/lfx/data`` and the
  readers of ``examples/predict_lfx.py`` keep that order and flip nothing.
* Sign. HCI's published disparity counts nearer points positive: a point of HCI disparity ``d_HCI``
  moves left in the views to the right and up in the views below, so it has ``d = -d_HCI`` here and
  ``refocus`` brings it into focus at ``alpha = -d_HCI``. On the HCI 4D scenes, depth from
  photo-consistency with ``refocus`` recovers the ground truth at ``alpha = -d_HCI`` with a median error
  of 0.05 px, as reported in the project's issue 16; not rerun here (the scenes cannot be downloaded
  on this project's machines); ``tests/test_lfio.py`` checks the
  sign on a light field rendered with HCI's camera geometry. UrbanLF-Syn's disparity maps and DUTLF-V2's
  views were not checked for their sign. ``lfx.synthetic`` renders its scenes in this module's terms
  with nearer layers at larger ``d`` (HCI's sign mirrored; in those scenes only consistency matters).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from ._errors import FoPASMError

__all__ = [
    "VIEW_SETS",
    "flip_focal_stack",
    "flip_views",
    "focal_stack",
    "hflip",
    "mirror_index",
    "refocus",
    "scale_crop_flip",
    "vflip",
    "view_set",
]

#: Named view sets. Each is the center first, then its auxiliary views in row-major order (row u, then
#: column v), the order CMNeXt's UrbanLF loader uses. ``c = (U // 2, V // 2)``.
#:
#: * ``"center"``: the center alone.
#: * ``"2x2"``: the paper's 2x2 angular subset plus the center: the four diagonal neighbours
#:   ``(c-1, c-1), (c-1, c+1), (c+1, c-1), (c+1, c+1)``, i.e. the corners of the central 3x3 block.
#:   The paper does not say which four views it used (architecture.md Part A); this is our choice.
#: * ``"cross5"``: the 4-neighbours: up ``(c-1, c)``, left, right, down ``(c+1, c)``.
#: * ``"diag5"``: the four corner views of the whole aperture ``(0, 0), (0, V-1), (U-1, 0), (U-1, V-1)``,
#:   the widest 5-view baseline (it would repeat ``"2x2"`` if it used the diagonal neighbours).
#: * ``"3x3"``: the 8-neighbourhood.
#: * ``"lf8"``: CMNeXt's LF8, the center row without the center.
#: * ``"lf33"``: CMNeXt's LF33, a star: center row, center column and both diagonals (32 auxiliary views
#:   on 9x9).
#: * ``"lf80"``: CMNeXt's LF80, all the non-center views.
VIEW_SETS: tuple[str, ...] = ("center", "2x2", "cross5", "diag5", "3x3", "lf8", "lf33", "lf80")


def _check_angular(angular: Sequence[int]) -> tuple[int, int]:
    if (
        not isinstance(angular, Sequence)
        or len(angular) != 2
        or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in angular)
    ):
        raise FoPASMError(f"angular must be (U, V), two positive ints, got angular={angular!r}")
    return int(angular[0]), int(angular[1])


def _named_aux(name: str, nu: int, nv: int) -> list[tuple[int, int]]:
    """The auxiliary views of a named set, unordered (``view_set`` sorts them row-major)."""
    cu, cv = nu // 2, nv // 2
    grid = [(u, v) for u in range(nu) for v in range(nv)]
    if name == "center":
        return []
    if name == "2x2":
        return [(cu + du, cv + dv) for du in (-1, 1) for dv in (-1, 1)]
    if name == "cross5":
        return [(cu - 1, cv), (cu, cv - 1), (cu, cv + 1), (cu + 1, cv)]
    if name == "diag5":
        return [(0, 0), (0, nv - 1), (nu - 1, 0), (nu - 1, nv - 1)]
    if name == "3x3":
        return [(cu + du, cv + dv) for du in (-1, 0, 1) for dv in (-1, 0, 1)]
    if name == "lf8":
        return [(cu, v) for v in range(nv)]
    if name == "lf33":
        return [(u, v) for u, v in grid if u == cu or v == cv or abs(u - cu) == abs(v - cv)]
    return grid  # "lf80"


def view_set(spec: str | Sequence[Sequence[int]], angular: Sequence[int] = (9, 9)) -> list[tuple[int, int]]:
    """The 0-based ``(u, v)`` of a view set, center first.

    Args:
        spec: a name from ``VIEW_SETS`` (see there for each set and its order), or an explicit list of
            ``(u, v)``; an explicit list is checked and returned in the given order, its first entry being
            the view the models treat as the center.
        angular: ``(U, V)``, the angular size of the light field. Named sets need odd ``U`` and ``V``.

    Returns:
        A list of ``(u, v)`` tuples of ints.

    Raises:
        FoPASMError: an unknown name, a view outside the grid (or a named set that does not fit it, e.g.
            ``"cross5"`` on a 1x9 grid), a repeated view, an empty list or a malformed entry.

    Example:
        >>> view_set("cross5")
        [(4, 4), (3, 4), (4, 3), (4, 5), (5, 4)]
    """
    nu, nv = _check_angular(angular)
    if isinstance(spec, str):
        if spec not in VIEW_SETS:
            raise FoPASMError(
                f"unknown view set {spec!r}; valid names are {VIEW_SETS}, or pass a list of (u, v)"
            )
        if nu % 2 == 0 or nv % 2 == 0:
            raise FoPASMError(
                f"named view sets need an odd angular size so the center is a view, got angular={angular!r}; "
                "pass an explicit list of (u, v) instead"
            )
        center = (nu // 2, nv // 2)
        aux = sorted(set(_named_aux(spec, nu, nv)) - {center})
        coords = [center, *aux]
    else:
        if not isinstance(spec, Sequence) or len(spec) == 0:
            raise FoPASMError(f"views must be a view-set name or a non-empty list of (u, v), got {spec!r}")
        coords = []
        for item in spec:
            if (
                not isinstance(item, Sequence)
                or len(item) != 2
                or not all(isinstance(i, int) and not isinstance(i, bool) for i in item)
            ):
                raise FoPASMError(f"each view must be a (u, v) pair of ints, got {item!r} in {spec!r}")
            coords.append((int(item[0]), int(item[1])))
        seen = [c for i, c in enumerate(coords) if c in coords[:i]]
        if seen:
            raise FoPASMError(f"views must not repeat, got {seen[0]} twice in {coords}")
    bad = [(u, v) for u, v in coords if not (0 <= u < nu and 0 <= v < nv)]
    if bad:
        raise FoPASMError(
            f"view {bad[0]} is outside the angular grid {nu}x{nv} (0-based u in 0..{nu - 1}, v in 0..{nv - 1}); "
            f"view set {spec!r}"
        )
    return coords


def _check_lf(lf: Tensor, name: str = "lf") -> None:
    if not isinstance(lf, Tensor) or lf.dim() < 5:
        shape = tuple(lf.shape) if isinstance(lf, Tensor) else type(lf).__name__
        raise FoPASMError(f"{name} must be a light field (..., U, V, C, H, W), got {shape}")
    if not lf.is_floating_point():
        raise TypeError(f"{name} must be floating point, got {lf.dtype}; convert with lf.float() / 255")


def refocus(lf: Tensor, alphas: Tensor | Sequence[float], *, padding_mode: str = "border") -> Tensor:
    """Shift-and-add refocusing (Eq. 1-2): one focal slice per shear ``alpha``.

    Slice ``n`` is ``I_n(y, x) = mean_{u,v} L_{u,v}(y + alpha_n (u - u_c), x + alpha_n (v - v_c))``,
    sampled bilinearly (``grid_sample``), so a scene point at disparity ``d`` (module docstring) is sharp
    in the slice with ``alpha = d`` and blurred by ``|alpha - d|`` pixels per view step elsewhere.
    ``alpha = 0`` is the plain mean of the views. Differentiable in ``lf`` and in ``alphas``.

    Args:
        lf: ``(..., U, V, C, H, W)`` floating point, any device.
        alphas: ``(n,)`` shears in pixels per view step.
        padding_mode: how samples outside a view are filled, as in ``grid_sample``: ``"border"``
            (replicate the edge, default: borders stay bright) or ``"zeros"``.

    Returns:
        ``(..., n, C, H, W)``, the dtype and device of ``lf``.

    Raises:
        FoPASMError: ``lf`` is not at least 5-d, or ``alphas`` is not 1-d.
        TypeError: ``lf`` is not floating point.

    Example:
        >>> lf = torch.rand(2, 9, 9, 3, 32, 32)
        >>> refocus(lf, [-1.0, 0.0, 1.0]).shape
        torch.Size([2, 3, 3, 32, 32])
    """
    _check_lf(lf)
    alphas = torch.as_tensor(alphas, dtype=lf.dtype, device=lf.device)
    if alphas.dim() != 1:
        raise FoPASMError(f"alphas must be 1-d (n,), got shape {tuple(alphas.shape)}")
    *lead, nu, nv, c, h, w = lf.shape
    # Views form the grid_sample batch; leading dims and channels share each view's grid.
    x = lf.reshape(-1, nu * nv, c, h, w).movedim(1, 0).reshape(nu * nv, -1, h, w)
    du = torch.arange(nu, dtype=lf.dtype, device=lf.device) - (nu - 1) / 2
    dv = torch.arange(nv, dtype=lf.dtype, device=lf.device) - (nv - 1) / 2
    offsets = torch.stack(torch.broadcast_tensors(du[:, None], dv[None, :]), dim=-1).reshape(-1, 1, 1, 2)
    # Pixel centres in grid_sample's normalised coordinates (align_corners=False); one pixel = 2 / size.
    gy = torch.linspace(-1 + 1 / h, 1 - 1 / h, h, dtype=lf.dtype, device=lf.device)
    gx = torch.linspace(-1 + 1 / w, 1 - 1 / w, w, dtype=lf.dtype, device=lf.device)
    base = torch.stack(torch.meshgrid(gy, gx, indexing="ij"), dim=-1)  # (h, w, 2) as (y, x)
    scale = torch.tensor([2 / h, 2 / w], dtype=lf.dtype, device=lf.device)
    slices = []
    for alpha in alphas:  # one slice at a time keeps memory at one copy of the views
        grid = (base + alpha * offsets * scale).flip(-1)  # grid_sample wants (x, y)
        shifted = F.grid_sample(x, grid, mode="bilinear", padding_mode=padding_mode, align_corners=False)
        slices.append(shifted.mean(dim=0))
    out = torch.stack(slices, dim=0).reshape(len(slices), -1, c, h, w).movedim(0, 1)
    return out.reshape(*lead, len(slices), c, h, w)


def focal_stack(lf: Tensor, n: int, disparity_range: tuple[float, float], **kwargs) -> Tensor:
    """``n`` slices refocused at evenly spaced ``alpha`` from ``disparity_range[0]`` to ``[1]``.

    Args:
        lf: ``(..., U, V, C, H, W)``.
        n: number of slices, >= 1 (``n = 1`` refocuses at the middle of the range).
        disparity_range: ``(d_min, d_max)`` in pixels per view step; the first slice is at ``d_min``.
        **kwargs: passed to ``refocus`` (``padding_mode``).

    Returns:
        ``(..., n, C, H, W)``.

    Raises:
        FoPASMError: ``n < 1`` or a malformed range.

    Example:
        >>> focal_stack(torch.rand(9, 9, 3, 16, 16), 12, (-2.0, 2.0)).shape
        torch.Size([12, 3, 16, 16])
    """
    if not isinstance(n, int) or n < 1:
        raise FoPASMError(f"n must be an int >= 1, got n={n!r}")
    if len(disparity_range) != 2 or not disparity_range[0] <= disparity_range[1]:
        raise FoPASMError(
            f"disparity_range must be (d_min, d_max) with d_min <= d_max, got {disparity_range!r}"
        )
    lo, hi = float(disparity_range[0]), float(disparity_range[1])
    alphas = torch.linspace(lo, hi, n) if n > 1 else torch.tensor([(lo + hi) / 2])
    return refocus(lf, alphas, **kwargs)


def hflip(lf: Tensor) -> Tensor:
    """Mirror a light field left-right: flip the width and the angular ``v`` axis together.

    View ``(u, v)`` becomes view ``(u, V - 1 - v)`` of the mirrored scene. Flipping the width alone would
    negate every disparity (the parallax would no longer match the views' positions).

    Args:
        lf: ``(..., U, V, C, H, W)``.

    Returns:
        The same shape.
    """
    _check_lf(lf)
    return lf.flip(-4, -1)


def vflip(lf: Tensor) -> Tensor:
    """Mirror a light field upside down: flip the height and the angular ``u`` axis together."""
    _check_lf(lf)
    return lf.flip(-5, -2)


def mirror_index(
    coords: Sequence[Sequence[int]], angular: Sequence[int] = (9, 9), *, horizontal: bool = True
) -> list[int]:
    """For each slot ``i``, the slot holding the mirror of ``coords[i]``.

    The mirror of ``(u, v)`` is ``(u, V - 1 - v)`` (horizontal) or ``(U - 1 - u, v)`` (vertical).

    Raises:
        FoPASMError: the view set is not closed under the mirror (then the flipped sample needs views
            that were not loaded: load the mirrored views instead, or use a symmetric view set).
    """
    nu, nv = _check_angular(angular)
    coords = [tuple(int(i) for i in c) for c in coords]
    index = []
    for u, v in coords:
        m = (u, nv - 1 - v) if horizontal else (nu - 1 - u, v)
        if m not in coords:
            raise FoPASMError(
                f"view set {coords} is not closed under the {'horizontal' if horizontal else 'vertical'} mirror: "
                f"{(u, v)} mirrors to {m}, which is not in it; use a symmetric set (every named set is) or "
                "load the mirrored views"
            )
        index.append(coords.index(m))
    return index


def flip_views(
    views: Tensor,
    coords: Sequence[Sequence[int]],
    angular: Sequence[int] = (9, 9),
    *,
    horizontal: bool = True,
) -> Tensor:
    """Mirror a list of views angular-correctly: slot ``i`` gets the flipped mirror view of ``coords[i]``.

    This is ``hflip`` (or ``vflip``) for a subset of the aperture: the center stays in slot 0 and every
    slot keeps its position on the aperture, so the parallax of the flipped views stays consistent.

    Args:
        views: ``(..., S, C, H, W)`` with ``S = len(coords)``.
        coords: the 0-based ``(u, v)`` of each slot.
        angular: ``(U, V)`` of the light field the views come from.
        horizontal: mirror left-right (width and ``v``); ``False`` mirrors up-down (height and ``u``).

    Returns:
        ``(..., S, C, H, W)``.

    Raises:
        FoPASMError: shape mismatch, or the set is not closed under the mirror (``mirror_index``).
    """
    if not isinstance(views, Tensor) or views.dim() < 4 or views.shape[-4] != len(coords):
        shape = tuple(views.shape) if isinstance(views, Tensor) else type(views).__name__
        raise FoPASMError(
            f"views must be (..., S, C, H, W) with S = len(coords) = {len(coords)}, got {shape}"
        )
    index = mirror_index(coords, angular, horizontal=horizontal)
    picked = views.index_select(-4, torch.tensor(index, device=views.device))
    return picked.flip(-1 if horizontal else -2)


def flip_focal_stack(stack: Tensor, *, horizontal: bool = True) -> Tensor:
    """Mirror focal slices ``(..., N, C, H, W)`` spatially; the slice order (focus depth) is kept."""
    if not isinstance(stack, Tensor) or stack.dim() < 3:
        raise FoPASMError(
            f"stack must be (..., N, C, H, W), got {getattr(stack, 'shape', type(stack).__name__)}"
        )
    return stack.flip(-1 if horizontal else -2)


def scale_crop_flip(
    views: Tensor,
    label: Tensor,
    *,
    scale: float = 1.0,
    crop: tuple[int, int] | None = None,
    offset: tuple[int, int] = (0, 0),
    flip: bool = False,
    coords: Sequence[Sequence[int]] | None = None,
    angular: Sequence[int] = (9, 9),
    label_fill: float = 255,
) -> tuple[Tensor, Tensor]:
    """One resize, crop and horizontal flip applied to all views of a sample and to its label.

    Views are resized bilinearly, the label with nearest neighbour; where the crop reaches past the
    resized image, views are padded with 0 and the label with ``label_fill``. With ``coords`` given the
    views are SAIs and the flip is angular-correct (``flip_views``); without, they are a focal stack (or
    a center view) and keep their order.

    Args:
        views: ``(S, C, H, W)`` floating point.
        label: ``(H, W)``, any dtype (class ids or a mask).
        scale: resize factor, > 0; the resized size is ``round(H * scale), round(W * scale)``.
        crop: ``(h, w)`` of the output; ``None`` keeps the resized size.
        offset: ``(top, left)`` of the crop in the resized (and padded) image.
        flip: mirror left-right after the crop.
        coords: the ``(u, v)`` of each view for an SAI sample; ``None`` for a focal stack.
        angular: ``(U, V)`` of the light field, used with ``coords``.
        label_fill: the label value of padded pixels (255 = ignore for segmentation).

    Returns:
        ``(views, label)``: ``(S, C, h, w)`` and ``(h, w)`` in the input dtypes.

    Raises:
        FoPASMError: mismatched shapes, a bad scale, a crop offset that leaves the padded image.
    """
    if views.dim() != 4 or label.shape != views.shape[-2:]:
        raise FoPASMError(
            f"views must be (S, C, H, W) and label (H, W) of the same size, got {tuple(views.shape)} and "
            f"{tuple(label.shape)}"
        )
    if not scale > 0:
        raise FoPASMError(f"scale must be > 0, got scale={scale}")
    h, w = views.shape[-2:]
    size = (max(1, round(h * scale)), max(1, round(w * scale)))
    if size != (h, w):
        views = F.interpolate(views, size=size, mode="bilinear", align_corners=False, antialias=scale < 1)
        label = F.interpolate(label[None, None].double(), size=size, mode="nearest-exact")[0, 0].to(
            label.dtype
        )
    ch, cw = crop if crop is not None else size
    top, left = offset
    ph, pw = max(ch, size[0]), max(cw, size[1])
    if not (0 <= top <= ph - ch and 0 <= left <= pw - cw):
        raise FoPASMError(f"crop {ch}x{cw} at offset {offset} leaves the {ph}x{pw} (resized, padded) image")
    if (ph, pw) != size:
        views = F.pad(views, (0, pw - size[1], 0, ph - size[0]), value=0.0)
        label = F.pad(label[None], (0, pw - size[1], 0, ph - size[0]), value=label_fill)[0]
    views = views[..., top : top + ch, left : left + cw]
    label = label[top : top + ch, left : left + cw]
    if flip:
        views = flip_focal_stack(views) if coords is None else flip_views(views, coords, angular)
        label = label.flip(-1)
    return views, label
