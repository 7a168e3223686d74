"""Tests of the UrbanLF and DUTLF-V2 loaders (examples/lfx/data/) on files written in the published layouts:
small hand-made fixtures (PIL / numpy / scipy) and sets written by the synthetic renderer."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import torch
from lfx.data import (
    DUTLFV2,
    IMAGENET_MEAN,
    IMAGENET_STD,
    DatasetError,
    RandomScaleCropFlip,
    UrbanLF,
    focal_indices,
    verify,
)
from lfx.synthetic import write_dutlf, write_urbanlf
from PIL import Image
from torch.utils.data import DataLoader

from fopasm import FoPASMError
from fopasm.lightfield import flip_views, view_set

torch.set_num_threads(1)
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
H, W = 12, 16


# ----------------------------------------------------------------------------- hand-made fixtures


def view_colour(u: int, v: int) -> tuple[int, int, int]:
    """1-based view (u, v) is painted (20 u, 20 v, 7): the loaders' view order can be read back."""
    return (20 * u, 20 * v, 7)


def make_urbanlf(
    root: Path, split: str = "train", n: int = 2, label_name: str = "5_5_label.npy", rgba: bool = False
):
    for k in range(n):
        folder = root / split / f"Image{k * 5}"  # Image0, Image5: natural order matters once k >= 2
        folder.mkdir(parents=True)
        for u in range(1, 10):
            for v in range(1, 10):
                arr = np.zeros((H, W, 4 if rgba else 3), np.uint8)
                arr[..., :3] = view_colour(u, v)
                if rgba:
                    arr[..., 3] = 128  # a half-transparent alpha must not change the RGB values read
                Image.fromarray(arr).save(folder / f"{u}_{v}.png")
        label = np.zeros((H, W), np.uint8)
        label[:, :15] = np.arange(15)  # ids 0..14
        label[:, 15] = 255
        np.save(folder / label_name, label)
    return root


def make_dutlf(root: Path, split: str = "train", names=("a01", "b02"), size=(H, W)):
    h, w = size
    top = root / split.capitalize()
    for part in ("images", "masks", "focals", "array"):
        (top / f"{split}_{part}").mkdir(parents=True)
    for name in names:
        Image.fromarray(np.full((h, w, 3), 200, np.uint8)).save(
            top / f"{split}_images" / f"{name}.jpg", quality=100
        )
        mask = np.zeros((h, w), np.uint8)
        mask[:, : w // 2] = 255
        Image.fromarray(mask).save(top / f"{split}_masks" / f"{name}.png")
        img = np.zeros((h, w, 36), np.uint8)
        for k in range(12):
            img[..., 3 * k : 3 * k + 3] = (10 * k, 10 * k + 1, 10 * k + 2)  # slice k, channel c = 10k + c
        scipy.io.savemat(top / f"{split}_focals" / f"{name}.mat", {"img": img})
        mosaic = np.zeros((9 * h, 9 * w, 3), np.uint8)
        for u in range(9):
            for v in range(9):
                mosaic[u * h : (u + 1) * h, v * w : (v + 1) * w] = view_colour(u + 1, v + 1)
        Image.fromarray(mosaic).save(top / f"{split}_array" / f"{name}.jpg", quality=100, subsampling=0)
    return root


def rgb(views: torch.Tensor) -> list[tuple[int, int, int]]:
    """The (constant) colour of each unnormalised view, in 0..255."""
    return [tuple(round(x) for x in (v.mean((1, 2)) * 255).tolist()) for v in views]


def assert_colours(views: torch.Tensor, expected: list[tuple[int, int, int]], tol: int = 2) -> None:
    """Colours read back from a JPEG (its YCbCr round trip moves values by about 1)."""
    got = rgb(views)
    assert len(got) == len(expected)
    for g, e in zip(got, expected):
        assert max(abs(a - b) for a, b in zip(g, e)) <= tol, (got, expected)


# ----------------------------------------------------------------------------- UrbanLF


@pytest.mark.parametrize("views", ["cross5", "lf8", [(0, 0), (8, 8), (4, 4)]])
def test_urbanlf_view_order_and_label_mapping(tmp_path, views):
    ds = UrbanLF(make_urbanlf(tmp_path), "train", views=views, normalize=False)
    assert len(ds) == 2 and ds.variant == "syn"
    s = ds[0]
    coords = view_set(views)
    assert s["views"].shape == (len(coords), 3, H, W) and s["views"].dtype == torch.float32
    assert rgb(s["views"]) == [view_colour(u + 1, v + 1) for u, v in coords]
    assert s["coords"] == coords and s["representation"] == "sai" and s["name"] == "Image0"
    lab = s["label"]
    assert lab.dtype == torch.int64 and lab.shape == (H, W)
    assert lab[0, 0] == 255 and lab[0, 15] == 255  # 0 and 255 are ignored
    assert lab[0, 1:15].tolist() == list(range(14))  # ids 1..14 -> 0..13


def test_urbanlf_real_vs_syn_by_files_not_path_and_rgba(tmp_path):
    root = make_urbanlf(tmp_path / "UrbanLF_Syn", "val", n=1, label_name="label.npy", rgba=True)
    ds = UrbanLF(root, "val", views="center", normalize=False)
    assert ds.variant == "real"  # the path says Syn, the files say Real
    assert rgb(ds[0]["views"]) == [view_colour(5, 5)]
    assert ds[0]["label"][0, 14] == 13


def test_urbanlf_normalisation(tmp_path):
    root = make_urbanlf(tmp_path, n=1)
    raw = UrbanLF(root, views="cross5", normalize=False)[0]["views"]
    mean, std = torch.tensor(IMAGENET_MEAN).view(3, 1, 1), torch.tensor(IMAGENET_STD).view(3, 1, 1)
    torch.testing.assert_close(UrbanLF(root, views="cross5")[0]["views"], (raw - mean) / std)
    unit = UrbanLF(root, views="cross5", aux_norm="unit")[0]["views"]
    torch.testing.assert_close(unit[0], (raw[0] - mean) / std)
    torch.testing.assert_close(unit[1:], raw[1:])


def test_urbanlf_natural_order_and_dataloader(tmp_path):
    root = make_urbanlf(tmp_path, n=3)  # Image0, Image5, Image10
    ds = UrbanLF(root, views="cross5", num_classes=14)
    assert [p.name for p in ds.samples] == ["Image0", "Image5", "Image10"]
    batch = next(iter(DataLoader(ds, batch_size=2)))
    assert batch["views"].shape == (2, 5, 3, H, W) and batch["label"].shape == (2, H, W)


def _first(root: Path) -> Path:
    return root / "train" / "Image0"


@pytest.mark.parametrize(
    "damage, error, match",
    [
        (lambda f: (f / "4_5.png").unlink(), FileNotFoundError, r"4_5\.png: missing"),
        (lambda f: (f / "5_5_label.npy").unlink(), FileNotFoundError, "no label.npy"),
        (lambda f: np.save(f / "label.npy", np.ones((H, W), np.uint8)), DatasetError, "both label.npy"),
    ],
)
def test_urbanlf_errors_at_construction(tmp_path, damage, error, match):
    root = make_urbanlf(tmp_path)
    damage(_first(root))
    with pytest.raises(error, match=match):
        UrbanLF(root, views="cross5")


def test_urbanlf_missing_label_ok_without_labels(tmp_path):
    root = make_urbanlf(tmp_path, n=1)
    (_first(root) / "5_5_label.npy").unlink()
    s = UrbanLF(root, views="cross5", labels=False)[0]
    assert "label" not in s and s["views"].shape[0] == 5


def _bad_label(value):
    def damage(folder: Path):
        lab = np.ones((H, W), np.int64)
        lab[3, 4] = value
        np.save(folder / "5_5_label.npy", lab)

    return damage


@pytest.mark.parametrize(
    "damage, match",
    [
        (_bad_label(17), r"5_5_label\.npy: label ids \[17\] outside 1\.\.14"),
        (_bad_label(-1), r"label ids \[-1\]"),
        (
            lambda f: np.save(f / "5_5_label.npy", np.ones((H, W + 1), np.uint8)),
            "label is 12x17, the views are 12x16",
        ),
        (
            lambda f: np.save(f / "5_5_label.npy", np.ones((H, W, 3), np.uint8)),
            r"shape \(12, 16, 3\), expected \(H, W\)",
        ),
        (lambda f: np.save(f / "5_5_label.npy", np.full((H, W), 1.5)), "non-integer"),
        (lambda f: (f / "5_5_label.npy").write_bytes(b"not a npy"), "unreadable .npy"),
        (lambda f: (f / "4_5.png").write_bytes(b"garbage"), r"4_5\.png: unreadable image"),
        (
            lambda f: Image.new("RGB", (W, H + 2)).save(f / "5_6.png"),
            r"5_6\.png: view is 14x16, the center view is 12x16",
        ),
    ],
)
def test_urbanlf_errors_when_reading(tmp_path, damage, match):
    root = make_urbanlf(tmp_path)
    damage(_first(root))
    ds = UrbanLF(root, views="cross5")
    with pytest.raises(DatasetError, match=match):
        ds[0]
    ds[1]  # the undamaged sample still loads


def test_urbanlf_smaller_class_range_rejects_larger_ids(tmp_path):
    ds = UrbanLF(make_urbanlf(tmp_path, n=1), views="center", num_classes=3)
    with pytest.raises(DatasetError, match=r"label ids \[4, 5, 6, 7, 8, 9, 10, 11, 12, 13\] outside 1\.\.3"):
        ds[0]


def test_urbanlf_split_and_option_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"val: UrbanLF split folder not found"):
        UrbanLF(make_urbanlf(tmp_path, n=1), "val")
    (tmp_path / "empty" / "train").mkdir(parents=True)
    with pytest.raises(DatasetError, match=r"empty/train: no sample folders, expected .*5_5\.png"):
        UrbanLF(tmp_path / "empty", "train")
    with pytest.raises(FoPASMError, match="unknown view set"):
        UrbanLF(tmp_path, views="cross4")
    with pytest.raises(FoPASMError, match="aux_norm"):
        UrbanLF(tmp_path, aux_norm="none")
    with pytest.raises(FoPASMError, match="not closed under the horizontal mirror"):
        UrbanLF(tmp_path, views=[(4, 4), (4, 5)], augment=True)


# ----------------------------------------------------------------------------- augmentation


class FlipEverything(RandomScaleCropFlip):
    """Scale 1, always flip: the result can be compared with the unaugmented sample."""

    def __init__(self):
        super().__init__(scale=(1.0, 1.0), flip_p=1.0)


def parallax(center: torch.Tensor, view: torch.Tensor, dv: int) -> float:
    """The horizontal disparity (px per view step) aligning ``view`` with ``center``, by correlation."""
    best = None
    for s in np.arange(-3.0, 3.01, 0.25):
        shift = s * dv  # view(x + s dv) == center(x) at the right s
        xs = torch.arange(center.shape[-1], dtype=torch.float32) + shift
        x0, frac = xs.floor().long(), xs - xs.floor()
        ok = (x0 >= 0) & (x0 + 1 < center.shape[-1])
        sampled = view[..., x0[ok]] * (1 - frac[ok]) + view[..., (x0[ok] + 1)] * frac[ok]
        err = (sampled - center[..., ok]).abs().mean().item()
        best = (err, s) if best is None or err < best[0] else best
    return best[1]


def test_urbanlf_augment_flip_is_angular_correct_on_rendered_light_fields(tmp_path):
    root = write_urbanlf(tmp_path, {"train": 2}, size=(48, 48), seed=2, camouflage=False)
    plain = UrbanLF(root, views="cross5", normalize=False, num_classes=3)
    flipped = UrbanLF(root, views="cross5", normalize=False, num_classes=3, transform=FlipEverything())
    coords = plain.coords
    right = coords.index((4, 5))
    for i in range(2):
        a, b = plain[i], flipped[i]
        torch.testing.assert_close(b["views"], flip_views(a["views"], coords))
        assert torch.equal(b["label"], a["label"].flip(-1))
        # the background's parallax keeps its sign: slot "right of center" still shows the right view
        d = parallax(a["views"][0], a["views"][right], +1)
        assert abs(d) >= 0.75
        assert parallax(b["views"][0], b["views"][right], +1) == d
        # a width-only flip (CMNeXt's) would reverse it
        assert parallax(a["views"][0].flip(-1), a["views"][right].flip(-1), +1) == -d


def test_random_scale_crop_flip_pads_label_with_ignore_and_keeps_size(tmp_path):
    ds = UrbanLF(make_urbanlf(tmp_path, n=1), views="3x3", normalize=False,
                 transform=RandomScaleCropFlip(scale=(0.5, 0.5), flip_p=0.0, generator=torch.Generator().manual_seed(0)))  # fmt: skip
    s = ds[0]
    assert s["views"].shape == (9, 3, H, W) and s["label"].shape == (H, W)
    assert (s["label"] == 255).float().mean() >= 0.7  # three quarters of the crop is padding
    assert set(s["label"].unique().tolist()) <= set(range(14)) | {255}
    aug = UrbanLF(make_urbanlf(tmp_path / "b", n=1), views="cross5", augment=True)[0]
    assert aug["views"].shape == (5, 3, H, W) and aug["label"].shape == (H, W)


# ----------------------------------------------------------------------------- DUTLF-V2


def test_dutlf_focal_stack_sample(tmp_path):
    ds = DUTLFV2(make_dutlf(tmp_path), "train", representation="fs", views=5, normalize=False)
    assert ds.names == ["a01", "b02"] and len(ds) == 2
    s = ds[0]
    assert s["views"].shape == (5, 3, H, W) and s["representation"] == "fs" and s["name"] == "a01"
    assert s["slices"] == focal_indices(4) == [1, 4, 7, 10]
    got = rgb(s["views"])
    assert_colours(s["views"][:1], [(200, 200, 200)])  # the all-in-focus image (JPEG) first
    assert got[1:] == [(10 * k, 10 * k + 1, 10 * k + 2) for k in (1, 4, 7, 10)]  # slices in order
    mask = s["mask"]
    assert mask.dtype == torch.float32 and set(mask.unique().tolist()) == {0.0, 1.0}
    assert mask[:, : W // 2].all() and not mask[:, W // 2 :].any()
    assert focal_indices(12) == list(range(12)) and focal_indices(1) == [6]
    assert DUTLFV2(tmp_path, views=13, normalize=False)[0]["views"].shape[0] == 13


def test_dutlf_sai_sample_and_resize(tmp_path):
    root = make_dutlf(tmp_path, "test")
    ds = DUTLFV2(root, "test", representation="sai", views=5, normalize=False)
    s = ds[1]
    assert s["coords"] == view_set("cross5") and s["name"] == "b02"
    assert_colours(s["views"], [view_colour(u + 1, v + 1) for u, v in view_set("cross5")])
    r = DUTLFV2(root, "test", representation="sai", views="lf8", size=(6, 8))[0]
    assert r["views"].shape == (9, 3, 6, 8) and r["mask"].shape == (6, 8)
    assert r["mask"][:, :4].all() and not r["mask"][:, 4:].any()


def test_dutlf_augment_keeps_slice_order_and_flips_mask(tmp_path):
    root = make_dutlf(tmp_path)
    plain = DUTLFV2(root, views=5, normalize=False)[0]
    s = DUTLFV2(root, views=5, normalize=False, transform=FlipEverything())[0]
    torch.testing.assert_close(s["views"], plain["views"].flip(-1))  # same slice order, mirrored
    assert torch.equal(s["mask"], plain["mask"].flip(-1))
    sai = DUTLFV2(root, representation="sai", views=5, normalize=False, transform=FlipEverything())[0]
    assert_colours(sai["views"], [view_colour(u + 1, 10 - (v + 1)) for u, v in view_set("cross5")])
    aug = DUTLFV2(root, views=5, augment=True)[0]
    assert aug["views"].shape == (5, 3, H, W) and set(aug["mask"].unique().tolist()) <= {0.0, 1.0}


def _dut(tmp_path: Path) -> Path:
    return make_dutlf(tmp_path) / "Train"


@pytest.mark.parametrize(
    "damage, representation, error, match",
    [
        (lambda t: (t / "train_masks" / "a01.png").unlink(), "fs", FileNotFoundError, r"a01\.png: missing"),
        (lambda t: (t / "train_focals" / "a01.mat").unlink(), "fs", FileNotFoundError, r"a01\.mat: missing"),
        (lambda t: (t / "train_array" / "b02.jpg").unlink(), "sai", FileNotFoundError, r"b02\.jpg: missing"),
    ],
)
def test_dutlf_missing_files(tmp_path, damage, representation, error, match):
    damage(_dut(tmp_path))
    with pytest.raises(error, match=match):
        DUTLFV2(tmp_path, representation=representation)


@pytest.mark.parametrize(
    "damage, representation, match",
    [
        (lambda t: scipy.io.savemat(t / "train_focals" / "a01.mat", {"stack": np.zeros((H, W, 36), np.uint8)}),
         "fs", r"a01\.mat: no key 'img' in the \.mat file, found keys \['stack'\]"),
        (lambda t: scipy.io.savemat(t / "train_focals" / "a01.mat", {"img": np.zeros((H, W, 30), np.uint8)}),
         "fs", r"'img' has shape \(12, 16, 30\), expected H x W x 36"),
        (lambda t: scipy.io.savemat(t / "train_focals" / "a01.mat", {"img": np.zeros((H, W + 2, 36), np.uint8)}),
         "fs", "slices are 12x18, the image is 12x16"),
        (lambda t: scipy.io.savemat(t / "train_focals" / "a01.mat", {"img": np.zeros((H, W, 36))}),
         "fs", "dtype float64, expected uint8"),
        (lambda t: (t / "train_focals" / "a01.mat").write_bytes(b"garbage"), "fs", r"a01\.mat: unreadable"),
        (lambda t: Image.new("RGB", (9 * W + 1, 9 * H)).save(t / "train_array" / "a01.jpg"),
         "sai", "mosaic is 108x145, not divisible into 9x9 views"),
        (lambda t: Image.new("RGB", (9 * W, 9 * (H + 1))).save(t / "train_array" / "a01.jpg"),
         "sai", r"views are 13x16, the mask is 12x16; pass size=\(H, W\)"),
        (lambda t: Image.new("RGB", (W + 1, H)).save(t / "train_images" / "a01.jpg"), "fs", "image is 12x17, its mask is 12x16"),
        (lambda t: (t / "train_masks" / "a01.png").write_bytes(b"garbage"), "fs", r"a01\.png: unreadable mask"),
    ],
)  # fmt: skip
def test_dutlf_bad_files(tmp_path, damage, representation, match):
    damage(_dut(tmp_path))
    ds = DUTLFV2(tmp_path, representation=representation)
    with pytest.raises(DatasetError, match=match):
        ds[0]
    ds[1]


def test_dutlf_split_and_option_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"test_images: DUTLF-V2 images folder not found"):
        DUTLFV2(make_dutlf(tmp_path), "test")
    for f in (tmp_path / "Train" / "train_images").iterdir():
        f.unlink()
    with pytest.raises(DatasetError, match=r"train_images: no \.jpg images"):
        DUTLFV2(tmp_path, "train")
    with pytest.raises(FoPASMError, match="'train' or 'test'"):
        DUTLFV2(tmp_path, "val")
    with pytest.raises(FoPASMError, match="representation"):
        DUTLFV2(tmp_path, representation="mv")
    with pytest.raises(FoPASMError, match=r"int in 1\.\.13"):
        DUTLFV2(tmp_path, representation="fs", views=14)
    with pytest.raises(FoPASMError, match="no named SAI set"):
        DUTLFV2(tmp_path, representation="sai", views=4)
    with pytest.raises(FoPASMError, match="either transform= or augment"):
        DUTLFV2(tmp_path, transform=FlipEverything(), augment=True)


# ----------------------------------------------------------------------------- rendered sets


def test_loaders_read_rendered_sets(tmp_path):
    u = write_urbanlf(tmp_path / "u", {"train": 2, "val": 1}, size=(32, 32), seed=0, num_types=2)
    ds = UrbanLF(u, "val", views="lf33", num_classes=3)
    s = ds[0]
    assert s["views"].shape == (33, 3, 32, 32) and set(s["label"].unique().tolist()) <= {0, 1, 2}
    assert (s["label"] == 0).any() and (s["label"] > 0).any()
    with pytest.raises(DatasetError, match="outside 1..1"):
        UrbanLF(u, "val", num_classes=1)[0]
    d = write_dutlf(tmp_path / "d", {"train": 1, "test": 2}, size=(32, 32), seed=0)
    for rep in ("fs", "sai"):
        s = DUTLFV2(d, "test", representation=rep, views=5)[1]
        assert s["views"].shape == (5, 3, 32, 32) and 0 < s["mask"].mean() < 1


# ----------------------------------------------------------------------------- verify


def run_verify(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lfx.data", "verify", *args],
        check=False,
        cwd=EXAMPLES,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_verify_cli_on_good_and_broken_roots(tmp_path):
    u = write_urbanlf(tmp_path / "u", {"train": 2, "val": 1}, size=(24, 24), seed=0)
    res = run_verify(str(u), "--num-classes", "3")
    assert res.returncode == 0, res.stdout + res.stderr
    assert (
        "train: 2 samples" in res.stdout and "val: 1 samples" in res.stdout and "test: missing" in res.stdout
    )
    assert "views 24x24" in res.stdout and "label ids present [1, 2, 3]" in res.stdout and "OK" in res.stdout
    # with the UrbanLF class range a synthetic set passes too; with 2 classes id 3 is out of range
    (u / "train" / "Image2" / "3_7.png").unlink()
    np.save(u / "val" / "Image1" / "5_5_label.npy", np.full((24, 24), 17, np.uint8))
    res = run_verify(str(u), "--dataset", "urbanlf")
    assert res.returncode == 1
    assert "Image2: missing 1 of 81 views: 3_7.png" in res.stdout
    assert "5_5_label.npy: label ids [17] outside 1..14" in res.stdout

    d = make_dutlf(tmp_path / "d")
    res = run_verify(str(d))
    assert (
        res.returncode == 0
        and "train: 2 samples, images 12x16" in res.stdout
        and "test: missing" in res.stdout
    )
    scipy.io.savemat(d / "Train" / "train_focals" / "b02.mat", {"x": np.zeros(3)})
    (d / "Train" / "train_array" / "a01.jpg").unlink()
    res = run_verify(str(d), "--dataset", "dutlf")
    assert res.returncode == 1
    assert "b02.mat: no key 'img'" in res.stdout and "a01.jpg: missing" in res.stdout


def test_verify_unknown_root(tmp_path):
    assert "neither a UrbanLF root" in verify(tmp_path)[0]
    res = run_verify(str(tmp_path / "nope"))
    assert res.returncode == 1 and "no such folder" in res.stdout
