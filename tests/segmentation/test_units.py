"""Normalisation, instance extraction, the ROI filter and weight-file validation (no simulator needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tracker_core.geometry import SlicePose
from tracker_core.segmentation import (
    Detection,
    ImageError,
    NeedleSegmenter,
    NeedleUNet,
    RegionOfInterest,
    RoiError,
    SegmenterError,
    UNetConfig,
    expected_iou,
    instances_from_probability,
    load_needle_segmenter,
    load_segmenter,
    normalize_image,
    save_weights,
)
from tracker_core.segmentation.segmenter import WEIGHTS_FORMAT, window_context_px


def texture(seed: int = 0, shape: tuple[int, int] = (64, 64)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.random(shape) * 0.5 + np.linspace(0.2, 0.6, shape[1])[None, :]


# ------------------------------------------------------------------------------------------- normalisation
@pytest.mark.parametrize("dtype,gain,offset", [(np.uint16, 4000.0, 100.0), (np.uint8, 200.0, 0.0),
                                               (np.int32, 1e6, -5e5), (np.float64, 3.0, 7.0),
                                               (np.float16, 1.0, 0.0)])
def test_normalisation_ignores_dtype_gain_and_offset(dtype: type, gain: float, offset: float) -> None:
    base = texture()
    ref = normalize_image(base)
    img: np.ndarray = (base * gain + offset).astype(dtype)
    out = normalize_image(img)
    assert out.dtype == np.float32 and out.shape == base.shape
    tol = 0.02 if dtype in (np.uint8, np.float16) else 1e-3
    assert np.abs(out - ref).max() < tol
    lo, hi = np.percentile(out, [1, 99])
    assert lo == pytest.approx(0.0, abs=0.02) and hi == pytest.approx(1.0, abs=0.02)


def test_normalisation_of_constant_and_complex_images() -> None:
    assert not normalize_image(np.full((16, 16), 7, np.uint16)).any()
    z = texture() * np.exp(1j * 0.3)
    assert np.allclose(normalize_image(z), normalize_image(texture()), atol=1e-5)


@pytest.mark.parametrize("bad,match", [(np.zeros((4, 4, 4)), "2D"), (np.zeros((4, 4)), "too small"),
                                       (np.array([["a"] * 10] * 10), "numeric"),
                                       (np.ones((10, 10), bool), "numeric")])
def test_bad_images_are_refused(bad: np.ndarray, match: str) -> None:
    with pytest.raises(ImageError, match=match):
        normalize_image(bad)


def test_nan_pixels_are_refused() -> None:
    img = texture()
    img[3, 4] = np.nan
    with pytest.raises(ImageError, match="1 NaN"):
        normalize_image(img)


# ----------------------------------------------------------------------------------------- instances
def test_components_become_scored_instances_best_first() -> None:
    prob = np.zeros((64, 64), np.float32)
    prob[10:14, 10:40] = 0.95          # a strong line
    prob[40:44, 40:44] = 0.6           # a weak blob
    prob[60, 60] = 0.99                # a speck below min_area_px
    dets = instances_from_probability(prob, "refined", threshold=0.5, min_area_px=3)
    assert [d.area_px for d in dets] == [120, 16]
    assert dets[0].score == pytest.approx(0.95) and dets[1].score == pytest.approx(0.6)
    assert dets[0].bbox_pixel == (10, 10, 39, 13)
    assert dets[0].centroid_pixel == pytest.approx((24.5, 11.5))


def test_nearby_lobes_are_one_instance_distant_ones_two() -> None:
    prob = np.zeros((64, 64), np.float32)
    prob[20:24, 10:14] = 0.9
    prob[20:24, 16:20] = 0.9   # 2 px gap: the same artefact
    prob[50:54, 50:54] = 0.9   # far away: another one
    dets = instances_from_probability(prob, "axial", group_px=2)
    assert sorted(d.area_px for d in dets) == [16, 32]
    # The grouped instance keeps only the above-threshold pixels.
    big = max(dets, key=lambda d: d.area_px)
    assert not big.mask[20:24, 14:16].any()


def _expected_iou_reference(prob: np.ndarray, mask: np.ndarray, ring_px: int) -> float:
    """Reference: the ratio of expectations on the whole map, the ring grown by 8-connected dilation steps."""
    from scipy import ndimage
    grown = ndimage.binary_dilation(mask, structure=np.ones((3, 3), bool), iterations=ring_px) if ring_px else mask
    inter = float(prob[mask].sum())
    return inter / (float(mask.sum()) + float(prob[grown].sum()) - inter)


def test_expected_iou_rewards_a_crisp_mask_and_charges_the_uncertain_ring() -> None:
    prob = np.zeros((32, 32), np.float32)
    prob[10:14, 10:14] = 1.0
    mask = prob > 0.5
    assert expected_iou(prob, mask, 3) == pytest.approx(1.0)
    # The same mask with needle probability 0.4 in a 1 px rim around it: the rim is expected missed needle.
    rim = np.zeros_like(mask)
    rim[9:15, 9:15] = True
    rim &= ~mask
    prob[rim] = 0.4
    want = 16.0 / (16.0 + (16.0 + 0.4 * 20) - 16.0)   # |M| = 16, E|M∩G| = 16, E|G| = 16 + 0.4·20
    assert expected_iou(prob, mask, 3) == pytest.approx(want)
    assert expected_iou(prob, mask, 0) == pytest.approx(1.0)   # no ring: the rim is not looked at
    # Uncertain inside: a mask of p = 0.6 pixels expects 0.6 of itself.
    assert expected_iou(np.where(mask, 0.6, 0.0), mask, 2) == pytest.approx(0.6)
    assert expected_iou(prob, np.zeros_like(mask), 3) == 0.0
    with pytest.raises(ValueError, match="differ in shape"):
        expected_iou(prob, mask[:, :-1], 3)


@pytest.mark.parametrize("ring_px", [1, 2, 4, 7])
def test_expected_iou_matches_the_dilation_reference_at_the_border(ring_px: int) -> None:
    rng = np.random.default_rng(ring_px)
    for _ in range(20):
        prob = rng.random((24, 20)).astype(np.float32) ** 3
        mask = np.zeros((24, 20), bool)
        r, c = int(rng.choice([0, 23, int(rng.integers(24))])), int(rng.choice([0, 19, int(rng.integers(20))]))
        mask[max(r - 2, 0):r + 2, max(c - 1, 0):c + 3] = True
        assert expected_iou(prob, mask, ring_px) == pytest.approx(_expected_iou_reference(prob, mask, ring_px))


def test_the_expected_iou_score_ranks_a_clean_mask_above_a_ragged_more_certain_one() -> None:
    prob = np.zeros((64, 64), np.float32)
    prob[10:16, 10:16] = 0.8            # a clean blob: nothing around it
    prob[40:46, 40:46] = 0.95           # a surer blob whose map runs on at p = 0.45 below the threshold
    prob[37:49, 37:49] = np.where(prob[37:49, 37:49] > 0, prob[37:49, 37:49], 0.45)
    by_mean = instances_from_probability(prob, "axial", threshold=0.5, min_area_px=3)
    by_iou = instances_from_probability(prob, "axial", threshold=0.5, min_area_px=3, score_ring_px=3)
    assert [d.centroid_pixel for d in by_mean] == [(42.5, 42.5), (12.5, 12.5)]
    assert [d.centroid_pixel for d in by_iou] == [(12.5, 12.5), (42.5, 42.5)]
    assert by_iou[0].score == pytest.approx(0.8)
    assert by_iou[1].score == pytest.approx(_expected_iou_reference(prob, by_iou[1].mask, 3))
    assert [np.array_equal(a.mask, b.mask) for a, b in zip(by_iou[::-1], by_mean, strict=True)] == [True, True]


def _whole_map_instances(prob: np.ndarray, threshold: float, min_area_px: int, group_px: int,
                         ring_px: int = 0) -> list[tuple[float, np.ndarray]]:
    """Reference: the components computed on the whole map, without the bounding-box crop."""
    from scipy import ndimage
    eight = np.ones((3, 3), bool)
    fg = prob > threshold
    grouped = ndimage.binary_dilation(fg, structure=eight, iterations=group_px) if group_px else fg
    labels, n = ndimage.label(grouped, structure=eight)
    labels = np.where(fg, labels, 0)
    out = []
    for lab in range(1, n + 1):
        m = labels == lab
        if m.sum() >= min_area_px:
            out.append((_expected_iou_reference(prob, m, ring_px) if ring_px else float(prob[m].mean()), m))
    out.sort(key=lambda t: (-t[0], -int(t[1].sum())))
    return out


@pytest.mark.parametrize(("group_px", "ring_px"), [(0, 0), (1, 0), (2, 0), (3, 0), (0, 4), (2, 1), (2, 4), (3, 6)])
def test_instances_equal_the_whole_map_computation(group_px: int, ring_px: int) -> None:
    # Blobs at the corners and edges (where the crop meets the image border), lobes just inside and just
    # outside the grouping distance, and speckle: the cropped computation must give exactly the whole map's,
    # scores included (with a ring, the expected IoU, whose ring reaches past the crop and into neighbours).
    rng = np.random.default_rng(group_px + 10 * ring_px)
    for trial in range(30):
        prob = (rng.random((48, 40)) ** 30).astype(np.float32)
        for _ in range(int(rng.integers(1, 5))):
            r = int(rng.choice([0, 1, 46, 47, int(rng.integers(48))]))
            c = int(rng.choice([0, 39, int(rng.integers(40))]))
            prob[max(r - 2, 0):r + 2, max(c - 3, 0):c + 3] = rng.uniform(0.55, 1.0)
        got = instances_from_probability(prob, "axial", threshold=0.5, min_area_px=2, group_px=group_px,
                                         score_ring_px=ring_px)
        ref = _whole_map_instances(prob, 0.5, 2, group_px, ring_px)[:20]  # at most 20 instances are returned
        assert len(got) == len(ref), trial
        for d, (score, mask) in zip(got, ref, strict=True):
            assert d.mask.shape == prob.shape
            assert np.array_equal(d.mask, mask), trial
            assert d.score == pytest.approx(score, abs=1e-6)


def test_detection_validates_its_fields() -> None:
    with pytest.raises(ValueError, match="score"):
        Detection(mask=np.ones((4, 4), bool), score=1.5, kind="axial")
    with pytest.raises(ValueError, match="bool"):
        Detection(mask=np.ones((4, 4), np.uint8), score=0.5, kind="axial")  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------------- ROI
def _det(v0: int, v1: int, u0: int, u1: int) -> Detection:
    m = np.zeros((64, 64), bool)
    m[v0:v1, u0:u1] = True
    return Detection(mask=m, score=0.9, kind="refined")


def test_roi_segment_keeps_detections_along_the_predicted_needle() -> None:
    roi = RegionOfInterest.from_segment((5, 10), (60, 10), margin_px=4, shape=(64, 64))
    on = _det(8, 12, 10, 50)
    off = _det(40, 44, 10, 50)
    half = _det(12, 18, 10, 20)   # rows 12..14 inside (|v-10| <= 4), 15..17 outside
    assert roi.filter([on, off, half]) == [on, half]
    assert roi.inside_fraction(half) == pytest.approx(0.5)
    assert RegionOfInterest.from_segment((5, 10), (60, 10), 4, (64, 64), min_inside_fraction=0.9).filter(
        [on, half]) == [on]


def test_roi_polygon_and_disc() -> None:
    poly = RegionOfInterest.from_polygon([(0, 0), (30, 0), (30, 30), (0, 30)], (64, 64))
    assert poly.mask[15, 15] and not poly.mask[40, 40]
    disc = RegionOfInterest.from_segment((32, 32), (32, 32), 5, (64, 64))
    assert disc.mask.sum() == pytest.approx(np.pi * 25, rel=0.1)


def test_roi_from_patient_segment_projects_through_the_slice_pose() -> None:
    pose = SlicePose.from_normal((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), read_hint=(0.0, 1.0, 0.0))
    shape, spacing = (64, 64), (1.5, 1.5)
    T = pose.T_patient_pixel(shape, spacing)
    start, end = T[:3] @ np.array([10.0, 20.0, 0.0, 1.0]), T[:3] @ np.array([50.0, 20.0, 0.0, 1.0])
    roi = RegionOfInterest.from_patient_segment(start, end, 3.0, T, shape, spacing)
    ref = RegionOfInterest.from_segment((10, 20), (50, 20), 2.0, shape)
    assert np.array_equal(roi.mask, ref.mask)


def test_bad_rois_are_refused() -> None:
    with pytest.raises(RoiError, match="3 vertices"):
        RegionOfInterest.from_polygon([(0, 0), (1, 1)], (8, 8))
    with pytest.raises(RoiError, match="margin"):
        RegionOfInterest.from_segment((0, 0), (1, 1), 0, (8, 8))
    with pytest.raises(RoiError, match="NaN"):
        RegionOfInterest.from_segment((0, np.nan), (1, 1), 2, (8, 8))
    with pytest.raises(RoiError, match="shape"):
        RegionOfInterest.from_segment((0, 0), (1, 1), 2, (8, 8)).filter([_det(0, 2, 0, 2)])


# ------------------------------------------------------------------------------------------ weight files
def test_weights_round_trip_and_fused_inference_matches_training_graph(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = NeedleUNet(UNetConfig(channels=(4, 8, 8)))
    with torch.no_grad():  # non-trivial BatchNorm statistics so the fold is exercised
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                assert m.running_mean is not None and m.running_var is not None
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    path = save_weights(tmp_path / "w.pt", model, threshold=0.4, meta={"note": "test"},
                        kind_thresholds={"axial": 0.25})
    seg = load_needle_segmenter(path, num_threads=None)
    assert seg.threshold == pytest.approx(0.4) and seg.meta["note"] == "test"
    assert seg.kind_thresholds == {"axial": 0.25}
    img = (texture(1, (61, 53)) * 3000).astype(np.uint16)  # not a multiple of 4: padded, then cropped
    prob = seg.probability(img, "refined")
    model.eval()
    padded = np.pad(normalize_image(img), ((0, 3), (0, 3)), mode="reflect")
    with torch.no_grad():
        ref = torch.sigmoid(model(torch.from_numpy(padded)[None, None]))[0, 1, :61, :53].numpy()
    assert prob.shape == (61, 53)
    assert np.abs(prob - ref).max() < 1e-4
    with pytest.raises(SegmenterError, match="kind"):
        seg.segment(img, "sagittal")


def test_corrupted_truncated_and_foreign_files_are_clear_errors(tmp_path: Path) -> None:
    good = save_weights(tmp_path / "good.pt", NeedleUNet(UNetConfig(channels=(4, 8))))
    data = good.read_bytes()
    cases: dict[str, tuple[bytes | None, str]] = {
        "missing.pt": (None, "not found"),
        "truncated.pt": (data[: len(data) // 2], "corrupted or truncated"),
        "garbage.pt": (b"\x00\x01 not a zip" * 100, "corrupted or truncated"),
    }
    for name, (content, match) in cases.items():
        p = tmp_path / name
        if content is not None:
            p.write_bytes(content)
        with pytest.raises(SegmenterError, match=match) as ei:
            load_segmenter(p, num_threads=None)
        assert name in str(ei.value)
    # A foreign torch file and a pickle that weights_only refuses.
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    with pytest.raises(SegmenterError, match="format"):
        load_segmenter(tmp_path / "foreign.pt", num_threads=None)
    torch.save({"format": WEIGHTS_FORMAT, "obj": object()}, tmp_path / "pickle.pt")
    with pytest.raises(SegmenterError, match=r"pickle\.pt"):
        load_segmenter(tmp_path / "pickle.pt", num_threads=None)


def test_weights_that_do_not_fit_the_declared_architecture_are_refused(tmp_path: Path) -> None:
    p = save_weights(tmp_path / "w.pt", NeedleUNet(UNetConfig(channels=(4, 8))))
    blob = torch.load(p, weights_only=True)
    blob["config"]["channels"] = [8, 16]
    torch.save(blob, tmp_path / "mismatch.pt")
    with pytest.raises(SegmenterError, match=r"mismatch.pt: weights do not match the architecture.*\[8, 16\]"):
        load_segmenter(tmp_path / "mismatch.pt", num_threads=None)
    blob["config"] = {"channels": [4, 8], "in_channels": 1, "out_channels": 3}
    torch.save(blob, tmp_path / "heads.pt")
    with pytest.raises(SegmenterError, match="output"):
        load_segmenter(tmp_path / "heads.pt", num_threads=None)
    blob = torch.load(p, weights_only=True)
    blob["kind_thresholds"] = {"axial": 1.5}
    torch.save(blob, tmp_path / "thr.pt")
    with pytest.raises(SegmenterError, match="kind_thresholds"):
        load_segmenter(tmp_path / "thr.pt", num_threads=None)
    blob = torch.load(p, weights_only=True)
    next(iter(v for k, v in blob["state_dict"].items() if k.endswith("weight")))[0] = float("nan")
    torch.save(blob, tmp_path / "nan.pt")
    with pytest.raises(SegmenterError, match="NaN"):
        load_segmenter(tmp_path / "nan.pt", num_threads=None)


def test_a_windows_context_grows_with_the_networks_depth() -> None:
    """Each level doubles how far a pixel's output reaches into the input, so the window's context does too: 32 px
    for the four-level network it was measured on, 64 px for five (measured too, docs/segmentation.md)."""
    assert [window_context_px(UNetConfig(channels=(4,) * n)) for n in (1, 2, 3, 4, 5, 6)] == [8, 8, 16, 32, 64, 128]
    four = NeedleSegmenter(NeedleUNet(UNetConfig(channels=(2, 2, 2, 2))))
    five = NeedleSegmenter(NeedleUNet(UNetConfig(channels=(2, 2, 2, 2, 2))))
    assert four.window_box((192, 192), (90, 100, 90, 100)) == (56, 132, 56, 132)
    assert five.window_box((192, 192), (90, 100, 90, 100)) == (16, 164, 16, 164)
