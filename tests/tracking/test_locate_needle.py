"""locate_needle on synthetic masks: rasterised thick bars at random oblique poses, with ragged ends."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tracker_core.geometry import SlicePose
from tracker_core.localization import (
    LocalizationError,
    NeedlePrior,
    TipOffsetError,
    TipOffsetTable,
    locate_needle,
)
from tracker_core.localization.tip_offset import COLUMNS, READOUTS
from tracker_core.tracking import TrackerConfig, TrackerError

from .synthetic import SHAPE, SPACING, bar_mask, random_direction, unit

ZERO = TipOffsetTable.zero()


def _case(rng: np.random.Generator, aligned: bool) -> tuple[SlicePose, np.ndarray, np.ndarray, float]:
    entry = rng.uniform(-30, 30, 3)
    a = random_direction(rng)
    L = float(rng.uniform(20, 100))
    tip = entry + L * a
    w = unit(np.cross(a, random_direction(rng)))
    n = unit(np.cross(a, w))
    centre = 0.5 * (entry + tip) + rng.uniform(-15, 15) * w
    # aligned: the needle along an image axis (as the planner sets it); else at a random in-plane angle.
    hint = a if aligned else unit(a + rng.uniform(-1, 1) * w)
    pose = SlicePose.from_normal(centre, n, read_hint=hint).normalized_for_access_i()
    return pose, entry, tip, float(rng.uniform(1.5, 3.5))


@pytest.mark.parametrize("aligned", [True, False])
@pytest.mark.parametrize("ragged_mm", [0.0, 1.5])
def test_recovers_entry_tip_and_axis_on_thick_bars(aligned: bool, ragged_mm: float) -> None:
    rng = np.random.default_rng(10 + int(aligned) + int(10 * ragged_mm))
    e_err, t_err, angs = [], [], []
    for _ in range(20):
        pose, entry, tip, radius = _case(rng, aligned)
        mask = bar_mask(pose, entry, tip, radius, rng=rng, ragged_mm=ragged_mm)
        a = unit(tip - entry)
        depth = float(np.linalg.norm(tip - entry))
        prior = NeedlePrior(entry + rng.normal(0, 2, 3), unit(a + rng.normal(0, 0.05, 3)), depth)
        est = locate_needle(mask, pose.T_patient_pixel(SHAPE, SPACING), prior=prior, tip_offset=ZERO)
        e_err.append(np.linalg.norm(est.entry_patient - entry))
        t_err.append(np.linalg.norm(est.tip_patient - tip))
        ang = float(np.degrees(np.arccos(min(1.0, float(est.axis_patient @ a)))))
        angs.append(ang)
        # Half a pixel across over the needle's length bounds the direction error of a binary mask.
        assert ang < max(0.5, float(np.degrees(0.5 * SPACING[0] / np.linalg.norm(tip - entry))))
        assert est.orientation_known and est.readout in READOUTS
    px = SPACING[0]
    # Sub-pixel: well under half a 1.5 mm pixel on average (about a third; which boundary pixels a bar
    # rasterises to differs in the last bits between CPUs, enough to move the mean of 20 by ~0.03 px),
    # never more than a pixel.
    assert np.mean(e_err) < 0.4 * px + 0.1 * ragged_mm and np.mean(t_err) < 0.4 * px + 0.1 * ragged_mm
    assert max(max(e_err), max(t_err)) < px
    assert np.mean(angs) < 0.3


def test_tip_is_the_end_deeper_along_the_prior() -> None:
    rng = np.random.default_rng(3)
    pose, entry, tip, r = _case(rng, aligned=False)
    mask = bar_mask(pose, entry, tip, r)
    T = pose.T_patient_pixel(SHAPE, SPACING)
    a = unit(tip - entry)
    fwd = locate_needle(mask, T, prior=NeedlePrior(entry, a, 50.0), tip_offset=ZERO)
    back = locate_needle(mask, T, prior=NeedlePrior(tip, -a, 50.0), tip_offset=ZERO)
    assert np.linalg.norm(fwd.tip_patient - tip) < 1.0 and np.linalg.norm(back.tip_patient - entry) < 1.0
    np.testing.assert_allclose(fwd.axis_patient, -back.axis_patient, atol=1e-9)
    bare = locate_needle(mask, T, tip_offset=ZERO)  # no prior: deterministic, flagged
    assert not bare.orientation_known
    assert bare.axis_patient[int(np.argmax(np.abs(bare.axis_patient)))] > 0


def _table(tip: float, entry: float, lateral: float) -> TipOffsetTable:
    cols = {ro: {"tip_offset_mm": np.full(2, tip), "entry_offset_mm": np.full(2, entry),
                 "lateral_offset_mm": np.full(2, lateral)} for ro in READOUTS}
    return TipOffsetTable(np.array([0.0, 90.0]), cols)


def test_offset_table_moves_the_ends_along_the_axis_and_across_for_a_cross_readout() -> None:
    rng = np.random.default_rng(4)
    for aligned_read in (True, False):
        entry = np.zeros(3)
        a = unit(np.array([1.0, 0.2, -0.3]))
        tip = entry + 60 * a
        w = unit(np.cross(a, [0.0, 0.0, 1.0]))
        n = unit(np.cross(a, w))
        pose = SlicePose.from_normal(0.5 * (entry + tip), n, read_hint=a if aligned_read else w)
        mask = bar_mask(pose, entry, tip, 2.0)
        T = pose.T_patient_pixel(SHAPE, SPACING)
        prior = NeedlePrior(entry, a, 60.0)
        base = locate_needle(mask, T, prior=prior, tip_offset=ZERO)
        corr = locate_needle(mask, T, prior=prior, tip_offset=_table(3.0, -1.0, 0.7))
        np.testing.assert_allclose(corr.tip_patient - base.tip_patient - 3.0 * base.axis_patient,
                                   (0.0 if aligned_read else 0.7) * pose.read, atol=1e-6)
        np.testing.assert_allclose(corr.entry_patient - base.entry_patient + 1.0 * base.axis_patient,
                                   (0.0 if aligned_read else 0.7) * pose.read, atol=1e-6)
        assert corr.readout == (base.readout if aligned_read else "across")
        np.testing.assert_allclose(corr.artifact_tip_patient, base.tip_patient, atol=1e-9)
    del rng


def test_out_of_plane_coordinate_comes_from_the_cross_section_line() -> None:
    entry = np.array([5.0, -3.0, 2.0])
    a = unit(np.array([0.3, 1.0, 0.2]))
    tip = entry + 50 * a
    w = unit(np.cross(a, [1.0, 0.0, 0.0]))
    n = unit(np.cross(a, w))
    # The slice sits 1.2 mm off the needle (inside the slab): the mask is the same, the plane is not.
    pose = SlicePose.from_normal(0.5 * (entry + tip) + 1.2 * n, n, read_hint=a)
    mask = bar_mask(pose, entry + 1.2 * n, tip + 1.2 * n, 2.0)
    T = pose.T_patient_pixel(SHAPE, SPACING)
    prior = NeedlePrior(entry, a, 50.0)
    plain = locate_needle(mask, T, prior=prior, tip_offset=ZERO)
    assert abs(float((plain.tip_patient - tip) @ n)) == pytest.approx(1.2, abs=1e-6)
    fused = locate_needle(mask, T, prior=prior, tip_offset=ZERO, through_plane_line=(entry + 10 * a, a))
    assert fused.through_plane_fused
    assert abs(float((fused.tip_patient - tip) @ n)) < 1e-6
    assert np.linalg.norm(fused.tip_patient - tip) < 1.0


def test_confidence_falls_for_a_blob_a_stray_and_disagreeing_cross_sections() -> None:
    entry, a = np.zeros(3), unit(np.array([1.0, 0.5, 0.0]))
    tip = entry + 60 * a
    w = unit(np.cross(a, [0.0, 0.0, 1.0]))
    n = unit(np.cross(a, w))
    pose = SlicePose.from_normal(0.5 * (entry + tip), n, read_hint=a)
    T = pose.T_patient_pixel(SHAPE, SPACING)
    prior = NeedlePrior(entry, a, 60.0)
    good = locate_needle(mask := bar_mask(pose, entry, tip, 2.0), T, prior=prior, score=0.9, tip_offset=ZERO,
                         cross_section_points=[entry + 5 * a, entry + 54 * a])
    blob = locate_needle(bar_mask(pose, entry + 25 * a, entry + 35 * a, 6.0), T, prior=prior, score=0.9,
                         tip_offset=ZERO)
    far = locate_needle(mask, T, prior=NeedlePrior(entry + 30 * w, unit(a + 0.6 * w), 60.0), score=0.9,
                        tip_offset=ZERO)
    off_cs = locate_needle(mask, T, prior=prior, score=0.9, tip_offset=ZERO,
                           cross_section_points=[entry + 5 * a + 6 * n, entry + 54 * a])
    assert good.confidence > 0.8
    assert blob.confidence_terms["linearity"] < 0.5 and blob.confidence < good.confidence
    assert far.confidence_terms["prior"] < 0.5 and far.confidence < good.confidence
    assert off_cs.confidence_terms["cross_sections"] < 0.1 and off_cs.confidence < 0.6
    assert 0.0 <= min(good.confidence_terms.values()) and max(good.confidence_terms.values()) <= 1.0


def test_bad_input_is_refused_with_a_clear_error() -> None:
    pose = SlicePose.from_normal([0, 0, 0], [0, 0, 1])
    T = pose.T_patient_pixel(SHAPE, SPACING)
    with pytest.raises(LocalizationError, match="at least"):
        locate_needle(np.zeros(SHAPE, bool), T)
    with pytest.raises(LocalizationError, match="2D"):
        locate_needle(np.zeros((2, 3, 4), bool), T)
    with pytest.raises(ValueError, match="last row"):
        bad = T.copy()
        bad[3, 0] = 1.0
        locate_needle(np.ones(SHAPE, bool), bad)
    with pytest.raises(LocalizationError, match="score"):
        locate_needle(np.ones(SHAPE, bool), T, score=1.5)


def test_tip_offset_table_round_trips_and_validates(tmp_path: Path) -> None:
    t = _table(2.0, -0.5, 0.3)
    p = tmp_path / "t.json"
    t.save(p)
    u = TipOffsetTable.load(p)
    for ro in READOUTS:
        for c in COLUMNS:
            np.testing.assert_allclose(u.columns[ro][c], t.columns[ro][c])
    # Interpolates in angle and clamps outside the range.
    cols = {ro: {"tip_offset_mm": np.array([0.0, 4.0, 8.0])} for ro in READOUTS}
    v = TipOffsetTable(np.array([10.0, 50.0, 90.0]), cols)
    assert v.lookup(30.0, "across")["tip_offset_mm"] == pytest.approx(2.0)
    assert v.lookup(0.0, "along_tip")["tip_offset_mm"] == pytest.approx(0.0)
    d = json.loads(p.read_text())
    d["format"] = "other"
    p.write_text(json.dumps(d))
    with pytest.raises(TipOffsetError, match="format"):
        TipOffsetTable.load(p)
    p.write_text("{not json")
    with pytest.raises(TipOffsetError, match="not valid JSON"):
        TipOffsetTable.load(p)
    with pytest.raises(TipOffsetError, match="increasing"):
        TipOffsetTable(np.array([50.0, 10.0]), cols)
    with pytest.raises(TipOffsetError, match="missing"):
        TipOffsetTable(np.array([0.0, 90.0]), {"across": {}})
    with pytest.raises(TipOffsetError, match="cannot read"):
        TipOffsetTable.load(tmp_path / "absent.json")


def test_prior_direction_fusion_weighs_the_fit_against_the_kinematics() -> None:
    entry, a = np.zeros(3), unit(np.array([1.0, 0.3, 0.0]))
    tip = entry + 20 * a  # short and wide: the fit's direction is uncertain
    w = unit(np.cross(a, [0.0, 0.0, 1.0]))
    n = unit(np.cross(a, w))
    pose = SlicePose.from_normal(0.5 * (entry + tip), n, read_hint=unit(a + 0.4 * w))
    T = pose.T_patient_pixel(SHAPE, SPACING)
    mask = bar_mask(pose, entry, tip, 4.0)
    turned = unit(a + np.tan(np.radians(4.0)) * w)  # the FK direction, 4° off in the slice plane
    prior = NeedlePrior(entry, turned, 20.0)
    plain = locate_needle(mask, T, prior=prior, tip_offset=ZERO)
    trust_fk = locate_needle(mask, T, prior=prior, tip_offset=ZERO, prior_direction_sigma_deg=0.01)
    trust_img = locate_needle(mask, T, prior=prior, tip_offset=ZERO, prior_direction_sigma_deg=1e4)
    ang = lambda u, v: float(np.degrees(np.arccos(min(1.0, float(u @ v)))))  # noqa: E731
    assert ang(trust_fk.axis_patient, turned) < 0.05
    assert ang(trust_img.axis_patient, plain.axis_patient) < 0.01
    mid = locate_needle(mask, T, prior=prior, tip_offset=ZERO, prior_direction_sigma_deg=3.0)
    assert ang(mid.axis_patient, turned) < ang(plain.axis_patient, turned)
    assert ang(mid.axis_patient, a) < 4.0


def test_cross_section_line_sets_the_in_plane_direction_by_inverse_variance() -> None:
    """A lopsided artifact whose centre line runs 5° off the needle in the slice: the cross-section line (the
    true direction) pulls the in-plane direction by its weight against the fit's, whose σ is at least
    FIT_DIRECTION_FLOOR_DEG; it replaces the blend with the prior rather than stacking on it."""
    from tracker_core.localization.locate import FIT_DIRECTION_FLOOR_DEG

    entry, a = np.array([2.0, -4.0, 1.0]), unit(np.array([1.0, 0.3, 0.1]))
    w = unit(np.cross(a, [0.0, 0.0, 1.0]))
    n = unit(np.cross(a, w))
    tilted = unit(a + np.tan(np.radians(5.0)) * w)  # what the mask shows
    pose = SlicePose.from_normal(entry + 20 * a, n, read_hint=a)
    T = pose.T_patient_pixel(SHAPE, SPACING)
    mask = bar_mask(pose, entry, entry + 40 * tilted, 2.5)
    line = (entry + 5 * a, a)
    ang = lambda u, v: float(np.degrees(np.arccos(min(1.0, abs(float(u @ v))))))  # noqa: E731
    plain = locate_needle(mask, T, tip_offset=ZERO, direction_hint=a, through_plane_line=line)
    assert plain.through_plane_fused and ang(plain.axis_patient, a) == pytest.approx(5.0, abs=0.5)
    exact = locate_needle(mask, T, tip_offset=ZERO, direction_hint=a, through_plane_line=line,
                          through_plane_sigma_deg=1e-3)
    assert ang(exact.axis_patient, a) < 0.02
    vague = locate_needle(mask, T, tip_offset=ZERO, direction_hint=a, through_plane_line=line,
                          through_plane_sigma_deg=1e4)
    assert ang(vague.axis_patient, plain.axis_patient) < 0.01
    # σ_line = the fit's floor: the line's weight is at least one half.
    even = locate_needle(mask, T, tip_offset=ZERO, direction_hint=a, through_plane_line=line,
                         through_plane_sigma_deg=FIT_DIRECTION_FLOOR_DEG)
    assert 0.02 < ang(even.axis_patient, a) <= 0.5 * ang(plain.axis_patient, a) + 0.05
    # The blend with the prior is replaced, not added: a prior turned the other way changes nothing.
    prior = NeedlePrior(entry, unit(a - np.tan(np.radians(6.0)) * w), 40.0)
    with_prior = locate_needle(mask, T, tip_offset=ZERO, prior=prior, through_plane_line=line,
                               through_plane_sigma_deg=FIT_DIRECTION_FLOOR_DEG, prior_direction_sigma_deg=0.01)
    assert ang(with_prior.axis_patient, even.axis_patient) < 1e-6
    # A line that the slice contradicts (3 mm out of a slab of ±2.5 mm) is not used at all.
    off = (entry + 5 * a + 3.0 * n, a)
    refused = locate_needle(mask, T, tip_offset=ZERO, direction_hint=a, through_plane_line=off,
                            through_plane_max_mm=2.5, through_plane_sigma_deg=1e-3)
    assert not refused.through_plane_fused
    assert ang(refused.axis_patient, plain.axis_patient) < 0.01
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(LocalizationError, match="through_plane_sigma_deg"):
            locate_needle(mask, T, tip_offset=ZERO, direction_hint=a, through_plane_line=line,
                          through_plane_sigma_deg=bad)


@pytest.mark.parametrize("blend", ["prior", "cross_section_line"])
def test_a_short_wide_artifact_leans_on_the_other_direction_more_than_a_long_thin_one(blend: str) -> None:
    """FIT_WIDTH_TILT: the fit's σ grows with width / length, so a 20 mm × 10 mm blob whose centre line runs
    6° off the needle is pulled toward the second direction (the true one here) far more than with the fit's
    standard error alone, while a 60 mm × 3 mm line hardly changes."""
    entry, a = np.array([2.0, -4.0, 1.0]), unit(np.array([1.0, 0.3, 0.1]))
    w = unit(np.cross(a, [0.0, 0.0, 1.0]))
    n = unit(np.cross(a, w))
    tilted = unit(a + np.tan(np.radians(6.0)) * w)  # what the mask shows
    ang = lambda u, v: float(np.degrees(np.arccos(min(1.0, abs(float(u @ v))))))  # noqa: E731

    def error(length: float, radius: float, k: float) -> float:
        pose = SlicePose.from_normal(entry + 0.5 * length * a, n, read_hint=a)
        T = pose.T_patient_pixel(SHAPE, SPACING)
        mask = bar_mask(pose, entry, entry + length * tilted, radius)
        if blend == "prior":
            est = locate_needle(mask, T, tip_offset=ZERO, prior=NeedlePrior(entry, a, length),
                                prior_direction_sigma_deg=3.0, fit_width_tilt=k)
        else:
            est = locate_needle(mask, T, tip_offset=ZERO, direction_hint=a, through_plane_line=(entry, a),
                                through_plane_sigma_deg=3.0, fit_width_tilt=k)
        return ang(est.axis_patient, a)

    wide_before, wide_after = error(20.0, 5.0, 0.0), error(20.0, 5.0, 0.25)
    assert wide_after < 0.6 * wide_before
    thin_before, thin_after = error(60.0, 1.5, 0.0), error(60.0, 1.5, 0.25)
    assert thin_after <= thin_before + 1e-9 and thin_before - thin_after < 1.0
    for bad in (-0.1, float("nan")):
        with pytest.raises(LocalizationError, match="fit_width_tilt"):
            locate_needle(bar_mask(SlicePose.from_normal(entry, n, read_hint=a), entry, entry + 20 * a, 2.0),
                          SlicePose.from_normal(entry, n, read_hint=a).T_patient_pixel(SHAPE, SPACING),
                          tip_offset=ZERO, direction_hint=a, fit_width_tilt=bad)
        with pytest.raises(TrackerError, match="fit_width_tilt"):
            TrackerConfig(fit_width_tilt=bad)
