"""A procedure double for the console's browser tests (until ``console.worker.procedure.BiopsyProcedure``
lands): it implements the worker's ``Procedure`` protocol and publishes realistic events built from the
real simulator pieces in the tree —

* the pre-op volume is ``tracker_core.mrsim.MRSimulator.volume`` of the breast phantom (with fiducials);
* every tracking frame is ``MRSimulator.slice`` (bSSFP, physics-based needle artifact) at a cross-section
  through the needle's entry / tip and a refined slice containing the needle;
* the masks come from the real classical segmenter (``tracker_core.segmentation``).

What is NOT real here (a stand-in, documented so nobody mistakes it): the robot's kinematics (a straight
needle along the planned line with a simulated lateral drift, "skipped steps"), the registration
residuals (small random numbers) and the needle estimate (simulator truth plus 0.3 mm noise).
"""

from __future__ import annotations

import multiprocessing
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from console.worker import RequestError, State, WorkerContext
from console.worker import events as ev
from console.worker import requests as rq
from tracker_core.geometry import SlicePose
from tracker_core.mrsim import MRSimulator, Needle, Phantom

FIDUCIALS = np.array([[-70.0, -62.0, 45.0], [70.0, -62.0, 45.0], [-70.0, -62.0, -45.0], [70.0, -62.0, -40.0]])
APPROACH = np.array([-0.35, 1.0, -0.25]) / np.linalg.norm([-0.35, 1.0, -0.25])
MAX_DEPTH_MM = 110.0
MAX_ANGLE_DEG = 40.0
REACHED_MM = 2.0


_CHILD: dict[str, Any] = {}


def _child_init(seed: int) -> None:
    """In the simulation process: the same phantom and simulator as the parent, and the segmenter."""
    from tracker_core.segmentation import load_segmenter

    _CHILD["sim"] = MRSimulator(Phantom.breast(seed=seed))
    _CHILD["seg"] = load_segmenter("classical")


def _child_slice(position: np.ndarray, normal: np.ndarray, read_hint: np.ndarray | None, entry: np.ndarray,
                 tip: np.ndarray, shape: tuple[int, int], spacing: tuple[float, float], kind: str
                 ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    pose = SlicePose.from_normal(position, normal, read_hint=read_hint)
    res = _CHILD["sim"].slice(pose, Needle.from_entry(entry, tip), shape=shape, spacing=spacing)
    dets = _CHILD["seg"].segment(res.image, kind)
    return res.image, res.T_patient_pixel, [np.asarray(d.mask, dtype=bool) for d in dets[:1]]


@dataclass(frozen=True, kw_only=True)
class JointStateFK(ev.JointState):
    """Joint state with the forward-kinematics needle (the fields ``console.ui.model.kinematic_needle`` reads)."""

    needle_entry_patient: list[float] | None = None
    needle_tip_patient: list[float] | None = None
    insertion_mm: float | None = None


class ProcedureDouble:
    """See the module docstring. ``slice_shape``/``slice_spacing`` size the tracking slices.

    ``out_of_process=True`` simulates the tracking slices in a child process, as a real scanner is another
    machine: numpy calls such as ``bincount`` hold the GIL for hundreds of ms, and in-process they would
    stall the console's websocket loop (measured: acknowledgements delayed until the slice was done).
    """

    def __init__(self, *, seed: int = 0, slice_shape: tuple[int, int] = (96, 96),
                 slice_spacing: tuple[float, float] = (1.5, 1.5), advance_mm: float = 6.0,
                 frame_pause_s: float = 0.0, volume_spacing_mm: float = 2.0, out_of_process: bool = False) -> None:
        self.rng = np.random.default_rng(seed)
        self.phantom = Phantom.breast(seed=seed)
        self.sim = MRSimulator(self.phantom)
        self.slice_shape = slice_shape
        self.slice_spacing = slice_spacing
        self.advance_mm = advance_mm
        self.frame_pause_s = frame_pause_s
        self.volume_spacing_mm = volume_spacing_mm
        self._segmenter = None
        self._lock = threading.Lock()
        self._halted = False
        self.target: np.ndarray | None = None
        self.entry: np.ndarray | None = None
        self.direction: np.ndarray | None = None
        self.q_plan: list[int] = []
        self.depth_mm = 0.0
        self.drift = np.zeros(3)
        self._group = 0
        self._last_update = 0.0
        self._pool: ProcessPoolExecutor | None = None
        if out_of_process:
            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_child_init, initargs=(seed,))

    # ------------------------------------------------------------------ helpers
    @property
    def lesion_center(self) -> np.ndarray:
        assert self.phantom.lesion is not None
        return np.asarray(self.phantom.lesion.center_patient, dtype=np.float64)

    def _segment(self, image: np.ndarray, kind: str) -> list[np.ndarray]:
        if self._segmenter is None:
            from tracker_core.segmentation import load_segmenter
            self._segmenter = load_segmenter("classical")  # type: ignore[assignment]
        dets = self._segmenter.segment(image, kind)  # type: ignore[attr-defined]
        return [np.asarray(d.mask, dtype=bool) for d in dets[:1]]

    def _true_tip(self) -> np.ndarray:
        assert self.entry is not None and self.direction is not None
        return self.entry + self.depth_mm * self.direction + self.drift * self.depth_mm

    def _fk_tip(self) -> np.ndarray:
        assert self.entry is not None and self.direction is not None
        return self.entry + self.depth_mm * self.direction

    def _joint_state(self, ctx: WorkerContext, moving: bool, q: list[int] | None = None) -> None:
        fk = None if self.entry is None else (self.entry.tolist(), self._fk_tip().tolist())
        ctx.publish(JointStateFK(q_steps=list(q if q is not None else self.q_plan), moving=moving, supply_kPa=600.0,
                                 needle_entry_patient=None if fk is None else fk[0],
                                 needle_tip_patient=None if fk is None else fk[1],
                                 insertion_mm=self.depth_mm))

    def _check(self) -> None:
        with self._lock:
            if self._halted:
                raise RequestError("robot halted by EMERGENCY")

    # ------------------------------------------------------------------ Procedure protocol
    def handle(self, request: rq.Request, ctx: WorkerContext) -> None:
        if isinstance(request, rq.Connect):
            ctx.publish(ev.ConnectionInfo(
                scanner={"name": "Simulated 1.5 T (mrsim)", "version": "Access-i 1.3 (double)",
                         "url": "https://127.0.0.1:7787", "host_control": True, "latency_ms": 1.4},
                robot={"name": "Sunram7-like (double)", "version": "igtl 3", "url": "igtl://127.0.0.1:18944",
                       "supply_kPa": 600.0, "latency_ms": 0.8}))
            ctx.set_state(State.CONNECTED, "scanner and robot connected")
        elif isinstance(request, rq.AcquireVolume):
            for k in range(1, 5):
                ctx.publish(ev.Progress(task="volume", fraction=k / 5, message=f"slab {k}/5"))
                time.sleep(0.05)
            vol = self.sim.volume(fiducials_patient=FIDUCIALS, spacing_mm=self.volume_spacing_mm)
            ctx.publish(ev.Progress(task="volume", fraction=1.0, message="done"))
            ctx.publish(ev.VolumeReady(shape_kji=tuple(vol.array.shape), spacing_mm=tuple(vol.spacing.tolist()),
                                       orientation=vol.orientation, T_patient_voxel=vol.T_patient_voxel.tolist(),
                                       volume=vol))
            ctx.set_state(State.VOLUME_ACQUIRED)
        elif isinstance(request, rq.Register):
            res = self.rng.uniform(0.15, 0.5, len(FIDUCIALS))
            rms = float(np.sqrt(np.mean(res ** 2)))
            if rms > request.max_rms_mm:
                raise RequestError(f"registration RMS {rms:.2f} mm exceeds {request.max_rms_mm:.2f} mm")
            ctx.publish(ev.RegistrationDone(T_patient_robot=np.eye(4).tolist(), rms_mm=rms,
                                            residuals_mm=res.tolist(), fiducials_patient=FIDUCIALS.tolist()))
            ctx.set_state(State.REGISTERED, f"RMS {rms:.2f} mm")
        elif isinstance(request, rq.SetTarget):
            t = np.asarray(request.target_patient)
            if not bool(self.phantom.contains(t[None, :])[0]):
                raise RequestError(f"target {np.round(t, 1).tolist()} mm is outside the breast")
            self.target = t
            self.entry = None if request.entry_patient is None else np.asarray(request.entry_patient)
            ctx.publish(ev.TargetSet(target_patient=t.tolist(),
                                     entry_patient=None if self.entry is None else self.entry.tolist()))
            ctx.set_state(State.TARGET_SET)
        elif isinstance(request, (rq.Plan, rq.Replan)):
            self._plan(ctx)
        elif isinstance(request, rq.Move):
            self._check()
            for k in range(1, 4):
                self._check()
                self._joint_state(ctx, True, [round(q * k / 3) for q in self.q_plan])
                time.sleep(0.05)
            self._joint_state(ctx, False)
            ctx.set_state(State.ALIGNED, "needle guide at the planned pose")
        elif isinstance(request, rq.InitialInsert):
            self._check()
            self.depth_mm = float(request.depth_mm)
            self.drift = np.zeros(3)
            self._joint_state(ctx, False)
            ctx.set_state(State.INSERTED, f"{request.depth_mm:g} mm inserted")
        elif isinstance(request, rq.StartTracking):
            ctx.set_state(State.TRACKING)
        elif isinstance(request, rq.PauseTracking):
            ctx.set_state(State.PAUSED, "operator pause")
        elif isinstance(request, rq.StopTracking):
            ctx.set_state(State.ABORTED, "operator stop")
            ctx.publish(ev.ProcedureEnded(outcome="aborted: operator stop"))
        elif isinstance(request, rq.InsertStep):
            self._check()
            self.depth_mm = max(0.0, self.depth_mm + float(request.depth_mm))
            self._joint_state(ctx, False)
        elif isinstance(request, rq.Retract):
            self._check()
            self.depth_mm = max(0.0, self.depth_mm - float(request.depth_mm))
            self._joint_state(ctx, False)
        elif isinstance(request, rq.Abort):
            ctx.set_state(State.ABORTED, request.reason)
        else:
            raise RequestError(f"{request.kind} is not supported by the procedure double")

    def _plan(self, ctx: WorkerContext) -> None:
        if self.target is None:
            raise RequestError("no target")
        t = self.target
        if self.entry is not None:
            d = t - self.entry
            d = d / np.linalg.norm(d)
            entry = self.entry
        else:
            d = APPROACH
            s = np.arange(0.0, 200.0, 0.5)
            pts = t[None, :] - s[:, None] * d[None, :]
            inside = self.phantom.contains(pts)
            outside = np.flatnonzero(~inside)
            entry = pts[outside[0]] if len(outside) else pts[-1]
        depth = float(np.linalg.norm(t - entry))
        angle = float(np.degrees(np.arccos(np.clip(d @ APPROACH, -1.0, 1.0))))
        reason = ""
        if depth > MAX_DEPTH_MM:
            reason = f"target is {depth:.0f} mm deep; the needle reaches {MAX_DEPTH_MM:.0f} mm"
        elif angle > MAX_ANGLE_DEG:
            reason = f"approach {angle:.0f}° off the robot axis exceeds the {MAX_ANGLE_DEG:.0f}° joint limit"
        q = [round(np.degrees(np.arctan2(d[0], d[1])) / 0.25), round(np.degrees(np.arcsin(d[2])) / 0.25),
             round(entry[0] / 0.1), round(entry[2] / 0.1), round(depth / 0.5)]
        ctx.publish(ev.PlanReady(reachable=not reason, reason=reason, q_steps=q, entry_patient=entry.tolist(),
                                 target_patient=t.tolist(), direction_patient=d.tolist(), rounding_error_mm=0.12))
        if reason:
            raise RequestError(f"not reachable: {reason}")
        self.entry, self.direction, self.q_plan = entry, d, q
        self.depth_mm = 0.0
        ctx.set_state(State.PLANNED)

    def step(self, ctx: WorkerContext) -> bool:
        """One tracking frame (groups 0, 1, 2 in turn); after the refined slice, an estimate and a correction."""
        with self._lock:
            if self._halted:
                return False
        assert self.entry is not None and self.direction is not None and self.target is not None
        d = self.direction
        tip = self._true_tip()
        needle = Needle.from_entry(self.entry - 5.0 * d, tip)
        g = self._group
        read_hint = None
        if g == 0:
            position, normal = self.entry + 3.0 * d, d
        elif g == 1:
            position, normal = tip - 2.0 * d, d
        else:
            n = np.cross(d, [0.0, 0.0, 1.0])
            position, normal, read_hint = 0.5 * (self.entry + tip), n / np.linalg.norm(n), d
        kind = "refined" if g == 2 else "axial"
        acquired = time.time()
        if self._pool is not None:
            image, T, masks = self._pool.submit(_child_slice, position, normal, read_hint, self.entry - 5.0 * d, tip,
                                                self.slice_shape, self.slice_spacing, kind).result()
        else:
            pose = SlicePose.from_normal(position, normal, read_hint=read_hint)
            res = self.sim.slice(pose, needle, shape=self.slice_shape, spacing=self.slice_spacing)
            image, T, masks = res.image, res.T_patient_pixel, self._segment(res.image, kind)
        if self.frame_pause_s:
            time.sleep(self.frame_pause_s)
        ctx.publish(ev.FrameReceived(group=g, acquired_at_s=acquired, received_at_s=time.time() + 0.004,
                                     T_patient_pixel=np.asarray(T).tolist(), image=image, masks=masks,
                                     score=0.9 if masks else None))
        self._group = (g + 1) % 3
        if g != 2:
            return True
        now = time.time()
        est_tip = tip + self.rng.normal(0.0, 0.3, 3)
        dist = float(np.linalg.norm(est_tip - self.target))
        ctx.publish(ev.NeedleEstimate(entry_patient=self.entry.tolist(), tip_patient=est_tip.tolist(),
                                      axis_patient=d.tolist(), confidence=0.93, movement="advancing",
                                      tip_to_target_mm=dist, processing_ms=38.0,
                                      update_period_s=None if not self._last_update else now - self._last_update))
        self._last_update = now
        if dist <= REACHED_MM:
            ctx.set_state(State.TARGET_REACHED, f"tip {dist:.1f} mm from the target")
            ctx.publish(ev.ProcedureEnded(outcome="reached", summary={"final_tip_to_target_mm": dist}))
            return True
        # correction: remove the drift the images show (robot re-referenced), then advance
        corr = float(np.linalg.norm(self.drift) * self.depth_mm)
        ctx.publish(ev.CorrectionApplied(action="reref" if corr > 0.5 else "continue", q_offset_steps=[1, -1, 0, 0, 0],
                                         predicted_miss_mm=corr, detail={"correction_mm": corr}))
        self.drift = self.rng.normal(0.0, 0.01, 3)
        self.drift -= (self.drift @ d) * d
        remaining = float(np.linalg.norm(self.target - self._fk_tip()))
        self.depth_mm += min(self.advance_mm, remaining)
        self._joint_state(ctx, False)
        return True

    def emergency(self, reason: str) -> None:
        with self._lock:
            self._halted = True

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
