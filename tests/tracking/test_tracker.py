"""ThreeSliceTracker end to end on synthetic slab images: full, refined-only and search update paths,
ROI gating, prior resets and pipelined acquisition."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from tracker_core.localization import NeedlePrior, TipOffsetTable
from tracker_core.segmentation import Detection
from tracker_core.tracking import (
    CENTRE_SIGMA_CENTROID_MM,
    CENTRE_SIGMA_REFINED_MM,
    Acquisition,
    AxisEstimate,
    AxisEvent,
    EstimateEvent,
    MissEvent,
    NeedleLine,
    ThreeSliceTracker,
    TrackerConfig,
    TrackerError,
    TrackerEvent,
    plane_contains_line,
)

from .synthetic import ThresholdSegmenter, render_slice, unit

ZERO = TipOffsetTable.zero()


class World:
    """The true needle (a flat-ended bar of artifact) and a scanner that renders any slice of it."""

    def __init__(self, entry: np.ndarray, direction: np.ndarray, depth: float, seed: int = 0) -> None:
        self.entry = np.asarray(entry, float)
        self.direction = unit(np.asarray(direction, float))
        self.depth = depth
        self.rng = np.random.default_rng(seed)
        self.t = 0.0
        self.blobs: tuple[tuple[np.ndarray, float], ...] = ()

    @property
    def tip(self) -> np.ndarray:
        out: np.ndarray = self.entry + self.depth * self.direction
        return out

    def acquire(self, acq: Acquisition) -> tuple[np.ndarray, np.ndarray, float]:
        img, T = render_slice(acq.pose, self.entry, self.tip, rng=self.rng, blobs=self.blobs)
        self.t += 0.289
        return img, T, self.t


def _fk_prior(world: World, lateral_mm: float = 2.0, turn_deg: float = 2.0) -> NeedlePrior:
    """The FK's view: the entry off by ``lateral_mm`` and the direction off by ``turn_deg`` (skipped steps)."""
    a = world.direction
    w = unit(np.cross(a, [0.3, 0.2, 1.0]))
    d = unit(a + np.tan(np.radians(turn_deg)) * unit(np.cross(a, w)))
    return NeedlePrior(world.entry + lateral_mm * w, d, world.depth)


def _step(trk: ThreeSliceTracker, world: World) -> tuple[Acquisition, TrackerEvent | None]:
    acq = trk.next_acquisitions()[0]
    img, T, t = world.acquire(acq)
    return acq, trk.on_frame(acq.group, img, T, t)


def _tip_error(ev: EstimateEvent, world: World) -> float:
    return float(np.linalg.norm(ev.estimate.tip_patient - world.tip))


def test_full_update_finds_the_needle_despite_a_wrong_prior() -> None:
    world = World([40.0, 10.0, -5.0], [-1.0, 0.3, 0.4], 45.0)
    seg = ThresholdSegmenter()
    trk = ThreeSliceTracker(seg, tip_offset=ZERO, prior=_fk_prior(world, 3.0, 3.0))
    assert [a.purpose for a in trk.next_acquisitions()] == ["entry", "tip", "refined"]
    assert [a.group for a in trk.next_acquisitions()] == [0, 1, 2]
    acq, ev = _step(trk, world)
    assert acq.purpose == "entry" and ev is None  # one cross-section: no axis yet
    acq, ev = _step(trk, world)
    assert acq.purpose == "tip" and isinstance(ev, AxisEvent)
    assert np.degrees(np.arccos(float(ev.axis.direction_patient @ world.direction))) < 1.5
    # The refined plane is now planned from the axis: it contains the true needle to within the axis error.
    refined = trk.next_acquisitions()
    assert [a.purpose for a in refined] == ["refined"]
    assert plane_contains_line(refined[0].pose, world.entry, world.direction, world.depth) < 1.0
    acq, ev = _step(trk, world)
    assert isinstance(ev, EstimateEvent) and ev.path == "full" and ev.movement is None
    assert _tip_error(ev, world) < 1.0
    assert np.linalg.norm(ev.estimate.entry_patient - world.entry) < 1.5
    assert ev.estimate.confidence > 0.8 and ev.estimate.through_plane_fused
    assert seg.calls == ["axial", "axial", "refined"]
    # Every plane the tracker asked for satisfied the Access-i rules.
    for a in trk.next_acquisitions():
        assert a.pose.is_access_i_conforming()


def test_insertion_along_the_axis_takes_the_refined_only_path_and_moves_the_tip_slice() -> None:
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 30.0, seed=1)
    # (No re-estimation for a longer baseline here: that rule has its own test below.)
    cfg = TrackerConfig(full_every=0, reestimate_baseline_gain=100.0)
    trk = ThreeSliceTracker(ThresholdSegmenter(), cfg, tip_offset=ZERO, prior=_fk_prior(world))
    for _ in range(3):
        _, ev = _step(trk, world)
    assert isinstance(ev, EstimateEvent) and ev.next_path == "refined_only"
    tip_cut_before = trk.planner.plan_cross_sections(trk.predicted_needle()).tip.position.copy()
    for k in range(4):
        world.depth += 6.0
        trk.update_prior(NeedlePrior(_fk_prior(world).entry_patient, _fk_prior(world).direction_patient, world.depth))
        acqs = trk.next_acquisitions()
        assert [a.purpose for a in acqs] == ["refined"]
        # The refined plane, planned from the last estimate advanced by the FK, still holds the needle.
        assert plane_contains_line(acqs[0].pose, world.entry, world.direction, world.depth) < 1.0
        _, ev = _step(trk, world)
        assert isinstance(ev, EstimateEvent) and ev.path == "refined_only"
        assert ev.movement is not None and ev.movement.kind == "forward"
        assert ev.movement.axial_mm == pytest.approx(6.0, abs=1.0)
        assert _tip_error(ev, world) < 1.0, k
    # The tip cross-section followed the tip: 24 mm deeper along the needle.
    tip_cut_after = trk.planner.plan_cross_sections(trk.predicted_needle()).tip.position
    assert float((tip_cut_after - tip_cut_before) @ world.direction) == pytest.approx(24.0, abs=1.5)


def test_a_deeper_needle_gets_its_orientation_re_estimated_on_a_longer_baseline() -> None:
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 22.0, seed=8)
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(full_every=0), tip_offset=ZERO,
                            prior=_fk_prior(world))
    for _ in range(3):
        _, ev = _step(trk, world)
    assert isinstance(ev, EstimateEvent) and trk.axis is not None
    first_baseline = trk.axis.baseline_mm
    paths = []
    for _ in range(4):
        world.depth += 6.0
        trk.update_prior(NeedlePrior(_fk_prior(world).entry_patient, _fk_prior(world).direction_patient, world.depth))
        while True:
            _, ev = _step(trk, world)
            if isinstance(ev, EstimateEvent):
                paths.append(ev.path)
                break
    # Refined-only while the baseline could not grow much, then a full update on the longer baseline.
    assert paths[0] == "refined_only" and "full" in paths
    assert trk.axis.baseline_mm >= 1.5 * first_baseline


def test_lateral_movement_in_the_plane_sends_the_tracker_back_to_the_cross_sections() -> None:
    world = World([10.0, -20.0, 0.0], [0.2, 1.0, 0.3], 50.0, seed=2)
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(full_every=0), tip_offset=ZERO,
                            prior=_fk_prior(world))
    for _ in range(3):
        _, ev = _step(trk, world)
    assert isinstance(ev, EstimateEvent) and ev.next_path == "refined_only"
    # The needle is pushed 3 mm sideways within the refined plane (the FK does not know).
    pose = trk.next_acquisitions()[0].pose
    w = unit(np.cross(pose.normal, world.direction))
    world.entry = world.entry + 3.0 * w
    _, ev = _step(trk, world)
    assert isinstance(ev, EstimateEvent) and ev.movement is not None
    assert ev.movement.moved_laterally and ev.movement.lateral_mm == pytest.approx(3.0, abs=0.8)
    assert ev.next_path == "full"
    assert [a.purpose for a in trk.next_acquisitions()] == ["entry", "tip", "refined"]


def test_needle_leaving_the_plane_triggers_a_bounded_search_that_finds_it() -> None:
    world = World([0.0, 0.0, 0.0], [1.0, 0.1, 0.2], 60.0, seed=3)
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(full_every=0), tip_offset=ZERO,
                            prior=_fk_prior(world, 1.0, 1.0))
    for _ in range(3):
        _, ev = _step(trk, world)
    assert isinstance(ev, EstimateEvent)
    # The needle pivots 5° out of the refined plane about its entry: the tip part leaves the 5 mm slab.
    n = trk.next_acquisitions()[0].pose.normal
    world.direction = unit(world.direction + np.tan(np.radians(5.0)) * n)
    _, ev = _step(trk, world)
    assert isinstance(ev, MissEvent) and "searching 4" in ev.reason and ev.partial is not None
    acqs = trk.next_acquisitions()
    assert [a.purpose for a in acqs] == ["search"] * 4 and {a.group for a in acqs} == {2}
    events = []
    for a in acqs:
        img, T, t = world.acquire(a)
        events.append(trk.on_frame(a.group, img, T, t))
    assert events[:3] == [None, None, None]
    final = events[3]
    assert isinstance(final, EstimateEvent) and final.path == "search" and final.next_path == "full"
    # Seen whole in the tilted plane: out of plane by up to its half-slab (2.1 mm here) plus in-plane error.
    assert _tip_error(final, world) < 3.0
    # The next update re-estimates the orientation and is accurate again.
    for _ in range(3):
        _, ev = _step(trk, world)
    assert isinstance(ev, EstimateEvent) and _tip_error(ev, world) < 1.0


def test_a_refined_view_shorter_than_the_tip_cross_section_is_not_taken_as_whole() -> None:
    """A 2.5° out-of-plane turn hides only the last ~20 % of a 60 mm needle: the length check alone would
    pass it, but the tip cross-section saw the needle deeper than the refined slice's tip."""
    world = World([0.0, 0.0, 0.0], [1.0, 0.1, 0.2], 60.0, seed=9)
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(full_every=0), tip_offset=ZERO,
                            prior=_fk_prior(world, 1.0, 1.0))
    for _ in range(3):
        _, ev = _step(trk, world)
    assert isinstance(ev, EstimateEvent) and ev.next_path == "refined_only"
    n = trk.next_acquisitions()[0].pose.normal
    world.direction = unit(world.direction + np.tan(np.radians(2.5)) * n)
    _, ev = _step(trk, world)
    assert isinstance(ev, MissEvent) and "tip cross-section saw the needle" in ev.reason
    assert ev.partial is not None and ev.partial.length_mm > 0.6 * 60.0
    assert [a.purpose for a in trk.next_acquisitions()] == ["search"] * 4


def test_roi_gating_drops_a_distractor_that_the_segmenter_ranks_first() -> None:
    world = World([20.0, 0.0, 0.0], [-1.0, 0.0, 0.3], 40.0, seed=4)
    trk = ThreeSliceTracker(ThresholdSegmenter(), tip_offset=ZERO, prior=_fk_prior(world))
    # A big dark blob 40 mm from the needle, in every slice near it, larger than the needle's artifact.
    mid = world.entry + 20 * world.direction
    cs = trk.planner.plan_cross_sections(trk.predicted_needle())
    offset = unit(np.cross(world.direction, [0.0, 1.0, 0.0])) * 40.0
    world.blobs = tuple((p + offset, 9.0) for p in (cs.entry.position, cs.tip.position, mid))
    events = [_step(trk, world)[1] for _ in range(3)]
    assert isinstance(events[1], AxisEvent)
    ev = events[2]
    assert isinstance(ev, EstimateEvent) and _tip_error(ev, world) < 1.0


def test_no_needle_in_view_is_a_miss_with_a_reason() -> None:
    world = World([20.0, 0.0, 0.0], [-1.0, 0.0, 0.3], 40.0, seed=5)
    far = NeedlePrior(world.entry + np.array([0.0, 60.0, 0.0]), world.direction, 40.0)
    trk = ThreeSliceTracker(ThresholdSegmenter(), tip_offset=ZERO, prior=far)
    events = []
    for acq in trk.next_acquisitions():  # one round of a round-robin scanner
        img, T, t = world.acquire(acq)
        events.append(trk.on_frame(acq.group, img, T, t))
    assert all(isinstance(e, MissEvent) for e in events)
    assert isinstance(events[2], MissEvent) and events[2].consecutive_misses == 3
    assert "entry cross-section" in events[0].reason and "refined slice" in events[2].reason
    assert trk.estimate is None and trk.path == "full"
    # The missed cross-sections are still wanted (the full update cannot complete without them).
    assert [a.purpose for a in trk.next_acquisitions()] == ["entry", "tip", "refined"]


def _tracking_a_still_needle() -> tuple[ThreeSliceTracker, NeedlePrior]:
    """A tracker past its first full update on a still needle, and its prior."""
    world = World([20.0, 0.0, 0.0], [-1.0, 0.0, 0.3], 40.0, seed=6)
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(full_every=0), tip_offset=ZERO,
                            prior=_fk_prior(world))
    for _ in range(3):
        _step(trk, world)
    assert trk.estimate is not None and trk.path == "refined_only"
    p = trk.prior
    assert p is not None
    return trk, p


def test_reoriented_prior_restarts_from_the_prior() -> None:
    trk, p = _tracking_a_still_needle()
    # A pure advance keeps the estimate; a turn of 10° (retract and re-orient) drops it.
    trk.update_prior(NeedlePrior(p.entry_patient, p.direction_patient, p.depth_mm + 3.0))
    assert trk.estimate is not None
    trk.update_prior(NeedlePrior(p.entry_patient, unit(p.direction_patient + np.array([0.0, 0.18, 0.0])), 10.0))
    assert trk.estimate is None and trk.axis is None and trk.path == "full"
    assert [a.purpose for a in trk.next_acquisitions()] == ["entry", "tip", "refined"]


def test_any_guide_move_restarts_from_the_prior() -> None:
    """A 1° re-orientation is below the reset thresholds, but the caller says the guide moved: the old axis
    would put the refined plane off a deep needle's tip, so the orientation is measured again."""
    trk, p = _tracking_a_still_needle()
    turned = NeedlePrior(p.entry_patient, unit(p.direction_patient + np.array([0.0, 0.0175, 0.0])), p.depth_mm)
    trk.update_prior(turned)
    assert trk.estimate is not None and trk.path == "refined_only"  # not said: under the thresholds, kept
    trk.update_prior(turned, guide_moved=True)
    assert trk.estimate is None and trk.axis is None and trk.path == "full"


def test_pipelined_acquisition_with_plans_one_frame_stale_still_tracks_an_insertion() -> None:
    """The caller plans slice k+1 before slice k is processed (it is being acquired meanwhile)."""
    world = World([-20.0, -10.0, 30.0], [0.7, 0.3, -0.6], 20.0, seed=7)
    trk = ThreeSliceTracker(ThresholdSegmenter(), tip_offset=ZERO, prior=_fk_prior(world))
    pending: tuple[Acquisition, np.ndarray, np.ndarray, float] | None = None
    errors = []
    for _ in range(18):
        acq = trk.next_acquisitions()[0]  # planned before the previous frame is processed
        frame = (acq, *world.acquire(acq))
        if pending is not None:
            a, img, T, t = pending
            ev = trk.on_frame(a.group, img, T, t)
            if isinstance(ev, EstimateEvent):
                errors.append(_tip_error(ev, world))
        pending = frame
        world.depth += 1.0  # a slow continuous insertion: 1 mm per slice
        trk.update_prior(NeedlePrior(_fk_prior(world).entry_patient, _fk_prior(world).direction_patient,
                                     world.depth))
    assert len(errors) >= 4
    # Estimates lag the insertion by at most the 1-2 mm moved since that frame was acquired.
    assert max(errors[1:]) < 3.0


def test_bad_calls_are_refused() -> None:
    trk = ThreeSliceTracker(ThresholdSegmenter(), tip_offset=ZERO)
    with pytest.raises(TrackerError, match="prior"):
        trk.next_acquisitions()
    trk.update_prior(NeedlePrior([0, 0, 0], [1, 0, 0], 30.0))
    T = np.eye(4)
    with pytest.raises(TrackerError, match="slice group 7"):
        trk.on_frame(7, np.ones((8, 8)), T, 0.0)
    with pytest.raises(TrackerError, match="2D"):
        trk.on_frame(0, np.ones(8), T, 0.0)
    with pytest.raises(TrackerError, match="acquired_at"):
        trk.on_frame(0, np.ones((8, 8)), T, float("nan"))
    with pytest.raises(TrackerError, match="segment"):
        ThreeSliceTracker(object())  # type: ignore[arg-type]
    with pytest.raises(TrackerError, match="distinct"):
        TrackerConfig(entry_group=1, tip_group=1)


def test_round_robin_scanner_with_all_groups_kept_set_from_planned_poses() -> None:
    """A scanner that cycles groups 0, 1, 2 on its own; the caller re-sets all three geometries from
    ``planned_poses()`` after each frame, which takes effect one acquisition later."""
    world = World([15.0, -25.0, 5.0], [-0.4, 1.0, -0.3], 25.0, seed=10)
    trk = ThreeSliceTracker(ThresholdSegmenter(), tip_offset=ZERO, prior=_fk_prior(world))
    geometry = trk.planned_poses()
    assert set(geometry) == {0, 1, 2} and all(p.is_access_i_conforming() for p in geometry.values())
    in_flight: tuple[tuple[int, np.ndarray, np.ndarray, float], np.ndarray] | None = None
    errors, kinds = [], []
    for k in range(24):
        group = k % 3
        frame = ((group, *world.acquire(Acquisition(group, geometry[group], "refined"))), world.tip.copy())
        if in_flight is not None:
            ev = trk.on_frame(*in_flight[0])
            kinds.append(None if ev is None else ev.kind)
            if isinstance(ev, EstimateEvent):  # scored against the tip when that frame was acquired
                errors.append(float(np.linalg.norm(ev.estimate.tip_patient - in_flight[1])))
        geometry = trk.planned_poses()
        in_flight = frame
        if k % 3 == 2:
            world.depth += 2.0
            p = _fk_prior(world)
            trk.update_prior(NeedlePrior(p.entry_patient, p.direction_patient, world.depth))
    assert kinds.count("axis") >= 4 and len(errors) >= 6
    assert max(errors[1:]) < 1.5
    assert float(np.mean(errors[1:])) < 1.0


def _track_to_estimate(trk: ThreeSliceTracker, world: World, max_frames: int = 12) -> EstimateEvent:
    for _ in range(max_frames):
        _, ev = _step(trk, world)
        if isinstance(ev, EstimateEvent):
            return ev
    raise AssertionError("no estimate")


@pytest.mark.parametrize("odometer", [True, False])
def test_a_dark_structure_in_line_with_the_tip_does_not_move_the_tip_when_an_odometer_is_kept(odometer: bool) -> None:
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 30.0, seed=3)
    cfg = TrackerConfig(full_every=0, reestimate_baseline_gain=100.0)
    ins = 30.0

    def prior() -> NeedlePrior:
        p = _fk_prior(world, 1.0, 1.0)
        return NeedlePrior(p.entry_patient, p.direction_patient, world.depth, inserted_mm=ins if odometer else None)

    trk = ThreeSliceTracker(ThresholdSegmenter(), cfg, tip_offset=ZERO, prior=prior())
    for _ in range(3):  # three agreeing image tips make the reference
        ev = _track_to_estimate(trk, world)
        assert ev.estimate.tip_source == "image" and _tip_error(ev, world) < 1.0
    # Insert 5 mm into a dark lesion just beyond the new tip: the mask runs on through it.
    world.depth += 5.0
    ins += 5.0
    world.blobs = ((world.tip + 3.0 * world.direction, 3.5),)
    trk.update_prior(prior())
    ev = _track_to_estimate(trk, world)
    over = float((ev.estimate.tip_patient - world.tip) @ world.direction)
    if odometer:
        assert ev.estimate.tip_source == "kinematics"
        assert abs(over) < 1.0 and ev.estimate.confidence < 0.9
        # The structure stays in line estimate after estimate: a consistent overshoot is still not believed.
        for _ in range(4):
            ev = _track_to_estimate(trk, world)
            assert ev.estimate.tip_source == "kinematics"
            assert abs(float((ev.estimate.tip_patient - world.tip) @ world.direction)) < 1.0
    else:  # nothing independent of the joint counts to compare with: the image is taken as it is
        assert ev.estimate.tip_source == "image" and over > 5.0


def test_a_single_first_image_tip_is_not_a_reference() -> None:
    # The first estimate after a guide move can be the bad one: a later tip that disagrees replaces it. (The
    # limit on tips far beyond the FK tip, which would catch this one, is switched off to show it.)
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 30.0, seed=6)
    cfg = TrackerConfig(full_every=0, reestimate_baseline_gain=100.0, tip_overshoot_unreferenced_mm=0.0)
    trk = ThreeSliceTracker(ThresholdSegmenter(), cfg, tip_offset=ZERO,
                            prior=NeedlePrior(_fk_prior(world, 1.0, 1.0).entry_patient,
                                              _fk_prior(world, 1.0, 1.0).direction_patient, 30.0, inserted_mm=0.0))
    world.blobs = ((world.tip + 3.0 * world.direction, 3.5),)
    first = _track_to_estimate(trk, world)
    assert first.estimate.tip_source == "image" and _tip_error(first, world) > 4.0  # ran on into the blob
    world.blobs = ()
    second = _track_to_estimate(trk, world)
    assert second.estimate.tip_source == "image" and _tip_error(second, world) < 1.0


@pytest.mark.parametrize("odometer", [True, False])
def test_before_any_reference_a_tip_far_beyond_the_fk_tip_is_limited_and_not_made_a_reference(
        odometer: bool) -> None:
    # A dark structure in line with the tip from the first frame on (a still needle imaged a few times, as
    # in the tip-accuracy bench): no image tip has yet measured the FK tip's offset, but the FK tip itself
    # bounds how deep the needle can be.
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 30.0, seed=6)
    cfg = TrackerConfig(full_every=0, reestimate_baseline_gain=100.0)
    p = _fk_prior(world, 1.0, 1.0)
    trk = ThreeSliceTracker(ThresholdSegmenter(), cfg, tip_offset=ZERO,
                            prior=NeedlePrior(p.entry_patient, p.direction_patient, 30.0,
                                              inserted_mm=30.0 if odometer else None))
    world.blobs = ((world.tip + 3.0 * world.direction, 3.5),)
    first = _track_to_estimate(trk, world)
    if not odometer:  # an FK depth nobody vouches for bounds nothing
        assert first.estimate.tip_source == "image" and _tip_error(first, world) > 4.0
        return
    assert first.estimate.tip_source == "kinematics" and _tip_error(first, world) < 1.5
    assert first.estimate.confidence < 0.9
    # The needle is still: the same overshoot again and again is not believed (it did not move with an insertion).
    for _ in range(3):
        ev = _track_to_estimate(trk, world)
        assert ev.estimate.tip_source == "kinematics" and _tip_error(ev, world) < 1.5
    # Not a reference: three clean image tips are needed before the tighter limit applies, and a tip 2 mm
    # beyond the FK tip (inside the 3 mm) is taken as the image's until then.
    world.blobs = ()
    tips = [_track_to_estimate(trk, world) for _ in range(2)]
    assert [t.estimate.tip_source for t in tips] == ["image", "image"]
    world.depth += 2.0  # the needle 2 mm deeper than the odometer says (within the registration's tolerance)
    ev = _track_to_estimate(trk, world)
    assert ev.estimate.tip_source == "image" and _tip_error(ev, world) < 1.0


def _advancing(world: World, fk_short_mm: float, step_mm: float, n: int,
               blobs: tuple[tuple[np.ndarray, float], ...] = (),
               in_plane_fusion: bool = TrackerConfig.axis_in_plane_fusion) -> list[EstimateEvent]:
    """``n`` estimates of a needle inserted ``step_mm`` before each, with the odometer (and the FK depth)
    ``fk_short_mm`` behind the real depth, and no reference yet."""
    cfg = TrackerConfig(full_every=0, reestimate_baseline_gain=100.0, axis_in_plane_fusion=in_plane_fusion)
    p = _fk_prior(world, 1.0, 1.0)

    def prior() -> NeedlePrior:
        return NeedlePrior(p.entry_patient, p.direction_patient, world.depth - fk_short_mm,
                           inserted_mm=world.depth - fk_short_mm)

    trk = ThreeSliceTracker(ThresholdSegmenter(), cfg, tip_offset=ZERO, prior=prior())
    world.blobs = blobs
    out = []
    for k in range(n):
        if k:
            world.depth += step_mm
            trk.update_prior(prior())
        out.append(_track_to_estimate(trk, world))
    return out


def test_tips_far_beyond_the_fk_tip_that_advance_with_the_insertion_are_believed_and_made_the_reference() -> None:
    # The guide lost steps while it moved back along the needle (the alignment): the real needle is 4.5 mm
    # deeper than the FK says. Its tips are limited at first, then, having moved with the odometer by 4 mm
    # at a steady offset, believed; the reference they make is the real one.
    # The mask's own in-plane direction (no blend with the cross-section axis): the believed tips within 1.25 mm,
    # against the 4.5 mm the FK is short by. These figures hang on rounding noise: with the refined slice read along
    # the needle, the mask line's end walk (tracker_core/localization/mask_line.py) puts every fourth sample on a
    # pixel boundary, where the last bits choose the pixel. The first believed tip measured 0.82-1.14 mm with
    # OPENBLAS_CORETYPE Prescott / Nehalem / Haswell / Sandybridge and 1.08 mm with this Intel Xeon's own kernel (a
    # 1e-9 mm shift of the slice moves it by 0.2-0.5 mm), which is why a 1.0 mm bound passed on one session's machine
    # and failed on the next one's. Sampling cell midpoints removes it, but changed closed-loop runs that a headless
    # test depends on, and is not landed (docs/benchmarks.md, twenty-first session).
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 30.0, seed=7)
    evs = _advancing(world, fk_short_mm=4.5, step_mm=2.0, n=5, in_plane_fusion=False)
    assert [e.estimate.tip_source for e in evs] == ["kinematics", "kinematics", "image", "image", "image"]
    assert max(_tip_error_at(e, world, 2.0 * (len(evs) - 1 - k)) for k, e in enumerate(evs[2:], 2)) < 1.25
    # The default, blended with a cross-section axis that leans a little on the 1° FK: the same verdicts, the
    # believed tips within 1.25 mm (1.10 mm measured on one machine, 0.78 mm on this Intel Xeon), against the 4.5 mm
    # the FK is short by.
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 30.0, seed=7)
    evs = _advancing(world, fk_short_mm=4.5, step_mm=2.0, n=5)
    assert [e.estimate.tip_source for e in evs] == ["kinematics", "kinematics", "image", "image", "image"]
    assert max(_tip_error_at(e, world, 2.0 * (len(evs) - 1 - k)) for k, e in enumerate(evs[2:], 2)) < 1.25


def _tip_error_at(ev: EstimateEvent, world: World, depth_back_mm: float) -> float:
    """Tip error against the needle as it was ``depth_back_mm`` shallower (an earlier estimate)."""
    return float(np.linalg.norm(ev.estimate.tip_patient - (world.tip - depth_back_mm * world.direction)))


def test_a_dark_structure_fixed_in_the_tissue_ahead_of_an_advancing_needle_is_not_believed() -> None:
    # The same insertion with the FK right, into a long dark structure in line: the mask's end stays where the
    # structure ends while the odometer advances, so the offsets do not agree and the tips stay limited.
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 30.0, seed=7)
    blob = ((world.tip + 5.0 * world.direction, 5.0),)
    evs = _advancing(world, fk_short_mm=0.0, step_mm=1.5, n=4, blobs=blob)
    assert [e.estimate.tip_source for e in evs] == ["kinematics"] * 4
    assert max(_tip_error_at(e, world, 1.5 * (len(evs) - 1 - k)) for k, e in enumerate(evs)) < 1.5


class _Odometer:
    """A tracker on the threshold segmenter whose prior follows an insertion odometer ``ins`` (mm), the FK right
    at the start: :meth:`move` commands an insertion and the needle in ``world`` takes ``real_mm`` of it."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.cfg = TrackerConfig(full_every=0, reestimate_baseline_gain=100.0, axis_in_plane_fusion=False)
        self._p = _fk_prior(world, 1.0, 1.0)
        self.ins = world.depth
        #: What the joint counts add to the odometer's depth (an insertion re-reference moves the counts only).
        self.counts_mm = 0.0
        self.trk = ThreeSliceTracker(ThresholdSegmenter(), self.cfg, tip_offset=ZERO, prior=self.prior())

    def prior(self) -> NeedlePrior:
        return NeedlePrior(self._p.entry_patient, self._p.direction_patient, self.ins + self.counts_mm,
                           inserted_mm=self.ins)

    def move(self, commanded_mm: float, real_mm: float | None = None) -> None:
        self.ins += commanded_mm
        self.world.depth += commanded_mm if real_mm is None else real_mm
        self.trk.update_prior(self.prior())

    def reference(self) -> None:
        """Three image tips at three positions 2 mm apart (looks at one still needle are one vote) make the
        tip reference."""
        for k in range(3):
            if k:
                self.move(2.0)
            assert _track_to_estimate(self.trk, self.world).estimate.tip_source == "image"


def _referenced_then(world: World, *, retract_mm: float, lost_mm: float, steps_mm: list[float],
                     blob_ahead_mm: float | None = None) -> list[EstimateEvent]:
    """Three image tips with the FK right make the reference; then the needle is retracted ``retract_mm`` by
    the odometer, of which ``lost_mm`` the insertion joint skipped (the needle stays that much deeper than the FK
    says), and imaged once after each insertion in ``steps_mm`` (0: held still). ``blob_ahead_mm``: a dark
    structure fixed in the tissue that far beyond the tip at the first estimate after the retraction."""
    od = _Odometer(world)
    od.reference()
    od.ins -= retract_mm
    world.depth -= retract_mm - lost_mm
    if blob_ahead_mm is not None:
        world.blobs = ((world.tip + blob_ahead_mm * world.direction, 5.0),)
    out = []
    for step in steps_mm:
        od.move(step)
        out.append(_track_to_estimate(od.trk, world))
    return out


def test_looks_at_one_still_position_are_one_vote_in_the_tip_reference() -> None:
    # Three positions 2 mm apart make the reference (the FK right); then, held still at a fourth, three looks that
    # all lie short of the prediction (here: the needle did not take the last 1.5 mm; in sphere 200051 the mask at
    # the lesion's edge, 2.5 mm). Counted as three tips they would re-make the reference on their own.
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 30.0, seed=7)
    od = _Odometer(world)
    od.reference()
    trk = od.trk
    ref = trk._reference_positions()
    assert ref is not None and len(ref) == 3
    before = float(np.median(ref))
    od.move(1.5, real_mm=0.0)  # commanded, not done
    for _ in range(3):
        assert _track_to_estimate(trk, world).estimate.tip_source == "image"  # within the short band: taken
    ref = trk._reference_positions()
    assert ref is not None
    assert float(np.median(ref)) == pytest.approx(before, abs=0.5)  # not moved by the one position
    # One look at a still needle, or three, never make a reference by themselves.
    trk2 = ThreeSliceTracker(ThresholdSegmenter(), od.cfg, tip_offset=ZERO, prior=od.prior())
    for _ in range(3):
        _track_to_estimate(trk2, world)
    assert trk2._reference_positions() is None


@pytest.mark.parametrize("told", [True, False])
def test_an_insertion_re_reference_moves_the_tip_reference_with_the_counts(told: bool) -> None:
    # The reference made with the FK right; then an insertion of 2.5 mm not done at all, and three more positions:
    # their tips lie 2.5 mm short of the FK tip (inside the short band: taken) and become the reference. The counts
    # are then re-referenced 2.5 mm back (the procedure's rule at the end of the travel): the FK tip moves back, the
    # needle does not. Told, the tracker moves its reference with the counts and the next image tip agrees with it;
    # not told, that tip lies 2.5 mm beyond the reference (over its 1.5 mm limit) and is put at the prediction.
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 30.0, seed=7)
    od = _Odometer(world)
    od.reference()
    od.move(2.5, real_mm=0.0)
    _track_to_estimate(od.trk, world)
    for _ in range(3):
        od.move(2.0)
        _track_to_estimate(od.trk, world)
    ref = od.trk._reference_positions()
    assert ref is not None and float(np.median(ref)) == pytest.approx(-2.5, abs=0.75)
    od.counts_mm = -2.5
    if told:
        od.trk.insertion_rereferenced(-2.5)
        ref = od.trk._reference_positions()
        assert ref is not None and float(np.median(ref)) == pytest.approx(0.0, abs=0.75)
    od.trk.update_prior(od.prior())
    od.move(2.0)
    est = _track_to_estimate(od.trk, world).estimate
    assert est.tip_source == ("image" if told else "kinematics")
    if told:
        assert _tip_error_at(_track_to_estimate(od.trk, world), world, 0.0) < 1.5
    with pytest.raises(TrackerError, match="finite"):
        od.trk.insertion_rereferenced(float("nan"))


def test_tips_beyond_the_reference_after_a_retraction_that_lost_steps_are_believed_once_they_advance() -> None:
    # Retracted 10 mm by the odometer, 7.5 mm in fact (10 insertion steps skipped): the needle is 2.5 mm deeper
    # than the reference predicts, beyond its 1.5 mm limit. Limited at first (it could be a lesion), believed
    # once the offset held while the needle advanced 4 mm with the odometer; the reference then follows it.
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 40.0, seed=7)
    evs = _referenced_then(world, retract_mm=10.0, lost_mm=2.5, steps_mm=[0.0, 2.0, 2.0, 2.0, 0.0])
    assert [e.estimate.tip_source for e in evs] == ["kinematics", "kinematics", "image", "image", "image"]
    depth_back = [6.0, 4.0, 2.0, 0.0, 0.0]  # how much shallower the needle was at each estimate than at the end
    short = [float((world.tip - b * world.direction - e.estimate.tip_patient) @ world.direction)
             for e, b in zip(evs, depth_back, strict=True)]
    assert short[0] == pytest.approx(2.5, abs=0.75) and short[1] == pytest.approx(2.5, abs=0.75)  # stale
    # Believed: the image's own tips (the synthetic masks' ends lie within 1.5 mm; measured 0.1–1.3 mm).
    assert max(_tip_error_at(e, world, b) for e, b in zip(evs[2:], depth_back[2:], strict=True)) < 1.5


def test_tips_beyond_the_reference_of_a_needle_held_still_are_not_believed() -> None:
    # The same lost retraction, but the needle is only imaged again where it is: nothing tells a needle deeper
    # than predicted from a lesion in line with it, so the tips stay at the prediction.
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 40.0, seed=7)
    evs = _referenced_then(world, retract_mm=10.0, lost_mm=2.5, steps_mm=[0.0] * 5)
    assert [e.estimate.tip_source for e in evs] == ["kinematics"] * 5


def test_a_dark_structure_ahead_of_a_referenced_advancing_needle_is_not_believed() -> None:
    # A retraction that lost nothing, then re-insertion toward a dark structure fixed in the tissue: the mask
    # ends where the structure ends while the odometer advances, so the offsets do not agree and the tips stay
    # at the (right) prediction.
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 40.0, seed=7)
    evs = _referenced_then(world, retract_mm=10.0, lost_mm=0.0, steps_mm=[0.0, 1.5, 1.5, 1.5],
                           blob_ahead_mm=4.0)
    assert [e.estimate.tip_source for e in evs] == ["kinematics"] * 4
    assert max(_tip_error_at(e, world, 1.5 * (len(evs) - 1 - k)) for k, e in enumerate(evs)) < 1.5


def test_a_tip_far_short_of_the_odometer_is_limited_and_a_persistent_consistent_one_believed() -> None:
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 30.0, seed=4)
    cfg = TrackerConfig(full_every=0, reestimate_baseline_gain=100.0, max_kinematic_tips=3)
    ins = 30.0
    lost = 0.0

    def prior() -> NeedlePrior:
        p = _fk_prior(world, 1.0, 1.0)
        return NeedlePrior(p.entry_patient, p.direction_patient, world.depth + lost, inserted_mm=ins)

    trk = ThreeSliceTracker(ThresholdSegmenter(), cfg, tip_offset=ZERO, prior=prior())
    for k in range(3):  # three positions 2 mm apart make the reference
        if k:
            ins += 2.0
            world.depth += 2.0
            trk.update_prior(prior())
        assert _track_to_estimate(trk, world).estimate.tip_source == "image"
    # 10 mm commanded, but the needle did not move (say the insertion rack lost its grip): the image keeps
    # showing the old tip, 10 mm short of the odometer's prediction.
    ins += 10.0
    lost = 10.0
    trk.update_prior(prior())
    sources = [_track_to_estimate(trk, world).estimate.tip_source for _ in range(4)]
    # Limited while it could be a partial view, then believed: the same tip, seen again and again.
    assert sources[:2] == ["kinematics", "kinematics"] and sources[2:] == ["image", "image"]


def test_a_full_update_reports_the_acquisition_time_its_frames_span() -> None:
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 35.0, seed=5)
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(full_every=1), tip_offset=ZERO,
                            prior=_fk_prior(world))
    first = _track_to_estimate(trk, world)
    assert first.path == "full" and first.next_path == "full"
    assert first.cycle_s == pytest.approx(2 * 0.289, abs=1e-6)  # entry → tip → refined, one slice apart
    cfg = TrackerConfig(full_every=0, reestimate_baseline_gain=100.0)
    trk = ThreeSliceTracker(ThresholdSegmenter(), cfg, tip_offset=ZERO, prior=_fk_prior(world))
    _track_to_estimate(trk, world)
    refined = _track_to_estimate(trk, world)
    assert refined.path == "refined_only" and refined.cycle_s == 0.0


def test_a_refined_frame_in_flight_when_a_full_update_starts_does_not_complete_it() -> None:
    """The round-robin scanner delivers a refined frame planned before the full update's cross-sections: it
    gives an interim refined-only estimate and the full update waits for a refined slice planned from them."""
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 35.0, seed=6)
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(full_every=1), tip_offset=ZERO,
                            prior=_fk_prior(world))
    first = _track_to_estimate(trk, world)
    assert first.path == "full" and trk.path == "full"
    world.depth += 1.0  # the needle advanced: the old plane still contains it, the tip moved
    p = _fk_prior(world)
    trk.update_prior(NeedlePrior(p.entry_patient, p.direction_patient, world.depth))
    refined_group = trk.config.refined_group
    img, T, t = world.acquire(Acquisition(refined_group, first.plane, "refined"))
    interim = trk.on_frame(refined_group, img, T, t)
    assert isinstance(interim, EstimateEvent) and interim.interim
    assert interim.path == "refined_only" and interim.next_path == "full"
    assert _tip_error(interim, world) < 1.5
    # Nothing of the full update was consumed: both cross-sections and the refined slice are still to come.
    assert [a.purpose for a in trk.next_acquisitions()] == ["entry", "tip", "refined"]
    assert trk.estimate is first.estimate
    full = _track_to_estimate(trk, world)
    assert full.path == "full" and not full.interim
    assert full.cycle_s == pytest.approx(2 * 0.289, abs=1e-6)
    assert _tip_error(full, world) < 1.0


def test_a_refined_frame_planned_before_the_cross_sections_completes_the_full_update_if_it_holds_the_needle(
) -> None:
    """The scanner starts the refined slice before the tip cross-section is read: a refined frame acquired after
    both cross-sections in the plane planned before them completes the full update when the line they give
    lies in that plane (three slices, not four); a plane the needle leaves does not."""
    from tracker_core.geometry import rotation_about_axis
    from tracker_core.geometry.slice_pose import SlicePose

    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 35.0, seed=6)
    for tilt_deg, completes in ((0.0, True), (6.0, False)):
        trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(full_every=1), tip_offset=ZERO,
                                prior=_fk_prior(world))
        first = _track_to_estimate(trk, world)
        assert first.path == "full" and trk.path == "full"
        world.depth += 1.0
        p = _fk_prior(world)
        trk.update_prior(NeedlePrior(p.entry_patient, p.direction_patient, world.depth))
        old = first.plane
        if tilt_deg:
            # The old plane turned about its in-plane perpendicular to the needle, through the needle's midpoint:
            # the tip leaves it by ~2 mm.
            a = world.direction
            w = np.cross(old.normal, a)
            R = rotation_about_axis(w / np.linalg.norm(w), np.radians(tilt_deg))
            old = SlicePose.from_normal(old.position, R @ old.normal, read_hint=R @ a).normalized_for_access_i()
        acqs = trk.next_acquisitions()
        assert [a.purpose for a in acqs] == ["entry", "tip", "refined"]
        for a in acqs[:2]:
            img, T, t = world.acquire(a)
            trk.on_frame(a.group, img, T, t)
        refined_group = trk.config.refined_group
        img, T, t = world.acquire(Acquisition(refined_group, old, "refined"))
        ev = trk.on_frame(refined_group, img, T, t)
        if completes:
            assert isinstance(ev, EstimateEvent) and ev.path == "full" and not ev.interim
            assert ev.cycle_s == pytest.approx(2 * 0.289, abs=1e-6)
            assert _tip_error(ev, world) < 1.0
            # Completed: with full_every=1 the next update is a new full cycle, not the old one's refined slice.
            assert [a.purpose for a in trk.next_acquisitions()] == ["entry", "tip", "refined"]
            assert trk.estimate is ev.estimate
        else:
            assert not (isinstance(ev, EstimateEvent) and ev.path == "full" and not ev.interim)
            assert [a.purpose for a in trk.next_acquisitions()] == ["refined"]


def test_the_tip_reference_holds_across_a_re_orientation() -> None:
    """After a retraction and re-orientation the first image tips can already run into the lesion: the
    reference (image tip against the FK tip) carries over the guide move."""
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 40.0, seed=8)
    cfg = TrackerConfig(full_every=0, reestimate_baseline_gain=100.0)
    ins = 40.0

    def prior() -> NeedlePrior:
        p = _fk_prior(world, 1.0, 1.0)
        return NeedlePrior(p.entry_patient, p.direction_patient, world.depth, inserted_mm=ins)

    trk = ThreeSliceTracker(ThresholdSegmenter(), cfg, tip_offset=ZERO, prior=prior())
    for _ in range(3):
        assert _track_to_estimate(trk, world).estimate.tip_source == "image"
    # Retract 10 mm, turn the guide by 6°, insert 15 mm: the new tip sits just short of a dark lesion.
    ins += 5.0
    w = unit(np.cross(world.direction, [0.0, 0.0, 1.0]))
    world.direction = unit(world.direction + np.tan(np.radians(6.0)) * w)
    world.depth += 5.0
    world.blobs = ((world.tip + 3.0 * world.direction, 3.5),)
    trk.update_prior(prior(), guide_moved=True)
    ev = _track_to_estimate(trk, world)
    assert ev.estimate.tip_source == "kinematics"
    assert abs(float((ev.estimate.tip_patient - world.tip) @ world.direction)) < 1.0


class WindowedThresholdSegmenter(ThresholdSegmenter):
    """ThresholdSegmenter that takes a ``window`` (as tracker_core.segmentation's does) and records it."""

    def __init__(self) -> None:
        super().__init__()
        self.windows: list[tuple[str, tuple[int, int, int, int] | None]] = []

    def segment(self, image: np.ndarray, kind: str,  # type: ignore[override]
                window: tuple[int, int, int, int] | None = None) -> list[Detection]:
        self.windows.append((kind, window))
        if window is None:
            return super().segment(image, kind)
        r0, r1, c0, c1 = window
        only = np.ones_like(np.asarray(image))
        only[r0:r1, c0:c1] = np.asarray(image)[r0:r1, c0:c1]
        return super().segment(only, kind)


def _estimates(seg: ThresholdSegmenter, frames: int = 9) -> list[EstimateEvent]:
    world = World([40.0, 10.0, -5.0], [-1.0, 0.3, 0.4], 45.0, seed=4)
    world.blobs = ((world.tip + np.array([30.0, 25.0, 0.0]), 4.0),)  # a dark distractor away from the needle
    trk = ThreeSliceTracker(seg, tip_offset=ZERO, prior=_fk_prior(world, 3.0, 3.0))
    out = []
    for _ in range(frames):
        _, ev = _step(trk, world)
        if isinstance(ev, EstimateEvent):
            out.append(ev)
    return out


def test_a_segmenter_that_takes_a_window_sees_only_the_predicted_needles_neighbourhood() -> None:
    """The tracker hands such a segmenter the ROI's window of each slice: the window holds the true needle
    (its crossing, or the whole needle in the refined slice) with room to spare, is a fraction of the slice,
    and the estimates are the same as from whole slices."""
    windowed, whole = WindowedThresholdSegmenter(), ThresholdSegmenter()
    got, ref = _estimates(windowed), _estimates(whole)
    assert len(got) == len(ref) >= 3
    for a, b in zip(got, ref, strict=True):
        assert np.allclose(a.estimate.tip_patient, b.estimate.tip_patient, atol=1e-9)
        assert np.allclose(a.estimate.axis_patient, b.estimate.axis_patient, atol=1e-9)
    kinds = [k for k, _ in windowed.windows]
    assert "axial" in kinds and "refined" in kinds
    for kind, win in windowed.windows:
        assert win is not None, kind
        r0, r1, c0, c1 = win
        assert (r1 - r0) * (c1 - c0) < 0.75 * 192 * 192, (kind, win)
    # a segmenter without the keyword is called as before, on whole slices
    assert whole.calls and all(k in ("axial", "refined") for k in whole.calls)


def test_roi_window_holds_the_predicted_crossing_and_needle_with_twice_the_margin() -> None:
    from tracker_core.geometry import SlicePose
    from tracker_core.tracking.roi_gate import pixel_of, roi_window

    rng = np.random.default_rng(7)
    for _ in range(20):
        d = unit(rng.normal(size=3))
        entry = rng.uniform(-20, 20, size=3)
        needle = NeedleLine(entry, d, 40.0)
        # an axial slice across the needle at 25 mm, and a refined slice containing it
        c = needle.point_at(25.0)
        p = unit(np.cross(d, [0.3, 0.9, 0.1]))
        cross = SlicePose(c, d, p, np.cross(d, p))
        T = cross.T_patient_pixel((192, 192), (1.5, 1.5))
        r0, r1, c0, c1 = roi_window(T, (192, 192), needle, "axial", 10.0)  # type: ignore[misc]
        u, v = pixel_of(T, c[None, :])[0]
        assert c0 + 13 <= u <= c1 - 13 and r0 + 13 <= v <= r1 - 13  # 2 × 10 mm = 13.3 px each side
        inplane = SlicePose(needle.point_at(20.0), np.cross(d, p), d, p)
        T = inplane.T_patient_pixel((192, 192), (1.5, 1.5))
        r0, r1, c0, c1 = roi_window(T, (192, 192), needle, "refined", 10.0)  # type: ignore[misc]
        for s in (-10.0, 50.0):  # the needle extended by the margin at both ends, with 2 × margin around it
            u, v = pixel_of(T, needle.point_at(s)[None, :])[0]
            assert c0 == 0 or u - c0 >= 13, (u, c0)  # (unless the window reaches the slice's edge)
            assert c1 == 192 or c1 - u >= 13, (u, c1)
            assert r0 == 0 or v - r0 >= 13, (v, r0)
            assert r1 == 192 or r1 - v >= 13, (v, r1)
        # a needle lying in an "axial" slice's plane: no window (the whole slice)
        assert roi_window(T, (192, 192), needle, "axial", 10.0) is None


def _axis_error_deg(ev: EstimateEvent, world: World) -> float:
    c = abs(float(ev.estimate.axis_patient @ world.direction))
    return float(np.degrees(np.arccos(min(c, 1.0))))


@pytest.mark.parametrize("in_plane_fusion", [False, True])
def test_an_interim_estimate_before_any_image_axis_since_a_guide_move_is_marked_plane_from_prior(
        in_plane_fusion: bool) -> None:
    """After a re-orientation the first refined frame is in a plane planned from the FK alone: one oblique slice
    does not see the needle's direction out of that plane, so the estimate keeps the FK's error there and is
    flagged (the console does not steer on it); once the cross-sections gave an axis, estimates are not."""
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 45.0, seed=7)
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(full_every=1, axis_in_plane_fusion=in_plane_fusion),
                            tip_offset=ZERO, prior=_fk_prior(world, 0.0, 0.0))
    first = _track_to_estimate(trk, world)
    assert first.path == "full" and not first.interim and not first.plane_from_prior
    # The guide moved and lost steps on the way: the FK is now 1.5 mm and 4° off the real needle.
    trk.update_prior(_fk_prior(world, 1.5, 4.0), guide_moved=True)
    acqs = trk.next_acquisitions()
    assert [a.purpose for a in acqs] == ["entry", "tip", "refined"]
    refined_group = trk.config.refined_group
    in_flight = acqs[2]  # the refined slice the scanner started before the cross-sections are read
    img, T, t = world.acquire(in_flight)
    early = trk.on_frame(refined_group, img, T, t)
    assert isinstance(early, EstimateEvent) and early.interim and early.plane_from_prior
    for a in acqs[:2]:
        img, T, t = world.acquire(a)
        trk.on_frame(a.group, img, T, t)
    assert trk.axis is not None
    img, T, t = world.acquire(in_flight)
    later = trk.on_frame(refined_group, img, T, t)
    assert isinstance(later, EstimateEvent) and not later.plane_from_prior
    # The same plane, read with the cross-sections' axis: the FK's error out of the plane is gone. (In the plane
    # the direction is the mask's, or with axis_in_plane_fusion blended with an axis that leans a little on the
    # 4° FK: the out-of-plane part is what this test is about.)
    n = np.asarray(T)[:3, 2] / np.linalg.norm(np.asarray(T)[:3, 2])

    def out_of_plane_error_deg(e: EstimateEvent) -> float:
        return abs(float(np.degrees(np.arcsin(np.clip(e.estimate.axis_patient @ n, -1, 1))
                                    - np.arcsin(np.clip(world.direction @ n, -1, 1)))))
    assert out_of_plane_error_deg(early) > 0.8  # (measured 1.05° and 0.24°)
    assert out_of_plane_error_deg(early) > 3.0 * out_of_plane_error_deg(later)
    if not in_plane_fusion:
        assert _axis_error_deg(early, world) > 2.0 * _axis_error_deg(later, world)
    else:  # in all: 1.25° → 0.64° measured, the blended axis leaning a little on the 4° FK
        assert _axis_error_deg(early, world) > 1.5 * _axis_error_deg(later, world)


class BlindAxialSegmenter(ThresholdSegmenter):
    """Sees nothing in its first ``blind`` cross-sections (a needle only just in tissue), then as usual."""

    def __init__(self, blind: int) -> None:
        super().__init__()
        self.blind = blind

    def segment(self, image: np.ndarray, kind: str) -> list[Detection]:
        if kind == "axial" and self.blind > 0:
            self.blind -= 1
            self.calls.append(kind)
            return []
        return super().segment(image, kind)


@pytest.mark.parametrize("blind", [1, 3])
def test_a_cross_section_that_misses_is_acquired_again_so_the_full_update_can_complete(blind: int) -> None:
    """A full update needs both cross-sections: one that saw nothing stays to be acquired (before the refined
    slice), so the update completes once the needle is seen, instead of waiting for ever while every refined
    frame gives an interim estimate."""
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 35.0, seed=8)
    trk = ThreeSliceTracker(BlindAxialSegmenter(blind), TrackerConfig(), tip_offset=ZERO, prior=_fk_prior(world))
    for k in range(blind):
        acq, ev = _step(trk, world)
        assert acq.purpose == "entry" and isinstance(ev, MissEvent) and ev.consecutive_misses == k + 1
        assert [a.purpose for a in trk.next_acquisitions()] == ["entry", "tip", "refined"]
    # A refined frame in flight meanwhile is an interim estimate and leaves the cross-sections to come.
    img, T, t = world.acquire(trk.next_acquisitions()[2])
    ev = trk.on_frame(trk.config.refined_group, img, T, t)
    assert isinstance(ev, EstimateEvent) and ev.interim and ev.plane_from_prior
    assert [a.purpose for a in trk.next_acquisitions()] == ["entry", "tip", "refined"]
    full = _track_to_estimate(trk, world)
    assert full.path == "full" and not full.interim and not full.plane_from_prior
    assert _tip_error(full, world) < 1.5 and trk.axis is not None


class BlindSpellSegmenter(ThresholdSegmenter):
    """Sees nothing while ``blind`` is set (a needle lost to every slice planned from a wrong estimate)."""

    def __init__(self) -> None:
        super().__init__()
        self.blind = False

    def segment(self, image: np.ndarray, kind: str) -> list[Detection]:
        if self.blind:
            self.calls.append(kind)
            return []
        return super().segment(image, kind)


def test_consecutive_misses_drop_the_estimate_and_re_acquire_from_the_prior() -> None:
    """After ``reacquire_after_misses`` misses in a row the tracker stops planning from its own estimate (which
    may have left the needle) and plans a full update from the kinematic prior again; tracking then resumes."""
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 40.0, seed=11)
    seg = BlindSpellSegmenter()
    prior = _fk_prior(world, 3.0, 3.0)
    trk = ThreeSliceTracker(seg, TrackerConfig(reacquire_after_misses=4), tip_offset=ZERO, prior=prior)
    first = _track_to_estimate(trk, world)
    assert not first.interim and trk.estimate is not None and trk.axis is not None
    from_estimate = trk.predicted_needle()
    seg.blind = True
    for k in range(1, 4):
        _, ev = _step(trk, world)
        assert isinstance(ev, MissEvent) and ev.consecutive_misses == k and "re-acquiring" not in ev.reason
        assert trk.estimate is not None  # a few misses: still planned from the estimate
    _, ev = _step(trk, world)
    assert isinstance(ev, MissEvent) and ev.consecutive_misses == 4 and "re-acquiring from the kinematic" in ev.reason
    assert trk.estimate is None and trk.axis is None and trk.path == "full"
    needle = trk.predicted_needle()
    assert np.allclose(needle.entry_patient, prior.entry_patient) and np.allclose(needle.direction_patient,
                                                                                   prior.direction_patient)
    assert not np.allclose(needle.entry_patient, from_estimate.entry_patient, atol=0.5)
    assert [a.purpose for a in trk.next_acquisitions()] == ["entry", "tip", "refined"]
    # Still blind: nothing is left to drop, so no further re-acquisition is reported.
    for k in range(5, 9):
        _, ev = _step(trk, world)
        assert isinstance(ev, MissEvent) and ev.consecutive_misses == k and "re-acquiring" not in ev.reason
    # The entry cross-sections missed again and again after the last good cycle's tip: that moves no entry cut.
    assert trk.entry_advances_total == 0
    seg.blind = False
    again = _track_to_estimate(trk, world)
    assert again.path == "full" and not again.interim and _tip_error(again, world) < 1.5


def test_re_acquisition_can_be_switched_off() -> None:
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 40.0, seed=11)
    seg = BlindSpellSegmenter()
    trk = ThreeSliceTracker(seg, TrackerConfig(reacquire_after_misses=0), tip_offset=ZERO, prior=_fk_prior(world))
    _track_to_estimate(trk, world)
    seg.blind = True
    for _ in range(12):
        _, ev = _step(trk, world)
        assert isinstance(ev, MissEvent) and "re-acquiring" not in ev.reason
    assert trk.estimate is not None
    with pytest.raises(TrackerError, match="reacquire_after_misses"):
        TrackerConfig(reacquire_after_misses=-1)


def _tip_cut(trk: ThreeSliceTracker, prior: NeedlePrior) -> float:
    """How far past the prior's entry, along its direction, the planned tip cross-section lies."""
    tip = next(a for a in trk.next_acquisitions() if a.purpose == "tip")
    return float((tip.pose.position - prior.entry_patient) @ prior.direction_patient)


def test_a_needle_shallower_than_predicted_is_found_by_moving_the_tip_cross_section_back() -> None:
    """Skipped insertion steps leave the needle 9 mm short of the FK tip: the tip cross-section, 6 mm behind the
    FK tip, cuts beyond the needle and sees nothing. With the entry cross-section seeing the needle, each miss in
    the planned tip plane moves the tip cut 2.5 mm back, until the needle is found and measured."""
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 31.0, seed=21)
    prior = NeedlePrior(world.entry, world.direction, 40.0)
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(), tip_offset=ZERO, prior=prior)
    assert _tip_cut(trk, prior) == pytest.approx(34.0, abs=0.05)
    acq, ev = _step(trk, world)
    assert acq.purpose == "entry" and ev is None
    acq, ev = _step(trk, world)
    assert acq.purpose == "tip" and isinstance(ev, MissEvent)
    assert "shallower than predicted" in ev.reason and "31.5 mm past the entry" in ev.reason
    assert _tip_cut(trk, prior) == pytest.approx(31.5, abs=0.05)
    assert trk.tip_retreats_total == 1
    # A tip frame still acquired in the old plane (pipelining) moves nothing further.
    old = trk.planner.plan_cross_sections(trk.predicted_needle()).tip
    img, T, t = world.acquire(Acquisition(trk.config.tip_group, old, "tip"))
    ev = trk.on_frame(trk.config.tip_group, img, T, t)
    assert isinstance(ev, MissEvent) and "shallower" not in ev.reason
    assert _tip_cut(trk, prior) == pytest.approx(31.5, abs=0.05)
    est = _track_to_estimate(trk, world)
    assert not est.interim and est.path == "full"
    assert _tip_error(est, world) < 1.5  # the depth is the image's: 9 mm short of the FK
    # The estimate measures the depth: the next cuts are planned from it, with no retreat left over.
    planned_tip = trk.planned_poses()[trk.config.tip_group]
    usual = trk.planner.plan_cross_sections(trk.predicted_needle()).tip
    np.testing.assert_allclose(planned_tip.position, usual.position, atol=1e-9)
    assert trk.tip_retreats_total >= 1  # the count is kept
    assert float((trk.predicted_needle().point_at(trk.predicted_needle().depth_mm) - world.tip)
                 @ world.direction) == pytest.approx(0.0, abs=1.5)


def test_without_the_tip_retreat_a_needle_shallower_than_predicted_is_never_measured() -> None:
    """The same needle with the retreat switched off: every tip cross-section misses, so no full update ever
    completes (the behaviour the retreat exists for)."""
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 31.0, seed=21)
    prior = NeedlePrior(world.entry, world.direction, 40.0)
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(tip_retreat_step_mm=0.0), tip_offset=ZERO,
                            prior=prior)
    for _ in range(12):
        acq, ev = _step(trk, world)
        assert not (isinstance(ev, EstimateEvent) and not ev.interim)
        if acq.purpose == "tip":
            assert isinstance(ev, MissEvent) and "shallower" not in ev.reason
    assert _tip_cut(trk, prior) == pytest.approx(34.0, abs=0.05)


def _tip_centre_depth(trk: ThreeSliceTracker, world: World) -> float:
    """How far past the real entry, along the real needle, the axis's tip cross-section centre lies."""
    assert trk.axis is not None
    return float((trk.axis.tip_centre_patient - world.entry) @ world.direction)


def test_a_tip_cross_section_found_by_a_retreat_moves_back_onto_the_shaft_before_it_gives_the_axis() -> None:
    """TrackerConfig.tip_backoff_after_retreat: the needle ends at 31 mm; the tip cuts at 34 and 31.5 mm see
    nothing and retreat, and the cut at 29 mm sees it: within one retreat step of where the needle ends, at the
    tip rather than on the shaft. That detection only ends the search; the tip cut moves the planner's 6 mm
    ``tip_backoff_mm`` further back, and the axis comes from there."""
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 31.0, seed=21)
    prior = NeedlePrior(world.entry, world.direction, 40.0)
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(), tip_offset=ZERO, prior=prior)
    acqs = [_step(trk, world) for _ in range(3)]
    assert [a.purpose for a, _ in acqs] == ["entry", "tip", "tip"]
    assert all(isinstance(ev, MissEvent) for _, ev in acqs[1:]) and trk.tip_retreats_total == 2
    assert _tip_cut(trk, prior) == pytest.approx(29.0, abs=0.05)
    acq, ev = _step(trk, world)
    assert acq.purpose == "tip" and ev is None and trk.axis is None  # seen, not used
    assert trk.tip_backoffs_total == 1 and _tip_cut(trk, prior) == pytest.approx(23.0, abs=0.05)
    acq, ev = _step(trk, world)
    assert acq.purpose == "tip" and isinstance(ev, AxisEvent)
    assert _tip_centre_depth(trk, world) == pytest.approx(23.0, abs=0.3)  # 8 mm behind the real tip
    est = _track_to_estimate(trk, world)
    assert not est.interim and est.path == "full" and _tip_error(est, world) < 1.5
    assert trk.tip_backoffs_total == 1  # an accepted estimate ends the search; the count is kept

    # Off: the detection at the tip gives the axis.
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(tip_backoff_after_retreat=False), tip_offset=ZERO,
                            prior=prior)
    for _ in range(4):
        acq, ev = _step(trk, world)
    assert acq.purpose == "tip" and isinstance(ev, AxisEvent) and trk.tip_backoffs_total == 0
    assert _tip_centre_depth(trk, world) > world.depth - 2.5


def test_the_backoff_after_a_retreat_is_done_once_per_search() -> None:
    """A cut moved back by the backoff that then sees nothing retreats as before (2.5 mm), and the needle found
    there gives the axis as it is: the backoff is not repeated in the same search."""
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 31.0, seed=21)
    prior = NeedlePrior(world.entry, world.direction, 40.0)
    seg = BlindSpellSegmenter()
    trk = ThreeSliceTracker(seg, TrackerConfig(), tip_offset=ZERO, prior=prior)
    for _ in range(4):  # entry; tips at 34 and 31.5 mm: misses, retreats; tip at 29 mm: seen, backoff
        _step(trk, world)
    assert trk.tip_backoffs_total == 1 and _tip_cut(trk, prior) == pytest.approx(23.0, abs=0.05)
    seg.blind = True  # the cut at 23 mm sees nothing (a blind spell)
    acq, ev = _step(trk, world)
    assert acq.purpose == "tip" and isinstance(ev, MissEvent) and "shallower than predicted" in ev.reason
    assert _tip_cut(trk, prior) == pytest.approx(20.5, abs=0.05)
    seg.blind = False
    acq, ev = _step(trk, world)
    assert acq.purpose == "tip" and isinstance(ev, AxisEvent) and trk.tip_backoffs_total == 1
    assert _tip_centre_depth(trk, world) == pytest.approx(20.5, abs=0.3)


def test_the_tip_retreat_stops_short_of_the_entry_cut_and_needs_the_entry_seen() -> None:
    """No needle at all: the entry cross-section misses too, so the tip cut is never moved; and with the entry
    seen but the tip never, the cut stops ``min_cut_gap_mm`` beyond the entry cut after at most
    ``max_tip_retreats`` steps."""
    world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 31.0, seed=21)
    prior = NeedlePrior(world.entry, world.direction, 40.0)
    trk = ThreeSliceTracker(BlindAxialSegmenter(100), TrackerConfig(), tip_offset=ZERO, prior=prior)
    for _ in range(8):
        _step(trk, world)
    assert _tip_cut(trk, prior) == pytest.approx(34.0, abs=0.05)

    def run(max_retreats: int) -> list[float]:
        seg = BlindSpellSegmenter()  # blind to every tip cross-section, sees the rest
        trk = ThreeSliceTracker(seg, TrackerConfig(max_tip_retreats=max_retreats, max_pair_age_s=100.0,
                                                   reacquire_after_misses=0), tip_offset=ZERO, prior=prior)
        cuts = []
        for _ in range(40):
            acq = trk.next_acquisitions()[0]
            seg.blind = acq.purpose == "tip"
            img, T, t = world.acquire(acq)
            trk.on_frame(acq.group, img, T, t)
            if acq.purpose == "tip":
                cuts.append(_tip_cut(trk, prior))
        return cuts

    cuts = run(20)
    assert min(cuts) == pytest.approx(5.0 + 2.0, abs=0.05)  # entry cut 5 mm, then the 2 mm gap
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(cuts))
    assert run(2)[-1] == pytest.approx(34.0 - 5.0, abs=0.05)
    for bad in ({"tip_retreat_step_mm": -1.0}, {"tip_retreat_step_mm": float("nan")}, {"max_tip_retreats": -1}):
        with pytest.raises(TrackerError, match=next(iter(bad))):
            TrackerConfig(**bad)  # type: ignore[arg-type]


class ThickNeedleWorld(World):
    """A needle whose artifact is 7 mm across (36 mm² in a cross-section): room for a dark speck a few pixels in
    size that the segmenter still detects."""

    def acquire(self, acq: Acquisition) -> tuple[np.ndarray, np.ndarray, float]:
        img, T = render_slice(acq.pose, self.entry, self.tip, radius_mm=3.5, rng=self.rng, blobs=self.blobs)
        self.t += 0.289
        return img, T, self.t


def _speck_beside_the_first_tip_cut(fraction: float | None = None, radius_mm: float = 2.4
                                    ) -> tuple[ThreeSliceTracker, ThickNeedleWorld,
                                               list[tuple[Acquisition, TrackerEvent | None]]]:
    """The needle ends at 31 mm, the FK says 40: the first tip cut (34 mm) lies beyond the needle, and a dark
    speck (a sphere of ``radius_mm``) sits 2.5 mm beside the predicted crossing there, well inside the ROI.
    ``fraction``: ``tip_section_min_area_fraction`` (None: the default)."""
    world = ThickNeedleWorld([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 31.0, seed=21)
    prior = NeedlePrior(world.entry, world.direction, 40.0)
    cfg = TrackerConfig() if fraction is None else TrackerConfig(tip_section_min_area_fraction=fraction)
    trk = ThreeSliceTracker(ThresholdSegmenter(), cfg, tip_offset=ZERO, prior=prior)
    tip = next(a for a in trk.next_acquisitions() if a.purpose == "tip")
    side = unit(np.cross(world.direction, [0.0, 0.0, 1.0]))
    world.blobs = ((tip.pose.position + 2.5 * side, radius_mm),)
    return trk, world, [_step(trk, world) for _ in range(2)]


def _axis_off_deg(trk: ThreeSliceTracker, world: World) -> float:
    assert trk.axis is not None
    return float(np.degrees(np.arccos(np.clip(abs(float(trk.axis.direction_patient @ world.direction)), 0, 1))))


def test_a_tip_cross_section_much_smaller_than_the_entrys_is_refused_and_the_tip_cut_retreats() -> None:
    """TrackerConfig.tip_section_min_area_fraction (the default, 0.5): the speck's 9 mm² against the entry's 36 mm² is
    not the needle's shaft. It is refused like a cut that saw nothing: the tip cut retreats, finds the needle, and the
    axis and tip are the needle's. Switched off, the speck gives the axis (4° off) and the tip lands 3 mm from the
    needle's (the failure traced in the twenty-ninth session, 2.7 mm beside a needle the network could not see)."""
    assert TrackerConfig().tip_section_min_area_fraction == 0.5
    trk, world, acqs = _speck_beside_the_first_tip_cut()
    (a0, e0), (a1, e1) = acqs
    assert a0.purpose == "entry" and e0 is None
    entry_obs = trk._cross["entry"]
    assert entry_obs.area_mm2 == pytest.approx(entry_obs.n_pixels * 1.5 * 1.5)
    assert a1.purpose == "tip" and isinstance(e1, MissEvent) and trk.axis is None
    assert "not the needle's shaft, refused" in e1.reason and "9.0 mm²" in e1.reason
    assert "shallower than predicted" in e1.reason and trk.tip_retreats_total == 1
    est = _track_to_estimate(trk, world)
    assert not est.interim and _tip_error(est, world) < 1.0 and _axis_off_deg(trk, world) < 1.0

    trk, world, acqs = _speck_beside_the_first_tip_cut(0.0)
    assert isinstance(acqs[1][1], AxisEvent) and trk.tip_retreats_total == 0
    assert _axis_off_deg(trk, world) > 3.0
    est = _track_to_estimate(trk, world)
    assert _tip_error(est, world) > 2.0


def test_a_detection_beyond_the_tip_at_four_tenths_of_the_entrys_area_is_refused() -> None:
    """The thirty-fourth session's measurement behind the default of 0.5 (it was 0.3): cuts beyond the real tip found
    detections of 0.35–0.42 of the entry's area 3–5 mm beside the needle (its bloom), the shaft's cuts at least 0.46.
    A speck of 13.5 mm² (0.38 of the entry's 36 mm²) beside a cut beyond the needle's end: the default refuses it and
    the tracker finds the needle; at the old 0.3 it is taken, and the axis is 3° off."""
    trk, world, acqs = _speck_beside_the_first_tip_cut(radius_mm=2.8)
    entry_obs = trk._cross["entry"]
    assert entry_obs.area_mm2 == pytest.approx(36.0)
    assert isinstance(acqs[1][1], MissEvent) and "13.5 mm² is 38%" in acqs[1][1].reason
    assert trk.tip_sections_refused_total == 1 and trk.tip_retreats_total == 1
    est = _track_to_estimate(trk, world)
    assert not est.interim and _tip_error(est, world) < 1.0 and _axis_off_deg(trk, world) < 1.0

    trk, world, acqs = _speck_beside_the_first_tip_cut(0.3, radius_mm=2.8)
    assert isinstance(acqs[1][1], AxisEvent) and trk.tip_sections_refused_total == 0
    assert _axis_off_deg(trk, world) > 2.5


def test_the_tip_sections_area_check_needs_a_recent_entry_and_a_valid_fraction() -> None:
    """With the entry cross-section older than ``max_pair_age_s`` there is nothing to compare with: the speck is
    taken (the pair is then too old for an axis, so nothing follows from it). Fractions outside [0, 1) are refused."""
    trk, _, _ = _speck_beside_the_first_tip_cut()
    assert trk._small_tip_section(9.0, trk._cross["entry"].acquired_at + trk.config.max_pair_age_s + 0.1) == ""
    assert trk._small_tip_section(9.0, trk._cross["entry"].acquired_at + 1.0) != ""
    assert trk._small_tip_section(15.0, trk._cross["entry"].acquired_at + 1.0) != ""  # 42 % of 36 mm²
    assert trk._small_tip_section(18.0, trk._cross["entry"].acquired_at + 1.0) == ""  # 50 %
    for bad in (1.0, -0.1, float("nan")):
        with pytest.raises(TrackerError, match="tip_section_min_area_fraction"):
            TrackerConfig(tip_section_min_area_fraction=bad)


class LopsidedSegmenter(ThresholdSegmenter):
    """Refined masks grow a side lobe along one half of the needle (as real artifacts' masks can), so the mask's
    centre line tilts in the slice; cross-sections are as usual."""

    def segment(self, image: np.ndarray, kind: str) -> list[Detection]:
        dets = super().segment(image, kind)
        if kind != "refined" or not dets:
            return dets
        m = dets[0].mask
        u = np.nonzero(m)[1]
        # The half of the mask nearer the image's left (the entry or the tip: either tilts the line).
        half = m & (np.arange(m.shape[1])[None, :] < np.median(u))
        lobe = np.roll(half, 2, axis=0) | np.roll(half, 4, axis=0) | np.roll(half, 6, axis=0)
        return [Detection(mask=m | lobe, score=0.9, kind=kind), *dets[1:]]


def test_the_cross_section_axis_straightens_a_lopsided_refined_mask() -> None:
    """TrackerConfig.axis_in_plane_fusion: the refined slice's in-plane direction is blended with the
    cross-section axis, so a mask tilted by a side lobe gives a better axis than the mask alone."""
    errs = {}
    for fusion in (True, False):
        world = World([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 50.0, seed=11)
        # The lobe lengthens the mask, so the estimated tip runs 6-7 mm deep and the next tip cut misses and
        # retreats; the backoff after a retreat (tested below) would move the cut that found the needle 6 mm
        # further back, a shorter baseline in one arm or the other: off, so that the arms differ in the fusion only.
        cfg = TrackerConfig(full_every=1, axis_in_plane_fusion=fusion, tip_backoff_after_retreat=False)
        trk = ThreeSliceTracker(LopsidedSegmenter(), cfg, tip_offset=ZERO, prior=_fk_prior(world, 0.0, 0.0))
        full = [e for e in (_track_to_estimate(trk, world) for _ in range(4)) if not e.interim]
        assert full, "no estimate from a full update"
        errs[fusion] = float(np.mean([_axis_error_deg(e, world) for e in full]))
    assert errs[False] > 0.7  # the lobe does tilt the mask's line (measured 0.98° and 0.44°)
    assert errs[True] < 0.6 * errs[False]


class ProbabilityThresholdSegmenter(ThresholdSegmenter):
    """ThresholdSegmenter that also returns a probability map (dark = 1), as tracker_core.segmentation's
    ``segment_with_probability`` does."""

    def segment_with_probability(self, image: np.ndarray, kind: str,
                                 window: tuple[int, int, int, int] | None = None
                                 ) -> tuple[list[Detection], np.ndarray]:
        return self.segment(image, kind), (np.asarray(image) < self.threshold).astype(np.float32)


class RecordingRefiner:
    """A tip refiner that answers a fixed offset (or fails) and records what it was given."""

    def __init__(self, offset: float | None) -> None:
        self.offset = offset
        self.calls: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def offset_mm(self, image: np.ndarray, probability: np.ndarray, T_patient_pixel: np.ndarray,
                  artifact_tip_patient: np.ndarray, axis_patient: np.ndarray, b0_patient: np.ndarray) -> float:
        self.calls.append((np.asarray(probability), np.asarray(artifact_tip_patient), np.asarray(axis_patient)))
        if self.offset is None:
            raise ValueError("cannot read this slice")
        return self.offset


def _first_estimate(refiner: RecordingRefiner | None) -> tuple[EstimateEvent, ThreeSliceTracker]:
    world = World([40.0, 10.0, -5.0], [-1.0, 0.3, 0.4], 45.0, seed=7)
    trk = ThreeSliceTracker(ProbabilityThresholdSegmenter(), tip_offset=ZERO, prior=_fk_prior(world, 2.0, 2.0),
                            tip_refiner=refiner)
    return _track_to_estimate(trk, world), trk


def test_a_tip_refiner_moves_the_tip_along_the_axis_by_its_offset_in_place_of_the_tables() -> None:
    base, _ = _first_estimate(None)
    ref = RecordingRefiner(-1.25)
    got, trk = _first_estimate(ref)
    b, g = base.estimate, got.estimate
    assert b.tip_offset_source == "table" and g.tip_offset_source == "refiner"
    assert g.tip_offset_mm == -1.25
    # the table here is zero: the refined tip is the same estimate's tip moved 1.25 mm back along its axis
    assert np.allclose(g.tip_patient, b.tip_patient - 1.25 * b.axis_patient, atol=1e-9)
    assert np.allclose(g.entry_patient, b.entry_patient) and np.allclose(g.axis_patient, b.axis_patient)
    prob, art_tip, axis = ref.calls[-1]
    assert np.allclose(art_tip, b.artifact_tip_patient) and np.allclose(axis, b.axis_patient)
    assert prob.shape == (192, 192) and prob.max() == 1.0  # the segmenter's map of that very slice
    assert trk.tip_refiner_failures == 0


def test_a_tip_refiner_that_cannot_read_the_slice_leaves_the_tables_tip_and_is_counted() -> None:
    base, _ = _first_estimate(None)
    got, trk = _first_estimate(RecordingRefiner(None))
    assert got.estimate.tip_offset_source == "table"
    assert np.allclose(got.estimate.tip_patient, base.estimate.tip_patient)
    assert trk.tip_refiner_failures >= 1 and "cannot read" in trk.tip_refiner_last_error


def test_a_tip_refiner_needs_a_segmenter_that_gives_its_probability_map() -> None:
    with pytest.raises(TrackerError, match="segment_with_probability"):
        ThreeSliceTracker(ThresholdSegmenter(), tip_refiner=RecordingRefiner(0.0))


class ShiftingCentreRefiner:
    """A centre refiner that moves every centroid by a fixed in-plane vector (or fails) and records its inputs."""

    def __init__(self, shift_mm: float | None) -> None:
        self.shift_mm = shift_mm
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []

    def centre_patient(self, image: np.ndarray, probability: np.ndarray, T_patient_pixel: np.ndarray,
                       centroid_patient: np.ndarray, axis_patient: np.ndarray, b0_patient: np.ndarray) -> np.ndarray:
        self.calls.append((np.asarray(centroid_patient), np.asarray(T_patient_pixel)))
        if self.shift_mm is None:
            raise ValueError("cannot read this cross-section")
        col = T_patient_pixel[:3, 0] / np.linalg.norm(T_patient_pixel[:3, 0])
        out: np.ndarray = np.asarray(centroid_patient) + self.shift_mm * col
        return out


def _first_axis(centre: ShiftingCentreRefiner | None,
                config: TrackerConfig | None = None) -> tuple[AxisEvent, ThreeSliceTracker]:
    world = World([40.0, 10.0, -5.0], [-1.0, 0.3, 0.4], 45.0, seed=7)
    trk = ThreeSliceTracker(ProbabilityThresholdSegmenter(), config, tip_offset=ZERO,
                            prior=_fk_prior(world, 2.0, 2.0), centre_refiner=centre)
    for _ in range(6):
        _, ev = _step(trk, world)
        if isinstance(ev, AxisEvent):
            return ev, trk
    raise AssertionError("no axis")


def test_a_centre_refiner_replaces_both_cross_section_centroids() -> None:
    _, base = _first_axis(None)
    ref = ShiftingCentreRefiner(0.8)
    _, trk = _first_axis(ref)
    assert len(ref.calls) == 2  # entry and tip cross-sections
    for (centroid, T), purpose in zip(ref.calls, ("entry", "tip"), strict=True):
        col = T[:3, 0] / np.linalg.norm(T[:3, 0])
        c_base = base._cross[purpose].centre_patient
        assert np.allclose(centroid, c_base)  # the refiner is given the mask's centroid
        assert np.allclose(trk._cross[purpose].centre_patient, c_base + 0.8 * col)  # and its answer is used
    assert trk.centre_refiner_failures == 0


def test_a_centre_refiner_that_fails_leaves_the_centroids_and_is_counted() -> None:
    _, base = _first_axis(None)
    _, trk = _first_axis(ShiftingCentreRefiner(None))
    for purpose in ("entry", "tip"):
        assert np.allclose(trk._cross[purpose].centre_patient, base._cross[purpose].centre_patient)
    assert trk.centre_refiner_failures == 2 and "cannot read" in trk.centre_refiner_last_error


class OneSliceFailingCentreRefiner(ShiftingCentreRefiner):
    """Reads every cross-section but the first (no shift)."""

    def centre_patient(self, image: np.ndarray, probability: np.ndarray, T_patient_pixel: np.ndarray,
                       centroid_patient: np.ndarray, axis_patient: np.ndarray, b0_patient: np.ndarray) -> np.ndarray:
        self.shift_mm = None if not self.calls else 0.0
        return super().centre_patient(image, probability, T_patient_pixel, centroid_patient, axis_patient,
                                      b0_patient)


@pytest.mark.parametrize("refiner, expected", [
    (lambda: ShiftingCentreRefiner(0.0), (CENTRE_SIGMA_REFINED_MM, CENTRE_SIGMA_REFINED_MM)),
    (lambda: ShiftingCentreRefiner(None), (CENTRE_SIGMA_CENTROID_MM, CENTRE_SIGMA_CENTROID_MM)),
    (lambda: OneSliceFailingCentreRefiner(0.0),
     (CENTRE_SIGMA_CENTROID_MM, CENTRE_SIGMA_REFINED_MM)),
])
def test_a_centre_the_refiner_could_not_read_is_weighted_as_a_centroid(refiner, expected) -> None:
    # The axis's σ follows how each of its two centres was found, not only whether the tracker has a refiner.
    ev, trk = _first_axis(refiner())
    assert (trk._cross["entry"].centre_sigma_mm, trk._cross["tip"].centre_sigma_mm) == expected
    rms = float(np.sqrt(0.5 * (expected[0] ** 2 + expected[1] ** 2)))
    assert ev.axis.centre_sigma_mm == pytest.approx(rms)
    s_img, _ = trk._axis_sigmas_rad(ev.axis)
    assert s_img == pytest.approx(np.sqrt(expected[0] ** 2 + expected[1] ** 2) / ev.axis.baseline_mm)
    # An explicit σ applies to every centre however it was found.
    ev, trk = _first_axis(refiner(), TrackerConfig(cross_section_sigma_mm=0.5))
    assert ev.axis.centre_sigma_mm == pytest.approx(0.5)


def test_the_axis_trusts_refined_centres_more_than_centroids() -> None:
    seg = ProbabilityThresholdSegmenter()
    fk = NeedlePrior(np.zeros(3), np.array([0.0, 0.0, 1.0]), 30.0)
    plain = ThreeSliceTracker(seg, prior=fk)
    refined = ThreeSliceTracker(seg, prior=fk, centre_refiner=ShiftingCentreRefiner(0.0))
    fixed = ThreeSliceTracker(seg, TrackerConfig(cross_section_sigma_mm=0.5), centre_refiner=ShiftingCentreRefiner(0.0))
    assert plain.centre_sigma_mm == CENTRE_SIGMA_CENTROID_MM == 0.7
    assert refined.centre_sigma_mm == CENTRE_SIGMA_REFINED_MM == 0.3
    assert fixed.centre_sigma_mm == 0.5  # an explicit value wins
    # with the FK prior (σ 3°) the refined centres' axis over a 20 mm baseline counts for more
    ax = AxisEstimate(np.zeros(3), np.array([0.0, 0.0, 20.0]), np.array([0.0, 0.0, 1.0]), 0.0)
    s_plain, s_ref = plain.axis_sigma_deg(ax), refined.axis_sigma_deg(ax)
    img = lambda s: np.degrees(np.sqrt(2) * s / 20.0)  # noqa: E731
    assert s_plain == pytest.approx(1 / np.sqrt(1 / img(0.7) ** 2 + 1 / 3.0**2))
    assert s_ref == pytest.approx(1 / np.sqrt(1 / img(0.3) ** 2 + 1 / 3.0**2))


class HiddenEntryWorld(World):
    """A needle whose first ``hidden_mm`` past the entry give no artifact the segmenter can tell from its
    surroundings (a skin surface the needle crosses obliquely: 5 mm along the needle it still lies at the breast's
    edge, half in the air): every slice sees only the rest of it."""

    def __init__(self, *args: object, hidden_mm: float, **kw: object) -> None:
        super().__init__(*args, **kw)  # type: ignore[arg-type]
        self.hidden_mm = hidden_mm

    def acquire(self, acq: Acquisition) -> tuple[np.ndarray, np.ndarray, float]:
        img, T = render_slice(acq.pose, self.entry + self.hidden_mm * self.direction, self.tip, rng=self.rng)
        self.t += 0.289
        return img, T, self.t


def _entry_cut(trk: ThreeSliceTracker) -> float:
    """How far past the predicted needle's entry, along it, the planned entry cross-section lies (after an
    estimate, its entry is where the refined slice saw the needle begin)."""
    pose = trk.planned_poses()[trk.config.entry_group]
    needle = trk.predicted_needle()
    return float((pose.position - needle.entry_patient) @ needle.direction_patient)


def _round_robin(trk: ThreeSliceTracker, world: World, frames: int) -> list[TrackerEvent | None]:
    """A scanner that cycles the three groups on its own, each set from ``planned_poses()`` before it is acquired
    (as the procedure's does): the tip cross-section is acquired whether or not the entry one saw the needle."""
    events: list[TrackerEvent | None] = []
    for k in range(frames):
        group = k % 3
        img, T, t = world.acquire(Acquisition(group, trk.planned_poses()[group], "refined"))
        events.append(trk.on_frame(group, img, T, t))
    return events


def test_an_entry_cross_section_that_cannot_see_the_needle_near_the_skin_moves_deeper_until_it_does() -> None:
    """Hit-rate sphere 1000002: after a re-orientation the entry cut, 5 mm past the skin along the needle, lay at
    the breast's edge and saw nothing in 40 looks while the tip cut saw the needle every time; no full update
    completed and the procedure aborted 2.5 mm short. With the tip seen and the entry missed in its own plane, the
    entry cut moves 5 mm deeper; the axis and full updates follow."""
    world = HiddenEntryWorld([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 40.0, seed=31, hidden_mm=8.0)
    prior = _fk_prior(world, 0.5, 0.5)
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(), tip_offset=ZERO, prior=prior)
    assert _entry_cut(trk) == pytest.approx(5.0, abs=0.05)
    events = _round_robin(trk, world, 12)
    misses = [e for e in events if isinstance(e, MissEvent) and e.purpose == "entry"]
    # The first entry miss comes before any tip cross-section: nothing says the needle is there, so nothing moves.
    assert misses[0].reason == "entry cross-section: no detection"
    assert "entry cross-section moves to 10.0 mm past the entry" in misses[1].reason
    assert len(misses) == 2 and trk.entry_advances_total == 1
    assert _entry_cut(trk) == pytest.approx(10.0, abs=0.2)
    assert any(isinstance(e, AxisEvent) for e in events)
    full = [e for e in events if isinstance(e, EstimateEvent) and not e.interim]
    assert full and not full[-1].plane_from_prior and _tip_error(full[-1], world) < 1.5
    assert _axis_error_deg(full[-1], world) < 1.5
    # The skin does not move with the insertion: the advance holds while the needle goes deeper ...
    world.depth += 4.0
    trk.update_prior(NeedlePrior(prior.entry_patient, prior.direction_patient, world.depth))
    assert _entry_cut(trk) == pytest.approx(10.0, abs=0.2)
    # ... and ends when the guide moves (a new line through the skin).
    trk.update_prior(NeedlePrior(prior.entry_patient, prior.direction_patient, world.depth), guide_moved=True)
    assert _entry_cut(trk) == pytest.approx(5.0, abs=0.05)


def test_without_the_entry_advance_a_needle_hidden_at_the_skin_never_gets_an_axis() -> None:
    """The same needle with the advance switched off: the entry cross-section never sees it, so no axis and no
    full update; every refined estimate is an interim one in a plane planned from the prior alone."""
    world = HiddenEntryWorld([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 40.0, seed=31, hidden_mm=8.0)
    prior = _fk_prior(world, 0.5, 0.5)
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(entry_advance_step_mm=0.0), tip_offset=ZERO,
                            prior=prior)
    events = _round_robin(trk, world, 24)
    assert not any(isinstance(e, AxisEvent) for e in events)
    estimates = [e for e in events if isinstance(e, EstimateEvent)]
    assert estimates and all(e.interim and e.plane_from_prior for e in estimates)
    assert trk.entry_advances_total == 0 and _entry_cut(trk) == pytest.approx(5.0, abs=0.05)


def test_the_entry_advance_needs_the_tip_seen_and_is_bounded() -> None:
    """No needle anywhere near the prior: the tip cross-section misses too, so the entry cut is never moved. A
    needle hidden over its first 30 mm: the entry cut moves at most ``max_entry_advances`` times, 5 mm each."""
    world = World([20.0, 0.0, 0.0], [-1.0, 0.0, 0.3], 40.0, seed=5)
    far = NeedlePrior(world.entry + np.array([0.0, 60.0, 0.0]), world.direction, 40.0)
    trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(), tip_offset=ZERO, prior=far)
    _round_robin(trk, world, 15)
    assert trk.entry_advances_total == 0 and _entry_cut(trk) == pytest.approx(5.0, abs=0.05)
    deep = HiddenEntryWorld([-30.0, 20.0, 10.0], [0.9, -0.2, -0.5], 40.0, seed=32, hidden_mm=30.0)
    prior = NeedlePrior(deep.entry, deep.direction, deep.depth)
    for max_advances in (3, 1):
        trk = ThreeSliceTracker(ThresholdSegmenter(), TrackerConfig(max_entry_advances=max_advances,
                                                                    reacquire_after_misses=0),
                                tip_offset=ZERO, prior=prior)
        _round_robin(trk, deep, 30)
        assert trk.entry_advances_total == max_advances
        assert _entry_cut(trk) == pytest.approx(5.0 + 5.0 * max_advances, abs=0.2)
    for bad in ({"entry_advance_step_mm": -1.0}, {"entry_advance_step_mm": float("nan")}, {"max_entry_advances": -1}):
        with pytest.raises(TrackerError, match=next(iter(bad))):
            TrackerConfig(**bad)  # type: ignore[arg-type]
