"""Tests of the synthetic light-field renderer and its UrbanLF / DUTLF-V2 writers (examples/lfx/synthetic.py)."""

from __future__ import annotations

import dataclasses
import hashlib
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import torch
import torch.nn.functional as F
from lfx.synthetic import (
    render,
    render_light_field,
    sample_scene,
    scene_focal_stack,
    write_dutlf,
    write_urbanlf,
)
from PIL import Image

from fopasm.lightfield import refocus

torch.set_num_threads(1)
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def auc(score: torch.Tensor, positive: torch.Tensor) -> float:
    """Area under the ROC curve of ``score`` separating ``positive`` pixels (Mann-Whitney, no ties)."""
    s, p = score.flatten().double(), positive.flatten().bool()
    ranks = torch.empty_like(s)
    ranks[s.argsort()] = torch.arange(1, len(s) + 1, dtype=torch.float64)
    n1, n0 = p.sum().double(), (~p).sum().double()
    return float((ranks[p].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def local_mean(x: torch.Tensor, k: int = 9) -> torch.Tensor:
    return F.avg_pool2d(x[None], k, 1, k // 2, count_include_pad=False)[0]


def center_features(center: torch.Tensor) -> list[torch.Tensor]:
    """Center-only statistics: local mean of each channel and local variance of the luminance."""
    g = center.mean(0, keepdim=True)
    return [local_mean(center[i : i + 1])[0] for i in range(3)] + [(local_mean(g**2) - local_mean(g) ** 2)[0]]


def depth_from_focus(lf) -> torch.Tensor:
    """A disparity cue: the refocus shear whose slice is locally sharpest, per pixel (H, W)."""
    alphas = torch.linspace(*lf.disparity_range, 12)
    fs = refocus(lf.views, alphas)
    lap = torch.tensor([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]])
    e = F.conv2d(fs.mean(1, keepdim=True), lap[None, None], padding=1).pow(2)
    return alphas[F.avg_pool2d(e, 7, 1, 3, count_include_pad=False)[:, 0].argmax(0)]


def digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------- the renderer


def test_render_shapes_labels_and_speed():
    render_light_field(0, (96, 96))  # warm-up (first grid_sample call)
    t0 = time.perf_counter()
    lf = render_light_field(1, (96, 96))
    elapsed = time.perf_counter() - t0
    assert elapsed < 0.6, f"rendering a 96x96 9x9 sample took {elapsed:.2f} s"
    assert lf.views.shape == (9, 9, 3, 96, 96) and lf.views.dtype == torch.float32
    assert 0 <= lf.views.min() and lf.views.max() <= 1
    assert lf.segmentation.shape == (96, 96) and lf.segmentation.dtype == torch.int64
    assert set(lf.segmentation.unique().tolist()) <= set(range(lf.num_classes)) and lf.num_classes == 3
    assert torch.equal(lf.mask, lf.segmentation > 0)
    fractions = [render_light_field(s, (64, 64)).mask.float().mean().item() for s in range(12)]
    assert 0.08 <= min(fractions) and max(fractions) <= 0.4, fractions
    lo, hi = lf.disparity_range
    assert abs(lf.disparity[~lf.mask]).min() >= 1.0  # the background is never at zero disparity
    assert torch.equal(lf.disparity[~lf.mask], torch.full_like(lf.disparity[~lf.mask], lo))
    assert lf.disparity[lf.mask].min() >= lo + 1.5 and hi == lf.disparity.max()


def test_render_has_true_parallax_and_occlusion():
    # one object in front of a background: each layer moves by its own disparity between views
    scene = sample_scene(np.random.default_rng(5), (64, 64), camouflage=False, num_objects=(1, 1))
    lf = render(scene)
    d_bg, d_obj = (layer.disparity for layer in scene.layers)
    obj = lf.mask
    for (u, v), layer_mask, d in (((4, 6), ~obj, d_bg), ((6, 4), obj, d_obj)):
        # view (u, v) at (y + d du, x + d dv) shows the center's (y, x): check on pixels of that layer
        # away from the boundaries, with the bilinear shift done by refocus-style sampling of the view
        shift = torch.tensor([d * (u - 4), d * (v - 4)])
        grid_y, grid_x = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")
        gy, gx = (2 * (grid_y + shift[0]) + 1) / 64 - 1, (2 * (grid_x + shift[1]) + 1) / 64 - 1
        back = F.grid_sample(lf.views[u, v][None], torch.stack([gx, gy], -1)[None], align_corners=False)[0]
        core = F.max_pool2d((~layer_mask).float()[None], 11, 1, 5)[0] == 0  # layer interior
        inside = (
            (grid_y + shift[0]).ge(0)
            & (grid_y + shift[0]).le(63)
            & (grid_x + shift[1]).ge(0)
            & (grid_x + shift[1]).le(63)
        )
        err = (back - lf.views[4, 4]).abs().mean(0)[core & inside]
        assert core.sum() > 50 and err.mean() < 0.03, (u, v, err.mean())
    # occlusion: the object hides the background, so in the center the object's own texture shows
    obj_tex = torch.from_numpy(
        scene.layers[1].texture[:, scene.margin : -scene.margin, scene.margin : -scene.margin]
    )
    core = F.max_pool2d((~obj).float()[None], 5, 1, 2)[0] == 0
    torch.testing.assert_close(lf.views[4, 4][:, core], obj_tex[:, core], atol=1e-5, rtol=0)


def test_camouflage_center_view_does_not_depend_on_the_objects():
    scene = sample_scene(np.random.default_rng(7), (64, 64), camouflage=True)
    empty = dataclasses.replace(scene, layers=scene.layers[:1])
    with_objects, background_only = render(scene), render(empty)
    assert with_objects.mask.any()
    torch.testing.assert_close(with_objects.views[4, 4], background_only.views[4, 4], atol=1e-5, rtol=0)
    # ... while the other views differ where the objects are
    assert (with_objects.views[0, 0] - background_only.views[0, 0]).abs().max() > 0.1
    # without camouflage the center view shows the objects
    plain = sample_scene(np.random.default_rng(7), (64, 64), camouflage=False)
    assert (
        render(plain).views[4, 4] - render(dataclasses.replace(plain, layers=plain.layers[:1])).views[4, 4]
    ).abs().max() > 0.1


def test_camouflage_center_statistics_do_not_separate_the_object_but_disparity_does():
    feats, masks, cue_auc = [[] for _ in range(4)], [], []
    plain_dev = []
    for seed in range(8):
        lf = render_light_field(seed, (64, 64), camouflage=True)
        for i, f in enumerate(center_features(lf.views[4, 4])):
            feats[i].append(f.flatten())
        masks.append(lf.mask.flatten())
        cue_auc.append(auc(depth_from_focus(lf), lf.mask))
        plain = render_light_field(seed, (64, 64), camouflage=False)
        plain_dev.append(max(abs(auc(f, plain.mask) - 0.5) for f in center_features(plain.views[4, 4])))
    m = torch.cat(masks)
    center_auc = [auc(torch.cat(f), m) for f in feats]
    assert all(abs(a - 0.5) < 0.08 for a in center_auc), center_auc
    assert min(cue_auc) > 0.85 and np.mean(cue_auc) > 0.9, cue_auc
    # the same statistics do find the objects when they are not camouflaged
    assert min(plain_dev) > 0.2, plain_dev


def test_focal_stack_focuses_background_first_and_object_last():
    lf = render_light_field(3, (64, 64), camouflage=True, num_objects=(1, 1))
    fs = scene_focal_stack(lf, 12)
    assert fs.shape == (12, 3, 64, 64)
    bg = F.max_pool2d(lf.mask.float()[None], 9, 1, 4)[0] == 0
    obj = F.max_pool2d((~lf.mask).float()[None], 9, 1, 4)[0] == 0
    inner = torch.zeros(64, 64, dtype=torch.bool)
    inner[8:-8, 8:-8] = True  # views shifted by up to 4 * |d| px run out of the image at the borders
    bg, obj = bg & inner, obj & inner
    err = (fs - lf.views[4, 4]).abs().mean(1)
    assert err[0][bg].mean() < 0.05 and err[-1][bg].mean() > 2 * err[0][bg].mean()
    assert err[-1][obj].mean() < 0.05 and err[0][obj].mean() > 2 * err[-1][obj].mean()


# ----------------------------------------------------------------------------- the writers


def test_write_urbanlf_layout_and_determinism(tmp_path):
    a = write_urbanlf(tmp_path / "a", {"train": 2, "val": 1}, size=(32, 48), seed=3)
    b = write_urbanlf(tmp_path / "b", {"train": 2, "val": 1}, size=(32, 48), seed=3)
    c = write_urbanlf(tmp_path / "c", {"train": 2, "val": 1}, size=(32, 48), seed=4)
    assert digest(a) == digest(b) != digest(c)
    folder = a / "train" / "Image1"
    names = {p.name for p in folder.iterdir()}
    assert names == {f"{u}_{v}.png" for u in range(1, 10) for v in range(1, 10)} | {"5_5_label.npy"}
    assert sorted(p.name for p in (a / "train").iterdir()) == ["Image1", "Image2"]
    with Image.open(folder / "5_5.png") as im:
        assert im.mode == "RGB" and im.size == (48, 32)
    label = np.load(folder / "5_5_label.npy")
    assert label.shape == (32, 48) and label.dtype == np.uint8 and set(np.unique(label)) <= {1, 2, 3}
    real = write_urbanlf(tmp_path / "r", {"val": 1}, size=(32, 32), kind="real")
    assert (real / "val" / "Image1" / "label.npy").is_file() and not (
        real / "val" / "Image1" / "5_5_label.npy"
    ).exists()
    with pytest.raises(ValueError, match="kind"):
        write_urbanlf(tmp_path / "x", {"val": 1}, kind="lytro")


def test_write_dutlf_layout_and_determinism(tmp_path):
    a = write_dutlf(tmp_path / "a", {"train": 2, "test": 1}, size=(32, 48), seed=1)
    b = write_dutlf(tmp_path / "b", {"train": 2, "test": 1}, size=(32, 48), seed=1)
    assert digest(a) == digest(b)
    for split, n in (("train", 2), ("test", 1)):
        top = a / split.capitalize()
        for part, ext in (("images", ".jpg"), ("masks", ".png"), ("focals", ".mat"), ("array", ".jpg")):
            assert sorted(p.name for p in (top / f"{split}_{part}").iterdir()) == [
                f"{k:04d}{ext}" for k in range(1, n + 1)
            ]
    top = a / "Train"
    with Image.open(top / "train_masks" / "0001.png") as im:
        mask = np.asarray(im)
    assert mask.shape == (32, 48) and set(np.unique(mask)) <= {0, 255} and (mask == 255).any()
    img = scipy.io.loadmat(top / "train_focals" / "0001.mat")["img"]
    assert img.shape == (32, 48, 36) and img.dtype == np.uint8
    with Image.open(top / "train_array" / "0001.jpg") as im:
        mosaic = np.asarray(im).astype(np.float64)
    with Image.open(top / "train_images" / "0001.jpg") as im:
        aif = np.asarray(im).astype(np.float64)
    assert mosaic.shape == (9 * 32, 9 * 48, 3)
    # the center tile (row 4, column 4) is the all-in-focus image; a corner tile is a different view
    assert np.abs(mosaic[4 * 32 : 5 * 32, 4 * 48 : 5 * 48] - aif).mean() < 3
    assert np.abs(mosaic[:32, :48] - aif).mean() > 10
    # the focal slices are the refocused light field: rendering the same scene gives them back
    from lfx.synthetic import _sample_rng

    lf = render(sample_scene(_sample_rng(1, "train", 1), (32, 48), camouflage=True))
    fs = scene_focal_stack(lf, 12)
    assert np.abs(img[..., 33:36] - fs[11].permute(1, 2, 0).numpy() * 255).max() <= 1


def test_cli_writes_a_set(tmp_path):
    out = tmp_path / "u"
    cmd = [
        sys.executable,
        "-m",
        "lfx.synthetic",
        "urbanlf",
        str(out),
        "--train",
        "1",
        "--val",
        "1",
        "--size",
        "32",
        "32",
    ]
    res = subprocess.run(cmd, check=False, cwd=EXAMPLES, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert (out / "train" / "Image1" / "5_5.png").is_file() and (
        out / "val" / "Image1" / "5_5_label.npy"
    ).is_file()


def test_background_sign_fixes_the_sign_and_keeps_the_other_draws():
    free = [sample_scene(np.random.default_rng(s), (32, 32)) for s in range(6)]
    fixed = [sample_scene(np.random.default_rng(s), (32, 32), background_sign=1) for s in range(6)]
    for a, b in zip(free, fixed):
        assert b.layers[0].disparity > 0
        assert abs(a.layers[0].disparity) == b.layers[0].disparity  # same magnitude: the same draws
        assert all(obj.disparity > b.layers[0].disparity for obj in b.layers[1:])
    with pytest.raises(ValueError, match="background_sign"):
        sample_scene(np.random.default_rng(0), (32, 32), background_sign=2)
