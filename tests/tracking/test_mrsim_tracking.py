"""The localisation and the tracker on physics-based simulated slices (tracker_core.mrsim).

Masks here are the simulator's own artifact masks (``res.artifact_mask``: the ground-truth label a
segmenter is trained to reproduce), so these tests measure the localisation and the tip-offset
correction, not the segmenter. Scores are against the simulator's *physical* needle.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tracker_core.localization import NeedlePrior, TipOffsetTable, locate_needle
from tracker_core.segmentation import Detection
from tracker_core.tracking import (
    AxisEvent,
    EstimateEvent,
    NeedleLine,
    SlicePlanner,
    ThreeSliceTracker,
    TrackerConfig,
    calibrate_tip_offset,
)
from tracker_core.tracking.tip_offset_calibration import _direction_at_angle, calibration_pose

mrsim = pytest.importorskip("tracker_core.mrsim")

B0 = np.array([0.0, 0.0, -1.0])


def _needles(theta: float, n: int, rng: np.random.Generator, ph: object) -> list[tuple[object, NeedleLine]]:
    out: list[tuple[object, NeedleLine]] = []
    while len(out) < n:
        d = _direction_at_angle(theta, float(rng.uniform(0, 2 * np.pi)), B0)
        if d[1] < 0:
            d = -d
        tip = np.array([0.0, -12.0, 0.0]) + rng.uniform([-25, -15, -20], [25, 15, 20])
        if not bool(ph.contains(tip[None, :])[0]):  # type: ignore[attr-defined]
            continue
        needle = mrsim.Needle(tip, d, length_mm=150.0, gauge=14)
        entry = needle.entry_in(ph)
        if entry is None or not 20.0 <= float(np.linalg.norm(tip - entry)) <= 65.0:
            continue
        out.append((needle, NeedleLine(entry, d, float(np.linalg.norm(tip - entry)))))
    return out


def test_physical_tip_within_a_millimetre_after_the_offset_correction() -> None:
    """Held-out needles (seed unlike the calibration's) at 45–90° to B0, every readout relation."""
    rng = np.random.default_rng(20261214)
    ph = mrsim.Phantom.breast(seed=5)  # a phantom the shipped table was not calibrated on
    planner = SlicePlanner()
    table = TipOffsetTable.load()
    corrected, raw = [], []
    for theta in (45.0, 60.0, 75.0, 88.0):
        for ro in ("along_tip", "along_entry", "across"):
            for needle, line in _needles(theta, 3, rng, ph):
                pose = calibration_pose(line, ro, planner)  # type: ignore[arg-type]
                res = mrsim.MRSimulator(ph, seed=int(rng.integers(1 << 30))).slice(pose, needle)
                a = line.direction_patient
                prior = NeedlePrior(line.entry_patient + rng.normal(0, 1.5, 3),
                                    a + rng.normal(0, 0.03, 3), line.depth_mm + float(rng.normal(0, 2)))
                est = locate_needle(res.artifact_mask, res.T_patient_pixel, prior=prior, tip_offset=table)
                assert est.readout == ro
                corrected.append(float(np.linalg.norm(est.tip_patient - res.truth.tip_patient)))
                raw.append(float(np.linalg.norm(est.artifact_tip_patient - res.truth.tip_patient)))
    corrected_a, raw_a = np.array(corrected), np.array(raw)
    # About a millimetre: what is left is the tip artifact's tissue-dependent extent along the needle and
    # the artifact's lopsidedness across it (docs/tracking.md, "Measured").
    assert np.median(corrected_a) <= 1.25
    assert corrected_a.mean() <= 1.4
    assert corrected_a.mean() < 0.75 * raw_a.mean()  # the correction is doing real work (raw ≈ 2 mm here)


def test_tracker_follows_an_insertion_on_simulated_slices() -> None:
    """Full → refined-only → full updates on mrsim images while the needle advances 20 → 38 mm."""
    ph = mrsim.Phantom.breast(seed=0)
    sim = mrsim.MRSimulator(ph, seed=0)
    d = np.array([-0.3, 1.0, 0.25])
    d /= np.linalg.norm(d)
    entry = mrsim.Needle(np.array([10.0, -15.0, 5.0]), d, length_mm=150.0, gauge=14).entry_in(ph)
    assert entry is not None
    w = np.cross(d, [0.0, 0.0, 1.0])
    w /= np.linalg.norm(w)

    class ArtifactMaskSegmenter:
        """Returns the simulator's artifact mask of the frame just rendered (the label, as a detection)."""

        mask: np.ndarray | None = None

        def segment(self, image: np.ndarray, kind: str) -> list[Detection]:
            assert self.mask is not None and image.shape == self.mask.shape
            return [Detection(self.mask, 0.9, kind)] if self.mask.any() else []

    seg = ArtifactMaskSegmenter()
    trk = ThreeSliceTracker(seg)
    t = 0.0
    events: list[tuple[float, EstimateEvent, np.ndarray]] = []
    for depth in (20.0, 20.0, 26.0, 32.0, 38.0, 38.0):
        tip = entry + depth * d
        needle = mrsim.Needle(tip, d, length_mm=150.0, gauge=14)
        trk.update_prior(NeedlePrior(entry + 2.0 * w, d, depth))  # the FK is 2 mm off
        for _ in range(6):
            acq = trk.next_acquisitions()[0]
            assert acq.pose.is_access_i_conforming()
            res = sim.slice(acq.pose, needle)
            seg.mask = res.artifact_mask
            ev = trk.on_frame(acq.group, res.image, res.T_patient_pixel, t)
            t += 0.289
            if isinstance(ev, EstimateEvent):
                events.append((depth, ev, tip))
                break
    assert len(events) == 6
    paths = [ev.path for _, ev, _ in events]
    assert "refined_only" in paths and paths[0] == "full"
    deep = [float(np.linalg.norm(ev.estimate.tip_patient - tip)) for depth, ev, tip in events if depth >= 26]
    assert np.mean(deep) < 2.0
    kinds = [ev.movement.kind for depth, ev, _ in events[1:] if ev.movement is not None]
    assert kinds.count("forward") >= 2


@pytest.mark.slow
def test_the_backoff_after_a_tip_retreat_keeps_the_tips_bloom_out_of_the_axis() -> None:
    """TrackerConfig.tip_backoff_after_retreat with the shipped segmenter and refiners: twelve needles 19-37 mm
    deep, nearly across B0 (as in a Sunram7 breast approach), 9 mm shallower than the prior says (lost insertion
    steps). The tip cut 6 mm behind the prior's tip lies beyond the needle, the retreat finds it within a step of
    its end, where the bloom shifts the cross-section off the needle. With the backoff every tip cross-section that
    gave the first axis lies on the shaft, and the first full estimate's axis is better. Measured when it was
    written: 1.28° mean (worst 4.2°) against 2.85° (8.45°), tip 1.33 against 1.69 mm, for one more slice."""
    from tracker_core.segmentation import load_centre_refiner, load_segmenter, load_tip_refiner

    seg, centre, tip_refiner = load_segmenter(), load_centre_refiner(), load_tip_refiner()
    ph = mrsim.Phantom.breast(seed=5)
    rng = np.random.default_rng(7)
    needles = []
    while len(needles) < 12:
        d = np.array([0.978, -0.195, 0.079]) + rng.normal(0, 0.15, 3)
        d /= np.linalg.norm(d)
        tip = np.array([-45.0, -5.0, -3.0]) + rng.uniform(-10, 10, 3)
        needle = mrsim.Needle(tip, d, length_mm=150.0, gauge=18)
        entry = needle.entry_in(ph)
        if entry is not None and 18 <= float(np.linalg.norm(tip - entry)) <= 40:
            needles.append((needle, entry, tip, d))
    errs: dict[bool, list[float]] = {True: [], False: []}
    for i, (needle, entry, tip, d) in enumerate(needles):
        for on in (True, False):
            sim = mrsim.MRSimulator(ph, seed=i + 1)
            trk = ThreeSliceTracker(seg, TrackerConfig(tip_backoff_after_retreat=on), tip_refiner=tip_refiner,
                                    centre_refiner=centre)
            trk.update_prior(NeedlePrior(entry, d, float(np.linalg.norm(tip - entry)) + 9.0))
            t, first_axis = 0.0, True
            for _ in range(14):
                acq = trk.next_acquisitions()[0]
                res = sim.slice(acq.pose, needle)
                ev = trk.on_frame(acq.group, res.image, res.T_patient_pixel, t)
                t += 0.3
                if isinstance(ev, AxisEvent) and first_axis:
                    first_axis = False
                    behind = float((tip - ev.axis.tip_centre_patient) @ d)
                    if on and trk.tip_retreats_total:
                        assert trk.tip_backoffs_total == 1 and behind > 3.0, (i, behind)
                if isinstance(ev, EstimateEvent) and not ev.interim and ev.path == "full":
                    a = np.asarray(ev.estimate.axis_patient)
                    errs[on].append(float(np.degrees(np.arccos(min(1.0, abs(float(a @ d)))))))
                    break
    assert len(errs[True]) == len(errs[False]) == 12
    assert np.mean(errs[True]) < 0.75 * np.mean(errs[False]), errs
    assert max(errs[True]) < max(errs[False]), errs


def test_calibration_routine_builds_a_valid_table(tmp_path: Path) -> None:
    out = tmp_path / "tip_offset.json"
    table = calibrate_tip_offset(angles_deg=(30.0, 60.0, 85.0), n_per_cell=2, seed=3, out_path=out)
    again = TipOffsetTable.load(out)
    np.testing.assert_allclose(again.angles_deg, [30.0, 60.0, 85.0])
    for ro in ("along_tip", "along_entry", "across"):
        tip = table.columns[ro]["tip_offset_mm"]
        assert np.all(np.isfinite(tip)) and np.all(np.abs(tip) < 10.0)
        assert float(np.median(tip)) < 0.0  # the artifact reaches past the physical tip
        assert table.meta["n_samples"][ro] == [2, 2, 2]
    assert "min_entry_angle_deg" in again.meta
