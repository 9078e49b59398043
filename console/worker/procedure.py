"""``BiopsyProcedure``: the behaviour behind the worker's requests — Algorithms 1 and 2 of the paper.

It owns the real links (the Access-i client and its image stream, the OpenIGTLink robot client), the robot's
kinematic model, the segmenter and the three-slice tracker, and is driven only by
:class:`console.worker.ProcedureWorker` (one thread). It speaks to any scanner and robot controller that
follow the contracts; nothing here uses a simulator-only service.

Safety rules carried out here (DESIGN.md):

* no robot motion from a stale, low-confidence or out-of-ROI estimate (the correction planner holds), and
  no estimate from a frame acquired while the robot was moving;
* every motion is bounded (the correction policy's per-update bounds; the controller refuses out-of-limit
  set-points);
* any fault (scanner or robot link lost, frames stop arriving, the needle lost for too long) stops the robot
  and ends in ABORTED with the reason; EMERGENCY goes straight to the robot from any thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from robot_link import (
    CorrectionPlan,
    CorrectionPolicy,
    JointState,
    NeedleObservation,
    RobotClient,
    RobotError,
    RobotRefused,
    SerialNeedleRobot,
    load_robot_config,
    plan_correction,
    register_robot,
)
from robot_link.model_config import DEFAULT_ROBOT_CONFIG, RobotModelConfig
from tracker_core.geometry import FloatArray, SlicePose, invert_transform, transform_points, transform_vectors
from tracker_core.localization import FIT_WIDTH_TILT, NeedlePrior
from tracker_core.scanner import AccessIClient, ImageStream, ScannerError, ScannerFrame, ScannerTimeout, load_licence
from tracker_core.tracking import (
    CENTRE_SIGMA_CENTROID_MM,
    AxisEvent,
    EstimateEvent,
    MissEvent,
    ThreeSliceTracker,
    TrackerConfig,
)
from tracker_core.volume import Volume

from . import events as ev
from . import requests as rq
from .skin import skin_entry, tissue_threshold
from .states import State
from .worker import RequestError, WorkerContext

log = logging.getLogger(__name__)


@dataclass
class ProcedureConfig:
    """Everything the procedure needs to reach its peers and how it behaves (mm, s)."""

    scanner_url: str = "https://127.0.0.1:7787"
    scanner_ws_url: str | None = None
    scanner_ca_file: Path | None = None
    scanner_ca_pem: bytes | None = None
    scanner_insecure: bool = False
    licence_file: Path | None = None
    """The site's Access-i licence block (JSON). Required."""
    robot_host: str = "127.0.0.1"
    robot_port: int = 18944
    robot_config: Path = DEFAULT_ROBOT_CONFIG
    """The robot's kinematic model (the same TOML the lab gives its controller)."""
    segmenter: str | None = None
    """Segmenter weights (None: the shipped model; ``"classical"``: the baseline)."""
    tip_refiner: str | None = None
    """The learned tip refiner's weights (docs/tracking.md, "Localisation", step 6). None: the shipped one, used
    only with the segmenter it was trained for (the shipped one), else the offset table alone; ``"none"``: the
    table alone; a path: that file, which must have been trained for the segmenter in use."""
    centre_refiner: str | None = None
    """The learned cross-section centre refiner's weights (docs/tracking.md, "The axis from the cross-sections");
    as ``tip_refiner``, with the masks' centroids where it is not used."""
    closed_loop: bool = True
    """False: insert along the plan with kinematics only (the paper's first experiment)."""
    insert_step_mm: float = 5.0
    """Largest insertion between two tracking updates."""
    target_tolerance_mm: float = 2.0
    """The predicted lateral miss of the target may be this large and the insertion continues."""
    depth_tolerance_mm: float = 0.75
    """The tip counts as on target when the remaining depth along the needle is within this (and the lateral
    miss within ``target_tolerance_mm``); a last shorter step brings it there, so the needle does not stop
    up to ``target_tolerance_mm`` short of a small lesion."""
    registration_max_rms_mm: float = 1.0
    max_updates: int = 120
    """Tracking updates before giving up (ABORTED)."""
    frame_timeout_s: float = 3.0
    """No frame for this long while tracking: the scanner link is treated as lost."""
    request_poll_s: float = 0.05
    """While waiting for a frame, how often to look for a waiting operator request (pause, stop)."""
    max_consecutive_misses: int = 15
    max_consecutive_holds: int = 12
    max_retractions: int = 4
    motion_timeout_s: float = 90.0
    supply_min_kPa: float | None = None
    """The lowest pneumatic supply (``JOINT_STATE.supply_kPa``) the steppers are moved at; None: the robot model's
    ``stepper.supply_min_kPa``, or 90 % of its ``stepper.supply_nominal_kPa`` where the file gives none. Below it a
    motion is refused before it starts, one under way is STOPped and the procedure ends (its step counts are
    doubtful), and tracking ends safely."""
    acquisition_s: float = 0.289
    """Duration of one 2D acquisition; a frame whose acquisition began before the last motion ended is not used."""
    scanner_clock_offset_s: float = 0.0
    """Scanner clock minus this machine's clock (s), for the motion check above."""
    cross_section_mode: str = "perpendicular"
    act_on_estimates: bool = True
    """False: track and publish estimates but never move the robot (accuracy measurements, observation)."""
    correction: CorrectionPolicy = field(default_factory=CorrectionPolicy)
    tracker: TrackerConfig | None = None
    fk_direction_sigma_deg: float = 3.0
    """Trust in the FK needle direction when the tracker fuses it with the image axis (0: no fusion). Fusion
    steadies the axis of a short needle but biases it toward the FK that skipped steps made wrong."""
    axis_in_plane_fusion: bool = True
    """``TrackerConfig.axis_in_plane_fusion`` (the refined mask's in-plane direction blended with the
    cross-section axis) when ``tracker`` is not given: on by default, see its documentation."""
    fit_width_tilt: float = FIT_WIDTH_TILT
    """``TrackerConfig.fit_width_tilt`` when ``tracker`` is not given (the refined mask's width / length in its
    direction's σ)."""
    axis_sigma_deg: float = 1.5
    """1-σ error of one needle-axis estimate of a deep needle (docs/benchmarks.md, tracking core)."""
    centre_sigma_mm: float | None = None
    """1-σ error of one cross-section centre; with ``axis_baseline_inset_mm`` it sets the axis error of a
    shallow needle, and so how far the predicted miss can be trusted and how the window's lines are weighted
    (:func:`line_weights`). Also the tracker's ``TrackerConfig.cross_section_sigma_mm`` (how much the
    cross-section axis counts against the FK's) when ``tracker`` is not given. None (the default): the tracker's
    choice, 0.3 mm with the centre refiner and 0.7 mm with the masks' centroids
    (``ThreeSliceTracker.centre_sigma_mm``). The centre refiner's median error is 0.19 mm (mean 0.29) on
    held-out cross-sections; 0.3 in place of 0.7 took the axis of a needle 35–60 mm deep from 0.9–2.5° to
    0.3–0.9° (``bench axis-insertion``); with the weighted window the closed-loop sphere hit rate was 96 / 100
    (94 before; docs/benchmarks.md, "hit-rate", fifteenth session)."""
    axis_baseline_inset_mm: float = 11.0
    min_visible_mm: float = 8.0
    """After a retraction, the needle is re-inserted to at least this depth past the skin so that it stays
    visible (the paper's initial insertion is 10 mm)."""
    smoothing_window: int = 6
    """Estimates since the guide last moved that are averaged into the observation the correction acts on
    (the needle line does not change while only the insertion joint moves)."""
    max_reorients_in_place: int = 5
    """A re-orientation the steppers did imperfectly is corrected by re-orienting again before inserting (no
    second retraction); this many in a row at the same depth, then ABORTED."""
    min_estimates_to_reref: int = 3
    """Joint counts are re-referenced only from an observation averaged over at least this many estimates:
    one estimate's axis error (1–3° on a shallow needle) is several steps of yaw or pitch."""
    min_estimates_to_reach: int = 3
    """The last step and the "reached" decision rest on at least this many estimates of the needle held still
    since its last motion, agreeing within ``reach_agreement_mm`` of their median: older estimates advanced
    by the odometer steer the approach, but those taken before the last step say nothing new about it. (A tip
    the tracker put at its odometer prediction because the mask ran on into the lesion counts: near the
    lesion that prediction is the better depth; see TrackerConfig.tip_overshoot_mm.)"""
    reach_agreement_mm: float = 1.0
    bracket_final_approach: bool = True
    """Once the confirmed tips of still positions since the guide last moved have put the needle more than
    ``depth_tolerance_mm`` both short of and beyond the target, the depth still to go is taken from all of them
    through the odometer (the mean of the target depths they imply, ``bracketed_to_go``), not from the current
    position's alone. Inside a small lesion the tip estimate's error along the needle depends on where the tip
    is: in sphere seed 100012 (sixteenth session) it was 1.5–1.9 mm short at one position and 0.5 mm deep at one
    1.5–2 mm further, so each position's own confirmed tip sent the needle to the other until the pull-backs
    were spent, with the real tip inside the lesion throughout."""
    insertion_reserve_mm: float = 5.0
    """Travel of the insertion joint a plan must leave unused, so that the correction loop can insert further
    than planned: about what the hit-rate runs needed beyond the plan (skipped insertion steps, 2 % of 100 mm,
    and the guide's slide along the needle lost by whole tooth pitches, up to 3 mm). A target that needs more is
    refused at planning with that reason (it was refused mid-procedure by the controller, or cut at the travel)."""
    min_guide_skin_gap_mm: float = 1.5
    """A plan whose guide tip would sit closer than this to the skin (found in the pre-op volume, to about a
    1.5 mm voxel) along the needle line is refused: the guide must not press into the breast."""
    final_approach_margin_mm: float = 2.0
    """Within ``insert_step_mm`` plus this of the target, every step waits for the confirmed tip above."""
    max_final_looks: int = 15
    """Estimates at one still position without a confirmed tip before the procedure ends safely."""
    reref_insertion_at_travel_end: bool = True
    """At the end of the insertion's travel by the controller's counts, a confirmed tip still beyond the reach rule
    below: re-reference the insertion joint by the steps the image shows it lost since the guide last moved (the
    odometer's advance less the tips' advance; with ``insertion_reref_across_guide_moves`` at its earlier poses
    too), then step on. The insertion stepper's losses are otherwise never
    re-referenced (the joint fit sees the needle's line; the final approach steers by the image tips), and the
    counts end the travel early by as much: sphere 500015 (eighteenth session) lost 8 insertion steps and ended 2.2
    mm short as out of travel, the real tip in the lesion. Bounded by ``insertion_reref_max_fraction`` and by
    ``insertion_reref_max_steps`` over the whole procedure; counts re-referenced too far only drive the rack into its
    end stop."""
    insertion_reref_min_mm: float = 1.0
    """Smallest shortfall that re-references the insertion at the travel end: the image's estimate of it carries
    the tip estimates' error along the needle at two positions (0.5 and 1.0 mm seen with no step lost, in two runs of
    the headless test that loses them all before the first image; the second on a loaded machine)."""
    insertion_reref_max_fraction: float = 0.1
    """Largest insertion re-reference at the travel end, as a fraction of the steps commanded over the positions
    it is estimated on (skipping loses a few per cent of them)."""
    insertion_reref_max_steps: int = 16
    """Most steps the insertion is re-referenced by at the travel end over the whole procedure: a tip estimate biased
    short at a rack already at its end stop would otherwise re-reference it again after every step that could not
    move it. 16 steps (4 mm, 4 % of the travel): sphere 900050 (twentieth session) had lost 16 insertion steps in
    all, twice the 8 of ``correction.max_correction_steps`` (the bound until then), and ended 3.8 mm short as out of
    travel; with this bound and ``insertion_reref_across_guide_moves`` it was a hit."""
    insertion_reref_across_guide_moves: bool = True
    """The insertion re-reference also counts what the needle lost at the guide's earlier poses: each pose's
    odometer advance less its image tips' advance, from its first imaged position to its last before the guide
    moved (the retraction and the guide's move between them are not imaged, so not counted), each pose's share only
    where positive. Off: only since the guide last moved. Sphere 600046 (nineteenth session) lost 4 insertion steps
    before its last re-orientation and 1 after it, and ended 1.4 mm short as out of travel with the real tip in the
    lesion: the 1 alone is under ``insertion_reref_min_mm``."""
    reach_at_travel_end: bool = True
    """At the end of the insertion's travel (by the controller's counts) the needle can go no deeper: a confirmed
    tip short of the target counts as reached when it lies within ``target_tolerance_mm`` of the target in 3D
    (its depth to go and lateral miss together), instead of ending the procedure as out of travel. The depth
    tolerance decides only while the needle can still be inserted. Off: the procedure ends safely there, saying by
    how much the target lies beyond the travel."""
    max_pullbacks: int = 3
    """A needle confirmed beyond the target by more than ``depth_tolerance_mm`` is pulled back along its line
    by the overshoot (no re-orientation); this many times, then ABORTED."""
    max_prior_plane_holds: int = 4
    """Estimates seen in a plane planned from the kinematics alone (``EstimateEvent.plane_from_prior``: after a
    guide move, before the cross-sections gave an axis) the needle is held still for, waiting for that axis;
    after this many in a row (the cross-sections do not see a needle only just in tissue) each further one gets an
    insertion step, so that the needle shows in the cross-sections, but never a re-orientation, a re-reference or
    the "reached" decision; the count restarts after the next guide move."""
    max_interim_holds: int = 3
    """Other interim estimates (``EstimateEvent.interim``: a full update, which re-estimates the orientation, is
    under way and its refined slice came before its cross-sections) the needle is held still for, in a row.
    Acting on them moves the needle while the cross-sections are acquired, which discards them: with an insertion
    step after every update the full update seldom completed, so the axis of a shallow needle (several degrees
    out of the refined plane) was kept to the end of the insertion. A round-robin scanner brings the
    cross-sections in the next two slices; after this many the loop acts on the interim estimates as before."""
    retraction_waits_for_axis: bool = True
    """A retraction decided on a refined-only estimate, when the tracker's next update is a full one (it
    re-estimates the axis: on a longer baseline than the axis in use, the needle moved across, or its periodic
    one), waits for that update: the needle is held still once and the next estimate, on the new axis, decides.
    A retraction cannot be taken back, and the axis in use may have been measured 15 mm shallower, where it is
    weakest (sphere 1100047, twenty-first session: the axis from 29 mm in tissue, 2.3° off, predicted a 3.3 mm miss
    at 43 mm and retracted a line that missed by 1.1 mm, the fourth retraction, so ABORTED)."""
    holds_before_advance: int = 4
    advance_to_be_seen_max_mm: float = 25.0
    """After every ``holds_before_advance`` holds in a row (0: never) a needle less than this deep in tissue (FK)
    and far from the target is inserted one step along its line: only just in tissue, it gives short,
    low-confidence masks and the cross-sections miss it, and holding it still changes nothing (hit-rate box
    seeds 28 and 47 ended after 12 holds at the initial 10 mm). The 12-hold limit still counts across it."""
    misses_before_advance: int = 6
    """After every this many slices in a row without the needle (0: never) the same step as after holds, on the same
    conditions (shallow, far from the target), and ``max_consecutive_misses`` still counts across it. At the initial
    10 mm the two cross-sections are 5 mm apart, and a centre that takes something else (skin, a fat lobule) gives
    an axis far from the prediction, refused, on every update: hit-rate sphere 200026 (sixteenth session) ended
    after 15 such misses on a needle never moved from 10 mm."""
    min_retract_depth_mm: float = 38.0
    """0: retract wherever the paper's rule says. A retraction decided on a needle less deep than this in tissue (by the
    FK) and more than one insertion step plus twice ``final_approach_margin_mm`` short of the target is deferred: the
    needle is inserted one step along its line instead, and the decision is taken again on the deeper needle. The axis
    of a shallow needle is poor (its two cross-sections close together, and after a guide move that lost yaw or pitch
    steps the cross-section axis still leans on the FK): traced sphere misses re-oriented at 28–33 mm on axes 1–5° off,
    the joint fit split the miss wrongly between translation and yaw or pitch, and each re-orientation took off only
    ~40 % of the lateral miss (seed 100009: 11.8, 7.1, 5.2, 2.5 mm), until four retractions had been spent. Deeper, the
    axis is 0.3–0.9° good (``bench axis-insertion``), and the retraction that follows re-orients on that better axis.
    The deferred step re-references the joint counts as any "continue" does (``min_estimates_to_reref``). 38 mm: the
    axis-insertion runs' axes were under 1° from 35 mm on, and the traced hit-rate lesions lay 70–85 mm deep. Measured
    (docs/benchmarks.md, hit-rate): sixteenth session, sphere 245 / 250 over five runs against 144 / 150 without it, but
    two false successes in those 250 (none in the 150 without), so it was left off; the one traced came from the tip
    reference (three looks at one still needle re-made it), which now counts one vote per still position
    (``TrackerConfig.tip_reference_count``); seventeenth session, with that, on by default."""
    redo_lossy_reorientation: bool = True
    """Right after a re-orientation (no insertion since), when the joint fit finds that it lost steps of a guide
    joint and the corrected line misses the target by more than ``target_tolerance_mm``, re-orient again in place
    (from the corrected counts, no retraction; ``max_reorients_in_place`` bounds it) instead of inserting along a
    line that only the tolerance widened by the axis uncertainty over the depth to go accepts; at most once per
    retraction. Sphere 500008 (eighteenth session): each re-orientation lost 2 yaw steps, the fit found them, the
    line (1.3–1.6 mm off, 1.5 mm tolerance) passed within the widened tolerance 10 mm short, and near the target it
    did not: four retractions were spent, the real tip in the lesion throughout."""
    min_estimates_to_retract: int = 3
    """A retraction (and re-orientation) is decided only on an observation averaged over at least this many
    estimates of the needle since the guide last moved; with fewer, the needle is held where it is and imaged
    again (one noisy estimate right after a re-orientation must not trigger the next retraction)."""


def line_weights(entries: FloatArray, tips: FloatArray, *, centre_sigma_mm: float, inset_mm: float,
                 floor_deg: float) -> FloatArray:
    """Normalised inverse-variance weights of needle-line estimates ``(entry, tip)`` (n × 3 each, patient mm)
    of one needle line: an estimate's axis is seen over a baseline of about its length in tissue less the cut
    insets, σ ≈ max(floor, atan(√2·σ_centre / baseline)) with the baseline at least 3 mm, so an estimate of the
    needle when it was deeper counts more (a needle inserted from 15 to 40 mm along an unchanged line: its first
    estimates' axes were several degrees off, the latest a fraction of one)."""
    lengths = np.linalg.norm(np.asarray(tips, dtype=np.float64) - np.asarray(entries, dtype=np.float64), axis=1)
    w = 1.0 / axis_sigma_rad(lengths, centre_sigma_mm=centre_sigma_mm, inset_mm=inset_mm, floor_deg=floor_deg) ** 2
    return np.asarray(w / float(w.sum()), dtype=np.float64)


def axis_sigma_rad(length_mm: float | FloatArray, *, centre_sigma_mm: float, inset_mm: float,
                   floor_deg: float) -> FloatArray:
    """1-σ axis error (rad) of a needle seen ``length_mm`` long in tissue: max(floor, atan(√2·σ_centre /
    baseline)), the baseline the length less the cut insets, at least 3 mm."""
    baseline = np.maximum(np.asarray(length_mm, dtype=np.float64) - inset_mm, 3.0)
    return np.asarray(np.maximum(np.radians(floor_deg), np.arctan(np.sqrt(2.0) * centre_sigma_mm / baseline)))


def bracketed_to_go(positions: list[tuple[float, float]], at_mm: float, tolerance_mm: float) -> float | None:
    """Depth still to go (mm) at odometer reading ``at_mm`` from the confirmed tips of several still positions,
    ``positions`` as (odometer reading (mm), confirmed depth to go there (mm)): the mean of the target depths
    they imply (reading + to go) less ``at_mm``; None unless they bracket the target (one more than
    ``tolerance_mm`` short of it and one more than that beyond). The odometer over the final approach's short
    moves is good to a few tenths of a millimetre; each position's tip error is its own."""
    if not (any(g > tolerance_mm for _, g in positions) and any(g < -tolerance_mm for _, g in positions)):
        return None
    return float(np.mean([r + g for r, g in positions])) - float(at_mm)


@dataclass
class _Links:
    scanner: AccessIClient
    stream: ImageStream
    robot: RobotClient
    rt_template: str
    volume_template: str
    scanner_info: dict[str, Any]


class SupplyPressureLow(RobotError):  # noqa: N818 (a robot fault, like RobotRefused)
    """The robot's pneumatic supply is below ``ProcedureConfig.supply_min_kPa``: its steppers lose steps.

    ``during_motion``: the drop was seen while (or as) the robot moved, so its step counts since are doubtful."""

    def __init__(self, supply_kPa: float, min_kPa: float, *, during_motion: bool) -> None:
        self.supply_kPa, self.min_kPa, self.during_motion = supply_kPa, min_kPa, during_motion
        what = "during a motion (STOPPED; its step counts are doubtful)" if during_motion else "no motion started"
        super().__init__(f"robot supply pressure {supply_kPa:.0f} kPa is below the {min_kPa:.0f} kPa minimum, {what}")


class BiopsyProcedure:
    """The procedure behind the worker (see the module docstring)."""

    def __init__(self, config: ProcedureConfig, *, segmenter: Any = None, tip_refiner: Any = None,
                 centre_refiner: Any = None) -> None:
        self.config = config
        self.model_config: RobotModelConfig = load_robot_config(config.robot_config)
        self.robot_model = SerialNeedleRobot(self.model_config)
        self._segmenter = segmenter
        self._refiners: dict[str, Any] = {"tip": tip_refiner, "centre": centre_refiner}
        #: Why a refiner ("tip", "centre") is not used (absent when it is, or before tracking starts).
        self.refiner_notes: dict[str, str] = {}
        self.links: _Links | None = None
        self.volume: Volume | None = None
        self._tissue_thr: float | None = None
        self.T_patient_robot: FloatArray | None = None
        self.target_patient: FloatArray | None = None
        self.entry_patient: FloatArray | None = None
        self.plan_steps: list[int] | None = None
        self.tracker: ThreeSliceTracker | None = None
        self._assigned: dict[int, list[tuple[SlicePose, int]]] = {}
        self._window: list[tuple[FloatArray, FloatArray, FloatArray, float, float]] = []
        #: Tips (patient mm) of the needle since it last moved: what the final approach acts on.
        self._still_tips: list[FloatArray] = []
        #: Image tips (``tip_source == "image"``) since the guide last moved, as (odometer reading (mm), tip): how far
        #: the needle really advanced against how far it was commanded to (``_insertion_shortfall``).
        self._depth_marks: list[tuple[float, FloatArray]] = []
        #: The guide's earlier poses since the last insertion re-reference, as (mm the needle advanced less than
        #: commanded, mm commanded) from each pose's first imaged position to its last (``_close_depth_pose``).
        self._closed_depth_poses: list[tuple[float, float]] = []
        #: Confirmed tips of the still positions of the final approach since the guide last moved, as (odometer
        #: reading (mm), depth to go (mm)): ``ProcedureConfig.bracket_final_approach``.
        self._final_positions: list[tuple[float, float]] = []
        self._final_looks = 0
        self.n_pullbacks = 0
        #: Re-orientations done again in place because the one before lost steps (redo_lossy_reorientation).
        self.n_reorients_redone = 0
        self._redone_since_retraction = False
        #: Insertion re-references at the end of the travel (reref_insertion_at_travel_end).
        self.n_insertion_rerefs = 0
        #: Retractions held for the axis's re-estimate (retraction_waits_for_axis), and those of them whose next
        #: decision other than a hold, on the re-estimated axis, was not a retraction.
        self.n_retraction_waits = 0
        self.n_retraction_waits_overturned = 0
        self._wait_outcome_pending = False
        self._insertion_reref_steps = 0
        #: Sum of the insertions this console commanded (mm): advances each windowed tip to "now".
        self._inserted_mm = 0.0
        self._reoriented_at_mm: float | None = None
        self._reorients_in_place = 0
        self._motion_end = 0.0
        self._robot_lock = threading.Lock()
        # Counters for reports.
        self.n_updates = 0
        #: Estimates whose tip the tracker put at the odometer's depth (``tip_source == "kinematics"``).
        self.n_kinematic_tips = 0
        self.n_frames_skipped = 0
        self.n_corrections = 0
        self.n_retractions = 0
        self._misses = 0
        self._holds = 0
        self._prior_plane_holds = 0
        self._interim_holds = 0
        #: The latest estimate was refined-only and the tracker's next update re-estimates the axis; and whether a
        #: retraction already waited for that update.
        self._axis_update_next = False
        self._retraction_waited = False
        self._last_estimate_at: float | None = None
        self._tracking_started_at: float | None = None
        self._frame_wait_since: float | None = None
        self._frame_wait_accepted = 0
        """The stream's accepted-frame count when the current wait for a frame began."""
        self.started_at = time.time()
        self.last_estimate: ev.NeedleEstimate | None = None
        self.outcome: str | None = None

    # ------------------------------------------------------------------ worker protocol
    def handle(self, request: rq.Request, ctx: WorkerContext) -> None:
        handler = getattr(self, "_on_" + request.kind, None)
        if handler is None:
            raise RequestError(f"{request.kind} is not handled by the biopsy procedure")
        try:
            handler(request, ctx)
        except SupplyPressureLow as exc:
            if exc.during_motion or ctx.state is State.TRACKING:
                self._end_safely(ctx, "robot", str(exc))
            else:
                self._fault(ctx, "robot", f"{request.kind}: {exc}", fatal=False)
            raise RequestError(f"robot: {exc}") from exc
        except ScannerError as exc:
            self._fault(ctx, "scanner", f"{request.kind}: {exc}", fatal=ctx.state is State.TRACKING)
            raise RequestError(f"scanner: {exc}") from exc
        except RobotError as exc:
            self._fault(ctx, "robot", f"{request.kind}: {exc}", fatal=ctx.state is State.TRACKING)
            raise RequestError(f"robot: {exc}") from exc

    def step(self, ctx: WorkerContext) -> bool:
        if ctx.state is not State.TRACKING or self.links is None or self.tracker is None:
            return False
        try:
            return self._tracking_step(ctx)
        except SupplyPressureLow as exc:
            self._end_safely(ctx, "robot", str(exc))
        except ScannerError as exc:
            self._end_safely(ctx, "scanner", f"scanner link lost while tracking: {exc}")
        except RobotRefused as exc:
            self._end_safely(ctx, "robot", f"robot refused a command while tracking: {exc}")
        except RobotError as exc:
            self._end_safely(ctx, "robot", f"robot link lost while tracking: {exc}")
        return True

    def emergency(self, reason: str) -> None:
        links = self.links
        if links is not None:
            links.robot.emergency()

    def close(self) -> None:
        links, self.links = self.links, None
        if links is None:
            return
        try:
            if links.robot.link_ok:
                links.robot.set_state("STOP")
        except RobotError as exc:
            log.warning("robot STOP on close failed: %s", exc)
        for fn in (links.scanner.stop, links.scanner.release_control, links.scanner.deregister):
            try:
                fn()
            except ScannerError as exc:
                log.warning("scanner %s on close failed: %s", fn.__name__, exc)
        links.stream.stop()
        links.scanner.close()
        links.robot.close()

    # ------------------------------------------------------------------ pre-op
    def _on_Connect(self, req: rq.Connect, ctx: WorkerContext) -> None:
        c = self.config
        if c.licence_file is None:
            raise RequestError("no Access-i licence file configured (--licence FILE)")
        licence = load_licence(c.licence_file)
        scanner = AccessIClient(c.scanner_url, ws_url=c.scanner_ws_url, ca_file=c.scanner_ca_file,
                                ca_pem=c.scanner_ca_pem, insecure=c.scanner_insecure)
        robot: RobotClient | None = None
        try:
            if not scanner.is_active():
                raise RequestError("scanner reports it is not active")
            version = scanner.version()
            scanner.register(licence)
            stream = scanner.open_image_stream("raw16bit")
            scanner.request_control()
            info = scanner.system_info()
            rt = scanner.find_template(interactive=True)
            vol_t = scanner.find_template(interactive=False)
            robot = RobotClient(c.robot_host, c.robot_port).connect()
            robot.set_state("START_UP")
        except BaseException:
            scanner.close()
            if robot is not None:
                robot.close()
            raise
        self.links = _Links(scanner, stream, robot, rt.id, vol_t.id, info)
        rtt = list(scanner.rtt_s)
        ctx.publish(ev.ConnectionInfo(
            scanner={"url": c.scanner_url, "version": version, "system": info, "has_control": True,
                     "realtime_template": rt.label, "volume_template": vol_t.label,
                     "rtt_ms_median": 1000 * float(np.median(rtt)) if rtt else None},
            robot={"host": c.robot_host, "port": c.robot_port, "model": self.model_config.name,
                   "state": robot.state, "joints": self.robot_model.joint_names}))
        ctx.set_state(State.CONNECTED, "scanner and robot connected, host control held")

    def _on_AcquireVolume(self, req: rq.AcquireVolume, ctx: WorkerContext) -> None:
        links = self._need_links()
        ctx.publish(ev.Progress(task="volume", fraction=0.0, message="3D TrueFISP running"))
        vol = links.scanner.acquire_volume(links.volume_template, links.stream)
        self.volume = vol
        self._tissue_thr = tissue_threshold(vol)
        ctx.publish(ev.Progress(task="volume", fraction=1.0, message="volume received"))
        ctx.publish(ev.VolumeReady(shape_kji=tuple(int(s) for s in vol.array.shape),  # type: ignore[arg-type]
                                   spacing_mm=tuple(float(s) for s in vol.spacing),  # type: ignore[arg-type]
                                   orientation=vol.orientation, T_patient_voxel=vol.T_patient_voxel.tolist(),
                                   volume=vol))
        ctx.set_state(State.VOLUME_ACQUIRED, repr(vol))

    def _on_Register(self, req: rq.Register, ctx: WorkerContext) -> None:
        links = self._need_links()
        if self.volume is None:
            raise RequestError("no pre-op volume")
        try:
            res = register_robot(self.volume.array, self.volume.T_patient_voxel, self.model_config)
        except ValueError as exc:
            raise RequestError(f"registration failed: {exc}") from exc
        if not res.rms_mm <= req.max_rms_mm:
            raise RequestError(f"registration RMS {res.rms_mm:.2f} mm exceeds {req.max_rms_mm} mm: check the "
                               f"fiducials (residuals {np.round(res.residuals_mm, 2).tolist()} mm)")
        links.robot.set_state("CALIBRATION")
        links.robot.send_registration(res.T_robot_patient)
        self.T_patient_robot = res.T_patient_robot
        fid = transform_points(res.T_patient_robot, self.model_config.fiducials_robot_mm)
        ctx.publish(ev.RegistrationDone(T_patient_robot=res.T_patient_robot.tolist(), rms_mm=float(res.rms_mm),
                                        residuals_mm=[float(r) for r in res.residuals_mm],
                                        fiducials_patient=np.asarray(fid).tolist()))
        ctx.set_state(State.REGISTERED, f"{res.n_matched} fiducials, RMS {res.rms_mm:.2f} mm")

    def _on_SetTarget(self, req: rq.SetTarget, ctx: WorkerContext) -> None:
        vol = self.volume
        assert vol is not None
        t = np.asarray(req.target_patient)
        ijk = vol.patient_to_voxel(t)
        if np.any(ijk < -0.5) or np.any(ijk > np.array(vol.shape_ijk) - 0.5):
            raise RequestError(f"target {np.round(t, 1).tolist()} mm is outside the pre-op volume")
        self.target_patient = t
        self.entry_patient = None if req.entry_patient is None else np.asarray(req.entry_patient)
        self.plan_steps = None
        ctx.publish(ev.TargetSet(target_patient=t.tolist(),
                                 entry_patient=None if self.entry_patient is None else self.entry_patient.tolist()))
        ctx.set_state(State.TARGET_SET, f"target {np.round(t, 1).tolist()} mm")

    def _on_Plan(self, req: rq.Plan | rq.Replan, ctx: WorkerContext) -> None:
        links = self._need_links()
        T_pr, tgt = self._need_plan_inputs()
        T_rp = invert_transform(T_pr)
        entry_r = None if self.entry_patient is None else transform_points(T_rp, self.entry_patient)
        c = self.config
        ik = self.robot_model.solve(transform_points(T_rp, tgt), entry_robot=entry_r,
                                    insertion_reserve_mm=c.insertion_reserve_mm)
        q = self.robot_model.from_steps(ik.steps)
        guide = self.robot_model.guide_pose(q)
        d_p = transform_vectors(T_pr, guide[:3, 2])
        g_p = transform_points(T_pr, guide[:3, 3])
        skin = self._skin(g_p, d_p)
        entry_p = skin if skin is not None else g_p
        reachable, reason = bool(ik.reachable), ik.reason
        if reachable and skin is not None:
            gap = float((skin - g_p) @ d_p)
            if gap < c.min_guide_skin_gap_mm:
                # E.g. the IK kept the insertion reserve by sliding the guide along the needle line into the skin.
                depth = float((tgt - skin) @ d_p)
                reachable = False
                reason = (f"the guide tip would sit {gap:.1f} mm from the skin (it must stay >= "
                          f"{c.min_guide_skin_gap_mm:g} mm outside): the target lies {depth:.1f} mm beneath the skin "
                          f"along this path and the plan leaves {c.insertion_reserve_mm:g} mm of the insertion's "
                          "travel for the correction loop; choose an entry point nearer the target")
        ctx.publish(ev.PlanReady(reachable=reachable, reason=reason, q_steps=[int(s) for s in ik.steps],
                                 entry_patient=np.asarray(entry_p).tolist(), target_patient=tgt.tolist(),
                                 direction_patient=np.asarray(d_p).tolist(),
                                 rounding_error_mm=float(ik.rounding_error_mm)))
        if not reachable:
            raise RequestError(f"target not reachable: {reason}")
        # The controller checks reachability itself (TGT_ → REACHABLE_TARGET) before it will move there.
        T_target = np.eye(4)
        T_target[:3, 3] = tgt
        T_target[:3, :3] = transform_vectors(T_pr, guide[:3, :3].T).T
        if links.robot.state not in ("PLANNING", "TARGETING"):
            links.robot.set_state("PLANNING")
        links.robot.set_state("TARGETING")
        links.robot.send_target(T_target)
        self.plan_steps = [int(s) for s in ik.steps]
        ctx.set_state(State.PLANNED, f"reachable; rounding {ik.rounding_error_mm:.2f} mm at the target")

    def _on_Move(self, req: rq.Move, ctx: WorkerContext) -> None:
        links = self._need_links()
        assert self.plan_steps is not None
        self._require_supply()
        links.robot.set_state("MOVE_TO_TARGET")  # the controller moves the guide to the accepted target
        js = self._wait_motion(ctx)
        # The controller's own IK may park the guide elsewhere on the same needle line; the console's plan
        # (which fixed the insertion depth) is the one to follow.
        want = [*self.plan_steps[:-1], int(js.q[-1])]
        if list(js.q) != want:
            self._require_supply()
            links.robot.move_joints(want)
            self._wait_motion(ctx)
        ctx.set_state(State.ALIGNED, "needle guide at the planned pose")

    def _on_InitialInsert(self, req: rq.InitialInsert, ctx: WorkerContext) -> None:
        self._need_links()
        if not 0 < req.depth_mm <= 30:
            raise RequestError(f"initial insertion must be in (0, 30] mm, got {req.depth_mm}")
        # The paper's 10 mm are into the breast: add the air gap between the guide tip and the skin.
        gap = self._gap_to_skin_mm()
        self._insert(gap + req.depth_mm)
        self._wait_motion(ctx)
        ctx.set_state(State.INSERTED, f"needle inserted {req.depth_mm:.1f} mm past the skin ({gap:.1f} mm air gap)")

    def _on_StartTracking(self, req: rq.StartTracking, ctx: WorkerContext) -> None:
        links = self._need_links()
        if self.tracker is None:
            seg = self._load_segmenter()
            self.tracker = ThreeSliceTracker(seg, self._tracker_config(), prior=self._prior(),
                                             tip_refiner=self.refiner_for("tip", seg),
                                             centre_refiner=self.refiner_for("centre", seg))
            for note in self.refiner_notes.values():
                ctx.publish(ev.Fault(source="tracker", reason=note, fatal=False))
            poses = self.tracker.planned_poses()
            links.scanner.configure_template(links.rt_template, poses)
            self._assigned = {g: [(p, g)] for g, p in poses.items()}
            links.robot.set_state("MANUAL")  # corrections and insertion steps from here on
        links.scanner.start(links.rt_template)
        links.stream.drain()
        self._frame_wait_since = None  # the scanner (re)starts now: the frame timeout counts from here
        self._tracking_started_at = self._tracking_started_at or time.time()
        self._motion_end = max(self._motion_end, time.time())
        ctx.set_state(State.TRACKING, "three-slice tracking running" if self.config.closed_loop
                      else "open loop: inserting along the plan")

    def _on_PauseTracking(self, req: rq.PauseTracking, ctx: WorkerContext) -> None:
        self._need_links().scanner.stop()
        ctx.set_state(State.PAUSED, "paused by the operator")

    def _on_StopTracking(self, req: rq.StopTracking, ctx: WorkerContext) -> None:
        self._end_safely(ctx, "worker", "operator stop", fatal=False)

    def _on_InsertStep(self, req: rq.InsertStep, ctx: WorkerContext) -> None:
        self._move_needle(ctx, req.depth_mm)

    def _on_Retract(self, req: rq.Retract, ctx: WorkerContext) -> None:
        self._move_needle(ctx, -abs(req.depth_mm))
        self.n_retractions += 1

    def _on_Replan(self, req: rq.Replan, ctx: WorkerContext) -> None:
        ctx.set_state(State.TARGET_SET, "re-planning")
        self._on_Plan(req, ctx)

    def _on_Reset(self, req: rq.Reset, ctx: WorkerContext) -> None:
        self.close()
        fresh = BiopsyProcedure(self.config, segmenter=self._segmenter, tip_refiner=self._refiners["tip"],
                                centre_refiner=self._refiners["centre"])
        keep = {"_robot_lock"}
        for k, v in vars(fresh).items():
            if k not in keep:
                setattr(self, k, v)
        ctx.set_state(State.IDLE, "reset: links closed")

    def _on_Abort(self, req: rq.Abort, ctx: WorkerContext) -> None:
        self._end_safely(ctx, "worker", req.reason, fatal=False)

    # ------------------------------------------------------------------ tracking
    def _tracking_step(self, ctx: WorkerContext) -> bool:
        links, tracker = self.links, self.tracker
        assert links is not None and tracker is not None
        c = self.config
        if not links.robot.link_ok:
            self._end_safely(ctx, "robot", "robot controller silent (watchdog)")
            return True
        self._require_supply()
        if not c.closed_loop:
            return self._open_loop_step(ctx)
        first = self._next_frame(ctx)
        if first is None:
            return False  # an operator request waits: the worker handles it, then tracking goes on
        # Real time: if processing fell behind, only the newest frame of each slice group is worth anything.
        frames = [first, *links.stream.drain()]
        latest: dict[int, ScannerFrame] = {}
        for f in frames:
            latest[f.slice_group_index] = f
        self.n_frames_skipped += len(frames) - len(latest)
        batch = sorted(latest.values(), key=lambda f: f.acquisition_time)
        for frame in batch:
            if ctx.state is not State.TRACKING or ctx.requests_pending():
                break  # an operator request goes first (the frames left are stale after it)
            self._process_frame(ctx, frame)
        return True

    def _next_frame(self, ctx: WorkerContext) -> ScannerFrame | None:
        """The next frame, or None as soon as an operator request is waiting (looked at every
        ``request_poll_s``), so that a pause or stop does not wait for the scanner. The frame timeout counts
        from when the wait began, across such interruptions as long as no frame arrived in between (a request
        does not hide a silent scanner)."""
        links = self._need_links()
        c = self.config
        accepted = links.stream.stats.accepted
        if self._frame_wait_since is None or accepted != self._frame_wait_accepted:
            # a new wait, or frames arrived since the last one was interrupted (a request that moved the robot
            # had them drained): the scanner is not silent, count afresh
            self._frame_wait_since, self._frame_wait_accepted = time.monotonic(), accepted
        while True:
            left = self._frame_wait_since + c.frame_timeout_s - time.monotonic()
            try:
                frame = links.stream.get(timeout_s=max(0.0, min(c.request_poll_s, left)))
            except ScannerTimeout:
                if left <= c.request_poll_s:
                    self._frame_wait_since = None
                    raise ScannerTimeout(f"no image frame within {c.frame_timeout_s:.2f} s (connected: "
                                         f"{links.stream.connected}, rejected so far: "
                                         f"{links.stream.stats.rejected_total})") from None
                if ctx.requests_pending():
                    return None
                continue
            self._frame_wait_since = None
            return frame

    def _process_frame(self, ctx: WorkerContext, frame: ScannerFrame) -> None:
        tracker = self.tracker
        assert tracker is not None
        c = self.config
        acq_start = frame.acquisition_time.timestamp() - c.scanner_clock_offset_s - c.acquisition_s
        if acq_start < self._motion_end:
            return  # acquired (partly) while the needle moved: not used for anything
        t0 = time.perf_counter()
        group = self._tracker_group(frame)
        out = tracker.on_frame(group, frame.image, frame.T_patient_pixel, frame.acquisition_time.timestamp())
        proc_ms = 1000 * (time.perf_counter() - t0)
        ctx.publish(ev.FrameReceived(group=frame.slice_group_index, acquired_at_s=frame.acquisition_time.timestamp(),
                                     received_at_s=frame.receive_time_s, T_patient_pixel=frame.T_patient_pixel.tolist(),
                                     image=frame.image, score=None, role=group))
        if isinstance(out, MissEvent):
            self._misses += 1
            ctx.publish(ev.Fault(source="tracker", reason=out.reason, fatal=False))
            if self._misses >= c.max_consecutive_misses:
                self._end_safely(ctx, "tracker", f"needle not found in {self._misses} consecutive slices: {out.reason}")
                return
            if c.act_on_estimates and c.misses_before_advance > 0 and self._misses % c.misses_before_advance == 0:
                self._advance_to_be_seen(ctx, f"{self._misses} slices in a row without the needle ({out.reason})")
        elif isinstance(out, AxisEvent):
            self._misses = 0
        elif isinstance(out, EstimateEvent):
            self._misses = 0
            self._on_estimate(ctx, out, frame, proc_ms)
        if ctx.state is State.TRACKING:
            self._apply_geometry()

    def _on_estimate(self, ctx: WorkerContext, out: EstimateEvent, frame: ScannerFrame, proc_ms: float) -> None:
        links = self.links
        assert links is not None and self.target_patient is not None and self.T_patient_robot is not None
        c = self.config
        est = out.estimate
        self.n_updates += 1
        self.n_kinematic_tips += est.tip_source == "kinematics"
        now = time.time()
        period = None if self._last_estimate_at is None else now - self._last_estimate_at
        self._last_estimate_at = now
        tip = np.asarray(est.tip_patient)
        event = ev.NeedleEstimate(
            entry_patient=np.asarray(est.entry_patient).tolist(), tip_patient=tip.tolist(),
            axis_patient=np.asarray(est.axis_patient).tolist(), confidence=float(est.confidence),
            movement=out.movement.kind if out.movement is not None else "first",
            tip_to_target_mm=float(np.linalg.norm(self.target_patient - tip)), processing_ms=proc_ms,
            update_period_s=period, refined_only=out.path == "refined_only", cycle_s=float(out.cycle_s),
            tip_source=est.tip_source, tip_offset_source=est.tip_offset_source, plane_from_prior=out.plane_from_prior,
            interim=out.interim)
        self.last_estimate = event
        ctx.publish(event)
        if not c.act_on_estimates:
            return
        self._note_update_path(out)
        if not out.plane_from_prior:
            self._prior_plane_holds = 0
        elif self._prior_plane_holds < c.max_prior_plane_holds:
            # Seen in a plane planned from the kinematics alone, before any image axis since the guide last moved:
            # its direction out of the plane is the prior's (EstimateEvent.plane_from_prior). Hold the needle still
            # for the cross-sections, which come next.
            self._prior_plane_holds += 1
            self._act(ctx, CorrectionPlan("hold", "estimate from a plane planned from the kinematics alone: "
                                                  "waiting for the cross-sections' axis", None, None, False,
                                          float("nan"), float("nan")))
            return
        if out.plane_from_prior:
            # Still no axis from the cross-sections in this guide pose after max_prior_plane_holds looks (a needle
            # only just in tissue): the estimate's direction out of its plane is the kinematics' own, and in the
            # plane a short mask's direction is the weakest (traced: 10–30° off at 15 mm). Insert one step so
            # that the cross-sections see the needle; never re-orient, re-reference or finish on such an estimate.
            ahead = float((self.target_patient - tip) @ np.asarray(est.axis_patient))
            far = ahead > c.insert_step_mm + c.final_approach_margin_mm
            why = ("estimate from a plane planned from the kinematics alone, no axis from the cross-sections after "
                   f"{self._prior_plane_holds} looks: ")
            self._act(ctx, CorrectionPlan("continue" if far else "hold",
                                          why + ("one insertion step so that they see the needle (no re-orientation "
                                                 "on it)" if far else "too near the target to insert on it"),
                                          None, None, False, float("nan"), ahead))
            return
        if not out.interim:
            self._interim_holds = 0
        elif self._interim_holds < c.max_interim_holds:
            # A full update is under way (its refined slice came first): moving now would discard its
            # cross-sections, and the orientation would not be re-estimated.
            self._interim_holds += 1
            self._act(ctx, CorrectionPlan("hold", "interim estimate: waiting for the full update's cross-sections "
                                                  "to re-estimate the orientation", None, None, False,
                                          float("nan"), float("nan")))
            return
        js = links.robot.joint_state
        if js is None:
            raise RobotError("no JOINT_STATE from the controller")
        self._window.append((np.asarray(est.entry_patient), np.asarray(est.tip_patient),
                             np.asarray(est.axis_patient), float(est.confidence), self._inserted_mm))
        del self._window[:-max(1, c.smoothing_window)]
        self._still_tips.append(np.asarray(est.tip_patient))
        if est.tip_source == "image":
            self._depth_marks.append((self._inserted_mm, np.asarray(est.tip_patient)))
        entry, tip_s, axis, conf = self._smoothed()
        obs = NeedleObservation(entry, tip_s, axis,
                                timestamp_s=frame.acquisition_time.timestamp() - c.scanner_clock_offset_s,
                                confidence=conf)
        # The predicted miss far from the target is only as good as the axis: widen the tolerance by what the
        # axis uncertainty can explain at that distance.
        ahead = max(float((self.target_patient - tip_s) @ axis), 0.0)
        # Two cross-sections (or the refined mask) see the axis over a baseline of about the needle's length in
        # tissue less the cut insets: the shorter it is, the worse the axis (σ ≈ √2·σ_centre / baseline).
        sigma_one = float(axis_sigma_rad(float(np.linalg.norm(tip_s - entry)), centre_sigma_mm=self.centre_sigma_mm,
                                         inset_mm=c.axis_baseline_inset_mm, floor_deg=c.axis_sigma_deg))
        # Estimates of a needle that has not moved share most of their error (the same geometry, artifact
        # and planes), so averaging them does not shrink it by √n.
        sigma = sigma_one
        policy = replace(c.correction, tolerance_mm=c.target_tolerance_mm + ahead * float(np.tan(sigma)))
        now = time.time()
        plan = plan_correction(self.robot_model, self.T_patient_robot, js.q, obs, self.target_patient,
                               policy=policy, now_s=now)
        self._act(ctx, self._redo_lossy_reorientation(plan, js.q, obs, policy, now))
        if self.n_updates >= c.max_updates and ctx.state is State.TRACKING:
            self._end_safely(ctx, "tracker", f"target not reached after {self.n_updates} updates")

    def _redo_lossy_reorientation(self, plan: CorrectionPlan, q_steps: Sequence[int], obs: NeedleObservation,
                                  policy: CorrectionPolicy, now_s: float) -> CorrectionPlan:
        """The plan, or a re-orientation in place (``redo_lossy_reorientation``): when the needle has not been
        inserted since the last re-orientation, the joint fit finds that the re-orientation lost steps of a guide
        joint (its re-reference moves a guide joint's count), and the corrected line misses the target by more
        than ``target_tolerance_mm`` (the plan continues only because the tolerance is widened by the axis
        uncertainty over the depth still to go), the re-orientation is done again where the needle is, from the
        corrected counts, before any insertion. Once per retraction: far from the target the fit's offsets carry
        the axis error, and redone re-orientations chasing it spent the in-place budget (sphere 700000, nineteenth
        session: five at 43 mm to go, three of them redone, then ABORTED)."""
        c = self.config
        if (not c.redo_lossy_reorientation or self._redone_since_retraction
                or plan.decision != "continue" or plan.reref_steps is None
                or self._reoriented_at_mm is None or self._inserted_mm > self._reoriented_at_mm + 0.5
                or not np.isfinite(plan.miss_mm) or plan.miss_mm <= c.target_tolerance_mm):
            return plan
        names = self.robot_model.joint_names
        lost = {names[i]: int(plan.reref_steps[i]) - int(q_steps[i]) for i in range(len(q_steps) - 1)
                if int(plan.reref_steps[i]) != int(q_steps[i])}
        if not lost:
            return plan
        assert self.T_patient_robot is not None and self.target_patient is not None
        again = plan_correction(self.robot_model, self.T_patient_robot, q_steps, obs, self.target_patient,
                                policy=replace(policy, tolerance_mm=c.target_tolerance_mm), now_s=now_s)
        if again.decision != "retract" or again.joints_setpoint is None:
            return plan
        steps = ", ".join(f"{k} {v:+d}" for k, v in lost.items())
        why = (f"the re-orientation lost steps ({steps} steps by the joint fit) and the corrected line misses the "
               f"target by {plan.miss_mm:.2f} mm > {c.target_tolerance_mm} mm: re-orient again in place")
        return replace(again, reason=why, extra={**again.extra, "reorientation_redone": 1.0})

    @property
    def centre_sigma_mm(self) -> float:
        """σ of one cross-section centre (mm): ``ProcedureConfig.centre_sigma_mm``, or the tracker's own choice
        (0.3 with the centre refiner, 0.7 with centroids; 0.7 before the tracker exists)."""
        if self.config.centre_sigma_mm is not None:
            return float(self.config.centre_sigma_mm)
        if self.tracker is not None:
            return float(self.tracker.centre_sigma_mm)
        return CENTRE_SIGMA_CENTROID_MM

    def _smoothed(self) -> tuple[FloatArray, FloatArray, FloatArray, float]:
        """The needle line averaged over the window (entry, unit axis), the tip on that line, and the latest
        confidence.

        The line is the inverse-variance mean of the window's lines (:func:`line_weights`): the needle's line
        does not change while only the insertion joint moves, but an estimate taken when it was deeper sees
        its axis over a longer baseline. The tip depth is the median over the window of each estimate's depth
        advanced by the insertion commanded since it (skipping loses a fraction of a step per millimetre, far
        less than one estimate's error), so a few noisy masks do not move the tip the correction and the
        "reached" decision act on.
        """
        c = self.config
        E = np.array([w[0] for w in self._window])
        tips = np.array([w[1] for w in self._window])
        A = np.array([w[2] for w in self._window])
        A = A * np.sign(A @ A[-1])[:, None]
        wts = line_weights(E, tips, centre_sigma_mm=self.centre_sigma_mm, inset_mm=c.axis_baseline_inset_mm,
                           floor_deg=c.axis_sigma_deg)
        axis = wts @ A
        axis /= float(np.linalg.norm(axis))
        entry = wts @ E
        depths = [float((w[1] - entry) @ axis) + (self._inserted_mm - w[4]) for w in self._window]
        tip_on_line = entry + float(np.median(depths)) * axis
        return entry, tip_on_line, axis, self._window[-1][3]

    def _advance(self, ctx: WorkerContext, step_mm: float, to_go_mm: float) -> None:
        """Insert ``step_mm`` towards a target ``to_go_mm`` ahead, within the insertion joint's travel (by the
        controller's counts; it refuses anything beyond): what is left is inserted, and a target beyond the
        travel ends the procedure safely, saying by how much.

        The insertion re-reference (``_rereference_insertion``) is tried before this in the final approach only.
        Far from the target the needle is imaged once per position, so the estimates of it held still that the
        re-reference needs are missing, and with the defaults it could not bridge the gap anyway: it gives back at
        most ``insertion_reref_max_steps`` (4 mm), less than the ``insert_step_mm + final_approach_margin_mm``
        (7 mm) that a target this far ahead lies beyond."""
        links = self._need_links()
        js = links.robot.joint_state
        if js is None:
            raise RobotError("no JOINT_STATE from the controller")
        j = self.robot_model.joints[-1]
        room = self._insertion_room_mm(js)
        if self._no_travel_left(js):
            self._end_safely(ctx, "robot", f"the target lies {to_go_mm:.1f} mm beyond the insertion's travel "
                                           f"(at its limit of {self.robot_model.max_steps[-1] * j.step:.0f} mm by "
                                           "the controller's counts)")
            return
        self._move_needle(ctx, min(step_mm, room))

    def _insertion_room_mm(self, js: JointState) -> float:
        """Insertion travel left by the controller's counts (mm)."""
        return float((int(self.robot_model.max_steps[-1]) - int(js.q[-1])) * self.robot_model.joints[-1].step)

    def _no_travel_left(self, js: JointState) -> bool:
        """Whether the insertion is at the end of its travel by the controller's counts (less than half a step left)."""
        return self._insertion_room_mm(js) < self.robot_model.joints[-1].step / 2

    def _insertion_shortfall(self) -> tuple[float, float] | None:
        """(How much less the needle advanced than it was commanded to (mm), the commanded advance (mm)) since the
        first position imaged after the guide last moved: the odometer's advance less the image tips' advance along
        the averaged axis, the first position's tips against the needle held still now (medians); with
        ``insertion_reref_across_guide_moves`` plus the same of the guide's earlier poses (``_close_depth_pose``),
        each pose's share counted only where positive. None without both ends here. Steps lost by the insertion
        stepper show only here: the joint fit sees the needle's line, and the final approach steers by the image
        tips, so nothing else needs them until the counts end the travel."""
        got = self._pose_shares()
        return None if got is None else (self._counted(got[0]), got[1])

    @staticmethod
    def _counted(shares: list[float]) -> float:
        """The shortfall the re-reference acts on from the poses' shares (``_pose_shares``): this pose's alone, or
        with earlier ones the sum of the positive shares."""
        if len(shares) == 1:
            return shares[0]
        # Each pose's share counts only where the needle advanced less than commanded: one whose tips advanced more
        # lost nothing to give back (its share is the tip estimates' error), and would cancel another's loss (sphere
        # 900050, twentieth session: 2.34, 1.07 and -1.59 mm over three poses, 4.25 mm lost).
        return sum(max(v, 0.0) for v in shares)

    @staticmethod
    def _share(marks: list[tuple[float, FloatArray]], last: list[FloatArray], last_at: float,
               axis: FloatArray) -> tuple[float, float]:
        """(mm the needle advanced less than commanded, mm commanded) from the first position of ``marks`` to the tips
        ``last`` at odometer ``last_at``: the odometer's advance less the median tips' advance along ``axis``."""
        first_at = marks[0][0]
        first = [t for at, t in marks if abs(at - first_at) <= 0.1]
        commanded = last_at - first_at
        seen = float(np.median(np.array(last) @ axis)) - float(np.median(np.array(first) @ axis))
        return commanded - seen, commanded

    def _pose_shares(self) -> tuple[list[float], float] | None:
        """What the needle lost at each pose counted by ``_insertion_shortfall``, the oldest first and this one last
        (mm; negative: its tips advanced more than commanded), and the advance commanded over them (mm)."""
        marks, still = self._depth_marks, self._still_tips[-5:]
        if not marks or len(still) < self.config.min_estimates_to_reach or not self._window:
            return None
        _, _, axis, _ = self._smoothed()
        lost_now, commanded = self._share(marks, still, self._inserted_mm, axis)
        earlier = self._closed_depth_poses if self.config.insertion_reref_across_guide_moves else []
        return ([lost for lost, _ in earlier] + [lost_now],
                commanded + sum(cmd for _, cmd in earlier))

    def _close_depth_pose(self) -> None:
        """Before the needle is retracted or the guide moves: keep what the needle lost at this pose of the guide,
        from its first imaged position to its last (the medians of their image tips along the averaged axis), for
        the insertion re-reference (``_insertion_shortfall``), and clear the marks. The retraction and the guide's
        move that follow are not imaged and so not counted. A pose imaged at one position only keeps nothing.
        While the needle is far from the target it is imaged once per position (one estimate, then a step), so
        either end may rest on one tip: as the estimate since the guide last moved does at its first position."""
        marks, self._depth_marks = self._depth_marks, []
        if not marks or not self._window:
            return
        _, _, axis, _ = self._smoothed()
        last_at = marks[-1][0]
        if abs(last_at - marks[0][0]) <= 0.1:
            return
        last = [t for at, t in marks if abs(at - last_at) <= 0.1]
        self._closed_depth_poses.append(self._share(marks, last, last_at, axis))

    def _rereference_insertion(self, ctx: WorkerContext, js: JointState) -> bool:
        """At the end of the insertion's travel by the counts, with the target still out of reach: re-reference the
        insertion joint by the steps it lost since the guide last moved, and at its earlier poses
        (``_insertion_shortfall``), when that is at least ``insertion_reref_min_mm`` and
        ``correction.reref_deadband_steps``; at most ``insertion_reref_max_fraction`` of the steps commanded over
        them, and ``insertion_reref_max_steps`` over the whole procedure. The tracker's tip reference moves with the
        counts. Whether it re-referenced (``reref_insertion_at_travel_end``)."""
        c = self.config
        if not c.reref_insertion_at_travel_end:
            return False
        shares = self._pose_shares()
        if shares is None:
            return False
        short_mm, commanded_mm = self._counted(shares[0]), shares[1]
        step = self.robot_model.joints[-1].step
        # Over the whole procedure at most insertion_reref_max_steps: a tip estimate biased short at a rack already at
        # its end stop would otherwise re-reference it again after every step that could not move it.
        cap = min(c.insertion_reref_max_steps - self._insertion_reref_steps,
                  int(c.insertion_reref_max_fraction * commanded_mm / step))
        n = min(round(short_mm / step), cap)
        if short_mm < c.insertion_reref_min_mm or n < c.correction.reref_deadband_steps:
            return False
        q = [int(v) for v in js.q]
        q[-1] -= n
        links = self._need_links()
        links.robot.rereference(q)
        # The travel left is read from the counts: wait for a JOINT_STATE that carries the new ones.
        links.robot.wait_for_joint_state(lambda s: [int(v) for v in s.q] == q, timeout_s=self.config.motion_timeout_s)
        self.n_corrections += 1
        self.n_insertion_rerefs += 1
        self._insertion_reref_steps += n
        if self.tracker is not None:
            self.tracker.insertion_rereferenced(-n * step)
        self._depth_marks = [(self._inserted_mm, t) for t in self._still_tips[-5:]]  # counted from here on
        self._closed_depth_poses = []
        parts = ", ".join(f"{v:.2f}" for v in shares[0])
        since = ("since the guide last moved" if len(shares[0]) == 1 else
                 f"over the guide's last {len(shares[0])} poses ({parts} mm, the oldest first; a negative one counts "
                 "as none)")
        why = (f"insertion re-referenced at the end of its travel: the needle advanced {short_mm:.2f} mm less than "
               f"the {commanded_mm:.1f} mm commanded {since}; counts {n} steps back "
               f"({n * step:.2f} mm of travel)")
        ctx.publish(ev.CorrectionApplied(action="reref", q_offset_steps=[0] * (len(q) - 1) + [-n],
                                         predicted_miss_mm=-1.0,
                                         detail={"reason": why, "limited": n < round(short_mm / step)}))
        log.info("insertion re-referenced by %d steps at the end of its travel", -n)
        return True

    def _confirmed_tip(self) -> tuple[float, float] | None:
        """(insertion still to go (mm, negative: beyond the target), lateral miss (mm)) of the tip, from the
        estimates of the needle held still since its last motion, on the averaged needle axis: the median of the
        latest five, if at least ``min_estimates_to_reach`` of them lie within ``reach_agreement_mm`` of it in
        depth; else None (image again). The lateral miss is that of the median tip itself, not of the line
        averaged since the guide last moved (a biopsy samples where the tip is)."""
        c = self.config
        assert self.target_patient is not None
        tips = self._still_tips[-5:]
        if len(tips) < c.min_estimates_to_reach or not self._window:
            return None
        _, _, axis, _ = self._smoothed()
        v = np.array([self.target_patient - t for t in tips])
        aheads = v @ axis
        med = float(np.median(aheads))
        ok = np.abs(aheads - med) <= c.reach_agreement_mm
        if int(np.count_nonzero(ok)) < c.min_estimates_to_reach:
            return None
        lateral = v[ok] - np.outer(aheads[ok], axis)
        return float(np.median(aheads[ok])), float(np.linalg.norm(np.median(lateral, axis=0)))

    def _act(self, ctx: WorkerContext, plan: CorrectionPlan) -> None:
        links = self.links
        assert links is not None
        c = self.config
        offset = [] if plan.estimate is None else [round(float(v)) for v in plan.estimate.offset_steps]
        self._note_wait_outcome(plan.decision)
        plan = self._deferred_retraction(plan)
        plan = self._retraction_waiting_for_axis(plan)
        ctx.publish(ev.CorrectionApplied(action=plan.decision if plan.reref_steps is None or plan.decision != "continue"
                                         else "reref", q_offset_steps=offset,
                                         predicted_miss_mm=float(plan.miss_mm) if np.isfinite(plan.miss_mm) else -1.0,
                                         detail={"reason": plan.reason, "ahead_mm": plan.ahead_mm,
                                                 "limited": plan.limited}))
        if plan.decision == "hold":
            self._holds += 1
            if self._holds >= c.max_consecutive_holds:
                self._end_safely(ctx, "tracker", f"{self._holds} consecutive updates unusable: {plan.reason}")
            elif c.holds_before_advance > 0 and self._holds % c.holds_before_advance == 0:
                self._advance_to_be_seen(ctx, f"{self._holds} holds in a row ({plan.reason})")
            return
        self._holds = 0
        if ctx.requests_pending():
            # An operator request (a pause, a stop) waits: start no motion now. The estimate stays in the
            # window; after the request the loop decides again on the next one.
            log.info("correction %s deferred: an operator request waits", plan.decision)
            return
        if plan.reref_steps is not None and len(self._window) >= c.min_estimates_to_reref:
            links.robot.rereference(plan.reref_steps)
            self.n_corrections += 1
        if plan.decision == "continue":
            ahead = float(plan.ahead_mm)
            if ahead > c.insert_step_mm + c.final_approach_margin_mm:
                self._advance(ctx, c.insert_step_mm, ahead)
                return
            tip = self._confirmed_tip()

            def decided(decision: str, reason: str, to_go_mm: float | None = None) -> None:
                ctx.publish(ev.FinalApproach(
                    decision=decision, to_go_mm=(None if tip is None else tip[0]) if to_go_mm is None else to_go_mm,
                    lateral_mm=None if tip is None else tip[1], reason=reason))

            if (tip is not None and tip[1] > c.target_tolerance_mm and tip[0] > c.depth_tolerance_mm
                    and len(self._window) <= len(self._still_tips)):
                # Short of the target, its still tips beside it, but the line of the still needle alone passes
                # within the tolerance widened by its axis uncertainty over the distance to go (this plan): step on
                # towards the target, where that widening vanishes and the tip's lateral miss decides (reached, or
                # the plan retracts). Holding would stall: sphere seed 45 stopped 6.3 mm short, the still tips 1.6
                # mm beside the target (their error 1.1 mm), the line 1.5 mm within 1.66 mm, the real line 0.56 mm.
                confirmed, lateral = tip
                step = min(c.insert_step_mm, confirmed)
                decided("step beside", f"the still tips {lateral:.2f} mm beside the target, over "
                                       f"{c.target_tolerance_mm} mm, but their line passes {plan.miss_mm:.2f} mm, "
                                       f"within its tolerance: {step:.2f} mm on, {confirmed:.2f} mm to go")
                # At the end of the travel by the counts, as below (sphere 900050, twentieth session, stepped beside
                # there, 16 insertion steps lost, and ended 3.8 mm short as out of travel).
                js = self._need_links().robot.joint_state
                if js is not None and self._no_travel_left(js):
                    self._rereference_insertion(ctx, js)
                self._advance(ctx, step, confirmed)
                return
            if tip is None or tip[1] > c.target_tolerance_mm:
                self._final_looks += 1
                n_still, need = len(self._still_tips[-5:]), c.min_estimates_to_reach
                if tip is not None:
                    why = f"{tip[1]:.1f} mm beside the target while the averaged line passes {plan.miss_mm:.1f} mm"
                elif n_still >= need:
                    why = f"not confirmed by {need} agreeing estimates"
                else:
                    why = f"not yet confirmed ({n_still} of the {need} estimates needed)"
                if self._final_looks > c.max_final_looks:
                    self._end_safely(ctx, "tracker", f"tip near the target {why} in {self._final_looks - 1} "
                                                     "estimates of the needle held still")
                    return
                decided("look again", f"tip {why}: the needle stays still "
                                      f"(look {self._final_looks} of {c.max_final_looks})")
                if tip is not None:
                    # The still needle's tips miss where the line averaged since the guide moved does not: decide
                    # on the still needle alone (the next plan retracts and re-orients if it misses).
                    del self._window[:-min(len(self._window), len(self._still_tips))]
                return  # hold still and image again
            confirmed, lateral = tip
            how = f"{len(self._still_tips)} estimates of the needle held still"
            if c.bracket_final_approach:
                at = self._inserted_mm
                self._final_positions = [p for p in self._final_positions if abs(p[0] - at) > 0.1]
                self._final_positions.append((at, confirmed))
                both = bracketed_to_go(self._final_positions, at, c.depth_tolerance_mm)
                if both is not None:
                    how += (f", with the confirmed tips of {len(self._final_positions)} positions on both sides of "
                            f"the target (here {confirmed:+.2f} mm)")
                    confirmed = both
            if abs(confirmed) <= c.depth_tolerance_mm:
                why = (f"tip at the target (lateral miss {lateral:.2f} mm <= {c.target_tolerance_mm} mm, "
                       f"{confirmed:+.2f} mm to go on {how})")
                decided("reached", why, confirmed)
                self._reached(ctx, why)
                return
            if confirmed > 0:
                step = min(c.insert_step_mm, confirmed)
                js = self._need_links().robot.joint_state
                off = float(np.hypot(confirmed, lateral))
                at_end = js is not None and self._no_travel_left(js)
                if at_end and js is not None and off > c.target_tolerance_mm and self._rereference_insertion(ctx, js):
                    js = self._need_links().robot.joint_state
                    at_end = js is not None and self._no_travel_left(js)
                if c.reach_at_travel_end and at_end and off <= c.target_tolerance_mm:
                    # The needle can go no deeper and its confirmed tip lies within the operator's tolerance of the
                    # target (3D): sample here rather than end short (sphere 300019: the real tip 1.37 mm from the
                    # centre of a 5 mm lesion, the estimate 0.9 mm short, the insertion at 100 mm by the counts).
                    why = (f"tip at the end of the insertion's travel, {confirmed:.2f} mm short of the target and "
                           f"{lateral:.2f} mm beside it: {off:.2f} mm from it <= {c.target_tolerance_mm} mm on {how}")
                    decided("reached", why, confirmed)
                    self._reached(ctx, why)
                    return
                decided("step", f"{confirmed:.2f} mm to go on {how}: {step:.2f} mm on", confirmed)
                self._advance(ctx, step, confirmed)
                return
            self.n_pullbacks += 1
            if self.n_pullbacks > c.max_pullbacks:
                self._end_safely(ctx, "tracker", f"tip still {-confirmed:.1f} mm beyond the target after "
                                                 f"{c.max_pullbacks} pull-backs")
                return
            decided("pull back", f"tip {-confirmed:.2f} mm beyond the target on {how}: pulled back along the line "
                                 f"(pull-back {self.n_pullbacks} of {c.max_pullbacks})", confirmed)
            self._move_needle(ctx, confirmed)  # pull back the overshoot along the line
            return
        # replan / retract: bounded re-orientation (and retraction) from the planner.
        if plan.decision == "retract" and len(self._window) < c.min_estimates_to_retract:
            return  # look again before retracting: the needle stays still, the next estimates join the window
        # Before the needle or the guide moves (neither motion is imaged): what the needle lost at this pose.
        self._close_depth_pose()
        in_place = (plan.decision == "retract" and self._reoriented_at_mm is not None
                    and self._inserted_mm <= self._reoriented_at_mm + 0.5)
        if in_place:
            # Not inserted since the last re-orientation (which the steppers may have done imperfectly):
            # re-orient again where the needle is, without a further retraction.
            self._reorients_in_place += 1
            if self._reorients_in_place > c.max_reorients_in_place:
                self._end_safely(ctx, "tracker", f"still off target after {self._reorients_in_place - 1} "
                                                 "re-orientations at the same depth")
                return
            if "reorientation_redone" in plan.extra:
                self.n_reorients_redone += 1
                self._redone_since_retraction = True
        elif plan.decision == "retract":
            if self.n_retractions >= c.max_retractions:
                self._end_safely(ctx, "tracker", f"still off target after {self.n_retractions} retractions")
                return
            self.n_retractions += 1
            self._redone_since_retraction = False
            # Never retract past the guide: the controller would refuse it (out of limits).
            js = links.robot.joint_state
            depth = self.robot_model.from_steps(js.q)[-1] if js is not None else c.correction.retract_mm
            back = min(abs(float(plan.insert_mm or -c.correction.retract_mm)), float(depth))
            if back > 0:
                self._insert(-back)
                self._wait_motion(ctx)
        if plan.joints_setpoint is not None:
            sp = list(plan.joints_setpoint)
            js = links.robot.joint_state
            if js is not None:
                sp[-1] = int(js.q[-1])  # the insertion joint stays where the retraction left it
            self._require_supply()
            links.robot.move_joints(sp)
            self._wait_motion(ctx)
            self._window.clear()  # the needle line changed
            self._reoriented_at_mm = self._inserted_mm
            if not in_place:
                self._reorients_in_place = 0
        self.n_corrections += 1
        self._ensure_visible(ctx)
        self._after_motion(guide_moved=plan.joints_setpoint is not None)

    def _deferred_retraction(self, plan: CorrectionPlan) -> CorrectionPlan:
        """The plan, or, for a retraction on a needle too shallow to re-orient on (``min_retract_depth_mm``), one
        insertion step along its line ("continue", its reason saying so; the re-reference is kept)."""
        c = self.config
        if plan.decision != "retract" or c.min_retract_depth_mm <= 0:
            return plan
        fk = self._fk_in_tissue()
        ahead = float(plan.ahead_mm)
        if fk is None or fk[0] >= c.min_retract_depth_mm or not np.isfinite(ahead) \
                or ahead <= c.insert_step_mm + 2 * c.final_approach_margin_mm:
            return plan
        return replace(plan, decision="continue", insert_mm=None, joints_setpoint=None,
                       reason=f"retraction deferred: the needle is {fk[0]:.1f} mm in tissue (< "
                              f"{c.min_retract_depth_mm:.0f} mm), too shallow for its axis to re-orient on; one "
                              f"insertion step along its line first ({plan.reason})")

    def _note_update_path(self, out: EstimateEvent) -> None:
        """Whether the tracker's next update re-estimates the axis the latest (refined-only) estimate used; an
        update that re-estimated it ends a retraction's wait (``retraction_waits_for_axis``)."""
        self._axis_update_next = out.path == "refined_only" and out.next_path == "full" and not out.interim
        if out.path != "refined_only":
            self._retraction_waited = False

    def _note_wait_outcome(self, decision: str) -> None:
        """After a retraction's wait, the first decision other than a hold (as the correction loop made it, before
        any deferral) says whether the re-estimated axis confirmed the retraction; one that did not is counted
        (``n_retraction_waits_overturned``)."""
        if not self._wait_outcome_pending or decision == "hold":
            return
        self._wait_outcome_pending = False
        if decision != "retract":
            self.n_retraction_waits_overturned += 1

    def _retraction_waiting_for_axis(self, plan: CorrectionPlan) -> CorrectionPlan:
        """The plan, or, for a retraction decided on a refined-only estimate whose next update re-estimates the axis
        (``retraction_waits_for_axis``), a hold until that update, once per such wait."""
        if (plan.decision != "retract" or not self.config.retraction_waits_for_axis or not self._axis_update_next
                or self._retraction_waited):
            return plan
        self._retraction_waited = True
        self.n_retraction_waits += 1
        self._wait_outcome_pending = True
        return replace(plan, decision="hold", insert_mm=None, joints_setpoint=None,
                       reason=f"retraction waits for the next update, which re-estimates the axis ({plan.reason})")

    def _advance_to_be_seen(self, ctx: WorkerContext, why: str) -> None:
        """After ``holds_before_advance`` holds, or ``misses_before_advance`` slices without the needle, in a row
        (``why`` says which) on a needle still shallow (less than ``advance_to_be_seen_max_mm`` in tissue by the FK)
        and far from the target, insert one step along its line: a needle only just in tissue gives short,
        low-confidence masks and cross-sections too close together for an axis, and holding it still does not change
        that. Never near the target, never a re-orientation."""
        c = self.config
        assert self.target_patient is not None
        fk = self._fk_in_tissue()
        if fk is None:
            return
        in_tissue, d, tip = fk
        ahead = float((self.target_patient - tip) @ d)
        if in_tissue >= c.advance_to_be_seen_max_mm or ahead <= c.insert_step_mm + 2 * c.final_approach_margin_mm:
            return
        ctx.publish(ev.CorrectionApplied(action="continue", q_offset_steps=[], predicted_miss_mm=-1.0,
                                         detail={"reason": f"{why} on a needle "
                                                           f"{in_tissue:.1f} mm in tissue: one insertion step along "
                                                           "its line so that it can be seen",
                                                 "ahead_mm": ahead, "limited": False}))
        if ctx.requests_pending():  # an operator request (a pause, a stop) waits: no motion now
            log.info("advance to be seen deferred: an operator request waits")
            return
        self._advance(ctx, c.insert_step_mm, ahead)

    def _fk_in_tissue(self) -> tuple[float, FloatArray, FloatArray] | None:
        """(mm of the believed FK needle past the skin of the pre-op volume, its direction, its tip), or None
        without a volume (or when the line misses the skin)."""
        g, d, tip = self._believed_needle()
        skin = self._skin(g, d)
        if skin is None:
            return None
        return float((tip - skin) @ d), d, tip

    def _ensure_visible(self, ctx: WorkerContext) -> None:
        """Re-insert to ``min_visible_mm`` past the skin if a retraction left too little needle in tissue."""
        self._need_links()
        fk = self._fk_in_tissue()
        if fk is None:
            return
        in_tissue = fk[0]
        if in_tissue < self.config.min_visible_mm:
            self._insert(self.config.min_visible_mm + 2.0 - in_tissue)
            self._wait_motion(ctx)

    def _open_loop_step(self, ctx: WorkerContext) -> bool:
        """Kinematics only: insert to the planned depth in steps, no image feedback."""
        links = self.links
        assert links is not None and self.plan_steps is not None
        js = links.robot.joint_state
        assert js is not None
        step = self.robot_model.joints[-1].step
        remaining = (self.plan_steps[-1] - js.q[-1]) * step
        if remaining <= step / 2:
            self._reached(ctx, "planned insertion depth reached (open loop)")
            return True
        self._move_needle(ctx, min(self.config.insert_step_mm, remaining))
        self.n_updates += 1
        return True

    def _reached(self, ctx: WorkerContext, why: str) -> None:
        links = self.links
        assert links is not None
        links.scanner.stop()
        self.outcome = "reached"
        ctx.set_state(State.TARGET_REACHED, why)
        ctx.publish(ev.ProcedureEnded(outcome="reached", summary=self.summary()))

    # ------------------------------------------------------------------ helpers
    def _move_needle(self, ctx: WorkerContext, depth_mm: float) -> None:
        self._need_links()
        if not np.isfinite(depth_mm) or abs(depth_mm) > 30:
            raise RequestError(f"an insertion step must be within ±30 mm, got {depth_mm}")
        self._insert(float(depth_mm))
        self._wait_motion(ctx)
        self._after_motion()

    def _insert(self, depth_mm: float) -> None:
        """INSERT_ (negative: retract), counted on the insertion odometer the tracker's tip check relies on."""
        self._require_supply()
        self._need_links().robot.insert(depth_mm)
        self._inserted_mm += depth_mm

    def _wait_motion(self, ctx: WorkerContext) -> JointState:
        """Wait for the commanded motion to end; the joint state is published as it starts (moving) and
        when it has ended."""
        links = self._need_links()
        start = links.robot.joint_state
        if start is not None:
            self._publish_joints(ctx, start, moving=True)
        low = self.supply_min_kPa
        t0 = time.time()
        # Idle again, or the supply fell below the minimum while it moved (then STOP at once).
        js = links.robot.wait_for_joint_state(
            lambda s: s.received_at > t0 and (not s.moving or s.supply_kPa < low),
            timeout_s=self.config.motion_timeout_s)
        if js.supply_kPa < low:
            if js.moving:
                links.robot.set_state("STOP")
            self._motion_end = time.time()
            self._publish_joints(ctx, js, moving=js.moving)
            raise SupplyPressureLow(js.supply_kPa, low, during_motion=True)
        self._motion_end = time.time()
        self._publish_joints(ctx, js, moving=js.moving)
        return js

    @property
    def supply_min_kPa(self) -> float:
        """The supply below which the robot is not moved (``ProcedureConfig.supply_min_kPa``, else the model's)."""
        c = self.config.supply_min_kPa
        return self.model_config.stepper.motion_supply_min_kPa if c is None else float(c)

    def _require_supply(self) -> None:
        """Raise SupplyPressureLow if the newest JOINT_STATE's supply is below the minimum (before a motion)."""
        js = self._need_links().robot.joint_state
        if js is not None and js.supply_kPa < self.supply_min_kPa:
            raise SupplyPressureLow(js.supply_kPa, self.supply_min_kPa, during_motion=False)

    def _publish_joints(self, ctx: WorkerContext, js: JointState, *, moving: bool) -> None:
        guide = tip = None
        q = self.robot_model.from_steps(js.q)
        if self.T_patient_robot is not None:
            guide = transform_points(self.T_patient_robot, self.robot_model.guide_pose(q)[:3, 3]).tolist()
            tip = transform_points(self.T_patient_robot, self.robot_model.needle_tip(q)).tolist()
        ctx.publish(ev.JointState(q_steps=list(js.q), moving=moving, supply_kPa=js.supply_kPa,
                                  supply_min_kPa=self.supply_min_kPa,
                                  needle_entry_patient=guide, needle_tip_patient=tip, insertion_mm=float(q[-1])))

    def _believed_needle(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(guide tip, unit needle direction, needle tip) in patient mm from the FK of the believed joints."""
        links = self._need_links()
        assert self.T_patient_robot is not None
        js = links.robot.joint_state
        if js is None:
            raise RobotError("no JOINT_STATE from the controller")
        q = self.robot_model.from_steps(js.q)
        guide = self.robot_model.guide_pose(q)
        g = transform_points(self.T_patient_robot, guide[:3, 3])
        d = transform_vectors(self.T_patient_robot, guide[:3, 2])
        tip = transform_points(self.T_patient_robot, self.robot_model.needle_tip(q))
        return g, d, tip

    def _gap_to_skin_mm(self) -> float:
        """Distance from the believed needle tip to the skin along the needle (0 if already in tissue)."""
        _, d, tip = self._believed_needle()
        skin = self._skin(tip, d)
        if skin is None:
            raise RequestError("the planned needle path never enters tissue in the pre-op volume")
        return float((skin - tip) @ d)

    def _after_motion(self, guide_moved: bool = False) -> None:
        self._still_tips.clear()
        self._interim_holds = 0
        if guide_moved:
            self._prior_plane_holds = 0
            self._final_positions = []
            self._depth_marks = []
        self._final_looks = 0
        if self.tracker is not None:
            self.tracker.update_prior(self._prior(), guide_moved=guide_moved)
            if self.links is not None:
                self.links.stream.drain()

    def _prior(self) -> NeedlePrior:
        """The tracker's kinematic prior: the believed FK needle, entering at the skin of the pre-op volume."""
        g, d, tip = self._believed_needle()
        skin = self._skin(g, d)
        entry = skin if skin is not None else g
        depth = max(float((tip - entry) @ d), 0.0)
        return NeedlePrior(entry, d, depth, lateral_sigma_mm=5.0, inserted_mm=self._inserted_mm)

    def _skin(self, start: FloatArray, direction: FloatArray) -> FloatArray | None:
        if self.volume is None:
            return None
        return skin_entry(self.volume, start, direction, threshold=self._tissue_thr)

    def _tracker_config(self) -> TrackerConfig:
        if self.config.tracker is not None:
            return self.config.tracker
        from tracker_core.tracking import PlannerConfig

        return TrackerConfig(planner=PlannerConfig(cross_section_mode=self.config.cross_section_mode),  # type: ignore[arg-type]
                             prior_direction_sigma_deg=self.config.fk_direction_sigma_deg,
                             axis_in_plane_fusion=self.config.axis_in_plane_fusion,
                             fit_width_tilt=self.config.fit_width_tilt,
                             cross_section_sigma_mm=self.config.centre_sigma_mm)

    def _load_segmenter(self) -> Any:
        if self._segmenter is None:
            from tracker_core.segmentation import load_segmenter

            self._segmenter = load_segmenter(self.config.segmenter)
        return self._segmenter

    def refiner_for(self, kind: str, segmenter: Any) -> Any:
        """The ``kind`` ("tip" or "centre") refiner for ``segmenter`` (see ``ProcedureConfig.tip_refiner``), or
        None with the reason in :attr:`refiner_notes`. One the configuration names explicitly that cannot be used
        is an error."""
        from tracker_core.segmentation import SegmenterError, load_centre_refiner, load_tip_refiner

        if kind not in ("tip", "centre"):
            raise ValueError(f"refiner kind must be 'tip' or 'centre', got {kind!r}")
        choice = self.config.tip_refiner if kind == "tip" else self.config.centre_refiner
        without = "the offset table alone" if kind == "tip" else "the masks' centroids"
        self.refiner_notes.pop(kind, None)
        if choice == "none":
            self.refiner_notes[kind] = f"{kind} refiner off (ProcedureConfig.{kind}_refiner = 'none'): {without}"
            return None
        if self._refiners[kind] is None:
            self._refiners[kind] = (load_tip_refiner if kind == "tip" else load_centre_refiner)(choice)
        ref = self._refiners[kind]
        seg_sha = getattr(segmenter, "weights_sha256", None)
        if seg_sha == ref.segmenter_sha256:
            return ref
        why = (f"the {kind} refiner {ref.name} was trained for the segmenter with SHA-256 "
               f"{ref.segmenter_sha256[:12]}…, not for {getattr(segmenter, 'name', type(segmenter).__name__)}"
               + (f" ({seg_sha[:12]}…)" if seg_sha else ""))
        if choice is not None:
            raise SegmenterError(why)
        self.refiner_notes[kind] = f"{why}: {without}"
        return None

    def _apply_geometry(self) -> None:
        """Point the slice groups at what the tracker wants next. When only the refined slice is needed,
        every group gets the refined plane, so a refined frame arrives with every acquisition."""
        links, tracker = self.links, self.tracker
        assert links is not None and tracker is not None
        acqs = tracker.next_acquisitions()
        if not acqs:
            return
        c = tracker.config
        wanted: dict[int, tuple[SlicePose, int]] = {}
        for a in acqs:
            wanted[a.group] = (a.pose, a.group)
        if all(a.group == c.refined_group for a in acqs):
            pose = acqs[0].pose
            wanted = {g: (pose, c.refined_group) for g in (c.entry_group, c.tip_group, c.refined_group)}
        for g, (pose, role) in wanted.items():
            hist = self._assigned.setdefault(g, [])
            if hist and hist[-1][1] == role and hist[-1][0].allclose(pose, atol=1e-3):
                continue
            applied = links.scanner.set_slice_pose(g, pose)
            hist.append((applied, role))
            del hist[:-4]

    def _tracker_group(self, frame: ScannerFrame) -> int:
        """Which tracker role a frame plays: the role of the latest assignment of its group whose plane it
        shows (frames acquired before a change carry the older plane)."""
        g = frame.slice_group_index
        for pose, role in reversed(self._assigned.get(g, [])):
            same_plane = abs(float(pose.normal @ frame.pose.normal)) > 0.9998 and \
                abs(float((frame.pose.position - pose.position) @ pose.normal)) < 0.5
            if same_plane:
                return role
        return g

    def _need_links(self) -> _Links:
        if self.links is None:
            raise RequestError("not connected")
        return self.links

    def _need_plan_inputs(self) -> tuple[FloatArray, FloatArray]:
        if self.T_patient_robot is None:
            raise RequestError("robot not registered")
        if self.target_patient is None:
            raise RequestError("no target")
        return self.T_patient_robot, self.target_patient

    def _fault(self, ctx: WorkerContext, source: str, reason: str, fatal: bool = True) -> None:
        ctx.publish(ev.Fault(source=source, reason=reason, fatal=fatal))

    def _end_safely(self, ctx: WorkerContext, source: str, reason: str, fatal: bool = True) -> None:
        """Stop the robot and the scan, then ABORTED with the reason (nothing recorded is lost)."""
        links = self.links
        if fatal:
            self._fault(ctx, source, reason)
        if links is not None:
            try:
                links.robot.set_state("STOP")
            except RobotError as exc:
                log.error("robot STOP failed (%s); sending EMERGENCY", exc)
                try:
                    links.robot.emergency()
                except RobotError as exc2:
                    self._fault(ctx, "robot", f"robot unreachable for STOP and EMERGENCY: {exc2}")
            try:
                links.scanner.stop()
            except ScannerError as exc:
                log.warning("scanner stop failed: %s", exc)
        self.outcome = f"aborted: {reason}"
        ctx.set_state(State.ABORTED, reason)
        ctx.publish(ev.ProcedureEnded(outcome=self.outcome, summary=self.summary()))

    def summary(self) -> dict[str, Any]:
        le = self.last_estimate
        return {
            "n_updates": self.n_updates, "n_corrections": self.n_corrections, "n_retractions": self.n_retractions,
            "n_pullbacks": self.n_pullbacks, "n_reorients_redone": self.n_reorients_redone,
            "n_insertion_rerefs": self.n_insertion_rerefs,
            "n_retraction_waits": self.n_retraction_waits,
            "n_retraction_waits_overturned": self.n_retraction_waits_overturned,
            "n_frames_skipped": self.n_frames_skipped,
            "n_tip_retreats": 0 if self.tracker is None else self.tracker.tip_retreats_total,
            "n_tip_backoffs": 0 if self.tracker is None else self.tracker.tip_backoffs_total,
            "n_tip_sections_refused": 0 if self.tracker is None else self.tracker.tip_sections_refused_total,
            "n_entry_advances": 0 if self.tracker is None else self.tracker.entry_advances_total,
            "n_kinematic_tips": self.n_kinematic_tips,
            # Slices the learned refiners could not read (the tip's table offset / the mask's centroid was used).
            "n_tip_refiner_failures": 0 if self.tracker is None else self.tracker.tip_refiner_failures,
            "n_centre_refiner_failures": 0 if self.tracker is None else self.tracker.centre_refiner_failures,
            "final_tip_patient_mm": None if le is None else le.tip_patient,
            "target_patient_mm": None if self.target_patient is None else self.target_patient.tolist(),
            "final_tip_to_target_mm": None if le is None else le.tip_to_target_mm,
            "procedure_time_s": time.time() - self.started_at,
        }
