"""The planner's geometry: the refined plane contains the needle, the cross-sections cut it at the intended
depths, and every plane obeys the Access-i vector rules."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from tracker_core.geometry import SlicePose
from tracker_core.tracking import NeedleLine, PlannerConfig, PlanningError, SlicePlanner, plane_contains_line

from .synthetic import random_direction, unit

B0 = np.array([0.0, 0.0, -1.0])


def _random_needles(n: int, seed: int) -> list[NeedleLine]:
    rng = np.random.default_rng(seed)
    return [NeedleLine(rng.uniform(-60, 60, 3), random_direction(rng), float(rng.uniform(10, 120))) for _ in range(n)]


def _conforming(pose: SlicePose) -> bool:
    return pose.is_access_i_conforming() and bool(np.allclose(np.cross(pose.phase, pose.read), pose.normal))


def _cut_depth(pose: SlicePose, needle: NeedleLine) -> float:
    """Distance past the entry where the needle line crosses the plane."""
    return float((pose.position - needle.entry_patient) @ pose.normal / (needle.direction_patient @ pose.normal))


@pytest.mark.parametrize("roll", ["b0", "sagittal", "coronal", "axial"])
def test_refined_plane_contains_the_needle_and_reads_along_it(roll: str) -> None:
    planner = SlicePlanner(PlannerConfig(refined_roll=roll))  # type: ignore[arg-type]
    for needle in _random_needles(200, seed=1):
        a = needle.direction_patient
        std = {"sagittal": [1, 0, 0], "coronal": [0, 1, 0], "axial": [0, 0, 1]}
        if roll != "b0" and abs(float(a @ np.asarray(std[roll], float))) > 0.99:
            continue  # the needle runs along that plane's normal: no such plane (tested below)
        pose = planner.plan_refined(needle)
        assert _conforming(pose)
        # Both ends (and so the whole segment) lie in the plane.
        assert plane_contains_line(pose, needle.entry_patient, a, needle.depth_mm) < 1e-9
        # The needle runs along an image axis: the readout, or the phase where the sign rule forbids it.
        assert max(abs(float(pose.read @ a)), abs(float(pose.phase @ a))) > 1 - 1e-12
        # Centred on the needle's midpoint, so a 288 mm FOV holds it with margin.
        np.testing.assert_allclose(pose.position, needle.entry_patient + 0.5 * needle.depth_mm * a, atol=1e-9)


def test_readout_runs_along_the_needle_whenever_the_sign_rule_allows() -> None:
    planner = SlicePlanner()
    n_read = 0
    needles = _random_needles(300, seed=2)
    for needle in needles:
        pose = planner.plan_refined(needle)
        if abs(float(pose.read @ needle.direction_patient)) > 1 - 1e-12:
            n_read += 1
        else:
            # Phase along the needle: then a readout along it would break the Access-i sign rule.
            a = needle.direction_patient
            for s in (1.0, -1.0):
                alt = SlicePose(pose.position, pose.normal, np.cross(s * a, pose.normal), s * a)
                assert not alt.is_access_i_conforming()
    assert 0.3 * len(needles) < n_read < 0.7 * len(needles)  # geometry decides, about half each


def test_b0_roll_puts_b0_in_the_refined_plane() -> None:
    planner = SlicePlanner()
    for needle in _random_needles(200, seed=3):
        theta = np.degrees(np.arccos(abs(float(needle.direction_patient @ B0))))
        pose = planner.plan_refined(needle)
        if theta > 30:
            # B0's direction lies in the plane (the blend toward a standard plane has faded out here).
            assert abs(float(pose.normal @ B0)) < np.sin(np.radians(0.1))


def test_b0_roll_stays_defined_and_continuous_for_a_needle_along_b0() -> None:
    planner = SlicePlanner()
    normals = []
    for tilt in np.linspace(0.0, 3.0, 31):  # 0° .. 3° from B0, in one azimuth
        a = unit(np.array([np.sin(np.radians(tilt)), 0.0, -np.cos(np.radians(tilt))]))
        pose = planner.plan_refined(NeedleLine(np.zeros(3), a, 50.0))
        assert plane_contains_line(pose, np.zeros(3), a, 50.0) < 1e-9
        normals.append(pose.normal)
    steps = [np.degrees(np.arccos(min(1.0, abs(float(n0 @ n1))))) for n0, n1 in itertools.pairwise(normals)]
    assert max(steps) < 5.0  # no jump of the plane as the needle passes near B0


@pytest.mark.parametrize("mode", ["perpendicular", "axial"])
def test_cross_sections_cut_the_needle_at_the_intended_depths(mode: str) -> None:
    cfg = PlannerConfig(cross_section_mode=mode, entry_inset_mm=5.0, tip_backoff_mm=6.0)  # type: ignore[arg-type]
    planner = SlicePlanner(cfg)
    n_axial = 0
    for needle in _random_needles(200, seed=4):
        plan = planner.plan_cross_sections(needle)
        for pose in (plan.entry, plan.tip):
            assert _conforming(pose)
        s_e, s_t = plan.entry_cut_mm, plan.tip_cut_mm
        if needle.depth_mm - 11.0 >= cfg.min_baseline_mm:
            assert s_e == pytest.approx(5.0) and s_t == pytest.approx(needle.depth_mm - 6.0)
        else:
            assert s_e == pytest.approx(0.25 * needle.depth_mm) and s_t == pytest.approx(0.75 * needle.depth_mm)
        assert _cut_depth(plan.entry, needle) == pytest.approx(s_e, abs=1e-9)
        assert _cut_depth(plan.tip, needle) == pytest.approx(s_t, abs=1e-9)
        # Centred on the needle: the cut point is the slice centre.
        np.testing.assert_allclose(plan.entry.position, needle.point_at(s_e), atol=1e-9)
        a = needle.direction_patient
        if plan.mode_used == "perpendicular":
            assert abs(float(plan.entry.normal @ a)) == pytest.approx(1.0)
        else:
            n_axial += 1
            np.testing.assert_allclose(np.abs(plan.tip.normal), [0, 0, 1], atol=1e-12)
            assert np.degrees(np.arcsin(abs(a[2]))) >= cfg.min_axial_angle_deg
    if mode == "axial":
        assert n_axial > 100


def test_axial_mode_falls_back_for_a_needle_lying_in_the_axial_plane() -> None:
    planner = SlicePlanner(PlannerConfig(cross_section_mode="axial"))
    plan = planner.plan_cross_sections(NeedleLine(np.zeros(3), unit(np.array([1.0, 0.2, 0.05])), 40.0))
    assert plan.mode_used == "perpendicular" and plan.notes
    assert abs(float(plan.entry.normal @ unit(np.array([1.0, 0.2, 0.05])))) == pytest.approx(1.0)


def test_search_planes_are_bounded_conforming_and_pivot_about_the_entry() -> None:
    cfg = PlannerConfig(search_tilts_deg=(3.0, -3.0), search_offsets_mm=(2.5, -2.5))
    planner = SlicePlanner(cfg)
    for needle in _random_needles(50, seed=5):
        refined = planner.plan_refined(needle)
        planes = planner.search_planes(needle, refined)
        assert len(planes) == 4
        for p in planes:
            assert _conforming(p)
        for p in planes[:2]:  # tilts contain the entry point and are 3° from the refined plane
            assert abs(float(p.signed_distance(needle.entry_patient))) < 1e-9
            ang = np.degrees(np.arccos(min(1.0, abs(float(p.normal @ refined.normal)))))
            assert ang == pytest.approx(3.0, abs=1e-6)
        for p, off in zip(planes[2:], (2.5, -2.5), strict=True):
            assert abs(float(p.normal @ refined.normal)) == pytest.approx(1.0)
            assert abs(float(refined.signed_distance(p.position))) == pytest.approx(abs(off))


def test_planner_refuses_what_it_cannot_plan() -> None:
    with pytest.raises(PlanningError, match="cross_section_mode"):
        PlannerConfig(cross_section_mode="oblique")  # type: ignore[arg-type]
    with pytest.raises(PlanningError, match="FOV"):
        SlicePlanner(PlannerConfig(fov_mm=(100.0, 100.0))).plan_refined(NeedleLine(np.zeros(3), [1, 0, 0], 90.0))
    with pytest.raises(PlanningError, match="bounded"):
        PlannerConfig(search_tilts_deg=(1, 2, 3, 4, 5), search_offsets_mm=(1, 2, 3, 4))
    with pytest.raises(PlanningError, match="zero length"):
        NeedleLine(np.zeros(3), np.zeros(3), 10.0)
    with pytest.raises(PlanningError, match="parallel"):
        SlicePlanner(PlannerConfig(refined_roll="axial")).plan_refined(NeedleLine(np.zeros(3), [0, 0, 1], 40.0))


@pytest.mark.parametrize("moved", ["tip_retreat_mm", "entry_advance_mm"])
def test_a_moved_cut_moves_along_the_needle_and_stops_short_of_the_other_cut(moved: str) -> None:
    """A retreated tip cut moves back toward the entry, an advanced entry cut deeper toward the tip; neither comes
    closer than ``min_cut_gap_mm`` to the other cut, which stays where it was."""
    planner = SlicePlanner(PlannerConfig(entry_inset_mm=5.0, tip_backoff_mm=6.0, min_cut_gap_mm=2.0))
    tip_moves = moved == "tip_retreat_mm"
    for needle in _random_needles(50, seed=9 if tip_moves else 10):
        base = planner.plan_cross_sections(needle)
        for amount in (1.0, 2.5, 5.0, 7.5, 15.0, 100.0):
            plan = planner.plan_cross_sections(needle, **{moved: amount})
            if tip_moves:
                cut, pose, kept, kept_base = plan.tip_cut_mm, plan.tip, plan.entry, base.entry
                want = max(base.tip_cut_mm - amount, min(base.tip_cut_mm, base.entry_cut_mm + 2.0))
                assert plan.entry_cut_mm == pytest.approx(base.entry_cut_mm)
            else:
                cut, pose, kept, kept_base = plan.entry_cut_mm, plan.entry, plan.tip, base.tip
                want = min(base.entry_cut_mm + amount, max(base.entry_cut_mm, base.tip_cut_mm - 2.0))
                assert plan.tip_cut_mm == pytest.approx(base.tip_cut_mm)
                assert planner.cut_depths(needle.depth_mm, entry_advance_mm=amount) == pytest.approx(
                    (plan.entry_cut_mm, plan.tip_cut_mm))
            assert _conforming(pose)
            np.testing.assert_allclose(kept.position, kept_base.position, atol=1e-12)
            assert cut == pytest.approx(want)
            assert _cut_depth(pose, needle) == pytest.approx(want, abs=1e-9)
            np.testing.assert_allclose(pose.position, needle.point_at(want), atol=1e-9)
            # Both cuts moved: they never cross.
            both = planner.plan_cross_sections(needle, entry_advance_mm=amount, tip_retreat_mm=amount)
            assert both.entry_cut_mm <= both.tip_cut_mm + 1e-9
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(PlanningError, match=moved):
            planner.plan_cross_sections(NeedleLine(np.zeros(3), [1, 0, 0], 40.0), **{moved: bad})
    with pytest.raises(PlanningError, match="min_cut_gap_mm"):
        PlannerConfig(min_cut_gap_mm=-1.0)
