"""The shipped weights on freshly generated slices (indices the training, validation and benchmark never used)."""

from __future__ import annotations

import numpy as np
import pytest

from tracker_core.segmentation import (
    DEFAULT_WEIGHTS,
    NeedleSegmenter,
    RegionOfInterest,
    load_segmenter,
)
from tracker_core.segmentation.dataset import SyntheticSlice, generate_slice

#: Fresh indices of the held-out test split (the benchmark uses 0..n-1 with n ≤ 1000).
FRESH = range(50_000, 50_048)


@pytest.fixture(scope="module")
def seg() -> NeedleSegmenter:
    s = load_segmenter()
    assert isinstance(s, NeedleSegmenter)
    return s


@pytest.fixture(scope="module")
def fresh() -> list[SyntheticSlice]:
    return [generate_slice("test", i) for i in FRESH]


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.logical_and(a, b).sum()) / max(1, int(np.logical_or(a, b).sum()))


def test_shipped_weights_are_small_and_load_with_weights_only() -> None:
    assert DEFAULT_WEIGHTS.is_file()
    assert DEFAULT_WEIGHTS.stat().st_size < 10 * 1024 * 1024


@pytest.mark.parametrize("kind", ["axial", "refined"])
def test_finds_the_needle_in_both_kinds(seg: NeedleSegmenter, fresh: list[SyntheticSlice], kind: str) -> None:
    # Measured on these 48 held-out slices (docs/segmentation.md): the best detection overlaps the label with
    # IoU >= 0.3 in 87 % (axial) / 100 % (refined) of needle slices and >= 0.5 in 74 % / 93 %; the floors
    # below leave slack for a slice or two.
    with_needle = [s for s in fresh if s.mask.any() and s.kind == kind]
    assert len(with_needle) >= 10
    best = []
    for s in with_needle:
        dets = seg.segment(s.image, s.kind)
        best.append(_iou(dets[0].mask, s.mask) if dets else 0.0)
    located = sum(b >= 0.3 for b in best)
    matched = sum(b >= 0.5 for b in best)
    assert located >= 0.75 * len(best), f"{kind}: located {located} of {len(best)} (IoU >= 0.3): {best}"
    assert matched >= 0.55 * len(best), f"{kind}: matched {matched} of {len(best)} (IoU >= 0.5): {best}"


def test_finds_nothing_in_most_needle_free_slices(seg: NeedleSegmenter, fresh: list[SyntheticSlice]) -> None:
    # Known limit: one of these 11 needle-free slices still gets a small (7 px) false detection at the default
    # threshold (bench: needle_free_fp_rate); the tracker's ROI filter is what removes those.
    free = [s for s in fresh if s.meta["no_needle"]]
    assert len(free) >= 4
    with_dets = [int(s.meta["index"]) for s in free if seg.segment(s.image, s.kind)]  # type: ignore[call-overload]
    assert len(with_dets) <= 1, f"detections in needle-free slices {with_dets}"


def test_scanner_uint16_range_gives_the_same_masks(seg: NeedleSegmenter, fresh: list[SyntheticSlice]) -> None:
    s = next(s for s in fresh if s.kind == "refined" and s.mask.any())
    as_float = seg.segment(s.image, s.kind)
    scale = 60000.0 / float(s.image.max())
    as_u16 = seg.segment((s.image * scale + 200).astype(np.uint16), s.kind)
    assert len(as_u16) == len(as_float) >= 1
    assert _iou(as_u16[0].mask, as_float[0].mask) > 0.9
    assert abs(as_u16[0].score - as_float[0].score) < 0.05


def test_roi_filter_drops_the_needle_when_the_robot_says_it_is_elsewhere(
        seg: NeedleSegmenter, fresh: list[SyntheticSlice]) -> None:
    s = next(s for s in fresh if s.kind == "refined" and s.mask.any())
    v, u = np.nonzero(s.mask)
    far_u = 10.0 if u.mean() > 96 else 180.0
    elsewhere = RegionOfInterest.from_segment((far_u, 10.0), (far_u, 180.0), 6.0, s.image.shape)
    # The "predicted needle": the label's principal axis between its extreme projections.
    q = np.stack([u, v], 1).astype(float)
    c = q.mean(0)
    axis = np.linalg.eigh(np.cov((q - c).T))[1][:, -1]
    t = (q - c) @ axis
    here = RegionOfInterest.from_segment(c + t.min() * axis, c + t.max() * axis, 8.0, s.image.shape)
    assert seg.segment(s.image, s.kind, roi=elsewhere) == []
    kept = seg.segment(s.image, s.kind, roi=here)
    assert kept and _iou(kept[0].mask, s.mask) >= 0.5


def test_classical_baseline_has_the_same_interface(fresh: list[SyntheticSlice]) -> None:
    base = load_segmenter("classical")
    s = next(s for s in fresh if s.kind == "axial")
    dets = base.segment(s.image.astype(np.float64), s.kind)
    assert all(d.mask.shape == s.image.shape and 0.0 <= d.score <= 1.0 for d in dets)
    assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)


def test_a_window_gives_the_whole_slices_probability_inside_it(seg: NeedleSegmenter,
                                                               fresh: list[SyntheticSlice]) -> None:
    """Only the window (and its context) goes through the network; inside it the map is the whole slice's,
    outside it 0, and the needle's detection is the same mask. Windows at odd offsets (off the pooling grid)."""
    checked = 0
    for s in fresh:
        if not s.mask.any():
            continue
        v, u = np.nonzero(s.mask)
        win = (int(v.min()) - 13, int(v.max()) + 14, int(u.min()) - 11, int(u.max()) + 12)
        full = seg.probability(s.image, s.kind)
        part = seg.probability(s.image, s.kind, window=win)
        r0, r1, c0, c1 = max(win[0], 0), min(win[1], 192), max(win[2], 0), min(win[3], 192)
        assert np.abs(part[r0:r1, c0:c1] - full[r0:r1, c0:c1]).max() < 0.05
        outside = np.ones(full.shape, bool)
        outside[r0:r1, c0:c1] = False
        assert not part[outside].any()
        whole = seg.segment(s.image, s.kind)
        windowed = seg.segment(s.image, s.kind, window=win)
        best_whole = max((_iou(d.mask, s.mask) for d in whole), default=0.0)
        best_window = max((_iou(d.mask, s.mask) for d in windowed), default=0.0)
        assert abs(best_whole - best_window) < 0.05, (best_whole, best_window)
        assert all(not d.mask[outside].any() for d in windowed)
        checked += 1
    assert checked >= 20
    with pytest.raises(ValueError, match="outside"):
        seg.probability(fresh[0].image, "axial", window=(500, 600, 0, 10))


def test_the_classical_baseline_keeps_only_what_lies_in_the_window(fresh: list[SyntheticSlice]) -> None:
    base = load_segmenter("classical")
    s = next(s for s in fresh if s.kind == "refined" and s.mask.any())
    whole = base.segment(s.image, s.kind)
    assert len(whole) >= 2  # the baseline finds dark tissue too
    u0, v0, u1, v1 = whole[0].bbox_pixel
    win = (v0, v1 + 1, u0, u1 + 1)
    windowed = base.segment(s.image, s.kind, window=win)
    assert windowed and np.array_equal(windowed[0].mask, whole[0].mask)
    assert all(d.mask[v0:v1 + 1, u0:u1 + 1].sum() == d.area_px for d in windowed)


def test_scores_are_expected_ious_and_rank_masks_by_quality(seg: NeedleSegmenter,
                                                            fresh: list[SyntheticSlice]) -> None:
    """The score is the mask's expected IoU under the network's own map (ring SCORE_RING_PX), the detections come
    ordered by it, and it ranks them by their true IoU with the label. Whether it ranks them better than the mean
    probability is a question for a larger sample than these 48 slices: over the 447 detections of the 600-slice
    `calib` split, Spearman 0.638 against 0.597 for the six-level network (0.655 against 0.592 for the five-level
    one before it), and COCO axial mAP50-95 0.300 against 0.285 (thirtieth session, docs/benchmarks.md); on these
    slices the five-level network gave 0.74 against 0.65, the six-level one 0.72 against 0.77."""
    from scipy import ndimage
    from scipy.stats import spearmanr

    from tracker_core.segmentation.segmenter import SCORE_RING_PX
    assert seg.score_ring_px == SCORE_RING_PX > 0
    scores, ious = [], []
    for s in fresh:
        dets, prob = seg.segment_with_probability(s.image, s.kind)
        for d in dets:
            grown = ndimage.binary_dilation(d.mask, structure=np.ones((3, 3), bool), iterations=SCORE_RING_PX)
            inter = float(prob[d.mask].sum())
            assert d.score == pytest.approx(inter / (d.area_px + float(prob[grown].sum()) - inter), rel=1e-6)
            scores.append(d.score)
            ious.append(_iou(d.mask, s.mask))
        assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)
    assert len(scores) >= 20
    assert spearmanr(scores, ious)[0] > 0.5
