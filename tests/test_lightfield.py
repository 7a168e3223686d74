"""Tests of fopasm.lightfield: view sets, shift-and-add refocusing (Eq. 1-2), angular-correct flips."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from fopasm import FoPASMError
from fopasm.lightfield import (
    VIEW_SETS,
    flip_focal_stack,
    flip_views,
    focal_stack,
    hflip,
    mirror_index,
    refocus,
    scale_crop_flip,
    vflip,
    view_set,
)

torch.set_num_threads(1)


# ----------------------------------------------------------------------------- helpers (written from the
# module's conventions, independently of its implementation)


def plane_lf(texture: torch.Tensor, d: int, angular=(9, 9), size=(32, 32)) -> torch.Tensor:
    """A fronto-parallel plane at integer disparity d: view (u, v) shows texture(y - d du, x - d dv)."""
    nu, nv = angular
    h, w = size
    m = (texture.shape[-1] - w) // 2
    views = torch.empty(nu, nv, texture.shape[0], h, w, dtype=texture.dtype)
    for u in range(nu):
        for v in range(nv):
            oy, ox = d * (u - nu // 2), d * (v - nv // 2)
            views[u, v] = texture[:, m - oy : m - oy + h, m - ox : m - ox + w]
    return views


def two_plane_lf(texture: torch.Tensor, d_left: int, d_right: int, size=(40, 40)) -> torch.Tensor:
    """Left half of the center view at disparity d_left, right half at d_right (a per-pixel warp)."""
    left, right = plane_lf(texture, d_left, size=size), plane_lf(texture, d_right, size=size)
    w = size[1]
    return torch.cat([left[..., : w // 2], right[..., w // 2 :]], dim=-1)


def sharpness(stack: torch.Tensor) -> torch.Tensor:
    """Local energy of the Laplacian of each slice: (n, c, h, w) -> (n, h, w)."""
    lap = torch.tensor([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]], dtype=stack.dtype)
    g = stack.mean(1, keepdim=True)
    e = F.conv2d(g, lap[None, None], padding=1).pow(2)
    return F.avg_pool2d(e, 7, 1, 3, count_include_pad=False)[:, 0]


def estimate_disparity(lf: torch.Tensor, alphas: torch.Tensor) -> torch.Tensor:
    """Depth from focus: the alpha whose refocused slice is sharpest at each pixel, (h, w)."""
    return alphas[sharpness(refocus(lf, alphas)).argmax(0)]


def texture(seed: int, size: int = 80, dtype=torch.float32) -> torch.Tensor:
    return torch.rand(3, size, size, generator=torch.Generator().manual_seed(seed), dtype=dtype)


# ----------------------------------------------------------------------------- view sets


def test_view_set_sizes_and_order():
    sizes = {"center": 1, "2x2": 5, "cross5": 5, "diag5": 5, "3x3": 9, "lf8": 9, "lf33": 33, "lf80": 81}
    assert set(VIEW_SETS) == set(sizes)
    for name, n in sizes.items():
        coords = view_set(name)
        assert len(coords) == n and len(set(coords)) == n, name
        assert coords[0] == (4, 4), name
        assert coords[1:] == sorted(coords[1:]), f"{name}: auxiliary views must be row-major"
    assert view_set("cross5") == [(4, 4), (3, 4), (4, 3), (4, 5), (5, 4)]
    assert view_set("2x2") == [(4, 4), (3, 3), (3, 5), (5, 3), (5, 5)]
    assert view_set("diag5") == [(4, 4), (0, 0), (0, 8), (8, 0), (8, 8)]
    assert view_set("lf8") == [(4, 4)] + [(4, v) for v in range(9) if v != 4]
    assert view_set("cross5", angular=(5, 7))[0] == (2, 3)


def test_view_set_lf33_is_cmnext_star():
    # architecture.md 3.4, 1-based: centre row, centre column, 1_1 .. 9_9 and 1_9 .. 9_1
    star = {(5, k) for k in range(1, 10)} | {(k, 5) for k in range(1, 10)}
    star |= {(k, k) for k in range(1, 10)} | {(k, 10 - k) for k in range(1, 10)}
    star -= {(5, 5)}
    assert {(u + 1, v + 1) for u, v in view_set("lf33")[1:]} == star and len(star) == 32


def test_view_set_explicit_list_kept_in_order():
    assert view_set([[0, 1], (4, 4), (8, 8)]) == [(0, 1), (4, 4), (8, 8)]
    assert view_set([(0, 0), (1, 1)], angular=(2, 2)) == [(0, 0), (1, 1)]


@pytest.mark.parametrize(
    "spec, angular, match",
    [
        ("cross9", (9, 9), "unknown view set"),
        ([(0, 9)], (9, 9), "outside the angular grid"),
        ([(-1, 0)], (9, 9), "outside the angular grid"),
        ([(1, 1), (2, 2), (1, 1)], (9, 9), "must not repeat"),
        ([], (9, 9), "non-empty"),
        ([(1, 2, 3)], (9, 9), r"\(u, v\) pair"),
        ([(1.0, 2)], (9, 9), r"\(u, v\) pair"),
        ("cross5", (8, 8), "odd angular size"),
        ("cross5", (1, 9), "outside the angular grid"),
        ("center", (0, 9), "two positive ints"),
    ],
)
def test_view_set_errors(spec, angular, match):
    with pytest.raises(FoPASMError, match=match):
        view_set(spec, angular)


# ----------------------------------------------------------------------------- refocus


@pytest.mark.parametrize("d", [-2, 1, 3])
def test_refocus_restores_plane_at_its_disparity_and_blurs_elsewhere(d):
    tex = texture(d + 10)
    lf = plane_lf(tex, d)
    center = lf[4, 4]
    alphas = torch.tensor([d - 1.0, d - 0.5, float(d), d + 0.5, d + 1.0])
    stack = refocus(lf, alphas)
    assert stack.shape == (5, 3, 32, 32)
    m = abs(d) * 4 + 1  # the border region where views run out of the image
    inner = (slice(None), slice(m, -m), slice(m, -m))
    torch.testing.assert_close(stack[2][inner], center[inner], atol=1e-5, rtol=0)
    energy = sharpness(stack)[:, m:-m, m:-m].mean((1, 2))
    assert energy[2] > 2 * energy[[0, 1, 3, 4]].max(), energy


def test_refocus_subpixel_disparity_on_smooth_texture():
    # a band-limited texture evaluated exactly at sub-pixel shifts; bilinear sampling is then close
    d, h, w = 1.5, 40, 40
    yy, xx = torch.meshgrid(
        torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij"
    )

    def tex(y, x):
        return torch.sin(0.3 * x + 0.2 * y) + torch.cos(0.25 * y - 0.1 * x)

    du = torch.arange(5.0, dtype=torch.float64) - 2
    lf = torch.stack([torch.stack([tex(yy - d * a, xx - d * b) for b in du]) for a in du])[:, :, None]
    out = refocus(lf, [d])[0, 0]
    torch.testing.assert_close(out[8:-8, 8:-8], tex(yy, xx)[8:-8, 8:-8], atol=0.02, rtol=0)
    assert (refocus(lf, [0.0])[0, 0] - tex(yy, xx))[8:-8, 8:-8].abs().mean() > 0.1


def test_refocus_alpha_zero_is_mean_and_focal_stack_alphas():
    lf = torch.rand(2, 3, 5, 2, 8, 8, dtype=torch.float64)
    torch.testing.assert_close(refocus(lf, [0.0])[:, 0], lf.mean((1, 2)))
    fs = focal_stack(lf, 3, (-1.0, 1.0))
    torch.testing.assert_close(fs, refocus(lf, [-1.0, 0.0, 1.0]))
    torch.testing.assert_close(focal_stack(lf, 1, (-1.0, 3.0)), refocus(lf, [1.0]))


def test_refocus_gradients_flow_to_input_and_alphas():
    lf = torch.rand(1, 3, 3, 2, 12, 12, requires_grad=True)
    alphas = torch.tensor([0.3, -0.7], requires_grad=True)
    refocus(lf, alphas).pow(2).sum().backward()
    assert lf.grad is not None and lf.grad.abs().sum() > 0
    assert alphas.grad is not None and alphas.grad.abs().sum() > 0


def test_refocus_errors():
    with pytest.raises(FoPASMError, match=r"\(\.\.\., U, V, C, H, W\)"):
        refocus(torch.rand(3, 8, 8), [0.0])
    with pytest.raises(TypeError, match="floating point"):
        refocus(torch.zeros(3, 3, 1, 4, 4, dtype=torch.uint8), [0.0])
    with pytest.raises(FoPASMError, match="1-d"):
        refocus(torch.rand(3, 3, 1, 4, 4), [[0.0]])
    with pytest.raises(FoPASMError, match="n must be"):
        focal_stack(torch.rand(3, 3, 1, 4, 4), 0, (0.0, 1.0))
    with pytest.raises(FoPASMError, match="d_min <= d_max"):
        focal_stack(torch.rand(3, 3, 1, 4, 4), 2, (1.0, 0.0))


@settings(max_examples=15, deadline=None)
@given(
    lead=st.lists(st.integers(1, 2), max_size=2),
    nu=st.integers(1, 4),
    nv=st.integers(1, 4),
    c=st.integers(1, 3),
    h=st.integers(3, 9),
    w=st.integers(3, 9),
    n=st.integers(1, 3),
    seed=st.integers(0, 2**16),
)
def test_refocus_shapes_and_single_view_identity(lead, nu, nv, c, h, w, n, seed):
    g = torch.Generator().manual_seed(seed)
    lf = torch.rand(*lead, nu, nv, c, h, w, generator=g, dtype=torch.float64)
    alphas = torch.randn(n, generator=g, dtype=torch.float64)
    out = refocus(lf, alphas)
    assert out.shape == (*lead, n, c, h, w) and out.dtype == lf.dtype
    # the output is a convex combination of the input values
    assert out.min() >= lf.min() - 1e-9 and out.max() <= lf.max() + 1e-9
    one = lf[..., :1, :1, :, :, :]  # a single view sits at the center: no shift whatever alpha
    torch.testing.assert_close(
        refocus(one, alphas), one[..., 0, 0, :, :, :].unsqueeze(-4).expand(*lead, n, c, h, w)
    )


@settings(max_examples=10, deadline=None)
@given(nu=st.sampled_from([1, 3, 5]), alpha=st.integers(-2, 2), seed=st.integers(0, 2**16))
def test_refocus_matches_naive_integer_shift_and_add(nu, alpha, seed):
    # Eq. (1)-(2) written out with integer shifts (torch.roll) and compared away from the borders
    lf = torch.rand(nu, nu, 2, 16, 16, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    c = nu // 2
    acc = torch.zeros(2, 16, 16, dtype=torch.float64)
    for u in range(nu):
        for v in range(nu):
            # out(y, x) = view(y + alpha du, x + alpha dv)  <=>  roll by -alpha * offset
            acc += torch.roll(lf[u, v], shifts=(-alpha * (u - c), -alpha * (v - c)), dims=(-2, -1))
    m = abs(alpha) * c
    ref = acc / nu**2
    out = refocus(lf, [float(alpha)])[0]
    torch.testing.assert_close(out[:, m : 16 - m, m : 16 - m], ref[:, m : 16 - m, m : 16 - m])


# ----------------------------------------------------------------------------- flips


def test_hflip_vflip_mirror_the_aperture():
    lf = torch.rand(2, 3, 5, 1, 4, 6)
    out = hflip(lf)
    torch.testing.assert_close(out[:, 1, 0], lf[:, 1, 4].flip(-1))
    torch.testing.assert_close(hflip(out), lf)
    out = vflip(lf)
    torch.testing.assert_close(out[:, 0, 3], lf[:, 2, 3].flip(-2))
    torch.testing.assert_close(vflip(out), lf)


def test_flip_then_estimate_disparity_equals_estimate_then_flip():
    lf = two_plane_lf(texture(3, 96), 2, -1)
    alphas = torch.arange(-3.0, 4.0)
    est = estimate_disparity(lf, alphas)
    inner = (slice(12, -12), slice(12, -12))
    truth = torch.cat([torch.full((40, 20), 2.0), torch.full((40, 20), -1.0)], dim=1)
    assert (est == truth)[inner].float().mean() > 0.85  # the estimator works (errors near the seam)
    # refocusing commutes with the angular-correct flip, slice by slice
    torch.testing.assert_close(refocus(hflip(lf), alphas), refocus(lf, alphas).flip(-1), atol=1e-5, rtol=0)
    torch.testing.assert_close(refocus(vflip(lf), alphas), refocus(lf, alphas).flip(-2), atol=1e-5, rtol=0)
    assert torch.equal(estimate_disparity(hflip(lf), alphas)[inner], est.flip(-1)[inner])
    assert torch.equal(estimate_disparity(vflip(lf), alphas)[inner], est.flip(-2)[inner])
    # flipping the width alone (what CMNeXt and OAFuser do) breaks the estimate: on the center row of
    # views (a 1x9 light field) it negates the disparity, on the full aperture it makes it inconsistent
    assert (estimate_disparity(lf.flip(-1), alphas) != est.flip(-1))[inner].float().mean() > 0.3
    row = lf[4:5]
    est_row = estimate_disparity(row, alphas)
    assert (est_row == truth)[inner].float().mean() > 0.85
    assert torch.equal(estimate_disparity(hflip(row), alphas)[inner], est_row.flip(-1)[inner])
    assert (estimate_disparity(row.flip(-1), alphas) == -est_row.flip(-1))[inner].float().mean() > 0.85


@pytest.mark.parametrize("name", VIEW_SETS)
@pytest.mark.parametrize("horizontal", [True, False])
def test_flip_views_matches_flipping_the_whole_light_field(name, horizontal):
    lf = torch.rand(2, 9, 9, 3, 5, 7)
    coords = view_set(name)
    pick = torch.stack([lf[:, u, v] for u, v in coords], dim=1)  # (2, S, 3, 5, 7)
    full = hflip(lf) if horizontal else vflip(lf)
    expected = torch.stack([full[:, u, v] for u, v in coords], dim=1)
    torch.testing.assert_close(flip_views(pick, coords, horizontal=horizontal), expected)


def test_flip_views_errors_and_mirror_index():
    assert mirror_index([(4, 4), (4, 3), (4, 5)]) == [0, 2, 1]
    assert mirror_index([(0, 1), (2, 1)], (3, 3), horizontal=False) == [1, 0]
    with pytest.raises(FoPASMError, match="not closed under the horizontal mirror"):
        flip_views(torch.rand(2, 3, 4, 4), [(4, 4), (4, 3)])
    with pytest.raises(FoPASMError, match="S = len"):
        flip_views(torch.rand(3, 3, 4, 4), [(4, 4), (4, 3)])


def test_flip_focal_stack_keeps_slice_order():
    fs = torch.rand(4, 3, 5, 6)
    torch.testing.assert_close(flip_focal_stack(fs), torch.stack([s.flip(-1) for s in fs]))
    torch.testing.assert_close(flip_focal_stack(fs, horizontal=False), fs.flip(-2))


# ----------------------------------------------------------------------------- scale / crop / flip


def test_scale_crop_flip_sai_and_fs():
    views = torch.rand(5, 3, 8, 10)
    label = torch.randint(0, 4, (8, 10))
    coords = view_set("cross5")
    v2, l2 = scale_crop_flip(views, label, scale=2.0, crop=(6, 6), offset=(3, 5), flip=True, coords=coords)
    big = F.interpolate(views, scale_factor=2, mode="bilinear", align_corners=False)
    expected = flip_views(big[..., 3:9, 5:11], coords)
    torch.testing.assert_close(v2, expected)
    assert torch.equal(l2, label.repeat_interleave(2, 0).repeat_interleave(2, 1)[3:9, 5:11].flip(-1))
    assert l2.dtype == label.dtype
    # a focal stack keeps its order; padding fills 0 (views) and label_fill (label)
    v3, l3 = scale_crop_flip(views, label, scale=0.5, crop=(6, 6), flip=True, label_fill=255)
    assert v3.shape == (5, 3, 6, 6) and l3.shape == (6, 6)
    assert (l3[4:, :] == 255).all() and (l3[:, :1] == 255).all() and (v3[:, :, 4:] == 0).all()
    small = F.interpolate(views, size=(4, 5), mode="bilinear", align_corners=False, antialias=True)
    torch.testing.assert_close(v3[:, :, :4, 1:], small.flip(-1))


def test_scale_crop_flip_errors():
    with pytest.raises(FoPASMError, match="same size"):
        scale_crop_flip(torch.rand(2, 3, 8, 8), torch.zeros(8, 7))
    with pytest.raises(FoPASMError, match="scale must be"):
        scale_crop_flip(torch.rand(2, 3, 8, 8), torch.zeros(8, 8), scale=0.0)
    with pytest.raises(FoPASMError, match="leaves"):
        scale_crop_flip(torch.rand(2, 3, 8, 8), torch.zeros(8, 8), crop=(4, 4), offset=(5, 0))
