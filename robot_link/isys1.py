"""iSYS1-like 4-DOF needle-guide robot: kinematics, closed-form IK, reachability, set-point bodies.

Not the real iSYS1's data (limits and end-effector layout are configurable guesses, see
static/robots/isys1_like.toml and docs/fluoro.md). Structure per paper 001: a POS module with X and Y
slides carries an ANG module rotating the guide by A about x and B about y.

Frames (mm): ``robot`` = origin at the ANG pivot when homed, +x/+y along the slides, +z along the guide
at home (into the patient). ``guide`` = origin at the guide tip, +z along the needle (the contract's
needle-guide pose). ``T_robot_endeffector(q) = Trans(X, Y, 0)·Rx(A)·Ry(B)``; the end-effector spheres are
fixed in that frame, so at home (q = 0) the registration gives ``T_patient_robot`` directly.
IK: ``n = (t − e)/‖t − e‖``, ``B = asin(n_x)``, ``A = atan2(−n_y, n_z)``; the pivot (X, Y, 0) is where the
line through e along n crosses z = 0.

Set-points on the wire are whole steps (contract /work/shared/robot-igtl.md): the TOML's ``[[joints]]``
(chain format of :mod:`robot_link.model_config`) gives the step sizes and the joint order
``[X, Y, A, B, insertion]``; the same file lets :class:`robot_link.sim_controller.SimController` serve an
iSYS1-like robot. The iSYS1 does not insert (the needle goes in by hand), so the insertion set-point is 0.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray, check_transform, invert_transform, transform_points, transform_vectors

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "static" / "robots" / "isys1_like.toml"

#: unit string of an iSYS1 JOINTS_/REREF_ body: q = whole steps of [X, Y, A, B, insertion]
SETPOINT_UNIT = "steps"
#: joint names in the TOML's [[joints]] (the wire order)
JOINT_NAMES = ("X", "Y", "A", "B", "insertion")


class ISys1ConfigError(ValueError):
    """A robot configuration file with a missing or bad value (names file and key)."""


class UnreachablePlanError(ValueError):
    """A planned path the robot cannot realise; ``reasons`` says which limit(s)."""

    def __init__(self, reasons: tuple[str, ...]):
        self.reasons = reasons
        super().__init__("plan refused, unreachable: " + "; ".join(reasons))


@dataclass(frozen=True)
class ISys1Limits:
    """Symmetric joint limits: |X| ≤ x_mm, |Y| ≤ y_mm, |A| ≤ a_deg, |B| ≤ b_deg."""

    x_mm: float = 20.0
    y_mm: float = 20.0
    a_deg: float = 30.0
    b_deg: float = 30.0


@dataclass(frozen=True)
class ISys1Steps:
    """Size of one step per joint: X, Y, insertion in mm, A, B in degrees."""

    x_mm: float = 0.05
    y_mm: float = 0.05
    a_deg: float = 0.05
    b_deg: float = 0.05
    insertion_mm: float = 0.05

    def as_array(self) -> FloatArray:
        return np.array([self.x_mm, self.y_mm, self.a_deg, self.b_deg, self.insertion_mm])


@dataclass(frozen=True)
class ISys1Config:
    """Everything configurable about the robot (from TOML)."""

    name: str
    limits: ISys1Limits
    tip_offset_mm: float
    """Guide tip distance from the pivot along the guide axis."""
    max_insertion_mm: float
    """Largest needle advance beyond the guide tip."""
    sphere_diameter_mm: float
    spheres_mm: FloatArray
    """(N, 3) registration sphere centres in the end-effector frame (= robot frame at home)."""
    source: str = ""
    steps: ISys1Steps = ISys1Steps()
    """Step sizes from the ``[[joints]]`` chain (what JOINTS_ bodies count in)."""

    @classmethod
    def from_toml(cls, path: str | Path | None = None) -> ISys1Config:
        p = Path(path) if path is not None else DEFAULT_CONFIG
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError as exc:
            raise ISys1ConfigError(f"{p}: no such robot config") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ISys1ConfigError(f"{p}: not valid TOML ({exc})") from exc
        return cls.from_mapping(data, source=str(p))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "config") -> ISys1Config:
        def num(section: str, key: str, positive: bool = True) -> float:
            try:
                val = data[section][key]
            except (KeyError, TypeError) as exc:
                raise ISys1ConfigError(f"{source}: missing [{section}] {key}") from exc
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
                raise ISys1ConfigError(f"{source}: [{section}] {key} = {val!r} is not a number")
            if positive and val <= 0:
                raise ISys1ConfigError(f"{source}: [{section}] {key} = {val!r} must be > 0")
            return float(val)

        limits = ISys1Limits(
            num("limits", "x_mm"), num("limits", "y_mm"), num("limits", "a_deg"), num("limits", "b_deg")
        )
        if limits.a_deg >= 90 or limits.b_deg >= 90:
            raise ISys1ConfigError(f"{source}: [limits] angles must be < 90 degrees, got {limits}")
        try:
            spheres = np.asarray(data["end_effector"]["spheres_mm"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise ISys1ConfigError(f"{source}: [end_effector] spheres_mm must be a list of [x, y, z] mm") from exc
        if spheres.ndim != 2 or spheres.shape[1] != 3 or len(spheres) < 3 or not np.all(np.isfinite(spheres)):
            raise ISys1ConfigError(
                f"{source}: [end_effector] spheres_mm must be ≥ 3 points [x, y, z], got {spheres.shape}"
            )
        name = str(data.get("robot", {}).get("name", "iSYS1-like"))
        steps = _steps_from_joints(data, source, limits)
        return cls(
            name=name,
            limits=limits,
            tip_offset_mm=num("guide", "tip_offset_mm", positive=False),
            max_insertion_mm=num("guide", "max_insertion_mm"),
            sphere_diameter_mm=num("end_effector", "sphere_diameter_mm"),
            spheres_mm=spheres,
            source=source,
            steps=steps,
        )


def _steps_from_joints(data: Mapping[str, Any], source: str, limits: ISys1Limits) -> ISys1Steps:
    """Step sizes from the chain-format ``[[joints]]``, checked against ``[limits]`` (one robot, one file)."""
    joints = data.get("joints")
    if not isinstance(joints, list) or [j.get("name") if isinstance(j, dict) else None for j in joints] != list(
        JOINT_NAMES
    ):
        got = [j.get("name") if isinstance(j, dict) else j for j in joints] if isinstance(joints, list) else joints
        raise ISys1ConfigError(f"{source}: [[joints]] must list {list(JOINT_NAMES)} in that order, got {got!r}")
    out: list[float] = []
    want = {"X": limits.x_mm, "Y": limits.y_mm, "A": limits.a_deg, "B": limits.b_deg}
    for j in joints:
        step = j.get("step")
        if isinstance(step, bool) or not isinstance(step, (int, float)) or not math.isfinite(step) or step <= 0:
            raise ISys1ConfigError(f"{source}: [[joints]] {j['name']} step = {step!r} must be a number > 0")
        if j["name"] in want and (j.get("min") != -want[j["name"]] or j.get("max") != want[j["name"]]):
            raise ISys1ConfigError(
                f"{source}: [[joints]] {j['name']} range [{j.get('min')}, {j.get('max')}] disagrees with "
                f"[limits] ±{want[j['name']]:g}"
            )
        out.append(float(step))
    return ISys1Steps(*out)


@dataclass(frozen=True)
class JointTarget:
    """Joint values: X, Y in mm, A, B in degrees."""

    x_mm: float
    y_mm: float
    a_deg: float
    b_deg: float

    def as_list(self) -> list[float]:
        return [self.x_mm, self.y_mm, self.a_deg, self.b_deg]

    @classmethod
    def home(cls) -> JointTarget:
        return cls(0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ISys1Solution:
    """IK result for an entry/target path (robot frame), with the reachability verdict."""

    q: JointTarget
    reachable: bool
    reasons: tuple[str, ...]
    """Empty when reachable; otherwise one message per violated limit."""
    entry_robot: FloatArray
    target_robot: FloatArray
    direction_robot: FloatArray
    insertion_mm: float
    """Needle advance from the guide tip to the target (mm)."""


def _rx(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(b: float) -> FloatArray:
    c, s = math.cos(b), math.sin(b)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class ISys1Model:
    """Forward / inverse kinematics and reachability of the iSYS1-like robot."""

    def __init__(self, config: ISys1Config | None = None):
        self.config = config if config is not None else ISys1Config.from_toml()

    # ------------------------------------------------------------------ kinematics
    def T_robot_endeffector(self, q: JointTarget) -> FloatArray:
        T = np.eye(4)
        T[:3, :3] = _rx(math.radians(q.a_deg)) @ _ry(math.radians(q.b_deg))
        T[:3, 3] = [q.x_mm, q.y_mm, 0.0]
        return T

    def forward(self, q: JointTarget) -> FloatArray:
        """``T_robot_guide``: origin at the guide tip, +z along the needle."""
        T = self.T_robot_endeffector(q)
        T[:3, 3] = T[:3, 3] + self.config.tip_offset_mm * T[:3, 2]
        return T

    def direction(self, q: JointTarget) -> FloatArray:
        """Guide direction n = Rx(A)·Ry(B)·ẑ = (sin B, −sin A cos B, cos A cos B)."""
        return np.asarray(self.T_robot_endeffector(q)[:3, 2], dtype=np.float64)

    def check_limits(self, q: JointTarget) -> tuple[str, ...]:
        """Messages for every joint outside its limit (empty when all are inside)."""
        lim = self.config.limits
        out = []
        for name, val, mx, unit in (
            ("X", q.x_mm, lim.x_mm, "mm"),
            ("Y", q.y_mm, lim.y_mm, "mm"),
            ("A", q.a_deg, lim.a_deg, "deg"),
            ("B", q.b_deg, lim.b_deg, "deg"),
        ):
            if not math.isfinite(val):
                out.append(f"{name} = {val} is not finite")
            elif abs(val) > mx + 1e-9:
                out.append(f"{name} = {val:+.2f} {unit} outside ±{mx:g} {unit}")
        return tuple(out)

    def inverse(self, entry_robot: ArrayLike, target_robot: ArrayLike) -> ISys1Solution:
        """Closed-form IK putting the guide axis through entry and target (robot frame mm), with reasons."""
        e = np.asarray(entry_robot, float).reshape(3)
        t = np.asarray(target_robot, float).reshape(3)
        v = t - e
        length = float(np.linalg.norm(v))
        reasons: list[str] = []
        if length < 1e-6:
            n = np.array([0.0, 0.0, 1.0])
            reasons.append("entry and target coincide: no direction")
        else:
            n = v / length
        if n[2] <= 1e-9:
            reasons.append(f"path points away from the patient (guide z component {n[2]:+.3f} ≤ 0)")
            q = JointTarget(math.nan, math.nan, math.nan, math.nan)
            return ISys1Solution(q, False, tuple(reasons), e, t, n, math.nan)
        b = math.asin(max(-1.0, min(1.0, float(n[0]))))
        a = math.atan2(-float(n[1]), float(n[2]))
        s = -e[2] / n[2]
        pivot = e + s * n
        q = JointTarget(float(pivot[0]), float(pivot[1]), math.degrees(a), math.degrees(b))
        reasons.extend(self.check_limits(q))
        tip = pivot + self.config.tip_offset_mm * n
        insertion = float((t - tip) @ n)
        if insertion < 0:
            reasons.append(f"target is {-insertion:.1f} mm behind the guide tip")
        elif insertion > self.config.max_insertion_mm:
            reasons.append(
                f"target needs {insertion:.1f} mm of needle beyond the guide tip "
                f"(max {self.config.max_insertion_mm:g} mm)"
            )
        return ISys1Solution(q, not reasons, tuple(reasons), e, t, n, insertion)

    # ------------------------------------------------------------------ patient-frame helpers
    def solve_path(
        self, entry_patient: ArrayLike, target_patient: ArrayLike, T_patient_robot: ArrayLike
    ) -> ISys1Solution:
        """IK for a path planned in patient mm, mapped into robot coordinates by the registration."""
        T_robot_patient = invert_transform(check_transform(T_patient_robot, "T_patient_robot"), "T_patient_robot")
        return self.inverse(
            transform_points(T_robot_patient, entry_patient), transform_points(T_robot_patient, target_patient)
        )

    def plan_or_refuse(
        self, entry_patient: ArrayLike, target_patient: ArrayLike, T_patient_robot: ArrayLike
    ) -> JointTarget:
        """Joint targets for the path, or :class:`UnreachablePlanError` with the reasons."""
        sol = self.solve_path(entry_patient, target_patient, T_patient_robot)
        if not sol.reachable:
            raise UnreachablePlanError(sol.reasons)
        return sol.q

    def guide_line_patient(
        self, q: JointTarget, T_patient_robot: ArrayLike, length_mm: float | None = None
    ) -> FloatArray:
        """(2, 3) patient mm: guide tip and the point ``length_mm`` (default max insertion) along the needle."""
        T = check_transform(T_patient_robot, "T_patient_robot") @ self.forward(q)
        L = self.config.max_insertion_mm if length_mm is None else length_mm
        return np.array([T[:3, 3], T[:3, 3] + L * T[:3, 2]])

    def reachability_polylines_robot(
        self, depth_mm: float, pivot: ArrayLike | None = None, samples: int = 24
    ) -> dict[str, FloatArray]:
        """Closed 3D polylines (robot mm) a panel projects over the images.

        ``xy_rectangle``: the pivot's XY limits at the pivot plane z = 0 (where the guide can be placed).
        ``xy_rectangle_at_depth``: the same rectangle carried to z = ``depth_mm`` (vertical-needle reach).
        ``angulation_limit``: at z = ``depth_mm``, the boundary of what the guide reaches from ``pivot``
        (default the rectangle centre) within the A/B limits.
        """
        lim = self.config.limits
        rect = np.array(
            [
                [-lim.x_mm, -lim.y_mm],
                [lim.x_mm, -lim.y_mm],
                [lim.x_mm, lim.y_mm],
                [-lim.x_mm, lim.y_mm],
                [-lim.x_mm, -lim.y_mm],
            ]
        )
        out = {
            "xy_rectangle": np.column_stack([rect, np.zeros(5)]),
            "xy_rectangle_at_depth": np.column_stack([rect, np.full(5, depth_mm)]),
        }
        p = np.zeros(3) if pivot is None else np.asarray(pivot, float).reshape(3)
        am, bm = lim.a_deg, lim.b_deg
        s = np.linspace(-1.0, 1.0, samples)
        edge = np.concatenate(
            [
                np.column_stack([s * am, np.full(samples, -bm)]),
                np.column_stack([np.full(samples, am), s * bm]),
                np.column_stack([-s * am, np.full(samples, bm)]),
                np.column_stack([np.full(samples, -am), -s * bm]),
            ]
        )
        pts = []
        for a, b in edge:
            n = self.direction(JointTarget(0, 0, float(a), float(b)))
            pts.append(p + (depth_mm - p[2]) / n[2] * n)
        pts.append(pts[0])
        out["angulation_limit"] = np.array(pts)
        return out

    def reachability_polylines_patient(
        self, T_patient_robot: ArrayLike, depth_mm: float, pivot_robot: ArrayLike | None = None
    ) -> dict[str, FloatArray]:
        """:meth:`reachability_polylines_robot` mapped into patient mm."""
        T = check_transform(T_patient_robot, "T_patient_robot")
        return {k: transform_points(T, v) for k, v in self.reachability_polylines_robot(depth_mm, pivot_robot).items()}

    def direction_patient(self, q: JointTarget, T_patient_robot: ArrayLike) -> FloatArray:
        return transform_vectors(T_patient_robot, self.direction(q))


def joints_to_steps(q: JointTarget, model: ISys1Model | None = None) -> list[int]:
    """Whole steps ``[X, Y, A, B, insertion = 0]`` nearest to ``q`` (each within half a step)."""
    m = model if model is not None else ISys1Model()
    st = m.config.steps.as_array()
    vals = np.array([*q.as_list(), 0.0]) / st
    if not np.all(np.isfinite(vals)):
        raise UnreachablePlanError((f"joint values are not finite: {q}",))
    return [round(float(v)) for v in vals]


def joints_from_steps(steps: ArrayLike, model: ISys1Model | None = None) -> JointTarget:
    """Joint values of a step vector ``[X, Y, A, B]`` or ``[X, Y, A, B, insertion]`` (insertion ignored)."""
    m = model if model is not None else ISys1Model()
    a = np.asarray(steps, dtype=np.float64).reshape(-1)
    if a.shape[0] not in (4, 5) or not np.all(np.isfinite(a)):
        raise ValueError(f"iSYS1 steps: expected 4 or 5 finite values {list(JOINT_NAMES)}, got {a.tolist()}")
    q = a[:4] * m.config.steps.as_array()[:4]
    return JointTarget(*(float(v) for v in q))


def joints_setpoint_body(q: JointTarget, model: ISys1Model | None = None) -> dict[str, Any]:
    """The JOINTS_ message body ``{"q": [X, Y, A, B, 0] whole steps, "unit": "steps"}``; refuses joints outside
    the limits (before and after rounding to steps)."""
    m = model if model is not None else ISys1Model()
    bad = m.check_limits(q)
    if bad:
        raise UnreachablePlanError(bad)
    steps = joints_to_steps(q, m)
    bad = m.check_limits(joints_from_steps(steps, m))
    if bad:
        raise UnreachablePlanError(bad)
    return {"q": steps, "unit": SETPOINT_UNIT}


def parse_joints_setpoint_body(body: str | Mapping[str, Any], model: ISys1Model | None = None) -> JointTarget:
    """Inverse of :func:`joints_setpoint_body` with validation of the JSON (whole steps, five joints)."""
    data = json.loads(body) if isinstance(body, str) else dict(body)
    if data.get("unit") != SETPOINT_UNIT:
        raise ValueError(f"iSYS1 set-point: unit must be {SETPOINT_UNIT!r}, got {data.get('unit')!r}")
    q = data.get("q")
    if (
        not isinstance(q, list)
        or len(q) != len(JOINT_NAMES)
        or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and float(x).is_integer() for x in q)
    ):
        raise ValueError(f"iSYS1 set-point: q must be five whole steps {list(JOINT_NAMES)}, got {q!r}")
    return joints_from_steps(q, model)
