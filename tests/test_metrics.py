"""Tests of lfx.metrics: UrbanLF segmentation metrics and SOD metrics against pysodmetrics 1.6.2."""

from __future__ import annotations

import math
import warnings

import numpy as np
import py_sod_metrics as psm
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from lfx.metrics import SegMetrics, SODMetrics, prepare_sod_prediction

# ---------------------------------------------------------------------------------------------------
# Segmentation
# ---------------------------------------------------------------------------------------------------

# 2x4 image, K = 3, one ignored pixel. (gt, pred) pairs read row by row:
# (0,0) (0,1) (1,1) (1,1) / (2,2) (2,0) (255,-) (0,0)
HAND_TARGET = torch.tensor([[[0, 0, 1, 1], [2, 2, 255, 0]]])
HAND_PRED = torch.tensor([[[0, 1, 1, 1], [2, 0, 2, 0]]])
# rows = GT class, columns = predicted class
HAND_CONFUSION = torch.tensor([[2, 1, 0], [0, 2, 0], [1, 0, 1]])
# tp = (2, 2, 1); GT counts (3, 2, 2); predicted counts (3, 3, 1); 7 labelled pixels
# IoU = tp / (gt + pred - tp) = (2/4, 2/3, 1/2); class acc = tp / gt = (2/3, 1, 1/2)
HAND_IOU = [1 / 2, 2 / 3, 1 / 2]
HAND_ACC = [2 / 3, 1.0, 1 / 2]
HAND_MIOU = 100 * (1 / 2 + 2 / 3 + 1 / 2) / 3  # = 100 * 5/9
HAND_MACC = 100 * (2 / 3 + 1 + 1 / 2) / 3  # = 100 * 13/18
HAND_PIXACC = 100 * 5 / 7
HAND_FWIOU = 100 * (3 / 7 * 1 / 2 + 2 / 7 * 2 / 3 + 2 / 7 * 1 / 2)  # = 100 * 23/42


def test_seg_hand_computed_case():
    m = SegMetrics(3)
    m.update(HAND_PRED, HAND_TARGET)
    assert torch.equal(m.confusion, HAND_CONFUSION)
    out = m.compute()
    assert out["mIoU"] == pytest.approx(100 * 5 / 9) == pytest.approx(HAND_MIOU)
    assert out["mAcc"] == pytest.approx(100 * 13 / 18) == pytest.approx(HAND_MACC)
    assert out["Acc"] == pytest.approx(HAND_PIXACC)
    assert out["fwIoU"] == pytest.approx(100 * 23 / 42) == pytest.approx(HAND_FWIOU)
    assert out["IoU"] == pytest.approx([100 * v for v in HAND_IOU])
    assert out["class_acc"] == pytest.approx([100 * v for v in HAND_ACC])


def test_seg_ignore_index():
    m = SegMetrics(3)
    pred = HAND_PRED.clone()
    pred[0, 1, 2] = 1  # the ignored pixel's prediction must not matter
    m.update(pred, HAND_TARGET)
    m.update(torch.zeros(2, 3, 5, dtype=torch.long), torch.full((2, 3, 5), 255))  # all ignored: adds nothing
    assert torch.equal(m.confusion, HAND_CONFUSION)

    other = SegMetrics(3, ignore_index=-1)
    other.update(HAND_PRED, torch.where(HAND_TARGET == 255, -1, HAND_TARGET))
    assert torch.equal(other.confusion, HAND_CONFUSION)
    with pytest.raises(ValueError, match="255"):  # 255 is no longer ignored, so it is out of range
        other.update(HAND_PRED, HAND_TARGET)


def test_seg_absent_class_rule():
    m = SegMetrics(4)  # class 3 has neither GT nor prediction
    m.update(HAND_PRED, HAND_TARGET)
    nan_rule = m.compute()
    assert nan_rule["mIoU"] == pytest.approx(HAND_MIOU) and nan_rule["mAcc"] == pytest.approx(HAND_MACC)
    assert math.isnan(nan_rule["IoU"][3]) and math.isnan(nan_rule["class_acc"][3])
    zero_rule = m.compute(absent="zero")  # CMNeXt: mean over all 4 classes with the absent one as 0
    assert zero_rule["mIoU"] == pytest.approx(100 * (5 / 3) / 4)
    assert zero_rule["mAcc"] == pytest.approx(100 * (13 / 6) / 4)
    assert zero_rule["IoU"][3] == 0 and zero_rule["class_acc"][3] == 0
    assert zero_rule["Acc"] == nan_rule["Acc"] == pytest.approx(HAND_PIXACC)
    default_zero = SegMetrics(4, absent="zero")
    default_zero.update(HAND_PRED, HAND_TARGET)
    assert default_zero.compute() == zero_rule

    # predicted but absent from the GT: IoU 0 under both rules (union > 0), accuracy undefined
    pred = HAND_PRED.clone()
    pred[0, 0, 0] = 3  # GT 0 predicted as 3
    m = SegMetrics(4)
    m.update(pred, HAND_TARGET)
    for rule in ("nan", "zero"):
        out = m.compute(absent=rule)
        assert out["IoU"][3] == 0
        assert out["IoU"][0] == pytest.approx(100 * 1 / 4)  # tp 1, gt 3, pred 2
    assert math.isnan(m.compute()["class_acc"][3])
    assert m.compute()["mIoU"] == pytest.approx(100 * (1 / 4 + 2 / 3 + 1 / 2 + 0) / 4)
    with pytest.raises(ValueError, match="absent"):
        m.compute(absent="skip")


def test_seg_logits_are_upsampled_labels_are_not():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 5, 6, 7, generator=g)
    target = torch.randint(0, 5, (2, 23, 31), generator=g)
    target[:, :3] = 255
    m = SegMetrics(5)
    m.update(logits, target)
    expected = F.interpolate(logits, size=(23, 31), mode="bilinear", align_corners=False).argmax(1)
    ref = SegMetrics(5)
    ref.update(expected, target)
    assert torch.equal(m.confusion, ref.confusion)
    assert m.confusion.sum() == (target != 255).sum()  # every full-resolution label pixel counted once
    same_size = SegMetrics(5)
    same_size.update(F.one_hot(target.clamp(max=4), 5).permute(0, 3, 1, 2).float(), target)
    assert same_size.compute()["mIoU"] == pytest.approx(100.0)


def _assert_same_metrics(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key, value in a.items():  # NaN (absent classes) compares equal here
        np.testing.assert_allclose(value, b[key], rtol=1e-12, err_msg=key)


def _naive_confusion(pred: torch.Tensor, target: torch.Tensor, k: int, ignore: int) -> np.ndarray:
    hist = np.zeros((k, k), dtype=np.int64)
    for t, p in zip(target.flatten().tolist(), pred.flatten().tolist()):
        if t != ignore:
            hist[t, p] += 1
    return hist


@settings(max_examples=25, deadline=None)
@given(
    k=st.integers(1, 6),
    shape=st.tuples(st.integers(1, 4), st.integers(1, 9), st.integers(1, 9)),
    chunks=st.integers(1, 4),
    seed=st.integers(0, 2**31 - 1),
)
def test_seg_batches_accumulate_like_one_update(k, shape, chunks, seed):
    g = torch.Generator().manual_seed(seed)
    pred = torch.randint(0, k, shape, generator=g)
    target = torch.randint(0, k, shape, generator=g)
    target[torch.rand(shape, generator=g) < 0.2] = 255
    whole, parts = SegMetrics(k), SegMetrics(k)
    whole.update(pred, target)
    for p, t in zip(pred.chunk(chunks), target.chunk(chunks)):
        parts.update(p, t)
    assert torch.equal(whole.confusion, parts.confusion)
    np.testing.assert_array_equal(whole.confusion.numpy(), _naive_confusion(pred, target, k, 255))
    if (target != 255).any():
        _assert_same_metrics(whole.compute(), parts.compute())


def test_seg_bad_inputs_raise_and_count_nothing():
    m = SegMetrics(14)
    target = torch.zeros(1, 4, 4, dtype=torch.long)
    bad = target.clone()
    bad[0, 0, :3] = torch.tensor([14, 20, -3])
    with pytest.raises(ValueError, match=r"target holds values outside \[0, 14\).*-3, 14, 20"):
        m.update(target, bad)
    with pytest.raises(ValueError, match=r"pred holds values outside.*: found 14"):
        m.update(torch.full((1, 4, 4), 14), target)
    with pytest.raises(ValueError, match="differ in shape"):
        m.update(torch.zeros(1, 4, 5, dtype=torch.long), target)
    with pytest.raises(ValueError, match=r"\(b, 14, h, w\)"):
        m.update(torch.randn(1, 13, 2, 2), target)
    with pytest.raises(TypeError, match="integer"):
        m.update(target, target.float())
    with pytest.raises(TypeError, match="class ids"):
        m.update(target.float(), target)
    with pytest.raises(ValueError, match="num_classes"):
        SegMetrics(0)
    assert m.confusion.sum() == 0
    with pytest.raises(RuntimeError, match="labelled"):
        m.compute()


def _ddp_worker(rank: int, world: int, init_file: str, out_file: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        pred, target, sod_pairs = _ddp_data()
        seg = SegMetrics(4)
        seg.update(pred[rank::world], target[rank::world])  # each rank sees its shard only
        sod = SODMetrics()
        for p, g in sod_pairs[rank::world]:
            sod.update(p, g)
        seg.all_reduce()
        sod.all_reduce()
        if rank == 0:
            torch.save({"seg": seg.compute(), "sod": sod.compute(), "n": sod.num_images}, out_file)
    finally:
        dist.destroy_process_group()


def _ddp_data():
    g = torch.Generator().manual_seed(7)
    pred = torch.randint(0, 4, (6, 8, 9), generator=g)
    target = torch.randint(0, 4, (6, 8, 9), generator=g)
    target[:, 0] = 255
    rng = np.random.default_rng(7)
    sod_pairs = [(rng.integers(0, 256, (9, 11), dtype=np.uint8), _blob_gt(rng, 9, 11)) for _ in range(5)]
    return pred, target, sod_pairs


@pytest.mark.slow
def test_all_reduce_over_two_gloo_processes_matches_single_process(tmp_path):
    out_file = tmp_path / "out.pt"
    mp.spawn(_ddp_worker, args=(2, str(tmp_path / "init"), str(out_file)), nprocs=2, join=True)
    got = torch.load(out_file, weights_only=True)
    pred, target, sod_pairs = _ddp_data()
    seg, sod = SegMetrics(4), SODMetrics()
    seg.update(pred, target)
    for p, g in sod_pairs:
        sod.update(p, g)
    _assert_same_metrics(got["seg"], seg.compute())
    assert got["n"] == 5 and got["sod"] == pytest.approx(sod.compute(), abs=1e-12)
    assert seg.all_reduce() is seg  # without a process group it is a no-op


# ---------------------------------------------------------------------------------------------------
# Salient object detection, against pysodmetrics
# ---------------------------------------------------------------------------------------------------


class _EmptyQuadrantSmeasure(psm.Smeasure):
    """pysodmetrics with the one documented deviation: an empty quadrant (weight 0) scores 0, not NaN."""

    def ssim(self, pred, gt):
        return 0.0 if pred.size == 0 else super().ssim(pred, gt)


def _reference(pairs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """pysodmetrics' results for ``pairs`` of (pred, gt) as SODMetrics accepts them."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Fmeasure's deprecation warning
        mae, sm, em, fm = psm.MAE(), _EmptyQuadrantSmeasure(), psm.Emeasure(), psm.Fmeasure(beta=0.3)
    for pred, gt in pairs:
        pred = pred.numpy() if isinstance(pred, torch.Tensor) else pred
        gt = gt.numpy() if isinstance(gt, torch.Tensor) else gt
        if pred.dtype == np.uint8 and gt.dtype == np.uint8 and gt.max() > 1:
            args = (pred, gt, True)  # the reference's own normalisation path
        else:
            p = pred / 255 if pred.dtype == np.uint8 else pred.astype(np.float64)
            if p.max() != p.min():
                p = (p - p.min()) / (p.max() - p.min())
            g = gt if gt.dtype == bool else (gt == 1 if gt.max() <= 1 else gt > 128)
            args = (p, g, False)
        for metric in (mae, sm, em, fm):
            metric.step(*args)
    e, f = em.get_results()["em"], fm.get_results()["fm"]
    scalars = {
        "MAE": mae.get_results()["mae"],
        "Sm": sm.get_results()["sm"],
        "maxE": e["curve"].max(),
        "meanE": e["curve"].mean(),
        "adpE": e["adp"],
        "maxF": f["curve"].max(),
        "meanF": f["curve"].mean(),
        "adpF": f["adp"],
    }
    # the reference's curves run from threshold 255 down to 0
    return scalars, {"E": e["curve"][::-1], "F": f["curve"][::-1]}


def _blob_gt(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    gt = np.zeros((h, w), np.uint8)
    y0, x0 = rng.integers(0, h), rng.integers(0, w)
    gt[y0 : y0 + rng.integers(1, h + 1), x0 : x0 + rng.integers(1, w + 1)] = 255
    return gt


GT_KINDS = ("blob", "noise", "empty", "full", "bool", "zero_one")
PRED_KINDS = (
    "uint8",
    "uint8_const",
    "float",
    "float_const",
    "float32_tensor",
    "uint8_tensor",
    "near_gt",
    "binary",
)


def _make_pair(kind_gt: str, kind_pred: str, h: int, w: int, seed: int) -> tuple:
    rng = np.random.default_rng(seed)
    gt = _blob_gt(rng, h, w)
    if kind_gt == "noise":
        gt = np.where(rng.random((h, w)) < 0.3, 255, 0).astype(np.uint8)
    elif kind_gt == "empty":
        gt = np.zeros((h, w), np.uint8)
    elif kind_gt == "full":
        gt = np.full((h, w), 255, np.uint8)
    elif kind_gt == "bool":
        gt = gt > 128
    elif kind_gt == "zero_one":
        gt = (gt > 128).astype(np.uint8)
    fg = np.asarray(gt, bool) if gt.dtype == bool else gt > (128 if gt.max() > 1 else 0)
    if kind_pred == "uint8":
        pred = rng.integers(0, 256, (h, w), dtype=np.uint8)
    elif kind_pred == "uint8_const":
        pred = np.full((h, w), rng.integers(0, 256), np.uint8)
    elif kind_pred == "float":
        pred = rng.random((h, w))
    elif kind_pred == "float_const":
        pred = np.full((h, w), rng.random())
    elif kind_pred == "float32_tensor":
        pred = torch.from_numpy(rng.random((h, w), dtype=np.float32))
    elif kind_pred == "uint8_tensor":
        pred = torch.from_numpy(rng.integers(0, 256, (h, w), dtype=np.uint8))
    elif kind_pred == "near_gt":  # a plausible map: the GT, blurred by noise
        pred = (np.clip(0.6 * fg + 0.4 * rng.random((h, w)), 0, 1) * 255).astype(np.uint8)
    else:
        pred = np.where(rng.random((h, w)) < 0.5, 255, 0).astype(np.uint8)
    return pred, gt


def _reference_pred(pred):
    # float32 tensors are read as float64 by SODMetrics; give the reference the same numbers
    return pred.double() if isinstance(pred, torch.Tensor) and pred.is_floating_point() else pred


image = st.tuples(
    st.sampled_from(GT_KINDS),
    st.sampled_from(PRED_KINDS),
    st.integers(1, 40),
    st.integers(1, 40),
    st.integers(0, 2**31 - 1),
).filter(lambda t: t[2] * t[3] >= 2)


@settings(max_examples=120, deadline=None)
@given(images=st.lists(image, min_size=1, max_size=3))
def test_sod_agrees_with_pysodmetrics(images):
    pairs = [_make_pair(*spec) for spec in images]
    m = SODMetrics()
    for pred, gt in pairs:
        m.update(pred, gt)
    want, want_curves = _reference([(_reference_pred(p), g) for p, g in pairs])
    got = m.compute()
    assert set(got) == set(want)
    for key in want:
        assert got[key] == pytest.approx(want[key], abs=1e-6, rel=1e-9), key
    for key in want_curves:
        np.testing.assert_allclose(m.curves()[key], want_curves[key], atol=1e-6, rtol=1e-9)


def test_sod_accumulates_over_images_of_many_sizes():
    rng = np.random.default_rng(3)
    specs = [
        ("blob", "near_gt", 256, 256),
        ("empty", "uint8", 33, 17),
        ("full", "float", 5, 64),
        ("blob", "uint8_const", 48, 48),
        ("noise", "binary", 2, 1),
        ("blob", "float32_tensor", 97, 61),
    ]
    pairs = [_make_pair(g, p, h, w, int(rng.integers(2**31))) for g, p, h, w in specs]
    m = SODMetrics()
    for pred, gt in pairs:
        m.update(pred, gt)
    assert m.num_images == len(pairs)
    want, want_curves = _reference([(_reference_pred(p), g) for p, g in pairs])
    assert m.compute() == pytest.approx(want, abs=1e-6)
    np.testing.assert_allclose(m.curves()["F"], want_curves["F"], atol=1e-6)
    m.reset()
    with pytest.raises(RuntimeError, match="no image"):
        m.compute()


def test_sod_empty_quadrant_is_finite_where_pysodmetrics_gives_nan():
    gt = np.zeros((6, 7), np.uint8)
    gt[:, 6] = 255  # centroid on the last column: the right quadrants are empty
    pred = np.random.default_rng(0).integers(0, 256, (6, 7), dtype=np.uint8)
    plain = psm.Smeasure()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain.step(pred, gt)
    assert math.isnan(plain.get_results()["sm"])
    m = SODMetrics()
    m.update(pred, gt)
    assert 0 <= m.compute()["Sm"] <= 1
    assert m.compute()["Sm"] == pytest.approx(_reference([(pred, gt)])[0]["Sm"], abs=1e-12)


def test_sod_input_formats_agree():
    rng = np.random.default_rng(1)
    pred = rng.integers(0, 256, (20, 30), dtype=np.uint8)
    gt = _blob_gt(rng, 20, 30)
    results = []
    for p, g in [
        (pred, gt),
        (torch.from_numpy(pred), torch.from_numpy(gt)),
        (pred, gt > 128),
        (pred, (gt > 128).astype(np.int64)),
        (pred.astype(np.float64) / 255, gt),
    ]:
        m = SODMetrics()
        m.update(p, g)
        results.append(m.compute())
    for r in results[1:]:
        assert r == pytest.approx(results[0], abs=1e-12)


def test_sod_bad_inputs_raise():
    m = SODMetrics()
    gt = np.zeros((4, 4), np.uint8)
    with pytest.raises(ValueError, match="native size"):
        m.update(np.zeros((4, 5), np.uint8), gt)
    with pytest.raises(ValueError, match=r"\[0, 1\].*sigmoid"):
        m.update(np.full((4, 4), 1.5), gt)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        m.update(np.full((4, 4), np.nan), gt)
    with pytest.raises(ValueError, match="2 pixels"):
        m.update(np.zeros((1, 1), np.uint8), gt[:1, :1])
    with pytest.raises(ValueError, match=r"\(h, w\)"):
        m.update(np.zeros((1, 4, 4), np.uint8), gt[None])
    with pytest.raises(TypeError, match="numpy array or torch tensor"):
        m.update([[0, 1]], [[0, 1]])
    with pytest.raises(ValueError, match="0..255"):
        m.update(np.full((4, 4), 300), gt)
    assert m.num_images == 0


def test_prepare_sod_prediction():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(1, 1, 8, 12, generator=g)
    out = prepare_sod_prediction(logits, (30, 41))
    expected = F.interpolate(logits, size=(30, 41), mode="bilinear", align_corners=False).sigmoid()[0, 0]
    torch.testing.assert_close(out, expected)
    assert out.shape == (30, 41) and 0 <= out.min() and out.max() <= 1
    torch.testing.assert_close(prepare_sod_prediction(logits[0, 0], (30, 41)), out)
    as_png = prepare_sod_prediction(logits, (30, 41), as_uint8=True)
    assert as_png.dtype == torch.uint8 and (as_png.float() - 255 * out).abs().max() <= 0.5 + 1e-4
    m = SODMetrics()
    m.update(out, torch.from_numpy(_blob_gt(np.random.default_rng(0), 30, 41)))  # the metric accepts it as is
    with pytest.raises(ValueError, match="one map"):
        prepare_sod_prediction(torch.randn(2, 1, 4, 4), (4, 4))
    with pytest.raises(TypeError, match="floating"):
        prepare_sod_prediction(torch.zeros(4, 4, dtype=torch.long), (4, 4))
