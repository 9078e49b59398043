"""What the console shows, kept up to date from the worker's events (no viser here).

The worker calls :meth:`ConsoleModel.on_event` from its own thread; that must stay cheap, so it only stores
the latest value of each kind under a lock and bumps a version counter. The UI's refresh thread takes a
:meth:`snapshot` at ≤ 5 Hz and pushes what changed to the browser. Frames keep only the newest per slice
group, so a slow browser skips stale frames instead of queueing them.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from console.worker import State
from console.worker import events as ev

#: Slice groups of the three-slice tracker (docs: access-i.md).
GROUP_NAMES = {0: "entry axial", 1: "tip axial", 2: "refined oblique"}


@dataclass(frozen=True)
class LogLine:
    t_unix_s: float
    kind: str
    text: str
    level: str = "info"
    """``info``, ``warn`` (refusals) or ``error`` (faults)."""


@dataclass(frozen=True)
class Snapshot:
    """An immutable view of the model at one moment (safe to read without the lock)."""

    version: int
    state: State
    state_reason: str
    connection: ev.ConnectionInfo | None
    progress: dict[str, ev.Progress]
    volume: Any
    volume_version: int
    registration: ev.RegistrationDone | None
    target: ev.TargetSet | None
    plan: ev.PlanReady | None
    joints: ev.JointState | None
    frames: dict[int, ev.FrameReceived]
    frame_versions: dict[int, int]
    estimate: ev.NeedleEstimate | None
    correction: ev.CorrectionApplied | None
    ended: ev.ProcedureEnded | None
    history_t_s: tuple[float, ...]
    history_tip_to_target_mm: tuple[float, ...]
    history_confidence: tuple[float, ...]
    correction_t_s: tuple[float, ...]
    correction_mm: tuple[float, ...]
    last_refusal: ev.RequestRefused | None
    log: tuple[LogLine, ...]
    counts: dict[str, int]


def _describe(e: ev.Event) -> tuple[str, str]:
    """Operator-facing one-line text and level for the log."""
    if isinstance(e, ev.StateChanged):
        return f"state {e.old} → {e.new}" + (f" ({e.reason})" if e.reason else ""), "info"
    if isinstance(e, ev.RequestRefused):
        return f"{e.request} refused: {e.reason}", "warn"
    if isinstance(e, ev.Fault):
        return f"FAULT [{e.source}] {e.reason}", "error"
    if isinstance(e, ev.RequestDone):
        return f"{e.request} done", "info"
    if isinstance(e, ev.RegistrationDone):
        return f"registration RMS {e.rms_mm:.2f} mm over {len(e.residuals_mm)} fiducials", "info"
    if isinstance(e, ev.TargetSet):
        t = ", ".join(f"{x:.1f}" for x in e.target_patient)
        return f"target set at ({t}) mm LPS" + (" with entry" if e.entry_patient else ""), "info"
    if isinstance(e, ev.PlanReady):
        return ("plan reachable" if e.reachable else f"plan NOT reachable: {e.reason}"), (
            "info" if e.reachable else "warn")
    if isinstance(e, ev.CorrectionApplied):
        return f"correction: {e.action} (predicted miss {e.predicted_miss_mm:.1f} mm)", "info"
    if isinstance(e, ev.FinalApproach):
        return f"final approach: {e.decision} ({e.reason})", "info"
    if isinstance(e, ev.ProcedureEnded):
        return f"procedure ended: {e.outcome}", "info"
    if isinstance(e, ev.VolumeReady):
        return f"volume ready {e.shape_kji} [k,j,i], {e.orientation}", "info"
    return e.kind, "info"


#: Events not written to the on-screen log (too frequent).
_QUIET = (ev.FrameReceived, ev.NeedleEstimate, ev.JointState, ev.Progress)
_URGENT = (ev.StateChanged, ev.RequestRefused, ev.Fault, ev.ProcedureEnded)


class ConsoleModel:
    """Thread-safe store of the latest state, fed by :meth:`on_event` (subscribe it to the worker)."""

    def __init__(self, history: int = 600, log_lines: int = 200) -> None:
        self._lock = threading.Lock()
        self._version = 0
        self._t0 = time.time()
        self._state = State.IDLE
        self._state_reason = ""
        self._connection: ev.ConnectionInfo | None = None
        self._progress: dict[str, ev.Progress] = {}
        self._volume: Any = None
        self._volume_version = 0
        self._registration: ev.RegistrationDone | None = None
        self._target: ev.TargetSet | None = None
        self._plan: ev.PlanReady | None = None
        self._joints: ev.JointState | None = None
        self._frames: dict[int, ev.FrameReceived] = {}
        self._frame_versions: dict[int, int] = {}
        self._estimate: ev.NeedleEstimate | None = None
        self._correction: ev.CorrectionApplied | None = None
        self._ended: ev.ProcedureEnded | None = None
        self._hist_t: deque[float] = deque(maxlen=history)
        self._hist_d: deque[float] = deque(maxlen=history)
        self._hist_c: deque[float] = deque(maxlen=history)
        self._corr_t: deque[float] = deque(maxlen=history)
        self._corr_mm: deque[float] = deque(maxlen=history)
        self._last_refusal: ev.RequestRefused | None = None
        self._log: deque[LogLine] = deque(maxlen=log_lines)
        self._counts: dict[str, int] = {}
        self._pending_notices: list[ev.Event] = []
        self._changed = threading.Event()
        self._urgent = threading.Event()

    @property
    def changed(self) -> threading.Event:
        """Set whenever an event arrives (the refresh thread waits on it)."""
        return self._changed

    @property
    def urgent(self) -> threading.Event:
        """Set by what the operator must see at once — a state change, a refusal, a fault, the end — so the
        refresh thread does not wait for its next turn."""
        return self._urgent

    def on_event(self, e: ev.Event) -> None:
        """Store ``e`` (called from the worker's thread; cheap, never blocks on the UI)."""
        with self._lock:
            self._version += 1
            self._counts[e.kind] = self._counts.get(e.kind, 0) + 1
            if isinstance(e, ev.StateChanged):
                self._state = State(e.new)
                self._state_reason = e.reason
                if self._state is State.IDLE:
                    self._ended = None
            elif isinstance(e, ev.ConnectionInfo):
                self._connection = e
            elif isinstance(e, ev.Progress):
                self._progress[e.task] = e
            elif isinstance(e, ev.VolumeReady):
                self._volume = e.volume
                self._volume_version += 1
            elif isinstance(e, ev.RegistrationDone):
                self._registration = e
            elif isinstance(e, ev.TargetSet):
                self._target = e
                self._plan = None
            elif isinstance(e, ev.PlanReady):
                self._plan = e
            elif isinstance(e, ev.JointState):
                self._joints = e
            elif isinstance(e, ev.FrameReceived):
                # Keyed by the role the frame played: the entry and tip views keep their last cross-section
                # while refined-only updates send the refined plane through every slice group.
                key = e.group if e.role is None else e.role
                self._frames[key] = e
                self._frame_versions[key] = self._frame_versions.get(key, 0) + 1
            elif isinstance(e, ev.NeedleEstimate):
                self._estimate = e
                self._hist_t.append(e.t_unix_s - self._t0)
                self._hist_d.append(float(e.tip_to_target_mm))
                self._hist_c.append(float(e.confidence))
            elif isinstance(e, ev.CorrectionApplied):
                self._correction = e
                self._corr_t.append(e.t_unix_s - self._t0)
                self._corr_mm.append(float(e.detail.get("correction_mm", e.predicted_miss_mm)))
            elif isinstance(e, ev.ProcedureEnded):
                self._ended = e
            elif isinstance(e, ev.RequestRefused):
                self._last_refusal = e
                self._pending_notices.append(e)
            elif isinstance(e, ev.Fault):
                self._pending_notices.append(e)
            if not isinstance(e, _QUIET):
                text, level = _describe(e)
                self._log.append(LogLine(e.t_unix_s, e.kind, text, level))
        if isinstance(e, _URGENT):
            self._urgent.set()
        self._changed.set()

    def take_notices(self) -> list[ev.Event]:
        """Refusals and faults since the last call (each is shown once, as a notification)."""
        with self._lock:
            out, self._pending_notices = self._pending_notices, []
        return out

    def snapshot(self) -> Snapshot:
        with self._lock:
            return Snapshot(
                version=self._version, state=self._state, state_reason=self._state_reason,
                connection=self._connection, progress=dict(self._progress), volume=self._volume,
                volume_version=self._volume_version, registration=self._registration, target=self._target,
                plan=self._plan, joints=self._joints, frames=dict(self._frames),
                frame_versions=dict(self._frame_versions), estimate=self._estimate,
                correction=self._correction, ended=self._ended,
                history_t_s=tuple(self._hist_t), history_tip_to_target_mm=tuple(self._hist_d),
                history_confidence=tuple(self._hist_c), correction_t_s=tuple(self._corr_t),
                correction_mm=tuple(self._corr_mm), last_refusal=self._last_refusal, log=tuple(self._log),
                counts=dict(self._counts))


def kinematic_needle(s: Snapshot) -> tuple[np.ndarray, np.ndarray] | None:
    """The robot's own (forward-kinematics) idea of the needle as (hub-side point, tip), patient mm.

    Uses the joint-state event's FK fields when the procedure provides them (``needle_entry_patient`` /
    ``needle_tip_patient``); otherwise the planned entry and direction with the insertion depth the
    joint state reports (``insertion_mm``), if any. None when neither is known.
    """
    j = s.joints
    if j is not None:
        e = getattr(j, "needle_entry_patient", None)
        t = getattr(j, "needle_tip_patient", None)
        if e is not None and t is not None:
            return np.asarray(e, dtype=np.float64), np.asarray(t, dtype=np.float64)
    if s.plan is not None and s.plan.reachable:
        depth = getattr(j, "insertion_mm", None) if j is not None else None
        if depth is None:
            return None
        e = np.asarray(s.plan.entry_patient, dtype=np.float64)
        d = np.asarray(s.plan.direction_patient, dtype=np.float64)
        d = d / (np.linalg.norm(d) or 1.0)
        return e, e + float(depth) * d
    return None


__all__ = ["GROUP_NAMES", "ConsoleModel", "LogLine", "Snapshot", "kinematic_needle"]
