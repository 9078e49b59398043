"""Correction of skipped steps from the imaged needle, and the continue / re-plan / retract decision.

The controller only counts steps; the image shows where the needle really is. From an imaged needle
(entry point, tip and axis in patient mm) and the believed joint state, :func:`estimate_offsets` finds
the joint offsets ``Δ = q_real − q_believed`` (steps) by least squares over the joints the image can
observe. An imaged needle fixes 5 numbers (its line: 4, the tip along it: 1); moving the guide along the
needle while inserting less leaves the image unchanged, so that one combination is reported as
unobservable and kept at the believed value by a weak prior. Restricting the fit to the joints that
moved since the last trusted reference (``suspect_joints``: a joint that did not step cannot have lost
steps) usually removes it. The tip's depth along the needle is the image's least reliable number;
``CorrectionPolicy.tip_depth_weight`` (default 0) leaves it out of the fit, so joints are re-referenced from
the needle's line and the depth still to go is taken from the observation as it is.

:func:`plan_correction` then bounds the offsets (``max_correction_steps`` per joint per update, never
outside the limits) into ``REREF_`` set-points and predicts the tip path along the corrected needle:
within ``tolerance_mm`` of the target → continue; otherwise re-plan while the needle is not yet in
tissue, or retract ``retract_mm`` (10 mm) and re-orient. It refuses to act (``hold``) on a stale or
low-confidence observation, or one the model cannot explain. :func:`apply_correction` sends the plan.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import least_squares

from tracker_core.geometry import FloatArray, check_transform, invert_transform, transform_points, transform_vectors

from .kinematics import SerialNeedleRobot

if TYPE_CHECKING:
    from .client import RobotClient, Status

Decision = Literal["continue", "replan", "retract", "hold"]


@dataclass(frozen=True)
class NeedleObservation:
    """A needle seen in the images, patient LPS mm, with when and how sure."""

    entry_patient: FloatArray
    tip_patient: FloatArray
    #: Unit axis pointing from the entry into the patient (towards the tip).
    axis_patient: FloatArray
    #: Unix time (s) of the images the estimate comes from.
    timestamp_s: float
    #: Estimator confidence in [0, 1].
    confidence: float
    #: 1-σ position uncertainty of entry and tip (mm), weighting the fit.
    sigma_mm: float = 0.5

    def __post_init__(self) -> None:
        for name in ("entry_patient", "tip_patient", "axis_patient"):
            v = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"NeedleObservation.{name}: expected 3 finite numbers, got {v.tolist()}")
            object.__setattr__(self, name, v)
        n = float(np.linalg.norm(self.axis_patient))
        if n < 1e-9:
            raise ValueError("NeedleObservation.axis_patient: zero length")
        object.__setattr__(self, "axis_patient", self.axis_patient / n)
        if not 0.0 <= self.confidence <= 1.0:
            raise ValueError(f"NeedleObservation.confidence: must be in [0, 1], got {self.confidence}")
        if not self.sigma_mm > 0:
            raise ValueError(f"NeedleObservation.sigma_mm: must be > 0, got {self.sigma_mm}")


@dataclass(frozen=True)
class CorrectionPolicy:
    """Bounds and thresholds of the correction loop (mm, steps, s)."""

    #: Predicted tip path may miss the target by this much and the insertion continues.
    tolerance_mm: float = 2.0
    #: Retraction before re-orienting (the paper's rule).
    retract_mm: float = 10.0
    #: Up to this insertion depth the needle is not in tissue yet: re-plan without retracting.
    replan_max_depth_mm: float = 2.0
    #: Largest change of any joint's count in one update.
    max_correction_steps: int = 8
    #: Older observations are stale.
    max_age_s: float = 2.0
    min_confidence: float = 0.5
    #: RMS fit residual (mm) above which the observation does not fit the model: hold.
    max_fit_residual_mm: float = 2.0
    #: Largest set-point change of any guide joint in one re-plan / re-orientation (steps); the rest
    #: follows on later updates.
    max_reorient_steps: int = 40
    #: Prior 1-σ on each guide joint's offset (steps): keeps unobservable combinations at the believed value.
    prior_sigma_steps: float = 200.0
    #: Prior 1-σ on the insertion joint's offset (steps; the last joint). The image sees insertion only as
    #: the tip's depth along the needle, its least reliable number (a tip seen in part or merged with a dark
    #: structure is off by millimetres), while the insertion stepper only loses a few per cent of its steps
    #: to skipping: a weak prior here lets one bad tip re-reference the insertion by many steps, and the
    #: slices planned from it then lose the needle. 0: as weak as the guide joints.
    insertion_prior_sigma_steps: float = 4.0
    #: Weight of the tip's depth along the needle in the joint fit, relative to its lateral position (1: a
    #: point like any other; 0: the fit sees the needle's line only). The depth is the image's least reliable
    #: number, and with it in the fit a wrong depth moves whichever joints shift the needle along itself
    #: (insertion, or a guide joint near the needle's direction) by many steps. At 0 the joints are
    #: re-referenced from the line, and the depth the decision uses is still the observed one.
    tip_depth_weight: float = 0.0
    #: Offsets smaller than this (steps, after rounding) are not re-referenced: below it they are image noise
    #: (a step is 0.25–0.5 mm or deg), and re-referencing noise each update is a random walk.
    reref_deadband_steps: int = 2


@dataclass(frozen=True)
class OffsetEstimate:
    """Joint offsets ``q_real − q_believed`` (steps) that explain an observation."""

    offset_steps: FloatArray
    #: Joints that were fitted (others held at 0).
    fitted_joints: tuple[str, ...]
    #: RMS of the geometric residuals (mm) after the fit.
    fit_residual_mm: float
    #: Unobservable combinations among the fitted joints: {joint: coefficient} unit vectors.
    unobservable: tuple[dict[str, float], ...]


@dataclass(frozen=True)
class CorrectionPlan:
    """What to do after one observation."""

    decision: Decision
    reason: str
    estimate: OffsetEstimate | None
    #: Counts to send with REREF_ (whole steps, bounded, within limits); None when nothing to re-reference.
    reref_steps: list[int] | None
    #: True when the bound or the limits cut the correction short.
    limited: bool
    #: Predicted miss (mm) of the target by the corrected needle path, and the depth still to go (mm).
    miss_mm: float
    ahead_mm: float
    #: Retraction (negative mm) to send with INSERT_ before re-orienting; None otherwise.
    insert_mm: float | None = None
    #: New set-points (JOINTS_) for replan / re-orientation, in the re-referenced counts.
    joints_setpoint: list[int] | None = None
    extra: dict[str, float] = field(default_factory=dict)


def _joint_indices(robot: SerialNeedleRobot, joints: ArrayLike | None) -> list[int]:
    if joints is None:
        return list(range(robot.n))
    out = []
    for v in np.asarray(joints, dtype=object).ravel():
        if isinstance(v, str):
            if v not in robot.joint_names:
                raise ValueError(f"unknown joint {v!r}; joints are {robot.joint_names}")
            out.append(robot.joint_names.index(v))
        else:
            i = int(v)
            if not 0 <= i < robot.n:
                raise ValueError(f"joint index {i} out of range 0..{robot.n - 1}")
            out.append(i)
    return sorted(set(out))


def estimate_offsets(
    robot: SerialNeedleRobot, T_patient_robot: ArrayLike, q_believed_steps: ArrayLike, obs: NeedleObservation,
    *, suspect_joints: ArrayLike | None = None, prior_sigma_steps: float | ArrayLike = 200.0,
    tip_depth_weight: float = 1.0,
) -> OffsetEstimate:
    """Least-squares joint offsets (steps) that move the FK needle onto the imaged one.

    ``prior_sigma_steps``: the 1-σ of the zero-mean prior on each offset, one number for all joints or one
    per joint (robot order). ``tip_depth_weight``: weight of the tip's offset along the imaged axis relative
    to its lateral offset (see ``CorrectionPolicy.tip_depth_weight``); the reported residual is weighted the
    same way."""
    if not 0.0 <= tip_depth_weight <= 1.0:
        raise ValueError(f"tip_depth_weight: must be in [0, 1], got {tip_depth_weight}")
    T_pr = check_transform(T_patient_robot, "T_patient_robot")
    T_rp = invert_transform(T_pr)
    qb = np.asarray(q_believed_steps, dtype=np.float64).reshape(-1)
    if qb.shape != (robot.n,):
        raise ValueError(f"q_believed_steps: expected {robot.n} values, got {qb.shape[0]}")
    idx = _joint_indices(robot, suspect_joints)
    if not idx:
        raise ValueError("suspect_joints: no joint to estimate")
    entry = transform_points(T_rp, obs.entry_patient)
    tip_o = transform_points(T_rp, obs.tip_patient)
    axis = transform_vectors(T_rp, obs.axis_patient)
    lever = max(float(np.linalg.norm(tip_o - entry)), 20.0)
    w = 1.0 / obs.sigma_mm
    sig_all = np.broadcast_to(np.asarray(prior_sigma_steps, dtype=np.float64), (robot.n,))
    if not np.all(sig_all > 0):
        raise ValueError(f"prior_sigma_steps: must be > 0, got {np.asarray(prior_sigma_steps).tolist()}")
    sig = sig_all[idx]

    def geom(x: FloatArray) -> FloatArray:
        q = qb.copy()
        q[idx] += x
        o, n, tip = robot.needle_pose(robot.from_steps(q))
        v = entry - o
        dt = tip - tip_o
        dt = dt - (1.0 - tip_depth_weight) * (dt @ axis) * axis
        return w * np.concatenate([dt, v - (v @ n) * n, lever * (n - axis)])

    def resid(x: FloatArray) -> FloatArray:
        return np.concatenate([geom(x), x / sig])

    res = least_squares(resid, np.zeros(len(idx)), method="trf", x_scale=1.0, xtol=1e-12, ftol=1e-12,
                        gtol=1e-12, max_nfev=200)
    off = np.zeros(robot.n)
    off[idx] = res.x
    g = geom(res.x) / w
    rms = float(np.sqrt(np.mean(g[:6] ** 2)))
    # Observability: singular directions of the geometric Jacobian among the fitted joints.
    J = res.jac[: len(g)]
    _, s, Vt = np.linalg.svd(J, full_matrices=True)
    s_full = np.zeros(len(idx))
    s_full[: len(s)] = s
    tol = 1e-4 * max(float(s_full.max()), 1e-12)
    names = [robot.joint_names[i] for i in idx]
    unobs = tuple(
        {nm: round(float(c), 4) for nm, c in zip(names, Vt[k], strict=True) if abs(c) > 1e-3}
        for k in range(len(idx)) if s_full[k] <= tol
    )
    return OffsetEstimate(off, tuple(names), rms, unobs)


def plan_correction(
    robot: SerialNeedleRobot, T_patient_robot: ArrayLike, q_believed_steps: ArrayLike, obs: NeedleObservation,
    target_patient: ArrayLike, *, policy: CorrectionPolicy | None = None, now_s: float | None = None,
    suspect_joints: ArrayLike | None = None, entry_patient: ArrayLike | None = None,
) -> CorrectionPlan:
    """Estimate the offsets, bound them into REREF_ counts, and decide continue / replan / retract / hold."""
    pol = policy or CorrectionPolicy()
    now = time.time() if now_s is None else float(now_s)
    qb = np.asarray(q_believed_steps, dtype=np.float64).reshape(-1)
    tgt = np.asarray(target_patient, dtype=np.float64).reshape(3)
    age = now - obs.timestamp_s
    if age > pol.max_age_s:
        return CorrectionPlan("hold", f"observation is stale ({age:.2f} s > {pol.max_age_s} s)", None, None,
                              False, float("nan"), float("nan"))
    if obs.confidence < pol.min_confidence:
        return CorrectionPlan("hold", f"confidence {obs.confidence:.2f} below {pol.min_confidence}", None, None,
                              False, float("nan"), float("nan"))
    sigma = np.full(robot.n, pol.prior_sigma_steps)
    if pol.insertion_prior_sigma_steps > 0:
        sigma[-1] = pol.insertion_prior_sigma_steps
    est = estimate_offsets(robot, T_patient_robot, qb, obs, suspect_joints=suspect_joints, prior_sigma_steps=sigma,
                           tip_depth_weight=pol.tip_depth_weight)
    if est.fit_residual_mm > pol.max_fit_residual_mm:
        return CorrectionPlan(
            "hold", f"the model cannot explain the observation (fit residual {est.fit_residual_mm:.2f} mm)", est,
            None, False, float("nan"), float("nan"))

    d_round = np.rint(est.offset_steps)
    d_round[np.abs(d_round) < pol.reref_deadband_steps] = 0.0
    d_bound = np.clip(d_round, -pol.max_correction_steps, pol.max_correction_steps)
    reref = np.clip(qb + d_bound, robot.min_steps, robot.max_steps)
    limited = bool(np.any(d_bound != d_round) or np.any(reref != qb + d_bound))
    reref_steps = [int(v) for v in reref] if np.any(reref != qb) else None

    # Predicted path: the best estimate of where the needle really is, advanced along its axis.
    T_pr = check_transform(T_patient_robot, "T_patient_robot")
    q_est = robot.from_steps(qb + est.offset_steps)
    _, n_r, tip_r = robot.needle_pose(q_est)
    tip = transform_points(T_pr, tip_r)
    n = transform_vectors(T_pr, n_r)
    # The tip's depth along the corrected needle is the observed one (the fit may not have used it).
    tip = tip + float((obs.tip_patient - tip) @ n) * n
    v = tgt - tip
    ahead = float(v @ n)
    # Lateral miss, also for a tip already past the target (the caller pulls a needle back along its line).
    miss = float(np.linalg.norm(v - ahead * n))
    depth = float(q_est[-1])
    if miss <= pol.tolerance_mm:
        why = f"predicted miss {miss:.2f} mm <= {pol.tolerance_mm} mm; {ahead:.1f} mm to go"
        return CorrectionPlan("continue", why, est, reref_steps, limited, miss, ahead)

    # Re-orient towards the target through the skin entry (given, or where the needle is seen to enter).
    entry = obs.entry_patient if entry_patient is None else np.asarray(entry_patient, dtype=np.float64).reshape(3)
    T_rp = invert_transform(T_pr)
    base = reref.astype(np.int64)
    ik = robot.solve(transform_points(T_rp, tgt), entry_robot=transform_points(T_rp, entry))
    goal = ik.steps.copy()
    sp = goal.copy()
    # Bounded re-orientation: guide joints move at most max_reorient_steps from the re-referenced counts.
    sp[:-1] = np.clip(goal[:-1], base[:-1] - pol.max_reorient_steps, base[:-1] + pol.max_reorient_steps)
    partial = bool(np.any(sp[:-1] != goal[:-1]))
    note = ""
    if not ik.reachable:
        note += f"; target not reachable exactly ({ik.reason}), nearest pose used"
    if partial:
        note += f"; re-orientation bounded to {pol.max_reorient_steps} steps per joint, more on the next update"
    info = {"ik_target_error_mm": ik.target_error_mm}
    if depth <= pol.replan_max_depth_mm:
        sp[-1] = base[-1]
        why = f"predicted miss {miss:.2f} mm > {pol.tolerance_mm} mm, needle not in tissue ({depth:.1f} mm): re-plan"
        return CorrectionPlan("replan", why + note, est, reref_steps, limited or partial, miss, ahead, None,
                              [int(v) for v in sp], info)
    retract_steps = round(pol.retract_mm / robot.joints[-1].step)
    sp[-1] = max(int(base[-1]) - retract_steps, int(robot.min_steps[-1]))
    why = (f"predicted miss {miss:.2f} mm > {pol.tolerance_mm} mm at depth {depth:.1f} mm: "
           f"retract {pol.retract_mm} mm and re-orient")
    return CorrectionPlan("retract", why + note, est, reref_steps, limited or partial, miss, ahead,
                          -pol.retract_mm, [int(v) for v in sp], info)


def apply_correction(client: RobotClient, plan: CorrectionPlan, *, idle_timeout_s: float = 30.0) -> list[Status]:
    """Send a plan: REREF_ (if any), then the retraction and/or the new set-points, waiting for motion."""
    out: list[Status] = []
    if plan.decision == "hold":
        return out
    if plan.reref_steps is not None:
        out.append(client.rereference(plan.reref_steps))
    if plan.insert_mm is not None:
        out.append(client.insert(plan.insert_mm))
        client.wait_until_idle(idle_timeout_s)
    if plan.joints_setpoint is not None:
        out.append(client.move_joints(plan.joints_setpoint))
        client.wait_until_idle(idle_timeout_s)
    return out
