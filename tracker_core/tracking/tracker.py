"""``ThreeSliceTracker``: the paper's Algorithm 2 as a pure state machine (no threads, no I/O).

The caller (the worker) owns the scanner and the robot; per tracking update it asks
:meth:`ThreeSliceTracker.next_acquisitions` which slices to acquire (slice group + SlicePose), feeds each
frame that arrives to :meth:`ThreeSliceTracker.on_frame` with the frame's own ``T_patient_pixel`` and
time stamp, and gets back an event: the axis from the two cross-sections, a needle estimate from the
refined slice, or a miss with its reason. It tells the tracker the robot's FK needle with
:meth:`ThreeSliceTracker.update_prior` whenever the robot moves.

Update paths (docs/tracking.md):

* ``full``: entry cross-section, tip cross-section (→ axis), refined slice (→ entry, tip);
* ``refined_only``: the refined slice alone, when the last movement was purely along the needle;
* ``search``: a fixed, small set of neighbouring refined planes, only when the needle was not seen whole.

Pipelining: the plan is always made from the latest knowledge and never waits for processing, and every
frame is interpreted with the geometry it carries, so the caller may acquire the next slice while this one
is processed (a frame acquired with a plan one slot old is still used correctly).
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tracker_core.geometry import FloatArray, SlicePose, check_affine
from tracker_core.localization import (
    FIT_WIDTH_TILT,
    LocalizationError,
    NeedleEstimate,
    NeedlePrior,
    TipOffsetTable,
    locate_needle,
)

from .axis_estimate import AxisEstimate, CrossSectionObservation, CrossSectionPurpose, axis_from_cross_sections
from .movement import Movement, MovementConfig, analyse_movement
from .roi_gate import DetectionLike, gate_cross_section, gate_refined, roi_window
from .slice_planner import (
    CrossSectionPlan,
    NeedleLine,
    PlannerConfig,
    PlanningError,
    SlicePlanner,
    plane_contains_line,
)

Purpose = Literal["entry", "tip", "refined", "search"]
#: How an estimate's tip relates to the odometer prediction ("image": no usable reference yet, and not far
#: beyond the FK tip; "agrees"; "limited": short of the prediction, replaced by it; "believed": short of it again
#: and again, so taken, and the reference restarted from it; "limited_high": beyond the prediction, replaced by
#: it; "limited_fk": no reference yet and far beyond the FK tip, so put at the FK depth; "advanced": far beyond
#: the prediction (or, with no reference, the FK tip) again and again while advancing with the insertion, so
#: taken, and made the reference) and how far beyond the prediction the image tip lay (mm; for "limited_high",
#: "limited_fk" and "advanced": beyond the FK tip itself).
TipVerdict = tuple[Literal["image", "agrees", "limited", "believed", "limited_high", "limited_fk", "advanced"],
                   float]
UpdatePath = Literal["full", "refined_only", "search"]


class TrackerError(ValueError):
    """The tracker was used in a way it cannot serve (no prior yet, unknown slice group, bad frame)."""


class SegmenterLike(Protocol):
    """``tracker_core.segmentation.load_segmenter()`` or any object with the same ``segment``."""

    def segment(self, image: NDArray[np.generic], kind: str) -> Sequence[DetectionLike]: ...


class CentreRefinerLike(Protocol):
    """``tracker_core.segmentation.load_centre_refiner()`` or any object with the same ``centre_patient``: where
    the needle crosses a cross-section (patient mm), read from the slice and the segmenter's probability map of
    it around the gated mask's centroid."""

    def centre_patient(self, image: NDArray[np.generic], probability: NDArray[np.floating],
                       T_patient_pixel: FloatArray, centroid_patient: FloatArray, axis_patient: FloatArray,
                       b0_patient: FloatArray) -> NDArray[np.float64]: ...


class TipRefinerLike(Protocol):
    """``tracker_core.segmentation.load_tip_refiner()`` or any object with the same ``offset_mm``: the physical
    tip along the axis from the artifact's tip end (mm), read from the refined slice and the segmenter's
    probability map of it."""

    def offset_mm(self, image: NDArray[np.generic], probability: NDArray[np.floating], T_patient_pixel: FloatArray,
                  artifact_tip_patient: FloatArray, axis_patient: FloatArray, b0_patient: FloatArray) -> float: ...


@dataclass(frozen=True)
class Acquisition:
    """One slice the tracker wants: set slice group ``group`` to ``pose`` and acquire it."""

    group: int
    pose: SlicePose
    purpose: Purpose
    index: int = 0
    """For ``search``: which neighbour plane (0-based); 0 otherwise."""


#: σ of one cross-section centre read by the centre refiner, and of a mask's centroid (mm): the tracker's default
#: ``TrackerConfig.cross_section_sigma_mm`` with and without a centre refiner.
CENTRE_SIGMA_REFINED_MM = 0.3
CENTRE_SIGMA_CENTROID_MM = 0.7


@dataclass(frozen=True)
class TrackerConfig:
    """The tracker's settings (mm, degrees, seconds)."""

    planner: PlannerConfig = field(default_factory=PlannerConfig)
    movement: MovementConfig = field(default_factory=MovementConfig)
    entry_group: int = 0
    tip_group: int = 1
    refined_group: int = 2
    roi_margin_mm: float = 15.0
    """Detections farther than this from the predicted needle are dropped (ROI gating)."""
    roi_min_inside_fraction: float = 0.5
    segment_window: bool = True
    """Run the segmenter only on the part of each slice the ROI gate can keep a detection from (``roi_window``:
    the predicted needle's neighbourhood, twice ``roi_margin_mm``) when the segmenter takes a ``window``
    (``tracker_core.segmentation`` does: the same detections there at a fraction of the cost); else the whole
    slice."""
    whole_fraction: float = 0.6
    """The refined mask must span this fraction of the predicted needle, else it is "not seen whole"."""
    min_whole_check_mm: float = 15.0
    """The wholeness check applies only to needles predicted at least this deep."""
    full_every: int = 8
    """Re-estimate the orientation at least every this many updates (0: only when something moved)."""
    max_pair_age_s: float = 5.0
    """Two cross-sections further apart in time than this are not paired into an axis."""
    max_axis_disagreement_deg: float = 30.0
    """An axis this far from the prediction is refused (a false detection in one cross-section)."""
    reset_angle_deg: float = 5.0
    """A prior turned by more than this (robot re-oriented) restarts from the prior."""
    reset_shift_mm: float = 5.0
    """A prior entry moved by more than this restarts from the prior."""
    prior_direction_sigma_deg: float = 3.0
    """Uncertainty of the FK's needle direction; the cross-section axis is fused with it by inverse
    variance, so a short baseline (shallow needle) leans on the kinematics and a long one on the image."""
    cross_section_sigma_mm: float | None = None
    """Uncertainty of one cross-section centre (artifact lopsidedness, pixel quantisation, the segmenter's mask);
    None (the default): :data:`CENTRE_SIGMA_REFINED_MM` (0.3) when the tracker has a centre refiner, else
    :data:`CENTRE_SIGMA_CENTROID_MM` (0.7). With the centre refiner (fourteenth session) the centres of held-out
    simulated cross-sections are 0.19 mm median, 0.29 mm mean off (the mask's centroid: 0.72 / 0.82 mm). At 0.3
    (since the fifteenth session; 0.7 before, whatever gave the centres) the FK direction, which skipped yaw or
    pitch steps make wrong by several degrees, holds the axis of a needle 35–60 mm deep 0.3–0.9° off instead of
    0.9–2.5° (docs/benchmarks.md, "axis-insertion")."""
    axis_in_plane_fusion: bool = True
    """Blend the refined mask's in-plane direction with the cross-section axis projected into the slice, by
    inverse variance (``locate_needle(through_plane_sigma_deg=...)``), in place of the blend with the predicted
    needle. The mask's centre line alone tilts with a short, wide artifact (5–34° measured on 17–25 mm × 10 mm
    masks), the axis through two centres far apart does not; the fit's σ grows with the mask's width / length
    (``tracker_core.localization.locate.FIT_WIDTH_TILT``), so a blob leans on the cross-sections and a long thin
    line on itself. On since the twelfth session: on still needles (``bench tip-accuracy``) the axis error fell
    from 1.85° / 0.95° to 0.72° / 0.78° mean, and over 100 + 100 hit-rate biopsies 99 % / 86 % hit with 2 false
    successes, against 98 % / 83 % and 3 (docs/benchmarks.md). On needles inserted 10 → 60 mm after guide skips
    (``bench axis-insertion``, the estimates not acted on) it is 3.1° against 3.4° mean, within that
    diagnostic's spread: down to 30 mm neither does much better than the FK. (The 5.8° → 1.9° once quoted here
    came from a bench that never inserted the needle nor injected the skips; withdrawn.) Before the width term the
    blend was measured off: on a still needle it cut the axis error from 1.72° / 1.54° to 1.06° / 1.23° mean, but
    over 100 + 100 hit-rate biopsies it hit no more lesions and gave 5 false successes against 2 (with both, the
    twelfth session's 100 + 100: 99 % / 86 %, 2 false; docs/benchmarks.md). Off: only the axis's out-of-plane
    slope is used (the mask sets the in-plane direction, blended with the prediction at
    ``prior_direction_sigma_deg``)."""
    fit_width_tilt: float = FIT_WIDTH_TILT
    """``locate_needle(fit_width_tilt=...)``: how much the refined mask's width / length widens its centre-line
    fit's direction σ in the in-plane blends (0: the fit's standard error alone)."""
    reestimate_baseline_gain: float = 1.5
    """Re-estimate the orientation when the cross-sections could now be this many times farther apart
    than when the axis was last estimated (the needle went deeper: a better axis is available)."""
    tip_section_slack_mm: float = 3.0
    """The refined view is incomplete if the tip cross-section saw the needle more than this beyond the
    refined slice's tip."""
    tip_overshoot_mm: float = 1.5
    """A refined mask whose tip lies more than this beyond the predicted tip (the FK tip moved by the
    reference image tips' offset from it; the FK tip advances with the insertion commanded) is running into a
    dark structure in line with the needle (the lesion it is entering, a duct): skipping during an insertion
    only loses insertion, so the needle cannot be there (unless a retraction or a guide move lost steps, which
    ``_limit_tip`` tells by the tips' moving with the insertion). The estimate keeps the image's line and takes the
    predicted depth (``tip_source="kinematics"``, confidence scaled by ``kinematic_tip_confidence``); see
    ``_limit_tip``, which also limits tips far short of it. 1.5 mm: closed-loop traces showed masks running
    1.5–6 mm into a 5 mm sphere lesion while the prediction was right to about 0.5 mm."""
    tip_overshoot_unreferenced_mm: float = 3.0
    """Until that reference exists (fewer than ``tip_reference_count`` agreeing image tips: the first
    estimates after the needle is found, or a still needle imaged only a few times), a tip more than this
    beyond the prior's FK tip itself is limited in the same way (0: off). The FK tip is where the odometer and
    the registration put the needle; the console accepts a registration only to 1 mm RMS
    (``registration_max_rms_mm``) and skipping only loses insertion, so an image tip 3 mm beyond it is a dark
    structure in line with the needle, not the needle: in the tip-accuracy bench's 56.7 mm insertion the mask
    ran 3.6–4.9 mm on into a dark region with the FK tip 0.02 mm from the physical one. Wider than
    ``tip_overshoot_mm`` because the FK tip's own offset from the image tips (registration, needle length,
    the artifact model) has not been measured yet.

    Such tips are believed (and become the reference) when ``max_kinematic_tips`` of them in a row lie beyond
    the FK tip by amounts that agree within ``tip_overshoot_mm`` while the odometer advanced by at least
    ``tip_advance_to_believe_mm`` between the first and the last: the tip then moves with the insertion, as the
    needle does and a dark structure fixed in the tissue does not. A guide joint that loses steps while it
    moves back along the needle (the alignment) can leave the real tip that far ahead of the FK; a still needle
    is never believed this way."""
    tip_advance_to_believe_mm: float = 3.0
    """Insertion (mm, by the odometer) over which consistent tips far beyond the FK tip must have advanced with
    it to be believed (see ``tip_overshoot_unreferenced_mm``): twice the agreement tolerance, so a structure
    fixed in the tissue, whose offset from the FK tip shrinks by the insertion, does not pass as consistent."""
    tip_undershoot_mm: float = 3.0
    tip_undershoot_fraction: float = 0.2
    kinematic_tip_confidence: float = 0.8
    max_kinematic_tips: int = 3
    tip_reference_count: int = 3
    """The tip reference (docs/tracking.md, "The tip against the insertion odometer") needs at least this many
    accepted image tips, over at least two still positions that agree: one vote per position, the median of its
    tips (``_reference_positions``), so that looks at one still needle, which share its error, cannot make it."""
    tip_reference_window: int = 5
    """The reference is made from the latest this many still positions (odometer readings within 0.1 mm)."""
    tip_reference_agreement_mm: float = 1.5
    """Positions whose votes lie within this of the votes' median agree; the reference is their median."""
    min_confidence: float = 0.3
    """An estimate below this confidence is reported as a miss (with the estimate as ``partial``)."""
    plane_match_mm: float = 0.5
    plane_match_deg: float = 0.5
    fresh_plane_tol_mm: float = 1.0
    """A refined frame acquired after both of a full update's cross-sections completes it when the needle line
    they give lies within this of the frame's plane over the needle's whole length (well inside the 5 mm
    slab), even if the plane was planned before them: the scanner starts the refined slice before the tip
    cross-section is read, and re-planning from an axis that moved by its noise alone would cost a fourth slice."""
    reacquire_after_misses: int = 6
    """After this many consecutive misses the estimate, its axis and the cross-sections are dropped and the
    slices are planned from the kinematic prior again (0: never). An estimate that left the needle (a wrong
    neighbour plane taken by the search, a distractor in the ROI) would otherwise keep every slice planned
    from it off the needle until the caller gives up; the prior, re-referenced as the procedure goes, is
    where the needle was found at the start. A search under way is left to finish first."""
    tip_retreat_step_mm: float = 2.5
    """When a full update's entry cross-section sees the needle and its tip cross-section, in the plane planned
    for it, sees nothing, the needle is most likely shallower than predicted (skipped insertion steps, or a
    guide joint that skipped back along the needle): the tip cut moves this much back toward the entry for the
    retry (half the 5 mm slab, so that successive slabs overlap and no depth is passed over), down to
    ``PlannerConfig.min_cut_gap_mm`` beyond the entry cut. An accepted estimate, which measures the depth,
    or a reset from the prior, ends the search."""
    max_tip_retreats: int = 4
    """At most this many retreats of the tip cut in a row."""
    tip_backoff_after_retreat: bool = True
    """A tip cross-section that sees the needle right after a retreat, in the retreated plane, cuts it within
    about one retreat step of where its artifact ends, the previous cut having seen nothing: at the tip, not on
    the shaft that ``PlannerConfig.tip_backoff_mm`` keeps the tip cut on. There the tip's bloom, which is not
    centred on the needle, shifts the cross-section's centre (traced after re-orientations with 9 mm of
    insertion lost: centres 0.4–0.5 mm beyond the real tip, 0.8–2.3 mm beside the needle, so axes 2–5.4° off on a
    21 mm baseline, and re-referenced guide joints from them). So that detection only ends the search: the tip
    cut moves a further ``tip_backoff_mm`` back (never closer to the entry cut than ``min_cut_gap_mm``) and the
    axis waits for the cross-section there, once per search. Off: the detection is used as it is."""
    entry_advance_step_mm: float = 5.0
    """When a full update's entry cross-section, in the plane planned for it, sees nothing while the tip
    cross-section saw the needle since the entry's previous miss (within ``max_pair_age_s``), the entry cut most
    likely falls where the needle cannot be told from its surroundings: a skin surface that the needle crosses
    obliquely, so that 5 mm along the needle it still lies at the breast's edge, its artifact half in the air.
    The entry cut moves this much
    deeper for the retry (up to ``PlannerConfig.min_cut_gap_mm`` short of the tip cut; the axis's baseline
    shortens by as much). The skin does not move with the insertion, so the advance holds until the guide moves
    (a reset from the prior); 0 switches it off."""
    max_entry_advances: int = 3
    """At most this many advances of the entry cut since the guide last moved."""
    tip_section_min_area_fraction: float = 0.5
    """A full update's tip cross-section detection whose area is less than this fraction of the entry cross-section's,
    seen within ``max_pair_age_s``, is not taken as the needle: the frame counts as a miss, and the tip cut retreats as
    after one that saw nothing (``tip_retreat_step_mm``). Both cuts are normal to the same predicted needle, so its
    shaft gives them about the same artifact; a much smaller one is a dark speck beside the needle, the needle's very
    end at the slab's edge, or the tip's bloom seen beyond the end, whose centre a retreat replaces with one on the
    shaft in every case. Measured in the thirtieth session (docs/benchmarks.md, "Tip cross-section area"): of the tip
    cross-sections with an entry to compare, 446 in 25 + 25 hit-rate biopsies (box, sphere) and 50 in 44 tip-accuracy
    trials with the five-level segmenter then shipped, and 55 in the same trials with a six-level one (the twenty-ninth
    session's candidate), all but two had at least 0.42 of the entry's area (0.59 in the tip-accuracy trials); the two
    were 4–6 px detections scored 0.65–0.67 at 0.19–0.20 of it, one of them 2.7 mm beside a needle the network could
    not see there, which turned the axis 4.1° and left the tip 4.3 mm off. 0.3 until the thirty-fourth session, which
    logged each cut against the simulator's true needle (the shipped six-level segmenter, the same hit-rate seeds):
    the 430 tip cross-sections cut on the shaft had at least 0.46 of the entry's area (the 0.46 at the needle's very
    end, 0.04 mm from the tip; the next 0.67), the 5 detections of cuts 0.9–1.1 mm beyond the tip 0.35–0.42, their
    centres 3.0–5.2 mm beside the needle (one of them taken, at 0.35, for an axis 7.3° off). 0 switches the check
    off."""
    b0_patient: tuple[float, float, float] = (0.0, 0.0, -1.0)

    def __post_init__(self) -> None:
        groups = {self.entry_group, self.tip_group, self.refined_group}
        if len(groups) != 3 or min(groups) < 0:
            raise TrackerError(f"slice groups must be three distinct non-negative ints, got "
                               f"{(self.entry_group, self.tip_group, self.refined_group)}")
        if not 0 < self.whole_fraction <= 1:
            raise TrackerError(f"whole_fraction must be in (0, 1], got {self.whole_fraction}")
        if self.roi_margin_mm <= 0:
            raise TrackerError(f"roi_margin_mm must be > 0, got {self.roi_margin_mm}")
        if self.reacquire_after_misses < 0:
            raise TrackerError(f"reacquire_after_misses must be >= 0, got {self.reacquire_after_misses}")
        if not (np.isfinite(self.tip_retreat_step_mm) and self.tip_retreat_step_mm >= 0):
            raise TrackerError(f"tip_retreat_step_mm must be finite and >= 0, got {self.tip_retreat_step_mm}")
        if not (np.isfinite(self.fit_width_tilt) and self.fit_width_tilt >= 0):
            raise TrackerError(f"fit_width_tilt must be finite and >= 0, got {self.fit_width_tilt}")
        if self.max_tip_retreats < 0:
            raise TrackerError(f"max_tip_retreats must be >= 0, got {self.max_tip_retreats}")
        if not (np.isfinite(self.entry_advance_step_mm) and self.entry_advance_step_mm >= 0):
            raise TrackerError(f"entry_advance_step_mm must be finite and >= 0, got {self.entry_advance_step_mm}")
        if self.max_entry_advances < 0:
            raise TrackerError(f"max_entry_advances must be >= 0, got {self.max_entry_advances}")
        if not (np.isfinite(self.tip_section_min_area_fraction) and 0 <= self.tip_section_min_area_fraction < 1):
            raise TrackerError(f"tip_section_min_area_fraction must be in [0, 1), got "
                               f"{self.tip_section_min_area_fraction}")


@dataclass(frozen=True)
class AxisEvent:
    """The two cross-sections gave a new needle axis."""

    axis: AxisEstimate
    acquired_at: float
    kind: Literal["axis"] = "axis"


@dataclass(frozen=True)
class EstimateEvent:
    """The refined slice gave a needle estimate (physical entry, tip, axis, confidence)."""

    estimate: NeedleEstimate
    movement: Movement | None
    """Against the previous estimate (None for the first)."""
    path: UpdatePath
    """Which update path produced it."""
    next_path: UpdatePath
    """The path the next update will take."""
    plane: SlicePose
    """The plane the estimate was seen in (from the frame's geometry)."""
    acquired_at: float
    cycle_s: float = 0.0
    """Acquisition time from the first frame of this update's cycle to the frame that completed it (s): for a
    full update, entry cross-section → refined slice planned from them; 0 for a single-frame update."""
    interim: bool = False
    """A refined-only estimate from a frame that arrived during a full update before that update's
    cross-sections had re-planned its plane (the full update is still pending; ``path`` is "refined_only")."""
    plane_from_prior: bool = False
    """An interim estimate with no image axis since the last reset (the start, or the guide moved): its plane
    was planned from the kinematic prior alone, and the needle's direction out of that plane, which one oblique
    slice cannot see, is the prior's. After a re-orientation that lost steps it is off by the lost steps and
    biased towards the planned line (the line through the target): not a basis for steering."""
    kind: Literal["estimate"] = "estimate"


@dataclass(frozen=True)
class MissEvent:
    """A frame that gave no usable observation, and why."""

    purpose: Purpose
    reason: str
    acquired_at: float
    consecutive_misses: int
    partial: NeedleEstimate | None = None
    """The estimate from a refined slice that saw the needle only in part (not for control)."""
    kind: Literal["miss"] = "miss"


TrackerEvent = AxisEvent | EstimateEvent | MissEvent


def _pixel_area_mm2(T: FloatArray) -> float:
    """The area (mm²) of one pixel of the slice whose pixel → patient transform is ``T``."""
    return float(np.linalg.norm(np.cross(T[:3, 0], T[:3, 1])))


def _plane_of(T: FloatArray) -> tuple[FloatArray, FloatArray]:
    n = np.cross(T[:3, 0], T[:3, 1])
    return n / float(np.linalg.norm(n)), T[:3, 3].copy()


def _pose_from_T(T: FloatArray, shape: tuple[int, int]) -> SlicePose:
    """The SlicePose (centre, phase = column axis, read = row axis) a frame's affine describes."""
    c0, c1 = T[:3, 0], T[:3, 1]
    p, r = c0 / float(np.linalg.norm(c0)), c1 / float(np.linalg.norm(c1))
    centre = T[:3, 3] + 0.5 * (shape[1] - 1) * c0 + 0.5 * (shape[0] - 1) * c1
    return SlicePose(centre, np.cross(p, r), p, r)


class ThreeSliceTracker:
    """Pure three-slice tracker; see the module docstring for the protocol."""

    def __init__(self, segmenter: SegmenterLike, config: TrackerConfig | None = None, *,
                 tip_offset: TipOffsetTable | None = None, prior: NeedlePrior | None = None,
                 tip_refiner: TipRefinerLike | None = None, centre_refiner: CentreRefinerLike | None = None) -> None:
        if not callable(getattr(segmenter, "segment", None)):
            raise TrackerError("segmenter must have a segment(image, kind) method")
        if ((tip_refiner is not None or centre_refiner is not None)
                and not callable(getattr(segmenter, "segment_with_probability", None))):
            raise TrackerError("a refiner needs the segmenter's probability map: the segmenter must have "
                               "segment_with_probability(image, kind, window=...) (tracker_core.segmentation's does)")
        self.segmenter = segmenter
        self.tip_refiner = tip_refiner
        self.centre_refiner = centre_refiner
        #: Refinements that failed (the table's offset / the centroid was kept), with the reason of the last one.
        self.tip_refiner_failures = 0
        self.tip_refiner_last_error = ""
        self.centre_refiner_failures = 0
        self.centre_refiner_last_error = ""
        self.config = config or TrackerConfig()
        try:
            takes_window = "window" in inspect.signature(segmenter.segment).parameters
        except (TypeError, ValueError):
            takes_window = False
        self._windowed = bool(self.config.segment_window and takes_window)
        self.planner = SlicePlanner(self.config.planner)
        self.tip_offset = tip_offset
        self._b0 = np.asarray(self.config.b0_patient, dtype=np.float64)
        self._prior: NeedlePrior | None = None
        self._prior_at_reset: NeedlePrior | None = None
        self._cross: dict[CrossSectionPurpose, CrossSectionObservation] = {}
        self._axis: AxisEstimate | None = None
        self._axis_baseline_mm = 0.0
        self._estimate: NeedleEstimate | None = None
        self._estimate_at: float = -np.inf
        self._estimate_prior_depth: float = 0.0
        self._path: UpdatePath = "full"
        self._pending: list[tuple[Purpose, int]] = []
        self._search_poses: list[SlicePose] = []
        self._search_results: list[tuple[NeedleEstimate, SlicePose, TipVerdict]] = []
        self._updates_since_full = 0
        self._misses = 0
        #: Accepted image tips as (depth beyond the FK tip along the needle (mm), odometer reading), newest last.
        self._tip_refs: list[tuple[float, float]] = []
        self._rejected_tips: list[float] = []
        #: Tips limited because they lay far beyond the prediction ("limited_high") or, before any reference, the
        #: FK tip ("limited_fk"), in a row, as (depth beyond the FK tip (mm), odometer reading), newest last.
        self._fk_limited_tips: list[tuple[float, float]] = []
        #: How far (mm) the tip cross-section is planned behind its usual cut, and after how many retreats.
        self._tip_retreat_mm = 0.0
        self._tip_retreats = 0
        self._tip_retreats_total = 0
        #: Whether this search's tip cut has been moved back from where a retreat found the needle, and how
        #: often that happened since the tracker was made (``TrackerConfig.tip_backoff_after_retreat``).
        self._tip_backed_off = False
        self._tip_backoffs_total = 0
        self._tip_sections_refused_total = 0
        #: How far (mm) the entry cross-section is planned beyond its usual cut, after how many advances.
        self._entry_advance_mm = 0.0
        self._entry_advances = 0
        self._entry_advances_total = 0
        #: When the entry cross-section last saw nothing (None: it saw the needle since, or a reset).
        self._entry_missed_at: float | None = None
        self._start_cycle("full")
        if prior is not None:
            self.update_prior(prior)

    # ------------------------------------------------------------------ state
    @property
    def prior(self) -> NeedlePrior | None:
        return self._prior

    @property
    def estimate(self) -> NeedleEstimate | None:
        """The latest estimate (None before the first, and after a reset by a re-oriented prior)."""
        return self._estimate

    @property
    def axis(self) -> AxisEstimate | None:
        return self._axis

    @property
    def tip_retreats_total(self) -> int:
        """How many times the tip cross-section was moved back toward the entry (a needle shallower than
        predicted) since the tracker was made."""
        return self._tip_retreats_total

    @property
    def tip_backoffs_total(self) -> int:
        """How many times a tip cross-section that found the needle after a retreat was moved a further
        ``tip_backoff_mm`` back onto the shaft before its centre was used (``tip_backoff_after_retreat``)."""
        return self._tip_backoffs_total

    @property
    def tip_sections_refused_total(self) -> int:
        """How many tip cross-section detections were refused as too small to be the needle's shaft
        (``TrackerConfig.tip_section_min_area_fraction``) since the tracker was made."""
        return self._tip_sections_refused_total

    @property
    def entry_advances_total(self) -> int:
        """How often the entry cross-section was moved deeper (a needle its entry cut could not see near the
        skin) since the tracker was made."""
        return self._entry_advances_total

    @property
    def path(self) -> UpdatePath:
        """The update path of the current cycle."""
        return self._path

    def update_prior(self, prior: NeedlePrior, *, guide_moved: bool = False) -> None:
        """Tell the tracker where the robot's FK puts the needle now (after every robot move).

        ``guide_moved``: joints other than the insertion moved since the last call (a re-orientation): the
        image estimate and the axis describe the needle before the move, so they are dropped and a full
        update starts from the new prior, however small the move (a 2° turn left as it was puts the refined
        plane 3 mm off the tip of a deep needle, and the refined-only estimates that follow are skewed by as
        much). The tip reference (image tip against the FK tip) is kept.

        An advance along the needle only moves the planned tip slice; a turn or a shift of the entry beyond
        the reset thresholds also resets, as above, when the caller does not say the guide moved.
        """
        if not isinstance(prior, NeedlePrior):
            raise TrackerError(f"prior must be a NeedlePrior, got {type(prior).__name__}")
        ref = self._prior_at_reset
        self._prior = prior
        if guide_moved:
            self._rejected_tips = []
            self._fk_limited_tips = []
        if ref is None:
            self._prior_at_reset = prior
            return
        ang = float(np.degrees(np.arccos(np.clip(float(prior.direction_patient @ ref.direction_patient), -1, 1))))
        shift = float(np.linalg.norm(prior.entry_patient - ref.entry_patient))
        if guide_moved or ang > self.config.reset_angle_deg or shift > self.config.reset_shift_mm:
            self._prior_at_reset = prior
            self._cross.clear()
            self._axis = None
            self._estimate = None
            self._estimate_at = -np.inf
            self._rejected_tips = []
            self._fk_limited_tips = []
            self._end_tip_retreat()
            self._entry_advance_mm = 0.0  # a new line through the skin
            self._entry_advances = 0
            self._entry_missed_at = None
            self._start_cycle("full")

    def insertion_rereferenced(self, delta_mm: float) -> None:
        """The insertion joint's counts were re-referenced by ``delta_mm`` (negative: the needle is less deep than
        they said) with no motion: the FK tip moves by that much along the needle while the needle does not, so
        the tip reference's offsets from the FK tip (the odometer check, :meth:`_limit_tip`) move the other way.
        Call :meth:`update_prior` with the new FK after it."""
        d = float(delta_mm)
        if not np.isfinite(d):
            raise TrackerError(f"insertion re-reference must be finite, got {delta_mm}")
        self._tip_refs = [(off - d, ins) for off, ins in self._tip_refs]
        self._fk_limited_tips = [(off - d, ins) for off, ins in self._fk_limited_tips]

    # ------------------------------------------------------------------ prediction and planning
    def predicted_needle(self) -> NeedleLine:
        """Best current guess of the physical needle: the latest estimate advanced by the FK's motion
        since, with the latest cross-section axis if it is newer; else the prior (patient mm)."""
        if self._prior is None:
            raise TrackerError("no kinematic prior yet: call update_prior() first")
        pr = self._prior
        est = self._estimate
        if est is not None:
            depth = est.length_mm + (pr.depth_mm - self._estimate_prior_depth)
            entry, d = est.entry_patient, est.axis_patient
        else:
            depth, entry, d = pr.depth_mm, pr.entry_patient, pr.direction_patient
        ax = self._axis
        if ax is not None and ax.acquired_at > self._estimate_at:
            d = ax.direction_patient
            x = entry - ax.entry_centre_patient
            entry = ax.entry_centre_patient + float(x @ d) * d
        return NeedleLine(entry, d, max(depth, 0.0))

    def planned_poses(self) -> dict[int, SlicePose]:
        """The pose each of the three slice groups should have now (for a caller that keeps all set)."""
        needle = self.predicted_needle()
        cs = self._plan_cross_sections(needle)
        c = self.config
        return {c.entry_group: cs.entry, c.tip_group: cs.tip, c.refined_group: self.planner.plan_refined(needle)}

    def next_acquisitions(self) -> list[Acquisition]:
        """The slices still needed to complete the current update, in order, planned from the latest
        knowledge (call again after every frame: poses follow each new observation)."""
        if not self._pending:
            return []
        needle = self.predicted_needle()
        c = self.config
        out: list[Acquisition] = []
        cs = None
        for purpose, idx in self._pending:
            if purpose in ("entry", "tip"):
                cs = cs or self._plan_cross_sections(needle)
                pose = cs.entry if purpose == "entry" else cs.tip
                out.append(Acquisition(c.entry_group if purpose == "entry" else c.tip_group, pose, purpose))
            elif purpose == "refined":
                out.append(Acquisition(c.refined_group, self.planner.plan_refined(needle), "refined"))
            else:
                out.append(Acquisition(c.refined_group, self._search_poses[idx], "search", idx))
        return out

    # ------------------------------------------------------------------ frames
    def on_frame(self, group: int, image: ArrayLike, T_patient_pixel: ArrayLike,
                 acquired_at: float) -> TrackerEvent | None:
        """Process one acquired frame; returns the event it produced (None: nothing to report)."""
        if self._prior is None:
            raise TrackerError("no kinematic prior yet: call update_prior() first")
        img = np.asarray(image)
        if img.ndim != 2 or img.size == 0:
            raise TrackerError(f"frame image must be a non-empty 2D array, got shape {img.shape}")
        T = check_affine(T_patient_pixel, "T_patient_pixel")
        t = float(acquired_at)
        if not np.isfinite(t):
            raise TrackerError(f"acquired_at must be a finite time stamp, got {acquired_at}")
        c = self.config
        if group == c.entry_group:
            return self._on_cross_section("entry", img, T, t)
        if group == c.tip_group:
            return self._on_cross_section("tip", img, T, t)
        if group == c.refined_group:
            if self._path == "search":
                idx = self._match_search(T, img.shape)
                if idx is None:
                    return None  # a refined frame still acquired with the plane before the search
                return self._on_search(idx, img, T, t)
            return self._on_refined(img, T, t)
        raise TrackerError(f"frame from slice group {group}: the tracker uses groups "
                           f"{c.entry_group} (entry), {c.tip_group} (tip), {c.refined_group} (refined)")

    # ------------------------------------------------------------------ internals
    def _start_cycle(self, path: UpdatePath) -> None:
        self._path = path
        self._cycle_t0: float | None = None
        if path == "full":
            self._pending = [("entry", 0), ("tip", 0), ("refined", 0)]
            self._updates_since_full = 0
        elif path == "refined_only":
            self._pending = [("refined", 0)]
        else:
            self._pending = [("search", i) for i in range(len(self._search_poses))]

    def _done(self, purpose: Purpose, idx: int = 0, t: float | None = None) -> None:
        if t is not None and self._cycle_t0 is None:
            self._cycle_t0 = t  # the first frame of this update's cycle
        if (purpose, idx) in self._pending:
            self._pending.remove((purpose, idx))

    def _retry(self, purpose: CrossSectionPurpose) -> None:
        """A full update's cross-section that gave nothing is acquired again (its order kept): without it the
        update cannot complete, and the refined slices would go on being read with no axis."""
        if self._path != "full" or (purpose, 0) in self._pending:
            return
        order = ("entry", "tip", "refined")
        at = sum(1 for p, _ in self._pending if order.index(p) < order.index(purpose))
        self._pending.insert(at, (purpose, 0))

    def _miss(self, purpose: Purpose, reason: str, t: float, partial: NeedleEstimate | None = None) -> MissEvent:
        self._misses += 1
        n = self.config.reacquire_after_misses
        if (n > 0 and self._misses % n == 0 and self._path != "search"
                and (self._estimate is not None or self._axis is not None)):
            self._reacquire()
            reason = f"{reason}; {self._misses} misses in a row: re-acquiring from the kinematic prior"
        return MissEvent(purpose, reason, t, self._misses, partial)

    def _reacquire(self) -> None:
        """Forget what the images said since the last reset and plan a full update from the prior (the tip
        reference, which ties the image tip to the FK's, is kept)."""
        self._cross.clear()
        self._axis = None
        self._estimate = None
        self._estimate_at = -np.inf
        self._end_tip_retreat()
        self._start_cycle("full")

    def _end_tip_retreat(self) -> None:
        self._tip_retreat_mm = 0.0
        self._tip_retreats = 0
        self._tip_backed_off = False

    def _tip_backoff(self, T: FloatArray, shape: tuple[int, int]) -> bool:
        """After a tip cross-section in the plane a retreat planned saw the needle: move the tip cut a further
        ``PlannerConfig.tip_backoff_mm`` back, onto the shaft, for a retry (``tip_backoff_after_retreat``; once per
        search). False, and nothing changed, if the detection is to be used as it is: no retreat in this search,
        the frame from another plane, the backoff done already, or the cut unable to move back by 1 mm."""
        c = self.config
        if (not c.tip_backoff_after_retreat or self._path != "full" or self._tip_retreats == 0
                or self._tip_backed_off):
            return False
        plans = self._plans_now_and_next(tip_retreat_mm=self._tip_retreat_mm + self.planner.config.tip_backoff_mm)
        if plans is None:
            return False
        now, nxt = plans
        if not self._in_plane(T, shape, now.tip) or nxt.tip_cut_mm > now.tip_cut_mm - 1.0:
            return False
        self._tip_retreat_mm += now.tip_cut_mm - nxt.tip_cut_mm
        self._tip_backed_off = True
        self._tip_backoffs_total += 1
        return True

    def _tip_retreat(self, T: FloatArray, shape: tuple[int, int], t: float) -> str:
        """After a tip cross-section miss: move the tip cut back toward the entry if this cycle's entry
        cross-section saw the needle and the missed frame was in the plane planned for the tip (a frame still
        acquired in an older plane says nothing about the new one). Returns a note for the miss ("" if not)."""
        c = self.config
        e = self._cross.get("entry")
        if (self._path != "full" or c.tip_retreat_step_mm <= 0 or self._tip_retreats >= c.max_tip_retreats
                or e is None or ("entry", 0) in self._pending or abs(t - e.acquired_at) > c.max_pair_age_s):
            return ""
        plans = self._plans_now_and_next(tip_retreat_mm=self._tip_retreat_mm + c.tip_retreat_step_mm)
        if plans is None:
            return ""
        now, nxt = plans
        if not self._in_plane(T, shape, now.tip) or nxt.tip_cut_mm >= now.tip_cut_mm - 1e-6:
            return ""
        self._tip_retreat_mm += now.tip_cut_mm - nxt.tip_cut_mm
        self._tip_retreats += 1
        self._tip_retreats_total += 1
        return (f"; the needle may be shallower than predicted: the tip cross-section moves back to "
                f"{nxt.tip_cut_mm:.1f} mm past the entry")

    def _plan_cross_sections(self, needle: NeedleLine, *, tip_retreat_mm: float | None = None,
                             entry_advance_mm: float | None = None) -> CrossSectionPlan:
        """The cross-sections for ``needle`` with the current tip retreat and entry advance (or those given)."""
        return self.planner.plan_cross_sections(
            needle, tip_retreat_mm=self._tip_retreat_mm if tip_retreat_mm is None else tip_retreat_mm,
            entry_advance_mm=self._entry_advance_mm if entry_advance_mm is None else entry_advance_mm)

    def _plans_now_and_next(self, **moved: float) -> tuple[CrossSectionPlan, CrossSectionPlan] | None:
        """The cross-sections planned now for the predicted needle, and with a cut moved (``tip_retreat_mm`` /
        ``entry_advance_mm``); None if either cannot be planned."""
        needle = self.predicted_needle()
        try:
            return self._plan_cross_sections(needle), self._plan_cross_sections(needle, **moved)
        except PlanningError:
            return None

    def _entry_advance(self, T: FloatArray, shape: tuple[int, int], t: float) -> str:
        """After an entry cross-section miss: move the entry cut deeper if the tip cross-section saw the needle
        between the entry's previous miss and this one (within ``max_pair_age_s``) and the missed frame was in the
        plane planned for the entry (a frame still acquired in an older plane says nothing about the new one).
        A tip seen before the entry's previous miss does not count: a needle lost to every slice (a wrong
        estimate, a blind spell) misses the entry again and again after its last good cycle. Returns a note for
        the miss ("" if not)."""
        c = self.config
        tp = self._cross.get("tip")
        before, self._entry_missed_at = self._entry_missed_at, t
        if (self._path != "full" or c.entry_advance_step_mm <= 0 or self._entry_advances >= c.max_entry_advances
                or tp is None or before is None or tp.acquired_at <= before
                or abs(t - tp.acquired_at) > c.max_pair_age_s):
            return ""
        plans = self._plans_now_and_next(entry_advance_mm=self._entry_advance_mm + c.entry_advance_step_mm)
        if plans is None:
            return ""
        now, nxt = plans
        if not self._in_plane(T, shape, now.entry) or nxt.entry_cut_mm <= now.entry_cut_mm + 1e-6:
            return ""
        self._entry_advance_mm += nxt.entry_cut_mm - now.entry_cut_mm
        self._entry_advances += 1
        self._entry_advances_total += 1
        return (f"; the tip cross-section saw the needle, so the entry cut may lie where it cannot be seen (at the "
                f"skin): the entry cross-section moves to {nxt.entry_cut_mm:.1f} mm past the entry")

    def _on_cross_section(self, purpose: CrossSectionPurpose, img: NDArray[np.generic], T: FloatArray,
                          t: float) -> TrackerEvent | None:
        self._done(purpose, t=t)
        needle = self.predicted_needle()
        dets, prob = self._segment_with_probability(img, T, needle, "axial", self.centre_refiner is not None)
        hit = gate_cross_section(dets, T, needle, self.config.roi_margin_mm)
        if hit is None:
            why = "no detection" if len(dets) == 0 else f"{len(dets)} detection(s), none within the ROI"
            if purpose == "tip":
                why += self._tip_retreat(T, (int(img.shape[0]), int(img.shape[1])), t)
            else:
                why += self._entry_advance(T, (int(img.shape[0]), int(img.shape[1])), t)
            self._retry(purpose)
            return self._miss(purpose, f"{purpose} cross-section: {why}", t)
        det, centre = hit
        area = int(np.count_nonzero(det.mask)) * _pixel_area_mm2(T)
        if purpose == "tip":
            small = self._small_tip_section(area, t)
            if small:
                self._tip_sections_refused_total += 1
                why = small + self._tip_retreat(T, (int(img.shape[0]), int(img.shape[1])), t)
                self._retry(purpose)
                return self._miss(purpose, f"{purpose} cross-section: {why}", t)
        if purpose == "tip" and self._tip_backoff(T, (int(img.shape[0]), int(img.shape[1]))):
            self._misses = 0  # the needle was seen
            self._retry("tip")  # the cross-section behind the tip, on the shaft, gives the axis
            return None
        refined = False
        if self.centre_refiner is not None and prob is not None:
            centre, refined = self._refine_centre(centre, img, prob, T, needle)
        n, _ = _plane_of(T)
        if purpose == "entry":
            self._entry_missed_at = None
        self._cross[purpose] = CrossSectionObservation(purpose, centre, n, int(np.count_nonzero(det.mask)),
                                                       float(det.score), t, self._centre_sigma_of(refined), area)
        e, tp = self._cross.get("entry"), self._cross.get("tip")
        if e is None or tp is None or abs(e.acquired_at - tp.acquired_at) > self.config.max_pair_age_s:
            return None
        try:
            ax = axis_from_cross_sections(e, tp)
        except LocalizationError as err:
            self._retry(purpose)
            return self._miss(purpose, f"axis: {err}", t)
        ang = float(np.degrees(np.arccos(np.clip(float(ax.direction_patient @ needle.direction_patient), -1, 1))))
        if ang > self.config.max_axis_disagreement_deg:
            self._retry(purpose)
            return self._miss(purpose, f"axis from the cross-sections is {ang:.1f}° from the predicted needle "
                                       f"(> {self.config.max_axis_disagreement_deg}°): refused", t)
        ax = self._fuse_with_prior(ax)
        self._axis = ax
        self._axis_baseline_mm = ax.baseline_mm
        self._misses = 0
        return AxisEvent(ax, t)

    def _small_tip_section(self, area_mm2: float, t: float) -> str:
        """Why a tip cross-section detection of ``area_mm2`` is too small to be the needle's shaft
        (``TrackerConfig.tip_section_min_area_fraction`` of the entry cross-section seen within ``max_pair_age_s``),
        or "" if it is not (or there is no such entry to compare with)."""
        c = self.config
        e = self._cross.get("entry")
        if (c.tip_section_min_area_fraction <= 0 or e is None or e.area_mm2 is None or e.area_mm2 <= 0
                or abs(t - e.acquired_at) > c.max_pair_age_s
                or area_mm2 >= c.tip_section_min_area_fraction * e.area_mm2):
            return ""
        return (f"the detection's {area_mm2:.1f} mm² is {area_mm2 / e.area_mm2:.0%} of the entry cross-section's "
                f"{e.area_mm2:.1f} mm² (< {c.tip_section_min_area_fraction:.0%}): not the needle's shaft, refused")

    def _segment(self, img: NDArray[np.generic], T: FloatArray, needle: NeedleLine, kind: str
                 ) -> Sequence[DetectionLike]:
        """The segmenter's detections of ``kind``, from the ROI's window of the slice where it takes one."""
        return self._segment_with_probability(img, T, needle, kind, False)[0]

    def _segment_with_probability(self, img: NDArray[np.generic], T: FloatArray, needle: NeedleLine, kind: str,
                                  want_probability: bool
                                  ) -> tuple[Sequence[DetectionLike], NDArray[np.floating] | None]:
        """:meth:`_segment`, and the probability map too when asked (the segmenter has it: checked at init)."""
        win = None
        if self._windowed and img.ndim == 2:
            win = roi_window(T, (int(img.shape[0]), int(img.shape[1])), needle, kind, self.config.roi_margin_mm)
        if want_probability:
            seg: Any = self.segmenter
            dets, prob = (seg.segment_with_probability(img, kind) if win is None
                          else seg.segment_with_probability(img, kind, window=win))
            return dets, prob
        if win is None:
            return self.segmenter.segment(img, kind), None
        return self.segmenter.segment(img, kind, window=win), None  # type: ignore[call-arg]  # (checked at init)

    @property
    def centre_sigma_mm(self) -> float:
        """σ of one cross-section centre the axis is weighted with (``TrackerConfig.cross_section_sigma_mm``,
        or by default the centre refiner's or the centroid's)."""
        if self.config.cross_section_sigma_mm is not None:
            return float(self.config.cross_section_sigma_mm)
        return CENTRE_SIGMA_REFINED_MM if self.centre_refiner is not None else CENTRE_SIGMA_CENTROID_MM

    def _centre_sigma_of(self, refined: bool) -> float:
        """σ of one cross-section centre: ``TrackerConfig.cross_section_sigma_mm`` if set, else the centre
        refiner's where it read the slice and the centroid's where it did not (or there is no refiner)."""
        if self.config.cross_section_sigma_mm is not None:
            return float(self.config.cross_section_sigma_mm)
        return CENTRE_SIGMA_REFINED_MM if refined else CENTRE_SIGMA_CENTROID_MM

    def _axis_sigmas_rad(self, ax: AxisEstimate) -> tuple[float, float | None]:
        """σ of a cross-section axis's direction from the image, √2·σ_centre / baseline (σ_centre the axis's own,
        from how each of its two centres was found, else :attr:`centre_sigma_mm`), and the prior's σ it is fused
        with (None: no fusion, no prior or ``prior_direction_sigma_deg`` ≤ 0), radians."""
        c = self.config
        sc = self.centre_sigma_mm if ax.centre_sigma_mm is None else float(ax.centre_sigma_mm)
        s_img = float(np.sqrt(2.0) * sc / max(ax.baseline_mm, 1e-6))
        if self._prior is None or c.prior_direction_sigma_deg <= 0:
            return s_img, None
        return s_img, float(np.radians(c.prior_direction_sigma_deg))

    def axis_sigma_deg(self, ax: AxisEstimate) -> float:
        """1-σ direction uncertainty of a cross-section axis (degrees): the image's σ, combined with the
        prior's when the axis was fused with it (:meth:`_fuse_with_prior`)."""
        s_img, s_pr = self._axis_sigmas_rad(ax)
        s = s_img if s_pr is None else 1.0 / np.sqrt(1.0 / s_img**2 + 1.0 / s_pr**2)
        return float(np.degrees(s))

    def _fuse_with_prior(self, ax: AxisEstimate) -> AxisEstimate:
        """Inverse-variance blend of the cross-section direction with the prior's (small-angle model).

        σ_image ≈ √2·σ_centre / baseline (rad); σ_prior from the config. The fused line keeps passing
        through the midpoint of the two centres, which the cross-sections do measure well.
        """
        s_img, s_pr = self._axis_sigmas_rad(ax)
        if self._prior is None or s_pr is None:
            return ax
        w_img, w_pr = 1.0 / s_img**2, 1.0 / s_pr**2
        d_pr = self._prior.direction_patient
        if float(d_pr @ ax.direction_patient) < 0:
            d_pr = -d_pr
        d = w_img * ax.direction_patient + w_pr * d_pr
        d = d / float(np.linalg.norm(d))
        mid = 0.5 * (ax.entry_centre_patient + ax.tip_centre_patient)
        half = 0.5 * ax.baseline_mm
        return AxisEstimate(mid - half * d, mid + half * d, d, ax.acquired_at, ax.centre_sigma_mm)

    def _locate(self, img: NDArray[np.generic], T: FloatArray) -> tuple[NeedleEstimate | None, str]:
        needle = self.predicted_needle()
        dets, prob = self._segment_with_probability(img, T, needle, "refined", self.tip_refiner is not None)
        det = gate_refined(dets, T, needle, self.config.roi_margin_mm, self.config.roi_min_inside_fraction)
        if det is None:
            why = "no detection" if len(dets) == 0 else f"{len(dets)} detection(s), none within the ROI"
            return None, f"refined slice: {why}"
        orient = NeedlePrior(needle.entry_patient, needle.direction_patient, needle.depth_mm,
                             self._prior.lateral_sigma_mm if self._prior else 5.0)
        fresh = [o.centre_patient for o in self._cross.values()]
        line = None
        line_sigma_deg = None
        if self._axis is not None:
            line = (self._axis.entry_centre_patient, self._axis.direction_patient)
            if self.config.axis_in_plane_fusion:
                line_sigma_deg = self.axis_sigma_deg(self._axis)
        try:
            est = locate_needle(det.mask, T, prior=orient, score=float(det.score), tip_offset=self.tip_offset,
                                b0_patient=self._b0, cross_section_points=np.array(fresh) if fresh else None,
                                through_plane_line=line,
                                through_plane_max_mm=0.5 * self.config.planner.thickness_mm,
                                through_plane_sigma_deg=line_sigma_deg,
                                prior_direction_sigma_deg=self.config.prior_direction_sigma_deg or None,
                                fit_width_tilt=self.config.fit_width_tilt)
        except LocalizationError as err:
            return None, f"refined slice: {err}"
        if self.tip_refiner is not None and prob is not None:
            est = self._refine_tip(est, img, prob, T)
        return est, ""

    def _refine_centre(self, centroid: FloatArray, img: NDArray[np.generic], prob: NDArray[np.floating],
                       T: FloatArray, needle: NeedleLine) -> tuple[FloatArray, bool]:
        """(The centre refiner's crossing in place of the mask's centroid (docs/tracking.md, "The axis from the
        cross-sections"), True); (the centroid, False), and the failure counted, if the refiner cannot read this
        slice or puts the crossing off the slice."""
        assert self.centre_refiner is not None
        try:
            c = np.asarray(self.centre_refiner.centre_patient(img, prob, T, centroid, needle.direction_patient,
                                                              self._b0), dtype=np.float64).reshape(3)
            n, _ = _plane_of(T)
            if not np.all(np.isfinite(c)) or abs(float((c - centroid) @ n)) > 1e-3:
                raise ValueError(f"crossing {c.tolist()} is not finite or not in the slice's plane")
        except (ValueError, RuntimeError) as err:
            self.centre_refiner_failures += 1
            self.centre_refiner_last_error = str(err)
            return centroid, False
        return c, True

    def _refine_tip(self, est: NeedleEstimate, img: NDArray[np.generic], prob: NDArray[np.floating],
                    T: FloatArray) -> NeedleEstimate:
        """The estimate with the tip refiner's offset along the axis in place of the table's (docs/tracking.md,
        "Localisation", step 6); unchanged, and the failure counted, if the refiner cannot read this slice."""
        assert self.tip_refiner is not None
        try:
            off = float(self.tip_refiner.offset_mm(img, prob, T, est.artifact_tip_patient, est.axis_patient,
                                                   self._b0))
            if not np.isfinite(off):
                raise ValueError(f"offset {off} is not finite")
        except (ValueError, RuntimeError) as err:
            self.tip_refiner_failures += 1
            self.tip_refiner_last_error = str(err)
            return est
        axis = np.asarray(est.axis_patient, dtype=np.float64)
        tip = np.asarray(est.tip_patient, dtype=np.float64) + (off - float(est.tip_offset_mm)) * axis
        return replace(est, tip_patient=tip, tip_offset_mm=off, tip_offset_source="refiner")

    def _limit_tip(self, est: NeedleEstimate) -> tuple[NeedleEstimate, TipVerdict]:
        """The estimate, with its tip put at the predicted depth if the mask's tip is implausibly far from it
        (see ``TrackerConfig.tip_overshoot_mm``), and the verdict :meth:`_accept` books if the estimate is used.

        The prediction is the prior's FK tip moved along the needle by how far beyond it the latest
        ``tip_reference_window`` accepted image tips lay, once ``tip_reference_count`` of them agree within
        ``tip_reference_agreement_mm`` (one or two tips after a re-orientation can both be bad); until then only
        a tip more than ``tip_overshoot_unreferenced_mm`` beyond the FK tip itself is limited, unless such tips
        keep that offset while the insertion advances (believed, and made the reference). While only the
        insertion moves, the FK tip advances by exactly the insertion commanded (the odometer), and a guide
        move carries the needle's insertion with it, so the reference holds across re-orientations; it is only
        trusted with an odometer (``NeedlePrior.inserted_mm``: the caller does not re-reference the insertion
        from image tips), else nothing is limited. A tip beyond it by more than ``tip_overshoot_mm`` is
        taken for a dark structure in line with the needle — the lesion it is entering — and limited, unless
        such tips keep their offset from the FK tip while the insertion advances (believed, and made the
        reference): a retraction or a guide move back along the needle that lost steps leaves the needle
        deeper than the reference, and its tips then move with the insertion, which a structure fixed in the
        tissue does not. A tip short of it by more than ``tip_undershoot_mm`` plus
        ``tip_undershoot_fraction`` of the insertion since is a needle seen only in part; after
        ``max_kinematic_tips`` limited estimates in a row whose own tips agree within ``tip_overshoot_mm`` (a
        persistent, consistent measurement: more likely a needle that did not advance than a fault), the image
        is believed again and the reference restarts. Pure: nothing changes until the estimate is accepted."""
        pr = self._prior
        c = self.config
        if pr is None or pr.inserted_mm is None or c.tip_overshoot_mm <= 0:
            return est, ("image", 0.0)
        a = est.axis_patient
        beyond_fk = float((est.tip_patient - self._fk_tip(pr)) @ a)
        refs = self._tip_refs
        agreeing = self._reference_positions()
        if agreeing is None:
            # No consistent reference yet (each new image tip may make one): only a tip far beyond the FK tip
            # itself is limited.
            lim = c.tip_overshoot_unreferenced_mm
            if lim <= 0 or beyond_fk <= lim:
                return est, ("image", 0.0)
            if self._advanced_with_insertion(beyond_fk, float(pr.inserted_mm)):
                return est, ("advanced", beyond_fk)
            return self._tip_moved_back(est, beyond_fk), ("limited_fk", beyond_fk)
        beyond = beyond_fk - float(np.median(agreeing))
        moved = float(pr.inserted_mm - refs[-1][1])
        short_limit = c.tip_undershoot_mm + c.tip_undershoot_fraction * abs(moved)
        if -short_limit <= beyond <= c.tip_overshoot_mm:
            return est, ("agrees", beyond)
        if beyond < 0:
            recent = [*self._rejected_tips, beyond][-c.max_kinematic_tips:]
            if len(recent) >= c.max_kinematic_tips and max(recent) - min(recent) <= c.tip_overshoot_mm:
                return est, ("believed", beyond)
            return self._tip_moved_back(est, beyond), ("limited", beyond)
        # Far beyond the prediction. Stepper skipping loses commanded motion whichever way it goes: a retraction
        # that lost steps, or a guide joint that lost them moving back along the needle (a re-orientation),
        # leaves the needle deeper than the reference says. Such tips move with the insertion; a dark structure
        # fixed in the tissue does not.
        if self._advanced_with_insertion(beyond_fk, float(pr.inserted_mm)):
            return est, ("advanced", beyond_fk)
        return self._tip_moved_back(est, beyond), ("limited_high", beyond_fk)

    def _reference_positions(self) -> NDArray[np.float64] | None:
        """The offsets from the FK tip that make the tip reference (its prediction is their median), or None
        while there is none. The accepted image tips count one vote per still position (the median of the
        tips taken there; a position is an odometer reading, within 0.1 mm), over the latest
        ``tip_reference_window`` positions; the reference is the positions within ``tip_reference_agreement_mm``
        of their median, if they are at least two and hold at least ``tip_reference_count`` tips. Repeated looks
        at a needle held still share its error (the same tissue at the tip, the same planes): counted as
        independent tips, three looks at the lesion's edge, all 2.5 mm short, once re-made the reference on their
        own, and the tips inside the lesion, limited to it, ended the insertion 2.3 mm beyond the target
        (hit-rate sphere 200051, sixteenth session)."""
        c = self.config
        groups: list[tuple[float, list[float]]] = []
        for off, ins in self._tip_refs:
            if groups and abs(ins - groups[-1][0]) <= 0.1:
                groups[-1][1].append(off)
            else:
                groups.append((ins, [off]))
        groups = groups[-c.tip_reference_window:]
        if not groups:
            return None
        med = np.array([float(np.median(g)) for _, g in groups])
        n = np.array([len(g) for _, g in groups])
        ok = np.abs(med - float(np.median(med))) <= c.tip_reference_agreement_mm
        if int(np.count_nonzero(ok)) < 2 or int(n[ok].sum()) < c.tip_reference_count:
            return None
        out: NDArray[np.float64] = med[ok]
        return out

    def _advanced_with_insertion(self, beyond_fk_mm: float, inserted_mm: float) -> bool:
        """Whether this tip, ``beyond_fk_mm`` beyond the FK tip at odometer reading ``inserted_mm``, ends a run of
        ``max_kinematic_tips`` limited tips in a row whose offsets from the FK tip agree within
        ``tip_overshoot_mm`` while the odometer advanced by at least ``tip_advance_to_believe_mm``."""
        c = self.config
        run = [*self._fk_limited_tips, (beyond_fk_mm, inserted_mm)][-c.max_kinematic_tips:]
        offs = [r[0] for r in run]
        ins = [r[1] for r in run]
        return (len(run) >= c.max_kinematic_tips and max(offs) - min(offs) <= c.tip_overshoot_mm
                and max(ins) - min(ins) >= c.tip_advance_to_believe_mm)

    def _tip_moved_back(self, est: NeedleEstimate, beyond_mm: float) -> NeedleEstimate:
        """The estimate with the image's line but its tip moved ``beyond_mm`` back along it (to the predicted
        depth): ``tip_source="kinematics"``, confidence scaled by ``kinematic_tip_confidence``."""
        a = est.axis_patient
        depth = max(float((est.tip_patient - est.entry_patient) @ a) - beyond_mm, 0.0)
        return replace(est, tip_patient=est.entry_patient + depth * a, tip_source="kinematics",
                       confidence=float(est.confidence * self.config.kinematic_tip_confidence))

    @staticmethod
    def _fk_tip(pr: NeedlePrior) -> FloatArray:
        out: FloatArray = pr.entry_patient + pr.depth_mm * pr.direction_patient
        return out

    def _book_tip(self, est: NeedleEstimate, verdict: TipVerdict) -> None:
        """Update the odometer reference with an accepted estimate's tip verdict (see :meth:`_limit_tip`)."""
        kind, beyond = verdict
        pr = self._prior
        if kind == "limited":
            self._rejected_tips.append(beyond)
            self._fk_limited_tips = []
            return
        if kind in ("limited_fk", "limited_high"):
            if kind == "limited_high":
                self._rejected_tips = []
            if pr is not None and pr.inserted_mm is not None:
                self._fk_limited_tips.append((beyond, float(pr.inserted_mm)))
                del self._fk_limited_tips[:-max(1, self.config.max_kinematic_tips)]
            return
        self._rejected_tips = []
        if kind == "believed":
            self._tip_refs = []  # the reference was wrong (the needle did not advance): start a new one
        if kind == "advanced":
            # The tips limited on the way agree with this one and moved with the insertion: they are the reference.
            keep = max(0, self.config.max_kinematic_tips - 1)
            self._tip_refs = self._fk_limited_tips[len(self._fk_limited_tips) - keep:] if keep else []
        self._fk_limited_tips = []
        if pr is not None and pr.inserted_mm is not None:
            off = float((est.tip_patient - self._fk_tip(pr)) @ est.axis_patient)
            self._tip_refs.append((off, float(pr.inserted_mm)))
            del self._tip_refs[:-max(1, 8 * self.config.tip_reference_window)]  # positions, several looks each

    def _is_whole(self, est: NeedleEstimate) -> tuple[bool, str]:
        c = self.config
        tip_obs = self._cross.get("tip")
        if tip_obs is not None:
            beyond = float((tip_obs.centre_patient - est.tip_patient) @ est.axis_patient)
            if beyond > c.tip_section_slack_mm:
                return False, (f"the tip cross-section saw the needle {beyond:.1f} mm beyond the refined "
                               "slice's tip")
        expected = self.predicted_needle().depth_mm
        if expected < c.min_whole_check_mm or est.length_mm >= c.whole_fraction * expected:
            return True, ""
        return False, (f"needle seen over {est.length_mm:.1f} mm of the {expected:.1f} mm predicted "
                       f"(< {c.whole_fraction:.0%})")

    def _fresh_for_full(self, T: FloatArray, shape: tuple[int, int], t: float) -> bool:
        """Whether a refined frame can complete the current full update: acquired after both of this cycle's
        cross-sections, in a plane that holds the needle line they gave to ``fresh_plane_tol_mm`` — the plane
        planned from that line, or one planned before them (the round-robin scanner starts the refined slice
        before the tip cross-section is read). A frame acquired before the cross-sections, or in a plane the
        fresh line leaves, does not (it gives an interim estimate)."""
        if ("entry", 0) in self._pending or ("tip", 0) in self._pending:
            return False
        e, tp = self._cross.get("entry"), self._cross.get("tip")
        if e is None or tp is None or t <= max(e.acquired_at, tp.acquired_at):
            return False
        needle = self.predicted_needle()
        off = plane_contains_line(_pose_from_T(T, shape), needle.entry_patient, needle.direction_patient,
                                  needle.depth_mm)
        return off <= self.config.fresh_plane_tol_mm

    def _read_refined(self, img: NDArray[np.generic], T: FloatArray,
                      t: float) -> tuple[NeedleEstimate, TipVerdict, str] | MissEvent:
        """A refined frame's estimate with its tip checked against the reference, its verdict, and why it is not
        the whole needle ("" if it is); or a miss (no needle in the ROI, too low a confidence)."""
        est, why = self._locate(img, T)
        if est is None:
            return self._miss("refined", why, t)
        if est.confidence < self.config.min_confidence:
            return self._miss("refined", f"confidence {est.confidence:.2f} < {self.config.min_confidence}", t,
                              partial=est)
        est, verdict = self._limit_tip(est)
        whole, why = self._is_whole(est)
        return est, verdict, "" if whole else why

    def _on_interim(self, img: NDArray[np.generic], T: FloatArray, t: float) -> TrackerEvent:
        """A refined frame that arrived during a full update before it could complete it: a refined-only
        estimate from the axis known so far, reported for control but changing nothing here (the full update
        goes on; its tip reference and movement baseline stay those of accepted full or refined updates)."""
        read = self._read_refined(img, T, t)
        if isinstance(read, MissEvent):
            return read
        est, _, not_whole = read
        if not_whole:
            return self._miss("refined", f"{not_whole} (frame from before the full update's cross-sections)", t,
                              partial=est)
        prev = self._estimate
        mv = analyse_movement(prev, est, self.config.movement) if prev is not None else None
        return EstimateEvent(est, mv, "refined_only", "full", _pose_from_T(T, img.shape[:2]), t, cycle_s=0.0,
                             interim=True, plane_from_prior=self._axis is None)

    def _on_refined(self, img: NDArray[np.generic], T: FloatArray, t: float) -> TrackerEvent:
        path = self._path
        if path == "full" and not self._fresh_for_full(T, img.shape[:2], t):
            return self._on_interim(img, T, t)
        self._done("refined", t=t)
        read = self._read_refined(img, T, t)
        if isinstance(read, MissEvent):
            self._start_cycle("full")
            return read
        est, verdict, why = read
        if why:
            plane = _pose_from_T(T, img.shape[:2])
            try:
                self._search_poses = self.planner.search_planes(self.predicted_needle(), plane)
            except PlanningError:
                self._search_poses = []
            self._search_results = [(est, plane, verdict)]
            if self._search_poses:
                self._start_cycle("search")
                return self._miss("refined", f"{why}: searching {len(self._search_poses)} neighbouring planes",
                                  t, partial=est)
            self._start_cycle("full")
            return self._miss("refined", why, t, partial=est)
        return self._accept(est, _pose_from_T(T, img.shape[:2]), path, t, verdict)

    def _in_plane(self, T: FloatArray, shape: tuple[int, ...], pose: SlicePose) -> bool:
        """Whether a frame (``T``, image ``shape``) was acquired in ``pose``'s plane, to ``plane_match_deg`` /
        ``plane_match_mm``: a frame's own geometry says which planned plane it is."""
        n, _ = _plane_of(T)
        centre = _pose_from_T(T, (int(shape[0]), int(shape[1]))).position
        return (abs(float(n @ pose.normal)) >= np.cos(np.radians(self.config.plane_match_deg))
                and abs(float((centre - pose.position) @ pose.normal)) <= self.config.plane_match_mm)

    def _match_search(self, T: FloatArray, shape: tuple[int, ...]) -> int | None:
        for i, pose in enumerate(self._search_poses):
            if ("search", i) in self._pending and self._in_plane(T, shape, pose):
                return i
        return None

    def _on_search(self, idx: int, img: NDArray[np.generic], T: FloatArray, t: float) -> TrackerEvent | None:
        self._done("search", idx, t=t)
        est, _ = self._locate(img, T)
        if est is not None:
            limited, verdict = self._limit_tip(est)
            self._search_results.append((limited, _pose_from_T(T, img.shape[:2]), verdict))
        if self._pending:
            return None
        best, plane, verdict = max(self._search_results,
                                   key=lambda r: (round(r[0].length_mm, 1), r[0].confidence))
        n_planes = len(self._search_poses) + 1
        self._search_poses = []
        self._search_results = []
        whole, why = self._is_whole(best)
        if whole and best.confidence < self.config.min_confidence:
            whole, why = False, f"confidence {best.confidence:.2f} < {self.config.min_confidence}"
        if not whole:
            self._start_cycle("full")
            return self._miss("search", f"not seen whole in {n_planes} planes: {why}", t, partial=best)
        # The best neighbour tells us the needle left the plane: re-estimate the orientation next.
        return self._accept(best, plane, "search", t, verdict, force_full=True)

    def _accept(self, est: NeedleEstimate, plane: SlicePose, path: UpdatePath, t: float, verdict: TipVerdict,
                force_full: bool = False) -> EstimateEvent:
        self._book_tip(est, verdict)
        self._end_tip_retreat()  # the estimate measures the depth: the next cuts are planned from it
        prev = self._estimate
        mv = analyse_movement(prev, est, self.config.movement) if prev is not None else None
        self._estimate = est
        self._estimate_at = t
        self._estimate_prior_depth = self._prior.depth_mm if self._prior is not None else 0.0
        self._misses = 0
        cycle_s = t - self._cycle_t0 if self._cycle_t0 is not None else 0.0
        self._updates_since_full += 1
        c = self.config
        s_e, s_t = self.planner.cut_depths(self.predicted_needle().depth_mm, entry_advance_mm=self._entry_advance_mm)
        better_axis = (s_t - s_e) >= c.reestimate_baseline_gain * max(self._axis_baseline_mm, 1e-6)
        need_full = (force_full or self._axis is None or better_axis or (mv is not None and mv.moved_laterally)
                     or (c.full_every > 0 and self._updates_since_full >= c.full_every))
        nxt: UpdatePath = "full" if need_full else "refined_only"
        self._start_cycle(nxt)
        return EstimateEvent(est, mv, path, nxt, plane, t, cycle_s=cycle_s)
