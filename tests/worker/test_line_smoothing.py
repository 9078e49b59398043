"""The needle line the correction acts on: estimates of one line since the guide last moved, averaged with the
weight of the baseline each one saw its axis over."""

from __future__ import annotations

import numpy as np
import pytest

from console.worker.procedure import BiopsyProcedure, ProcedureConfig, line_weights


def _rot(axis: np.ndarray, deg: float, about: np.ndarray) -> np.ndarray:
    """``axis`` turned by ``deg`` about ``about`` (Rodrigues)."""
    k = about / np.linalg.norm(about)
    t = np.radians(deg)
    return axis * np.cos(t) + np.cross(k, axis) * np.sin(t) + k * (k @ axis) * (1 - np.cos(t))


def test_weights_follow_the_baseline_and_stop_at_the_floor() -> None:
    entries = np.zeros((4, 3))
    tips = np.array([[0, 0, 15.0], [0, 0, 25.0], [0, 0, 60.0], [0, 0, 90.0]])
    w = line_weights(entries, tips, centre_sigma_mm=0.7, inset_mm=11.0, floor_deg=1.5)
    assert w.sum() == pytest.approx(1.0)
    assert w[0] < w[1] < w[2]
    assert w[2] == pytest.approx(w[3])  # both deep enough that the floor is their σ
    # below the floor σ = atan(√2·σ_centre / baseline): 4 mm and 14 mm baselines
    s0, s1 = np.arctan(np.sqrt(2) * 0.7 / 4.0), np.arctan(np.sqrt(2) * 0.7 / 14.0)
    assert w[1] / w[0] == pytest.approx((s0 / s1) ** 2, rel=1e-6)
    same = line_weights(np.zeros((3, 3)), np.tile([0, 0, 30.0], (3, 1)), centre_sigma_mm=0.7, inset_mm=11.0,
                        floor_deg=1.5)
    assert same == pytest.approx([1 / 3] * 3)


def test_the_smoothed_axis_leans_on_the_deeper_estimates() -> None:
    proc = BiopsyProcedure(ProcedureConfig(centre_sigma_mm=0.7))
    true_axis = np.array([0.6, 0.0, 0.8])
    entry = np.array([10.0, -20.0, 0.0])
    side = np.array([0.0, 1.0, 0.0])
    # A needle inserted 15 → 50 mm along one line: the shallow estimates 4° off, the deep one 0.3° off.
    window = []
    for depth, err in ((15.0, 4.0), (20.0, 4.0), (25.0, 3.0), (50.0, 0.3)):
        a = _rot(true_axis, err, side)
        window.append((entry.copy(), entry + depth * a, a, 0.9, depth))
    proc._window = window
    proc._inserted_mm = 50.0
    _, tip, axis, conf = proc._smoothed()
    ang = np.degrees(np.arccos(np.clip(axis @ true_axis, -1, 1)))
    plain = np.mean([w[2] for w in window], axis=0)
    plain_ang = np.degrees(np.arccos(np.clip(plain @ true_axis / np.linalg.norm(plain), -1, 1)))
    assert plain_ang > 2.5  # the unweighted mean the loop used to steer on
    assert ang < 1.0
    assert conf == 0.9
    assert float(np.linalg.norm(tip - (entry + 50.0 * axis))) < 0.5


def test_the_procedure_takes_the_trackers_centre_sigma_unless_told() -> None:
    from tracker_core.segmentation import load_segmenter
    from tracker_core.tracking import CENTRE_SIGMA_CENTROID_MM, CENTRE_SIGMA_REFINED_MM, ThreeSliceTracker

    assert BiopsyProcedure(ProcedureConfig()).centre_sigma_mm == CENTRE_SIGMA_CENTROID_MM  # no tracker yet
    assert BiopsyProcedure(ProcedureConfig(centre_sigma_mm=0.45)).centre_sigma_mm == 0.45
    seg = load_segmenter()
    for config, want in ((ProcedureConfig(), CENTRE_SIGMA_REFINED_MM),  # the shipped segmenter: the refiner
                         (ProcedureConfig(centre_refiner="none"), CENTRE_SIGMA_CENTROID_MM),
                         (ProcedureConfig(centre_sigma_mm=0.45), 0.45)):
        proc = BiopsyProcedure(config)
        # the tracker as StartTracking builds it: the procedure's tracker config and its choice of refiner
        proc.tracker = ThreeSliceTracker(seg, proc._tracker_config(), centre_refiner=proc.refiner_for("centre", seg))
        assert proc.tracker.centre_sigma_mm == want
        assert proc.centre_sigma_mm == want
