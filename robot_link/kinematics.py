"""Kinematics of a serial needle-guide robot read from a TOML model (default: the Sunram7-like MODEL).

Frames: everything here is in the robot base frame (``robot``, mm). ``T_robot_guide`` has its origin at
the guide tip and +z along the needle into the patient; the needle tip is the guide origin plus the
insertion depth along +z. Joint values ``q`` are in joint units (mm for slides and insertion, degrees
for the curved racks); ``steps`` are whole pneumatic-stepper steps, ``q = steps * step``, as on the wire.

Inverse kinematics is closed form for the shipped structure (prismatic slides, then two curved racks,
then insertion: the two rack angles from the needle direction — Paden–Kahan subproblem 2 — then the
slides from the guide origin, then the depth), refined with ``scipy.optimize.least_squares`` within the
joint limits, then rounded to whole steps with the rounding error reported in mm at the target.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from tracker_core.geometry import FloatArray, rotation_about_axis

from .model_config import DEFAULT_ROBOT_CONFIG, JointSpec, RobotModelConfig, load_robot_config

#: Lever arm (mm) that turns a direction error (unit vector difference) into mm in the IK residuals.
DIRECTION_LEVER_MM = 50.0


class KinematicsError(ValueError):
    """Bad input to the kinematics (wrong joint count, non-finite values, degenerate target)."""


@dataclass(frozen=True)
class JointViolation:
    """One joint that a solution needs beyond its limit."""

    joint: str
    value: float
    limit: float
    unit: str

    @property
    def excess(self) -> float:
        """By how much the limit is exceeded (joint units, > 0)."""
        return abs(self.value - self.limit)

    def __str__(self) -> str:
        side = "max" if self.value > self.limit else "min"
        return (
            f"{self.joint} needs {self.value:.2f} {self.unit}, beyond its {side} {self.limit:g} {self.unit} "
            f"by {self.excess:.2f} {self.unit}"
        )


@dataclass(frozen=True)
class IKResult:
    """Inverse-kinematics solution for one target, in the robot frame."""

    reachable: bool
    #: Why not (empty when reachable): each violated joint and by how much.
    reason: str
    violations: tuple[JointViolation, ...]
    #: Exact continuous solution in joint units (may lie outside the limits when not reachable).
    q_exact: FloatArray
    #: The same in (fractional) steps.
    steps_exact: FloatArray
    #: Whole steps to command: the rounded exact solution, or the nearest reachable one when not reachable.
    steps: NDArray[np.int64]
    #: ``steps - steps_exact`` of the commanded solution's own continuous optimum (each within ±0.5 step).
    rounding_steps: FloatArray
    #: Distance (mm) between the needle tip at ``steps`` and at the continuous solution it was rounded from.
    rounding_error_mm: float
    #: Distance (mm) between the needle tip at ``steps`` and the requested target.
    target_error_mm: float
    #: Angle (deg) between the needle direction at ``steps`` and the requested direction.
    direction_error_deg: float
    target_robot: FloatArray
    direction_robot: FloatArray
    extra: dict[str, float] = field(default_factory=dict)


def _trans(t: FloatArray) -> FloatArray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def _rot(axis: FloatArray, angle_rad: float, centre: FloatArray) -> FloatArray:
    T = np.eye(4)
    R = rotation_about_axis(axis, angle_rad)
    T[:3, :3] = R
    T[:3, 3] = centre - R @ centre
    return T


def _signed_angle(u: FloatArray, v: FloatArray, axis: FloatArray) -> float:
    """Angle (rad) that rotates ``u`` onto ``v`` about unit ``axis`` (components along the axis ignored)."""
    up = u - (u @ axis) * axis
    vp = v - (v @ axis) * axis
    return float(np.arctan2(axis @ np.cross(up, vp), up @ vp))


class SerialNeedleRobot:
    """Forward / inverse kinematics and reachability of a needle-guide robot model."""

    def __init__(self, config: RobotModelConfig) -> None:
        self.config = config
        self.joints: tuple[JointSpec, ...] = config.joints
        self.n = len(self.joints)
        self._motion = [j for j in self.joints if j.kind != "insertion"]
        self._step = np.array([j.step for j in self.joints])
        self.min_steps = np.array([j.min_steps for j in self.joints], dtype=np.int64)
        self.max_steps = np.array([j.max_steps for j in self.joints], dtype=np.int64)
        kinds = [j.kind for j in self._motion]
        n_pris = kinds.count("prismatic")
        # Closed form needs: all slides first, then exactly two curved racks.
        self._has_closed_form = kinds == ["prismatic"] * n_pris + ["revolute", "revolute"] and n_pris >= 1
        self._n_pris = n_pris
        self.home_tip_robot = self.guide_pose(np.zeros(self.n))[:3, 3]

    @classmethod
    def from_file(cls, path: str | Path = DEFAULT_ROBOT_CONFIG) -> SerialNeedleRobot:
        return cls(load_robot_config(path))

    # ----- units -------------------------------------------------------------------------------
    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    def _check_q(self, q: ArrayLike, name: str = "q") -> FloatArray:
        a = np.asarray(q, dtype=np.float64).reshape(-1)
        if a.shape != (self.n,):
            raise KinematicsError(f"{name}: expected {self.n} joint values ({self.joint_names}), got {a.shape[0]}")
        if not np.all(np.isfinite(a)):
            raise KinematicsError(f"{name}: contains NaN or infinite values: {a.tolist()}")
        return a

    def to_steps(self, q: ArrayLike) -> FloatArray:
        """Joint units (mm / deg) → fractional steps."""
        out: FloatArray = self._check_q(q) / self._step
        return out

    def from_steps(self, steps: ArrayLike) -> FloatArray:
        """Steps → joint units (mm / deg)."""
        out: FloatArray = self._check_q(steps, "steps") * self._step
        return out

    def limit_violations(self, q: ArrayLike, tol: float = 1e-9) -> list[JointViolation]:
        """Joints of ``q`` (joint units) outside their limits."""
        a = self._check_q(q)
        out = []
        for j, v in zip(self.joints, a, strict=True):
            if v > j.max + tol:
                out.append(JointViolation(j.name, float(v), j.max, j.unit))
            elif v < j.min - tol:
                out.append(JointViolation(j.name, float(v), j.min, j.unit))
        return out

    def step_violations(self, steps: ArrayLike) -> list[JointViolation]:
        """Joints of a step vector outside their limits (reported in joint units)."""
        return self.limit_violations(self.from_steps(steps))

    # ----- forward kinematics ------------------------------------------------------------------
    def guide_pose(self, q: ArrayLike) -> FloatArray:
        """``T_robot_guide`` for joint values ``q`` (joint units; the insertion value is ignored)."""
        a = self._check_q(q)
        T = np.eye(4)
        for j, v in zip(self.joints, a, strict=True):
            if j.kind == "prismatic":
                T = T @ _trans(v * j.axis)
            elif j.kind == "revolute":
                T = T @ _rot(j.axis, float(np.deg2rad(v)), j.centre_mm)
        out: FloatArray = T @ self.config.T_chain_guide0
        return out

    def needle_tip(self, q: ArrayLike) -> FloatArray:
        """Needle tip in the robot frame (mm): guide origin + insertion depth along guide +z."""
        a = self._check_q(q)
        T = self.guide_pose(a)
        out: FloatArray = T[:3, 3] + a[-1] * T[:3, 2]
        return out

    def needle_pose(self, q: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(guide origin, needle direction, needle tip) in the robot frame."""
        a = self._check_q(q)
        T = self.guide_pose(a)
        return T[:3, 3].copy(), T[:3, 2].copy(), T[:3, 3] + a[-1] * T[:3, 2]

    def guide_pose_steps(self, steps: ArrayLike) -> FloatArray:
        return self.guide_pose(self.from_steps(steps))

    def needle_tip_steps(self, steps: ArrayLike) -> FloatArray:
        return self.needle_tip(self.from_steps(steps))

    # ----- inverse kinematics ------------------------------------------------------------------
    def _closed_form_angles(self, n_d: FloatArray) -> tuple[float, float] | None:
        """Rack angles (rad) turning the neutral direction onto ``n_d`` (subproblem 2), or None."""
        r1, r2 = self._motion[self._n_pris], self._motion[self._n_pris + 1]
        a1, a2 = r1.axis, r2.axis
        n0 = self.config.T_chain_guide0[:3, 2]
        c12 = float(a1 @ a2)
        den = 1.0 - c12 * c12
        if den < 1e-12:
            return None
        p1, p2 = float(a1 @ n_d), float(a2 @ n0)
        alpha = (p1 - c12 * p2) / den
        beta = (p2 - c12 * p1) / den
        w = np.cross(a1, a2)
        base = alpha * a1 + beta * a2
        g2 = (1.0 - float(base @ base)) / float(w @ w)
        if g2 < -1e-12:
            return None
        best: tuple[float, float] | None = None
        for sgn in (1.0, -1.0):
            z = base + sgn * np.sqrt(max(g2, 0.0)) * w
            th = _signed_angle(n0, z, a2)
            ps = _signed_angle(z, n_d, a1)
            if best is None or abs(ps) + abs(th) < abs(best[0]) + abs(best[1]):
                best = (ps, th)
        return best

    def _origin_rot(self, psi_deg: float, th_deg: float) -> FloatArray:
        q = np.zeros(self.n)
        q[self._n_pris], q[self._n_pris + 1] = psi_deg, th_deg
        return self.guide_pose(q)[:3, 3]

    def _closed_form(self, target: FloatArray, n_d: FloatArray, entry: FloatArray | None,
                     max_insertion: float | None = None) -> FloatArray | None:
        ang = self._closed_form_angles(n_d)
        if ang is None:
            return None
        psi, th = np.rad2deg(ang[0]), np.rad2deg(ang[1])
        o_rot = self._origin_rot(psi, th)
        ins = self.joints[-1]
        if entry is not None:
            o_d = entry - self.config.standoff_mm * n_d
        else:
            # On the needle line through the target, as close as the racks leave the guide (least slide travel).
            t = float(np.clip((target - o_rot) @ n_d, ins.min, ins.max if max_insertion is None else max_insertion))
            o_d = target - t * n_d
        A = np.column_stack([j.axis for j in self._motion[: self._n_pris]])
        s, *_ = np.linalg.lstsq(A, o_d - o_rot, rcond=None)
        q = np.zeros(self.n)
        q[: self._n_pris] = s
        q[self._n_pris], q[self._n_pris + 1] = psi, th
        o = self.guide_pose(q)[:3, 3]
        q[-1] = float((target - o) @ n_d)
        return q

    def _residuals(
        self, x_steps: FloatArray, target: FloatArray, n_d: FloatArray, entry: FloatArray | None,
        x_ref: FloatArray, reg: float,
    ) -> FloatArray:
        q = x_steps * self._step
        T = self.guide_pose(q)
        o, n = T[:3, 3], T[:3, 2]
        tip = o + q[-1] * n
        parts = [tip - target, DIRECTION_LEVER_MM * (n - n_d)]
        if entry is not None:
            # The guide tip sits standoff_mm before the entry point, on the needle line.
            parts.append(o - (entry - self.config.standoff_mm * n_d))
        parts.append(reg * (x_steps - x_ref))
        return np.concatenate(parts)

    def _refine(
        self, x0_steps: FloatArray, target: FloatArray, n_d: FloatArray, entry: FloatArray | None,
        bounded: bool, reg: float = 1e-3, max_insertion_steps: float | None = None,
    ) -> FloatArray:
        lo = self.min_steps.astype(np.float64)
        hi = self.max_steps.astype(np.float64)
        if max_insertion_steps is not None:
            hi[-1] = min(hi[-1], max_insertion_steps)
        x0 = np.clip(x0_steps, lo, hi) if bounded else x0_steps
        if bounded:
            # least_squares needs x0 strictly inside the bounds.
            eps = 1e-9 * np.maximum(1.0, hi - lo)
            x0 = np.clip(x0, lo + eps, hi - eps)
        res = least_squares(
            self._residuals, x0, args=(target, n_d, entry, x0.copy(), reg),
            bounds=(lo, hi) if bounded else (-np.inf, np.inf), method="trf", x_scale=1.0,
            xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200,
        )
        out: FloatArray = res.x
        return out

    def solve(
        self, target_robot: ArrayLike, entry_robot: ArrayLike | None = None,
        direction_robot: ArrayLike | None = None, *, insertion_reserve_mm: float = 0.0,
    ) -> IKResult:
        """IK for a needle-tip target (robot mm), with an optional entry point or approach direction.

        Without either, the needle points from the home guide tip to the target. With an entry point
        the guide tip stops ``standoff_mm`` before it; with a direction, the guide sits on the line
        where the slides travel least. Returns whole steps, rounding error, and why not if unreachable.

        ``insertion_reserve_mm``: travel of the insertion joint the plan must leave unused (the correction
        loop's room to insert further when skipped steps or a re-orientation lengthen the path). A solution
        that needs more is unreachable, with that reason; without an entry point the guide first slides
        along the needle line towards the target to shorten the insertion, if the other joints allow.
        """
        t = np.asarray(target_robot, dtype=np.float64).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise KinematicsError(f"target_robot: expected 3 finite numbers, got {np.asarray(target_robot).tolist()}")
        e: FloatArray | None = None
        if entry_robot is not None and direction_robot is not None:
            raise KinematicsError("give either entry_robot or direction_robot, not both")
        if entry_robot is not None:
            e = np.asarray(entry_robot, dtype=np.float64).reshape(-1)
            if e.shape != (3,) or not np.all(np.isfinite(e)):
                raise KinematicsError(f"entry_robot: expected 3 finite numbers, got {e.tolist()}")
            v = t - e
        elif direction_robot is not None:
            v = np.asarray(direction_robot, dtype=np.float64).reshape(-1)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise KinematicsError(f"direction_robot: expected 3 finite numbers, got {v.tolist()}")
        else:
            v = t - self.home_tip_robot
        nv = float(np.linalg.norm(v))
        if nv < 1e-6:
            what = "entry point and target coincide" if e is not None else "direction has zero length"
            raise KinematicsError(f"cannot define a needle direction: {what}")
        n_d = v / nv
        ins = self.joints[-1]
        reserve = float(insertion_reserve_mm)
        if not (np.isfinite(reserve) and 0.0 <= reserve < ins.max - ins.min):
            raise KinematicsError(f"insertion_reserve_mm must be in [0, {ins.max - ins.min:g}) mm, got {reserve}")
        cap_mm = ins.max - reserve
        cap_steps = float(np.floor(cap_mm / ins.step + 1e-9)) if reserve > 0 else None

        q0 = self._closed_form(t, n_d, e, cap_mm if reserve > 0 else None) if self._has_closed_form else None
        x0 = q0 / self._step if q0 is not None else np.zeros(self.n)
        # Unbounded refinement: the exact solution (closed form polished, or found from home).
        x_exact = self._refine(x0, t, n_d, e, bounded=False)
        q_exact = x_exact * self._step
        viol = self.limit_violations(q_exact, tol=1e-6)
        if reserve > 0 and q_exact[-1] > cap_mm + 1e-6 and not any(x.joint == ins.name for x in viol):
            viol.append(JointViolation(ins.name, float(q_exact[-1]), cap_mm, ins.unit))
        resid = self._residuals(x_exact, t, n_d, e, x_exact, 0.0)
        exact_ok = float(np.max(np.abs(resid))) < 1e-4
        reasons = [self._reserve_reason(x, reserve) if x.joint == ins.name and reserve > 0 else str(x)
                   for x in viol]
        if not exact_ok:
            reasons.append(f"no joint values put the needle on this target (residual {np.max(np.abs(resid)):.2f} mm)")
        reachable = not viol and exact_ok
        extra: dict[str, float] = {}
        # Nearest reachable pose; without an entry point hardly any pull back to the first guess, so the
        # guide is free to slide along the needle line.
        x_cmd = x_exact if reachable else self._refine(x_exact, t, n_d, e, bounded=True,
                                                       reg=1e-3 if e is not None else 1e-7,
                                                       max_insertion_steps=cap_steps)
        if not reachable and e is None:
            # Without an entry point the guide may sit anywhere on the needle line: if another place
            # on it is within every limit (and leaves the insertion reserve), the target is reachable after all.
            r = self._residuals(x_cmd, t, n_d, e, x_cmd, 0.0)
            q_c = x_cmd * self._step
            if (float(np.max(np.abs(r))) < 1e-4 and not self.limit_violations(q_c, tol=1e-6)
                    and q_c[-1] <= cap_mm + 1e-6):
                reachable, viol, reasons = True, [], []
                x_exact, q_exact = x_cmd, x_cmd * self._step
                extra["guide_moved_along_needle"] = 1.0
        hi_steps = self.max_steps.copy()
        if cap_steps is not None and reachable:
            hi_steps[-1] = min(int(hi_steps[-1]), int(cap_steps))
        steps = np.clip(np.rint(x_cmd), self.min_steps, hi_steps).astype(np.int64)
        q_cmd = steps * self._step
        tip_cmd = self.needle_tip(q_cmd)
        n_cmd = self.guide_pose(q_cmd)[:3, 2]
        return IKResult(
            reachable=reachable,
            reason="; ".join(reasons),
            violations=tuple(viol),
            q_exact=q_exact,
            steps_exact=x_exact,
            steps=steps,
            rounding_steps=steps - x_cmd,
            rounding_error_mm=float(np.linalg.norm(tip_cmd - self.needle_tip(x_cmd * self._step))),
            target_error_mm=float(np.linalg.norm(tip_cmd - t)),
            direction_error_deg=float(np.rad2deg(np.arccos(np.clip(n_cmd @ n_d, -1.0, 1.0)))),
            target_robot=t,
            direction_robot=n_d,
            extra=extra,
        )

    def _reserve_reason(self, v: JointViolation, reserve: float) -> str:
        ins = self.joints[-1]
        if v.value > ins.max + 1e-6:
            return str(v)
        return (f"{ins.name} needs {v.value:.2f} {ins.unit}, leaving {ins.max - v.value:.2f} {ins.unit} of its "
                f"{ins.max:g} {ins.unit} travel; the plan keeps {reserve:g} {ins.unit} for the correction loop")


def load_default_robot() -> SerialNeedleRobot:
    """The shipped Sunram7-like MODEL (static/robots/sunram7_like.toml)."""
    return SerialNeedleRobot.from_file(DEFAULT_ROBOT_CONFIG)
