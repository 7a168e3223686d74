"""examples/predict_lfx.py on light fields written in the layouts users have (UrbanLF folder, HCI 4D
benchmark folder, row_col folders, a DUTLF-V2 mosaic, a focal-stack .mat, and every form of
tests/test_lfio.py), with checkpoints of 2-step training runs of the two scripts: view selection per
layout, output sizes, what checkpoints record, a batch that survives a bad input, and one-line errors."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import predict_lfx
import pytest
import scipy.io
import test_lfio
import tifffile
import torch
import train_lfx_dutlf
import train_lfx_urbanlf
from PIL import Image

from fopasm.lightfield import view_set

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SCRIPT = EXAMPLES / "predict_lfx.py"
TINY = ["--size", "32", "32", "--num-samples", "6", "--batch-size", "2", "--epochs", "1", "--max-steps", "2",
        "--num-figures", "1", "--threads", "1"]
H, W = 40, 56  # native size of the fixtures: not the training size (32x32), not a multiple of 32
CROSS5 = view_set("cross5")


@pytest.fixture(scope="session")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    """best.pt of a 2-step run each: segmentation (cross5 SAIs), SOD on SAIs (5) and on focal stacks (5)."""
    root = tmp_path_factory.mktemp("runs")
    cache = ["--data-cache", str(root / "data")]
    train_lfx_urbanlf.main([*TINY, *cache, "--out", str(root / "seg")])
    train_lfx_dutlf.main([*TINY, *cache, "--representation", "sai", "--out", str(root / "sai")])
    train_lfx_dutlf.main([*TINY, *cache, "--representation", "fs", "--out", str(root / "fs")])
    return {name: root / name / "best.pt" for name in ("seg", "sai", "fs")}


# ----------------------------------------------------------------------------- fixtures in each layout


def colour(u: int, v: int) -> tuple[int, int, int]:
    """Grid view (u, v) (0-based, in the file's own grid) is painted (20 u + 10, 20 v + 10, 90)."""
    return (20 * u + 10, 20 * v + 10, 90)


def paint(u: int, v: int, size=(H, W)) -> np.ndarray:
    return np.broadcast_to(np.array(colour(u, v), dtype=np.uint8), (*size, 3)).copy()


def write_grid(folder: Path, name, grid=(9, 9), size=(H, W)) -> Path:
    folder.mkdir(parents=True)
    for u in range(grid[0]):
        for v in range(grid[1]):
            Image.fromarray(paint(u, v, size)).save(folder / name(u, v))
    return folder


LAYOUTS = {  # layout -> (file name of 0-based grid view (u, v), grid, the pattern detected)
    "urbanlf": (lambda u, v: f"{u + 1}_{v + 1}.png", (9, 9), "{u}_{v}.png"),
    "hci": (lambda u, v: f"input_Cam{9 * u + v:03d}.png", (9, 9), "input_Cam{i}.png"),
    "rowcol": (lambda u, v: f"{u:03d}_{v:03d}.png", (9, 9), "{u}_{v}.png"),  # 0-based, zero-padded
}


def write_mosaic(path: Path, size=(H, W)) -> Path:
    tiles = np.concatenate([np.concatenate([paint(u, v, size) for v in range(9)], 1) for u in range(9)], 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(tiles).save(path, quality=95)
    return path


def write_focal(path: Path, size=(H, W), aif: Path | None = None) -> Path:
    """12 slices, slice k painted (10 k, 200 - 10 k, 30); the all-in-focus image (250, 250, 250) at ``aif``."""
    img = np.concatenate([np.broadcast_to(np.array([10 * k, 200 - 10 * k, 30], np.uint8), (*size, 3))
                          for k in range(12)], axis=2)
    path.parent.mkdir(parents=True, exist_ok=True)
    scipy.io.savemat(path, {"img": np.ascontiguousarray(img)})
    if aif is not None:
        aif.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.full((*size, 3), 250, np.uint8)).save(aif)
    return path


def spec_of(checkpoint: Path) -> predict_lfx.Spec:
    return predict_lfx.load_model(checkpoint, torch.device("cpu"))[1]


def centre_colours(views: torch.Tensor) -> list[tuple[int, ...]]:
    """The centre pixel of each view (read in [0, 1]) in 0..255."""
    return [tuple(round(255 * float(x)) for x in views[i, :, H // 2, W // 2]) for i in range(views.shape[0])]


# ----------------------------------------------------------------------------- which views are read


def test_checkpoints_say_task_representation_and_views(checkpoints):
    seg, sai, fs = (spec_of(checkpoints[k]) for k in ("seg", "sai", "fs"))
    expected = ("seg", "sai", 1 + train_lfx_urbanlf.SYN_TYPES, CROSS5, None)
    assert (seg.task, seg.representation, seg.num_classes, seg.coords, seg.size) == expected
    assert (sai.task, sai.representation, sai.coords, sai.size) == ("sod", "sai", CROSS5, (32, 32))
    assert (fs.task, fs.representation, fs.slices, fs.size) == ("sod", "fs", [1, 4, 7, 10], (32, 32))


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_sai_layouts_are_detected_and_read_center_first(tmp_path, checkpoints, layout):
    name, grid, pattern = LAYOUTS[layout]
    folder = write_grid(tmp_path / "lf", name, grid)
    assert predict_lfx.detect_views(folder).pattern == pattern
    (item,) = predict_lfx.find_inputs(folder, spec_of(checkpoints["seg"]))
    views = predict_lfx.read_input(item, spec_of(checkpoints["seg"]))
    assert views.shape == (5, 3, H, W) and views.dtype == torch.float32
    assert centre_colours(views) == [colour(u, v) for u, v in CROSS5]


def test_rowcol_one_based_and_other_grids_are_taken_around_their_center(tmp_path, checkpoints):
    spec = spec_of(checkpoints["seg"])
    one = write_grid(tmp_path / "one", lambda u, v: f"{u + 1}_{v + 1}.jpg", (9, 9))  # 1-based, not UrbanLF's .png
    assert predict_lfx.detect_views(one).pattern == "{u}_{v}.jpg"
    got = centre_colours(predict_lfx.read_input(predict_lfx.Item(one, "views", Path("one")), spec))
    assert all(abs(a - b) <= 3 for g, e in zip(got, [colour(u, v) for u, v in CROSS5]) for a, b in zip(g, e))
    small = write_grid(tmp_path / "small", lambda u, v: f"{u}_{v}.png", (5, 7))  # center (2, 3)
    views = predict_lfx.read_input(predict_lfx.Item(small, "views", Path("small")), spec)
    assert centre_colours(views) == [colour(2 + u - 4, 3 + v - 4) for u, v in CROSS5]


def test_mosaic_and_focal_stack_are_read_as_the_loaders_build_samples(tmp_path, checkpoints):
    views = predict_lfx.read_input(predict_lfx.Item(write_mosaic(tmp_path / "m.jpg"), "image", Path("m")),
                                   spec_of(checkpoints["sai"]))
    got = centre_colours(views)
    assert all(abs(a - b) <= 4 for g, e in zip(got, [colour(u, v) for u, v in CROSS5]) for a, b in zip(g, e))
    mat = write_focal(tmp_path / "Test" / "test_focals" / "x.mat", aif=tmp_path / "Test" / "test_images" / "x.jpg")
    views = predict_lfx.read_input(predict_lfx.Item(mat, "focal", Path("x")), spec_of(checkpoints["fs"]))
    assert views.shape == (5, 3, H, W)
    assert all(abs(a - 250) <= 2 for a in centre_colours(views)[0])  # the all-in-focus image first
    assert centre_colours(views)[1:] == [(10 * k, 200 - 10 * k, 30) for k in (1, 4, 7, 10)]


# ----------------------------------------------------------------------------- the command


def read_png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im).copy()


def test_segmentation_outputs_at_native_size_for_every_layout(tmp_path, checkpoints):
    inputs = tmp_path / "in"
    for layout, (name, grid, _) in LAYOUTS.items():
        write_grid(inputs / layout, name, grid)
    write_mosaic(inputs / "more" / "mosaic.jpg", size=(36, 44))  # a subfolder, another size
    out = tmp_path / "out"
    assert predict_lfx.main(["--checkpoint", str(checkpoints["seg"]), "--input", str(inputs), "--out", str(out),
                             "--id-offset", "1"]) == 0
    for rel, size in [("hci", (H, W)), ("rowcol", (H, W)), ("urbanlf", (H, W)), ("more/mosaic", (36, 44))]:
        label, over = read_png(out / f"{rel}.png"), read_png(out / "overlays" / f"{rel}.png")
        assert label.shape == size and label.dtype == np.uint8 and set(np.unique(label)) <= {1, 2, 3}
        assert over.shape == (*size, 3)


def test_one_sample_folder_is_one_input(tmp_path, checkpoints):
    folder = write_grid(tmp_path / "Image7", LAYOUTS["urbanlf"][0])
    assert predict_lfx.main(["--checkpoint", str(checkpoints["seg"]), "--input", str(folder),
                             "--out", str(tmp_path / "out")]) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["Image7.png", "overlays"]
    assert read_png(tmp_path / "out" / "Image7.png").max() <= 2


def test_sod_on_mosaics_and_focal_stacks_at_native_size(tmp_path, checkpoints):
    write_mosaic(tmp_path / "m" / "a.jpg")
    assert predict_lfx.main(["--checkpoint", str(checkpoints["sai"]), "--input", str(tmp_path / "m" / "a.jpg"),
                             "--out", str(tmp_path / "o1")]) == 0
    assert read_png(tmp_path / "o1" / "a.png").shape == (H, W)
    root = tmp_path / "DUTLF-V2" / "Test"  # the DUTLF-V2 layout: images, masks and mosaics are skipped
    write_focal(root / "test_focals" / "b.mat", size=(36, 44), aif=root / "test_images" / "b.jpg")
    write_mosaic(root / "test_array" / "b.jpg", size=(36, 44))
    Image.fromarray(np.zeros((36, 44), np.uint8)).save((root / "test_masks").mkdir() or root / "test_masks" / "b.png")
    write_focal(tmp_path / "DUTLF-V2" / "c.mat", aif=tmp_path / "DUTLF-V2" / "c.png")  # all-in-focus beside it
    out = tmp_path / "o2"
    assert predict_lfx.main(["--checkpoint", str(checkpoints["fs"]), "--input", str(tmp_path / "DUTLF-V2"),
                             "--out", str(out)]) == 0
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*.png")) == [
        "Test/test_focals/b.png", "c.png", "overlays/Test/test_focals/b.png", "overlays/c.png"]
    assert read_png(out / "Test" / "test_focals" / "b.png").shape == (36, 44)
    assert read_png(out / "c.png").shape == (H, W)
    assert read_png(out / "overlays" / "c.png").shape == (H, W, 3)


def _corrupt_view(tmp: Path) -> tuple[Path, str]:
    folder = write_grid(tmp / "lf", LAYOUTS["urbanlf"][0])
    (folder / "5_6.png").write_bytes(b"not a png")
    return folder, r"5_6\.png: unreadable image"


def _missing_view(tmp: Path) -> tuple[Path, str]:
    folder = write_grid(tmp / "lf", LAYOUTS["hci"][0])
    (folder / "input_Cam041.png").unlink()
    return folder, r"lf: no view input_Cam041\.png, which the checkpoint needs at offset \(\+0, \+1\)"


def _bad_mosaic(tmp: Path) -> tuple[Path, str]:
    path = tmp / "m.png"
    Image.fromarray(np.zeros((50, 50, 3), np.uint8)).save(path)
    return path, r"m\.png: mosaic is 50x50, not divisible into 9x9 views"


def _focal_for_sai(tmp: Path) -> tuple[Path, str]:
    return write_focal(tmp / "x.mat", aif=tmp / "x.jpg"), r"x\.mat: a focal stack, but the checkpoint takes"


def _too_small(tmp: Path) -> tuple[Path, str]:
    return write_grid(tmp / "lf", LAYOUTS["urbanlf"][0], size=(16, 16)), r"lf: views H=16 is too small"


def _nothing(tmp: Path) -> tuple[Path, str]:
    (tmp / "empty").mkdir()
    (tmp / "empty" / "notes.txt").write_text("x")
    return tmp / "empty", r"empty: no light field found, expected a folder of views"


def _two_readings(tmp: Path) -> tuple[Path, str]:
    folder = write_grid(tmp / "lf", lambda u, v: f"view_{u}_{v}.png", (3, 3))
    for p in list(folder.iterdir()):
        (folder / p.name.replace("view", "depth")).write_bytes(p.read_bytes())
    return folder, r"lf: the file names admit 2 readings: .*; pick one with --names"


@pytest.mark.parametrize("make", [_corrupt_view, _missing_view, _bad_mosaic, _focal_for_sai, _too_small, _nothing,
                                  _two_readings])
def test_bad_inputs_give_one_line_naming_the_file(tmp_path, checkpoints, capsys, make):
    path, match = make(tmp_path)
    code = predict_lfx.main(["--checkpoint", str(checkpoints["seg"]), "--input", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and err.startswith("error: "), err
    assert re.search(match, err), err


def test_focal_stack_without_all_in_focus_and_forced_layout(tmp_path, checkpoints, capsys):
    mat = write_focal(tmp_path / "train_focals" / "y.mat")
    assert predict_lfx.main(["--checkpoint", str(checkpoints["fs"]), "--input", str(mat), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "y.mat: no all-in-focus image" in err and str(tmp_path / "train_images" / "y.jpg") in err
    folder = write_grid(tmp_path / "zero", LAYOUTS["rowcol"][0])
    args = ["--checkpoint", str(checkpoints["seg"]), "--input", str(folder), "--out", str(tmp_path / "o")]
    assert predict_lfx.main([*args, "--layout", "hci"]) == 2  # 000_000.png is not HCI's naming
    assert "zero: no file named as input_Cam{i}.png (found 000_000.png" in capsys.readouterr().err
    assert predict_lfx.main([*args, "--layout", "rowcol"]) == 0
    scenes = tmp_path / "scenes"  # a forced naming applies to the light fields in a folder of them
    write_grid(scenes / "a", lambda u, v: f"v{u}x{v}.png")
    write_grid(scenes / "b", lambda u, v: f"v{u}x{v}.png")
    assert predict_lfx.main([*args[:2], "--input", str(scenes), "--out", str(tmp_path / "o2"),
                             "--names", "v{u}x{v}.png"]) == 0
    assert sorted(p.name for p in (tmp_path / "o2").glob("*.png")) == ["a.png", "b.png"]
    lfs = tmp_path / "lfs"  # numbered mosaics: a series that spans no square grid of views
    for k in range(1, 5):
        write_mosaic(lfs / f"lf{k}.png")
    args = [*args[:2], "--input", str(lfs), "--out", str(tmp_path / "o3")]
    assert predict_lfx.main(args) == 2
    assert "4 numbered images (lf1.png .. lf4.png) do not span a square grid of 3x3" in capsys.readouterr().err
    assert predict_lfx.main([*args, "--layout", "files"]) == 0
    assert sorted(p.name for p in (tmp_path / "o3").glob("*.png")) == [f"lf{k}.png" for k in range(1, 5)]


def test_command_line_error_is_one_line_exit_2_and_debug_shows_the_traceback(tmp_path, checkpoints):
    path, _ = _bad_mosaic(tmp_path)
    args = ["--checkpoint", str(checkpoints["seg"]), "--input", str(path), "--out", str(tmp_path / "o")]
    run = subprocess.run([sys.executable, str(SCRIPT), *args, "--threads", "1"], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 2 and run.stderr.splitlines() == [
        f"error: {path}: mosaic is 50x50, not divisible into 9x9 views (--grid U V for another grid, --lenslet N "
        "for a lenslet image)"], run.stderr
    with pytest.raises(predict_lfx.InputError, match="not divisible into 9x9 views"):
        predict_lfx.main([*args, "--debug"])


def test_unusable_checkpoint_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    for ckpt, match in [(bad, "unreadable checkpoint"), (tmp_path / "none.pt", "no such checkpoint")]:
        assert predict_lfx.main(["--checkpoint", str(ckpt), "--input", str(tmp_path), "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {ckpt}: {match}") and err.count("\n") == 1, err


# ----------------------------------------------------------------------------- what checkpoints record


def test_checkpoint_config_records_what_the_model_takes(checkpoints):
    seg = torch.load(checkpoints["seg"], weights_only=True)["config"]["inference"]
    assert seg == {"task": "seg", "num_classes": 2, "class_names": list(train_lfx_urbanlf.SYN_CLASSES),
                   "representation": "sai", "angular": [9, 9], "coords": [list(c) for c in CROSS5], "slices": None,
                   "input_size": None, "normalization": {"scale": "stored bit depth to [0, 1]",
                                                         "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225],
                                                         "aux_norm": "imagenet"}}
    fs = torch.load(checkpoints["fs"], weights_only=True)["config"]["inference"]
    assert (fs["task"], fs["class_names"], fs["representation"], fs["coords"], fs["slices"], fs["input_size"]) == (
        "sod", ["salient object"], "fs", None, [1, 4, 7, 10], [32, 32])
    spec = spec_of(checkpoints["seg"])
    assert (spec.class_names, spec.offsets, spec.aux_norm) == (list(train_lfx_urbanlf.SYN_CLASSES),
                                                               [(0, 0), (-1, 0), (0, -1), (0, 1), (1, 0)], "imagenet")


def test_a_checkpoint_without_the_record_still_predicts_the_same(tmp_path, checkpoints, capsys):
    ckpt = torch.load(checkpoints["seg"], weights_only=True)
    del ckpt["config"]["inference"]  # as checkpoints were written before it was recorded
    torch.save(ckpt, tmp_path / "old.pt")
    folder = write_grid(tmp_path / "lf", LAYOUTS["hci"][0])
    for name, ckpt_path in (("new", checkpoints["seg"]), ("old", tmp_path / "old.pt")):
        assert predict_lfx.main(["--checkpoint", str(ckpt_path), "--input", str(folder),
                                 "--out", str(tmp_path / name)]) == 0
    err = capsys.readouterr().err
    assert f"note: {tmp_path / 'old.pt'} records no inference config" in err and err.count("note:") == 1
    assert np.array_equal(read_png(tmp_path / "old" / "lf.png"), read_png(tmp_path / "new" / "lf.png"))


# ----------------------------------------------------------------------------- every form, and a batch


def write_forms(root: Path) -> dict[str, bool]:
    """Every detected form of tests/test_lfio.py under ``root``, each as its output name -> whether it
    holds exactly the views of the ``urbanlf`` folder (8-bit) rather than to within 1/255 (16-bit)."""
    forms = {"urbanlf": True}
    test_lfio.save_views(root / "urbanlf", lambda i, j, u, v: f"{u + 1}_{v + 1}.png")
    for k, (form, (name, rows, cols, options)) in enumerate(test_lfio.FOLDERS.items()):
        if not options:
            test_lfio.save_views(root / f"folder{k}", name, rows, cols)
            forms[f"folder{k}"] = True
    for k, (form, (name, write, options, exact)) in enumerate(test_lfio.ARRAYS.items()):
        if not options:
            (root / f"array{k}").mkdir()
            write(root / f"array{k}" / name)
            forms[f"array{k}/{Path(name).stem}"] = exact
    lf16 = test_lfio.LF.astype(np.uint16) * 257
    test_lfio.save_views(root / "png16", lambda i, j, u, v: f"{u}_{v}.png", lf=lf16, save=test_lfio.save_png16)
    test_lfio.save_views(root / "tif16", lambda i, j, u, v: f"{u}_{v}.tif", lf=lf16, save=tifffile.imwrite)
    test_lfio.save_views(root / "gray", lambda i, j, u, v: f"{u}_{v}.png", lf=test_lfio.LF[..., 0])
    mosaic = test_lfio.LF.transpose(0, 2, 1, 3, 4).reshape(9 * test_lfio.H, 9 * test_lfio.W, 3)
    Image.fromarray(mosaic).save(root / "mosaic.png")
    return {**forms, "png16": False, "tif16": False, "gray": False, "mosaic": True}


def test_every_form_is_predicted_at_native_size(tmp_path, checkpoints, capsys):
    forms = write_forms(tmp_path / "in")
    args = ["--checkpoint", str(checkpoints["seg"]), "--out", str(tmp_path / "out")]
    assert predict_lfx.main([*args, "--input", str(tmp_path / "in")]) == 0
    assert capsys.readouterr().out.strip().startswith(f"{len(forms)} predicted, 0 skipped")
    reference = read_png(tmp_path / "out" / "urbanlf.png")
    assert reference.shape == (test_lfio.H, test_lfio.W)
    for name, exact in forms.items():
        label = read_png(tmp_path / "out" / f"{name}.png")
        assert label.shape == reference.shape, name
        assert not exact or np.array_equal(label, reference), name  # the same views, the same prediction
    lenslet = test_lfio.LF.transpose(2, 0, 3, 1, 4).reshape(9 * test_lfio.H, 9 * test_lfio.W, 3)
    Image.fromarray(lenslet).save(tmp_path / "raw.png")
    flagged = {name: (rows, cols, options) for name, (_, rows, cols, options) in test_lfio.FOLDERS.items() if options}
    runs = [(tmp_path / "raw.png", ["--lenslet", "9"], True)]
    for k, (form, (name, rows, cols, options)) in enumerate(test_lfio.FOLDERS.items()):
        if options:
            folder = test_lfio.save_views(tmp_path / f"flagged{k}", name, rows, cols)
            flag, value = next(iter(options.items()))
            runs.append((folder, [f"--{flag}", *(str(x) for x in np.atleast_1d(value))], True))
    for k, (form, (name, write, options, exact)) in enumerate(test_lfio.ARRAYS.items()):
        if options:
            write(tmp_path / f"a{k}{Path(name).suffix}")
            flag, value = next(iter(options.items()))
            runs.append((tmp_path / f"a{k}{Path(name).suffix}", [f"--{flag}", value], exact))
    assert len(runs) == 1 + len(flagged) + 2
    for path, flags, exact in runs:
        out = tmp_path / "flagged_out"
        assert predict_lfx.main([*args[:2], "--out", str(out), "--input", str(path), *flags]) == 0, flags
        label = read_png(out / f"{path.stem}.png")
        assert label.shape == reference.shape and (not exact or np.array_equal(label, reference)), flags


def test_a_batch_skips_what_it_cannot_read_and_says_so(tmp_path, checkpoints, capsys):
    inputs = tmp_path / "in"
    write_grid(inputs / "good1", LAYOUTS["urbanlf"][0])
    write_grid(inputs / "good2", LAYOUTS["hci"][0])
    (inputs / "broken.h5").write_bytes(b"not an HDF5 file")
    two = write_grid(inputs / "two", lambda u, v: f"view_{u}_{v}.png", (3, 3))
    for p in list(two.iterdir()):
        (two / p.name.replace("view", "mask")).write_bytes(p.read_bytes())
    args = ["--checkpoint", str(checkpoints["seg"]), "--input", str(inputs), "--out", str(tmp_path / "out")]
    assert predict_lfx.main(args) == 1
    captured = capsys.readouterr()
    skipped = [line for line in captured.err.splitlines() if line.startswith("skipped ")]
    assert len(skipped) == 2, captured.err
    assert skipped[0].startswith(f"skipped {inputs / 'broken.h5'}: unreadable .h5 file")
    assert skipped[1].startswith(f"skipped {two}: the file names admit 2 readings") and "--names" in skipped[1]
    assert captured.out.strip().startswith("2 predicted, 2 skipped")
    assert read_png(tmp_path / "out" / "good1.png").shape == (H, W) and (tmp_path / "out" / "good2.png").is_file()
    assert predict_lfx.main([*args, "--fail-fast"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {inputs / 'broken.h5'}: unreadable .h5 file"), err
