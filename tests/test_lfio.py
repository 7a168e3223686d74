"""examples/lfx/lfio: light fields read in the forms their makers store them, each written here from one
synthetic 9x9 light field, and the views read compared bit for bit with the UrbanLF-named folder's
(16-bit forms to within 1/255); the errors for names with two readings, missing views and even grids;
and the sign of HCI's disparity against ``fopasm.lightfield.refocus`` on a light field rendered with
HCI's camera geometry."""

from __future__ import annotations

import re
from pathlib import Path

import h5py
import numpy as np
import png
import pytest
import scipy.io
import tifffile
import torch
from scipy.ndimage import gaussian_filter
from lfx.lfio import InputError, ReadOptions, Spec, find_inputs, read_input
from PIL import Image

from fopasm.lightfield import refocus, view_set

H, W = 32, 36  # MiT needs >= 29 pixels: tests/test_predict.py predicts on these forms
LF = np.random.default_rng(0).integers(0, 256, (9, 9, H, W, 3), dtype=np.uint8)  # (U, V, H, W, C)
SPEC = Spec("seg", "sai", 2, view_set("3x3"), None, None)  # the center and its 8 neighbours


def views_of(path: Path, **options) -> torch.Tensor:
    opts = ReadOptions(**options)
    (item,) = find_inputs(path, SPEC, opts)
    return read_input(item, SPEC, opts)


def save_views(folder: Path, name, rows=range(9), cols=range(9), lf=LF, save=None) -> Path:
    """View ``(u, v)`` of ``lf`` for u in ``rows``, v in ``cols``, named ``name(i, j, u, v)`` (i, j: 0-based in the crop)."""
    folder.mkdir(parents=True)
    for i, u in enumerate(rows):
        for j, v in enumerate(cols):
            (save or (lambda p, a: Image.fromarray(a).save(p)))(folder / name(i, j, u, v), lf[u, v])
    return folder


def reference(center=(4, 4)) -> torch.Tensor:
    """The 3x3 views around ``center`` of ``LF`` as the readers return them: (9, 3, H, W) float32 in [0, 1]."""
    cu, cv = center
    return torch.stack([torch.from_numpy(LF[cu + u - 4, cv + v - 4].astype(np.float32) / 255).permute(2, 0, 1)
                        for u, v in SPEC.coords])


def save_png16(path: Path, a: np.ndarray) -> None:
    png.from_array(a.reshape(a.shape[0], -1), mode="RGB;16").save(str(path))


@pytest.fixture(scope="module")
def ref(tmp_path_factory) -> torch.Tensor:
    folder = save_views(tmp_path_factory.mktemp("urbanlf") / "lf", lambda i, j, u, v: f"{u + 1}_{v + 1}.png")
    views = views_of(folder)
    assert torch.equal(views, reference())  # the UrbanLF-named folder itself reads the light field exactly
    return views


FOLDERS = {  # name -> (file name of crop view (i, j) = LF view (u, v), rows, cols, read options)
    "hci": (lambda i, j, u, v: f"input_Cam{9 * i + j:03d}.png", range(9), range(9), {}),
    "prefixed 5x5": (lambda i, j, u, v: f"view_{i + 1:02d}_{j + 1:02d}.png", range(2, 7), range(2, 7), {}),
    "scene prefix": (lambda i, j, u, v: f"2067_{i + 1:02d}_{j + 1:02d}.png", range(9), range(9), {}),
    "3x3 crop at base 8": (lambda i, j, u, v: f"{u + 5:02d}_{v + 5:02d}.png", range(3, 6), range(3, 6), {}),
    "stanford": (lambda i, j, u, v: f"out_{i:02d}_{j:02d}_{-381.909271 + 13.7 * j:.6f}_{1103.376221 - 9.1 * i:.6f}_.png",
                 range(9), range(9), {}),
    "flat 7x7": (lambda i, j, u, v: f"image_{7 * i + j:03d}.png", range(1, 8), range(1, 8), {}),
    "flat 3x5 --grid": (lambda i, j, u, v: f"frame{5 * i + j + 1}.png", range(3, 6), range(2, 7), {"grid": (3, 5)}),
    "8x8 --center": (lambda i, j, u, v: f"{i}_{j}.png", range(8), range(8), {"center": (4, 4)}),
    "forced --names": (lambda i, j, u, v: f"v{i}x{j}.png", range(9), range(9), {"names": "v{u}x{v}.png"}),
}


@pytest.mark.parametrize("form", sorted(FOLDERS))
def test_view_folders_are_read_by_their_numbers(tmp_path, ref, form):
    name, rows, cols, options = FOLDERS[form]
    folder = save_views(tmp_path / "lf", name, rows, cols)
    Image.fromarray(LF[0, 0]).save(folder / "label.png")  # an unnumbered image is not a view
    assert torch.equal(views_of(folder, **options), ref)


def test_16_bit_png_and_tiff_and_grayscale_views(tmp_path, ref):
    low = np.random.default_rng(2).integers(0, 256, LF.shape, dtype=np.uint16)  # bits an 8-bit reader would lose
    lf16 = LF.astype(np.uint16) * 256 + low
    for ext, save in ((".png", save_png16), (".tif", lambda p, a: tifffile.imwrite(p, a))):
        folder = save_views(tmp_path / ext[1:], lambda i, j, u, v: f"{u}_{v}{ext}", lf=lf16, save=save)
        views = views_of(folder)
        expected = torch.from_numpy(np.stack([lf16[u, v] for u, v in SPEC.coords])).permute(0, 3, 1, 2) / 65535
        torch.testing.assert_close(views, expected.float(), atol=1e-7, rtol=0)  # full precision, not 8 bits
        assert (views - ref).abs().max() <= 1 / 255
    gray = LF[..., 0]
    folder = save_views(tmp_path / "gray", lambda i, j, u, v: f"{u}_{v}.png", lf=gray)
    views = views_of(folder)
    assert torch.equal(views, ref[:, :1].expand(-1, 3, -1, -1))
    folder = save_views(tmp_path / "gray16", lambda i, j, u, v: f"{u}_{v}.png", lf=gray.astype(np.uint16) * 257)
    torch.testing.assert_close(views_of(folder), views)


def write_mat73(path: Path, name: str, array: np.ndarray) -> None:
    """A MATLAB v7.3 file as MATLAB writes one: HDF5 behind a 512-byte header, the array column-major."""
    with h5py.File(path, "w", userblock_size=512) as f:
        f.create_dataset(name, data=np.ascontiguousarray(array.transpose(tuple(range(array.ndim))[::-1])))
        f[name].attrs["MATLAB_class"] = np.bytes_(str(array.dtype))
    with open(path, "r+b") as f:
        f.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Tue Dec 15 2026 HDF5 schema 1.00 .".ljust(128))


def write_h5(path: Path, name: str, array: np.ndarray) -> None:
    with h5py.File(path, "w") as f:
        f.create_dataset(name, data=array)


LF16W = np.concatenate([LF.astype(np.uint16) * 257, np.full((*LF.shape[:4], 1), 65535, np.uint16)], axis=-1)
ARRAYS = {  # form -> (file name, writer, options, exact)
    "h5 LF uvhwc uint8": ("lf.h5", lambda p: write_h5(p, "LF", LF), {}, True),
    "hdf5 light_field uvchw float": (
        "lf.hdf5", lambda p: write_h5(p, "light_field", LF.transpose(0, 1, 4, 2, 3) / np.float32(255)), {}, True),
    "mat v5 toolbox uint16 + weight": ("lf.mat", lambda p: scipy.io.savemat(p, {"LF": LF16W}), {}, False),
    "mat v7.3 lf uint8": ("lf73.mat", lambda p: write_mat73(p, "lf", LF), {}, True),
    "npy hwuvc float 0-255": ("lf.npy", lambda p: np.save(p, LF.transpose(2, 3, 0, 1, 4).astype(np.float64)), {}, True),
    "npz --key": ("lf.npz", lambda p: np.savez(p, depth=np.zeros((9, 9, H, W)), views=LF), {"key": "views"}, True),
    "npy --axes": ("lf.npy", lambda p: np.save(p, LF.transpose(4, 0, 1, 2, 3)), {"axes": "cuvhw"}, True),
}


@pytest.mark.parametrize("form", sorted(ARRAYS))
def test_array_files(tmp_path, ref, form):
    name, write, options, exact = ARRAYS[form]
    write(tmp_path / name)
    views = views_of(tmp_path / name, **options)
    if exact:
        assert torch.equal(views, ref)
    else:
        torch.testing.assert_close(views, ref, atol=1e-6, rtol=0)


def test_lenslet_and_mosaic_images(tmp_path, ref):
    lenslet = LF.transpose(2, 0, 3, 1, 4).reshape(H * 9, W * 9, 3)  # pixel (9 y + u, 9 x + v) = view (u, v) at (y, x)
    Image.fromarray(np.pad(lenslet, ((0, 5), (0, 3), (0, 0)))).save(tmp_path / "raw.png")  # a partial macro-pixel row
    assert torch.equal(views_of(tmp_path / "raw.png", lenslet=9), ref)
    mosaic = LF.transpose(0, 2, 1, 3, 4).reshape(9 * H, 9 * W, 3)
    Image.fromarray(mosaic).save(tmp_path / "mosaic.png")
    assert torch.equal(views_of(tmp_path / "mosaic.png"), ref)
    Image.fromarray(mosaic[: 5 * H, : 7 * W]).save(tmp_path / "small.png")  # 5 rows, 7 columns: center (2, 3)
    expected = torch.stack([ref.new_tensor(LF[2 + u - 4, 3 + v - 4] / 255.0).permute(2, 0, 1) for u, v in SPEC.coords])
    torch.testing.assert_close(views_of(tmp_path / "small.png", grid=(5, 7)), expected)


# ----------------------------------------------------------------------------- errors, one line each


def error_of(path: Path, **options) -> str:
    with pytest.raises(InputError) as info:
        views_of(path, **options)
    message = str(info.value)
    assert "\n" not in message
    return message


def test_names_with_two_readings_list_both_and_the_flag(tmp_path):
    folder = save_views(tmp_path / "lf", lambda i, j, u, v: f"view_{u}_{v}.png")
    save_views(tmp_path / "masks", lambda i, j, u, v: f"mask_{u}_{v}.png")
    for p in (tmp_path / "masks").iterdir():
        p.rename(folder / p.name)
    message = error_of(folder)
    assert "admit 2 readings" in message and "mask_{u}_{v}.png" in message and "view_{u}_{v}.png" in message
    assert "--names" in message
    assert torch.equal(views_of(folder, names="view_{u}_{v}.png"), reference())
    scenes = save_views(tmp_path / "scenes", lambda i, j, u, v: f"lf_1_{u}_{v}.png")
    save_views(tmp_path / "two", lambda i, j, u, v: f"lf_2_{u}_{v}.png", lf=LF[::-1])
    for p in (tmp_path / "two").iterdir():
        p.rename(scenes / p.name)
    message = error_of(scenes)
    assert "3 number fields that repeat" in message and "--names 'lf_*_{u}_{v}.png'" in message
    assert torch.equal(views_of(scenes, names="lf_1_{u}_{v}.png"), reference())


def test_missing_view_even_grid_and_unsquare_series_name_what_to_do(tmp_path):
    hci = save_views(tmp_path / "hci", FOLDERS["hci"][0])
    (hci / "input_Cam041.png").unlink()
    message = error_of(hci)
    assert re.search(r"no view input_Cam041\.png, which the checkpoint needs at offset \(\+0, \+1\).*9x9 views "
                     r"input_Cam\{i\}\.png .*80 of 81 present", message), message
    even = save_views(tmp_path / "even", FOLDERS["8x8 --center"][0], range(8), range(8))
    assert "8x8 grid" in error_of(even) and "--center U V" in error_of(even)
    crop = save_views(tmp_path / "crop", lambda i, j, u, v: f"{u:02d}_{v:02d}.png", range(4, 6), range(4, 6))
    assert "--center 1 1" in error_of(crop) and "no view 03_03.png" in error_of(crop, center=(0, 0))
    series = save_views(tmp_path / "series", lambda i, j, u, v: f"Cam_{5 * i + j:03d}.png", range(3), range(5))
    assert "--grid U V" in error_of(series) and "--layout files" in error_of(series)
    np.save(tmp_path / "cube.npy", np.zeros((5, 5, 5, 5, 3), np.uint8))
    assert "--axes" in error_of(tmp_path / "cube.npy")
    (tmp_path / "bad.h5").write_bytes(b"not hdf5")
    assert "bad.h5: unreadable .h5 file" in error_of(tmp_path / "bad.h5")


# ----------------------------------------------------------------------------- geometry against HCI


def test_hci_disparity_is_refocus_alpha_negated(tmp_path):
    """HCI's cameras sit on a grid, row u downwards and column v rightwards, input_Cam{9u+v}; their
    sensors are shifted so the focal plane Z0 has disparity 0, and a plane at depth Z has HCI disparity
    d = f b (1/Z - 1/Z0): positive when nearer. Rendered from that geometry, read through lfio, the
    photo-consistent refocus shear is alpha = -d."""
    rng = np.random.default_rng(1)
    size, f_b, z0 = 64, 800.0, 100.0
    tex = torch.from_numpy(gaussian_filter(rng.random((3, size, size)), (0, 1.5, 1.5)).astype(np.float32))
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    for depth in (80.0, 160.0):  # nearer than the focal plane, then farther
        d = f_b * (1 / depth - 1 / z0)
        folder = tmp_path / f"z{depth:g}"
        folder.mkdir()
        ys, xs = torch.meshgrid(torch.arange(size, dtype=torch.float32), torch.arange(size, dtype=torch.float32), indexing="ij")
        for u in range(9):
            for v in range(9):
                # camera (u, v) sits at (b (v - 4), b (u - 4)) (x right, y down); the plane's point seen at (y, x)
                # in the center view projects to (y - d (u - 4), x - d (v - 4)) in it (pinhole, shifted sensor)
                grid = torch.stack([(xs + d * (v - 4)) / (size - 1) * 2 - 1, (ys + d * (u - 4)) / (size - 1) * 2 - 1], -1)
                view = torch.nn.functional.grid_sample(tex[None], grid[None], align_corners=True, padding_mode="border")[0]
                pixels = (view.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                Image.fromarray(pixels).save(folder / f"input_Cam{9 * u + v:03d}.png")
        spec = Spec("seg", "sai", 2, view_set("lf80"), None, None)
        (item,) = find_inputs(folder, spec)
        views = read_input(item, spec)
        lf = torch.zeros(9, 9, 3, size, size)
        for (u, v), view in zip(spec.coords, views):
            lf[u, v] = view
        alphas = torch.linspace(-4, 4, 81)
        inner = (slice(None), slice(None), slice(16, -16), slice(16, -16))
        cost = (refocus(lf**2, alphas) - refocus(lf, alphas) ** 2)[inner].mean(dim=(1, 2, 3))
        best = float(alphas[cost.argmin()])
        assert abs(best - (-d)) <= 0.1, (d, best)
