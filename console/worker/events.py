"""Typed events the worker publishes to subscribers (UI, procedure log, bridges).

Every event is a frozen dataclass with a monotonic sequence number and a wall-clock time stamp, and
serialises to one JSON object (``to_json``) for the append-only procedure log.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if hasattr(v, "value") and hasattr(v, "name") and not isinstance(v, type):  # Enum
        return v.value
    return v


@dataclass(frozen=True, kw_only=True)
class Event:
    seq: int = 0
    """Sequence number assigned by the worker (strictly increasing)."""
    t_unix_s: float = field(default_factory=time.time)
    """Wall-clock time of the event."""

    @property
    def kind(self) -> str:
        return type(self).__name__

    def to_json(self) -> dict[str, Any]:
        d = {f.name: _jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)
             if f.metadata.get("log", True)}
        d["event"] = self.kind
        return d


@dataclass(frozen=True, kw_only=True)
class StateChanged(Event):
    old: str
    new: str
    reason: str = ""


@dataclass(frozen=True, kw_only=True)
class RequestRefused(Event):
    request: str
    reason: str


@dataclass(frozen=True, kw_only=True)
class RequestDone(Event):
    request: str
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class Progress(Event):
    task: str
    fraction: float
    message: str = ""


@dataclass(frozen=True, kw_only=True)
class Fault(Event):
    source: str
    """``scanner``, ``robot``, ``tracker``, ``worker``."""
    reason: str
    fatal: bool = True


@dataclass(frozen=True, kw_only=True)
class ConnectionInfo(Event):
    scanner: dict[str, Any] = field(default_factory=dict)
    robot: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class VolumeReady(Event):
    shape_kji: tuple[int, int, int]
    spacing_mm: tuple[float, float, float]
    orientation: str
    T_patient_voxel: list[list[float]]
    volume: Any = field(default=None, metadata={"log": False}, repr=False)
    """The ``tracker_core.volume.Volume`` itself (not logged)."""


@dataclass(frozen=True, kw_only=True)
class RegistrationDone(Event):
    T_patient_robot: list[list[float]]
    rms_mm: float
    residuals_mm: list[float]
    fiducials_patient: list[list[float]]


@dataclass(frozen=True, kw_only=True)
class TargetSet(Event):
    target_patient: list[float]
    entry_patient: list[float] | None


@dataclass(frozen=True, kw_only=True)
class PlanReady(Event):
    reachable: bool
    reason: str
    q_steps: list[int]
    entry_patient: list[float]
    target_patient: list[float]
    direction_patient: list[float]
    rounding_error_mm: float


@dataclass(frozen=True, kw_only=True)
class JointState(Event):
    q_steps: list[int]
    """What the controller believes (step counting)."""
    moving: bool
    supply_kPa: float
    supply_min_kPa: float | None = None
    """The supply below which the procedure moves nothing (``ProcedureConfig.supply_min_kPa``), when known."""
    needle_entry_patient: list[float] | None = None
    """Needle-guide tip from forward kinematics of ``q_steps`` (patient LPS mm), once registered."""
    needle_tip_patient: list[float] | None = None
    """Needle tip from forward kinematics (patient LPS mm), once registered."""
    insertion_mm: float | None = None


@dataclass(frozen=True, kw_only=True)
class FrameReceived(Event):
    """A slice frame from the scanner. The image itself is not logged (``metadata log=False``)."""

    group: int
    acquired_at_s: float
    received_at_s: float
    T_patient_pixel: list[list[float]]
    image: Any = field(default=None, metadata={"log": False}, repr=False)
    masks: Any = field(default=None, metadata={"log": False}, repr=False)
    score: float | None = None
    role: int | None = None
    """The tracker role the frame played, as the slice group of that role (0 entry, 1 tip, 2 refined): in a
    refined-only update every group carries the refined plane, so ``group`` alone does not say what it shows.
    None: unknown (the frame's own group)."""


@dataclass(frozen=True, kw_only=True)
class NeedleEstimate(Event):
    entry_patient: list[float]
    tip_patient: list[float]
    axis_patient: list[float]
    confidence: float
    movement: str
    tip_to_target_mm: float
    processing_ms: float
    update_period_s: float | None = None
    refined_only: bool = False
    cycle_s: float = 0.0
    """Acquisition time spanned by the frames of this update (entry cross-section → refined slice for a full
    update; 0 for a refined-only one): a full update's period is this plus one slice's acquisition."""
    tip_source: str = "image"
    """``"image"`` or ``"kinematics"`` (the mask ran beyond where the needle can be; see TrackerConfig)."""
    tip_offset_source: str = "table"
    """Where the artifact-to-tip offset came from: ``"table"`` or ``"refiner"`` (the learned tip refiner)."""
    plane_from_prior: bool = False
    """Seen in a plane planned from the kinematics alone, before any image axis since the guide last moved
    (tracker_core EstimateEvent.plane_from_prior): shown, but not steered on."""
    interim: bool = False
    """From a refined slice that came before a full update's cross-sections (tracker_core EstimateEvent.interim):
    the orientation out of its plane is the previous update's; the loop holds for the cross-sections
    (ProcedureConfig.max_interim_holds) before it steers on such an estimate."""
    truth_tip_error_mm: float | None = None


@dataclass(frozen=True, kw_only=True)
class CorrectionApplied(Event):
    action: str
    """``continue``, ``reref``, ``replan``, ``retract``."""
    q_offset_steps: list[int] = field(default_factory=list)
    predicted_miss_mm: float = 0.0
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class FinalApproach(Event):
    """A decision of the final approach (the tip within one insertion step of the target), taken on the tips of
    the needle held still since its last motion."""

    decision: str
    """``look again`` (the tip not confirmed, or beside the target: the needle stays still), ``step`` (short of
    the target: insert), ``step beside`` (short of it, the tips beside it but the still needle's line within the
    tolerance: insert), ``reached``, ``pull back`` (beyond it: retract the overshoot along the line)."""
    to_go_mm: float | None = None
    """Insertion still to go by the confirmed tips (negative: beyond the target); None when not confirmed."""
    lateral_mm: float | None = None
    """Lateral miss of the confirmed tips (mm); None when not confirmed."""
    reason: str = ""


@dataclass(frozen=True, kw_only=True)
class ProcedureEnded(Event):
    outcome: str
    summary: dict[str, Any] = field(default_factory=dict)
