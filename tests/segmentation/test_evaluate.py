"""Both AP flavours on hand-made masks whose AP is known by hand."""

from __future__ import annotations

import numpy as np
import pytest

from tracker_core.segmentation.evaluate import (
    EvalSample,
    coco_ground_truth,
    coco_map,
    mask_iou,
    yolo_compute_ap,
    yolo_map,
    yolo_match,
)

SHAPE = (64, 64)


def disk(cu: float, cv: float, r: float) -> np.ndarray:
    vv, uu = np.mgrid[:SHAPE[0], :SHAPE[1]]
    return (uu - cu) ** 2 + (vv - cv) ** 2 <= r * r


def box(u0: int, v0: int, u1: int, v1: int) -> np.ndarray:
    m = np.zeros(SHAPE, bool)
    m[v0:v1, u0:u1] = True
    return m


def test_perfect_detections_score_one_coco_and_0_995_yolo() -> None:
    s = [EvalSample("axial", SHAPE, [disk(20, 20, 5)], [disk(20, 20, 5)], [0.9]),
         EvalSample("refined", SHAPE, [box(5, 30, 60, 33)], [box(5, 30, 60, 33)], [0.7])]
    coco, yolo = coco_map(s), yolo_map(s)
    for kind in ("axial", "refined"):
        assert coco[kind]["map50"] == pytest.approx(1.0)
        assert coco[kind]["map50_95"] == pytest.approx(1.0)
        # Ultralytics' trapezoid ends with interp(1.0) = 0 (the appended (r=1, p=0) point): the last 0.01-wide
        # trapezoid counts half, so a perfect model scores 0.995 in `yolo val`, as it does there.
        assert yolo[kind]["map50"] == pytest.approx(0.995)
        assert yolo[kind]["map50_95"] == pytest.approx(0.995)


def test_one_hit_one_false_positive_one_miss() -> None:
    # Image 1: exact hit (score 0.9). Image 2: its GT is missed, a false positive (0.8) elsewhere.
    # PR after sorting: (r=0.5, p=1), (r=0.5, p=0.5). COCO: precision 1 at the 51 recall points 0..0.50,
    # 0 above → 51/101. YOLO: envelope 1 up to r=0.5, then a linear ramp from 0.5 to 0 at r=1 (trapezoids
    # on 101 points: 0.49 + (1+0.5)/2·0.01 + 0.5·0.5/2 = 0.6225).
    s = [EvalSample("axial", SHAPE, [disk(20, 20, 5)], [disk(20, 20, 5)], [0.9]),
         EvalSample("axial", SHAPE, [disk(40, 40, 5)], [disk(10, 50, 4)], [0.8])]
    assert coco_map(s)["axial"]["map50"] == pytest.approx(51 / 101)
    assert yolo_map(s)["axial"]["map50"] == pytest.approx(0.6225)


def test_false_positive_ranked_first_costs_more_than_ranked_last() -> None:
    gt = [disk(20, 20, 5)]
    hi = [EvalSample("axial", SHAPE, gt, [disk(20, 20, 5), disk(50, 50, 4)], [0.5, 0.9])]
    lo = [EvalSample("axial", SHAPE, gt, [disk(20, 20, 5), disk(50, 50, 4)], [0.9, 0.5])]
    assert coco_map(lo)["axial"]["map50"] == pytest.approx(1.0)
    assert coco_map(hi)["axial"]["map50"] == pytest.approx(0.5)  # precision 0.5 at every recall point
    assert yolo_map(hi)["axial"]["map50"] == pytest.approx(0.5, abs=0.01)


def test_map50_95_counts_the_iou_thresholds_passed() -> None:
    # GT 10×10 box; detection 10×8 inside it: IoU 0.8 → passes 0.50..0.80 (7 of 10 thresholds).
    s = [EvalSample("refined", SHAPE, [box(10, 10, 20, 20)], [box(10, 10, 20, 18)], [0.9])]
    assert mask_iou(s[0].gt_masks, s[0].det_masks)[0, 0] == pytest.approx(0.8)
    assert coco_map(s)["refined"]["map50"] == pytest.approx(1.0)
    assert coco_map(s)["refined"]["map50_95"] == pytest.approx(0.7)
    assert yolo_map(s)["refined"]["map50_95"] == pytest.approx(0.7 * 0.995)


def test_needle_free_images_only_add_false_positives() -> None:
    hit = EvalSample("axial", SHAPE, [disk(20, 20, 5)], [disk(20, 20, 5)], [0.6])
    empty_quiet = EvalSample("axial", SHAPE, [], [], [])
    empty_fp = EvalSample("axial", SHAPE, [], [disk(30, 30, 3)], [0.95])
    assert coco_map([hit, empty_quiet])["axial"]["map50"] == pytest.approx(1.0)
    assert coco_map([hit, empty_fp])["axial"]["map50"] == pytest.approx(0.5)


def test_yolo_match_one_tp_per_gt_like_ultralytics() -> None:
    # Two detections (in confidence order) overlap one GT. Ultralytics sorts pairs by IoU, then de-duplicates
    # with np.unique, which re-sorts by detection index: where both pass a threshold the first (most confident)
    # detection keeps the GT, not the higher-IoU one. Above 0.6 only the second passes and is the TP.
    iou = np.array([[0.6, 0.9]])
    correct = yolo_match(iou)
    assert correct[:, 0].tolist() == [True, False]
    assert correct.sum(axis=0).tolist() == [1] * 9 + [0]
    assert correct[:, 8].tolist() == [False, True]  # IoU 0.9 passes t=0.90
    assert not correct[:, 9].any()                   # nothing passes 0.95


def test_yolo_compute_ap_ramps_to_zero_beyond_max_recall() -> None:
    # Precision 1 up to recall 0.6, nothing beyond: COCO would give 61/101; the trapezoid ramp adds ~0.2.
    ap = yolo_compute_ap(np.array([0.6]), np.array([1.0]))
    assert ap == pytest.approx(0.6 + 0.4 * 0.5, abs=0.006)


def test_coco_export_has_rle_annotations_per_kind() -> None:
    s = [EvalSample("axial", SHAPE, [disk(20, 20, 5)]), EvalSample("refined", SHAPE, [box(0, 0, 30, 2)])]
    d = coco_ground_truth(s)
    anns = d["annotations"]
    assert isinstance(anns, list) and [a["category_id"] for a in anns] == [1, 2]
    assert anns[1]["area"] == 60.0 and anns[1]["bbox"] == [0.0, 0.0, 30.0, 2.0]
    assert isinstance(anns[0]["segmentation"]["counts"], str)


def test_bad_samples_are_refused() -> None:
    with pytest.raises(ValueError, match="kind"):
        EvalSample("sagittal", SHAPE)
    with pytest.raises(ValueError, match="shape"):
        EvalSample("axial", SHAPE, [np.zeros((10, 10), bool)])
    with pytest.raises(ValueError, match="scores"):
        EvalSample("axial", SHAPE, [], [disk(1, 1, 1)], [])
