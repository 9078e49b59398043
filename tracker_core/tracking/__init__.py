"""The three-slice tracker: slice planning, the axis from two cross-sections, movement analysis, the
pipelined per-update state machine, and the tip-offset calibration (docs/tracking.md).

Typical use (the worker)::

    tracker = ThreeSliceTracker(load_segmenter(), prior=NeedlePrior(entry, direction, depth_mm))
    for acq in tracker.next_acquisitions():       # (slice group, SlicePose, purpose)
        scanner.set_geometry(acq.group, acq.pose)
    event = tracker.on_frame(group, image, T_patient_pixel, acquired_at)
"""

from .axis_estimate import (
    AxisEstimate,
    CrossSectionObservation,
    axis_from_cross_sections,
    cross_section_centre,
)
from .movement import Movement, MovementConfig, MovementKind, analyse_movement
from .roi_gate import gate_cross_section, gate_refined, line_plane_intersection
from .slice_planner import (
    CrossSectionPlan,
    NeedleLine,
    PlannerConfig,
    PlanningError,
    SlicePlanner,
    plane_contains_line,
)
from .tip_offset_calibration import (
    DEFAULT_ANGLES_DEG,
    OffsetSample,
    calibrate_tip_offset,
    collect_offset_samples,
    table_from_samples,
)
from .tracker import (
    CENTRE_SIGMA_CENTROID_MM,
    CENTRE_SIGMA_REFINED_MM,
    Acquisition,
    AxisEvent,
    EstimateEvent,
    MissEvent,
    ThreeSliceTracker,
    TrackerConfig,
    TrackerError,
    TrackerEvent,
    UpdatePath,
)

__all__ = [
    "CENTRE_SIGMA_CENTROID_MM",
    "CENTRE_SIGMA_REFINED_MM",
    "DEFAULT_ANGLES_DEG",
    "Acquisition",
    "AxisEstimate",
    "AxisEvent",
    "CrossSectionObservation",
    "CrossSectionPlan",
    "EstimateEvent",
    "MissEvent",
    "Movement",
    "MovementConfig",
    "MovementKind",
    "NeedleLine",
    "OffsetSample",
    "PlannerConfig",
    "PlanningError",
    "SlicePlanner",
    "ThreeSliceTracker",
    "TrackerConfig",
    "TrackerError",
    "TrackerEvent",
    "UpdatePath",
    "analyse_movement",
    "axis_from_cross_sections",
    "calibrate_tip_offset",
    "collect_offset_samples",
    "cross_section_centre",
    "gate_cross_section",
    "gate_refined",
    "line_plane_intersection",
    "plane_contains_line",
    "table_from_samples",
]
