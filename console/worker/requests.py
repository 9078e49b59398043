"""Immutable requests to the procedure worker (the only way the UI or headless mode acts)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _vec(v: object, name: str) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected 3 finite coordinates in patient LPS mm, got {v!r}")
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass(frozen=True)
class Request:
    """Base class; ``kind`` is the class name (used by the state table and the log)."""

    @property
    def kind(self) -> str:
        return type(self).__name__


@dataclass(frozen=True)
class Connect(Request):
    """Connect scanner and robot, register with the scanner and take host control."""


@dataclass(frozen=True)
class AcquireVolume(Request):
    """Run the 3D TrueFISP template and assemble the pre-op volume."""


@dataclass(frozen=True)
class Register(Request):
    """Find the robot's fiducials in the pre-op volume and compute T_patient_robot."""

    max_rms_mm: float = 1.0
    """Refuse a registration whose fiducial RMS residual exceeds this."""


@dataclass(frozen=True)
class SetTarget(Request):
    """The lesion target (and optionally a skin entry point), patient LPS mm."""

    target_patient: tuple[float, float, float]
    entry_patient: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "target_patient", _vec(self.target_patient, "target_patient"))
        if self.entry_patient is not None:
            object.__setattr__(self, "entry_patient", _vec(self.entry_patient, "entry_patient"))


@dataclass(frozen=True)
class Plan(Request):
    """Inverse kinematics and reachability for the current target."""


@dataclass(frozen=True)
class Move(Request):
    """Move the needle guide to the planned joint set-point."""


@dataclass(frozen=True)
class InitialInsert(Request):
    """Insert the needle by ``depth_mm`` (the paper's 10 mm) so that it becomes visible."""

    depth_mm: float = 10.0


@dataclass(frozen=True)
class StartTracking(Request):
    """Start (or resume) the three-slice tracking and correction loop."""


@dataclass(frozen=True)
class PauseTracking(Request):
    """Pause tracking; the robot holds."""


@dataclass(frozen=True)
class StopTracking(Request):
    """Stop tracking and end the procedure safely (ABORTED with reason 'operator stop')."""


@dataclass(frozen=True)
class InsertStep(Request):
    """Manual insertion step (negative retracts)."""

    depth_mm: float = 5.0


@dataclass(frozen=True)
class Retract(Request):
    """Retract the needle by ``depth_mm``."""

    depth_mm: float = 10.0


@dataclass(frozen=True)
class Replan(Request):
    """Re-run IK from the current state (after a retraction or a new target)."""


@dataclass(frozen=True)
class Reset(Request):
    """After EMERGENCY, an abort or the end: close the links and start over from IDLE (the robot controller
    stays in EMERGENCY / STOP until the next Connect sends START_UP)."""


@dataclass(frozen=True)
class Abort(Request):
    """Stop safely with a reason."""

    reason: str = "operator abort"


@dataclass(frozen=True)
class Emergency(Request):
    """EMERGENCY: stop all motion now. Admitted in every state; handled ahead of the queue."""

    reason: str = "operator EMERGENCY"


@dataclass(frozen=True)
class Shutdown(Request):
    """Stop the worker thread (after making the robot safe)."""

    options: dict[str, object] = field(default_factory=dict, compare=False)
