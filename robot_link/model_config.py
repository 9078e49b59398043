"""Robot model configuration read from a TOML file in ``static/robots/`` (e.g. ``sunram7_like.toml``).

The shipped Sunram7-like file is a MODEL (the real parameters are unpublished); every number the
kinematics, the simulated controller and registration use comes from here. Validation names the file,
the field and the value that is wrong (:class:`RobotConfigError`).
"""

from __future__ import annotations

import itertools
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from tracker_core.geometry import FloatArray

JointKind = Literal["prismatic", "revolute", "insertion"]

#: The shipped Sunram7-like model.
DEFAULT_ROBOT_CONFIG = Path(__file__).resolve().parent.parent / "static" / "robots" / "sunram7_like.toml"


class RobotConfigError(ValueError):
    """A robot configuration file that is missing a field or holds an invalid value."""


@dataclass(frozen=True)
class JointSpec:
    """One joint of the serial chain."""

    name: str
    kind: JointKind
    #: Unit axis in the frame carried by the previous joints (unused for ``insertion``: guide +z).
    axis: FloatArray
    #: Centre of rotation (remote centre) in that frame, mm; zeros for prismatic joints.
    centre_mm: FloatArray
    #: Range in joint units (mm or deg) and the size of one step in the same units.
    min: float
    max: float
    step: float
    unit: Literal["mm", "deg"]
    #: Pistons per stepper; a tooth pitch is ``2 * cylinders`` steps.
    cylinders: int
    #: Whether the joint steps at the loaded (slower) rate.
    loaded: bool

    @property
    def min_steps(self) -> int:
        return round(self.min / self.step)

    @property
    def max_steps(self) -> int:
        return round(self.max / self.step)

    @property
    def pitch_steps(self) -> int:
        """Steps in one tooth pitch (the rack re-engages a whole number of these behind)."""
        return 2 * self.cylinders

    @property
    def step_si(self) -> float:
        """Step size in mm (prismatic) or radians (revolute)."""
        return float(np.deg2rad(self.step)) if self.unit == "deg" else self.step


@dataclass(frozen=True)
class StepperSpec:
    """Pneumatic stepper behaviour shared by all joints (used by the simulated controller)."""

    step_rate_loaded_hz: float
    step_rate_unloaded_hz: float
    supply_nominal_kPa: float
    skip_prob_at_nominal: float
    skip_prob_max: float
    skip_pressure_min_kPa: float
    rack_hold_min_kPa: float
    supply_min_kPa: float | None = None
    """The lowest supply (kPa) at which this robot's steppers are trusted to move (optional in the TOML)."""

    @property
    def motion_supply_min_kPa(self) -> float:
        """``supply_min_kPa`` if the robot file gives it, else 90 % of ``supply_nominal_kPa``."""
        return 0.9 * self.supply_nominal_kPa if self.supply_min_kPa is None else self.supply_min_kPa

    def skip_probability(self, supply_kPa: float) -> float:
        """Probability that one commanded step is lost at this supply pressure (linear ramp)."""
        if supply_kPa >= self.supply_nominal_kPa:
            return self.skip_prob_at_nominal
        span = self.supply_nominal_kPa - self.skip_pressure_min_kPa
        frac = min(1.0, max(0.0, (self.supply_nominal_kPa - supply_kPa) / span))
        return self.skip_prob_at_nominal + frac * (self.skip_prob_max - self.skip_prob_at_nominal)


@dataclass(frozen=True)
class RobotModelConfig:
    """Everything in one robot TOML file."""

    path: Path
    name: str
    disclaimer: str
    joints: tuple[JointSpec, ...]
    #: Guide tip (mm) and guide rotation (columns x, y, z; z = needle) in the frame after the last
    #: motion joint, at q = 0.
    T_chain_guide0: FloatArray
    standoff_mm: float
    stepper: StepperSpec
    fiducials_robot_mm: FloatArray
    fiducial_diameter_mm: float
    fiducial_min_gap_mm: float
    #: Ground-truth placement of the simulated robot in the patient frame.
    sim_T_patient_robot: FloatArray

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]


def _err(path: Path, field: str, msg: str) -> RobotConfigError:
    return RobotConfigError(f"{path}: field '{field}': {msg}")


def _get(path: Path, table: dict[str, Any], key: str, field: str) -> Any:
    if key not in table:
        raise _err(path, field, "missing")
    return table[key]


def _float(path: Path, table: dict[str, Any], key: str, field: str) -> float:
    v = _get(path, table, key, field)
    if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
        raise _err(path, field, f"expected a finite number, got {v!r}")
    return float(v)


def _vec3(path: Path, table: dict[str, Any], key: str, field: str, unit: bool = False) -> FloatArray:
    v = _get(path, table, key, field)
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise _err(path, field, f"expected 3 numbers, got {v!r}") from exc
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise _err(path, field, f"expected 3 finite numbers, got {v!r}")
    if unit:
        n = float(np.linalg.norm(a))
        if n < 1e-9:
            raise _err(path, field, "zero-length axis")
        a = a / n
    return a


def _joint(path: Path, i: int, t: dict[str, Any]) -> JointSpec:
    f = f"joints[{i}]"
    name = _get(path, t, "name", f + ".name")
    if not isinstance(name, str) or not name:
        raise _err(path, f + ".name", f"expected a non-empty string, got {name!r}")
    kind = _get(path, t, "kind", f + ".kind")
    if kind not in ("prismatic", "revolute", "insertion"):
        raise _err(path, f + ".kind", f"expected prismatic, revolute or insertion, got {kind!r}")
    unit = _get(path, t, "unit", f + ".unit")
    want_unit = "deg" if kind == "revolute" else "mm"
    if unit != want_unit:
        raise _err(path, f + ".unit", f"a {kind} joint is in {want_unit}, got {unit!r}")
    axis = _vec3(path, t, "axis", f + ".axis", unit=True) if kind != "insertion" else np.array([0.0, 0.0, 1.0])
    centre = _vec3(path, t, "centre_mm", f + ".centre_mm") if kind == "revolute" else np.zeros(3)
    lo = _float(path, t, "min", f + ".min")
    hi = _float(path, t, "max", f + ".max")
    step = _float(path, t, "step", f + ".step")
    if step <= 0:
        raise _err(path, f + ".step", f"must be > 0, got {step}")
    if not lo < hi:
        raise _err(path, f + ".min", f"min {lo} must be below max {hi}")
    for key, v in (("min", lo), ("max", hi)):
        if abs(v / step - round(v / step)) > 1e-9:
            raise _err(path, f"{f}.{key}", f"{v} is not a whole number of steps of {step}")
    if not lo <= 0.0 <= hi:
        raise _err(path, f + ".min", f"the range [{lo}, {hi}] must contain 0 (q = 0 is the home pose)")
    cyl = _get(path, t, "cylinders", f + ".cylinders")
    if isinstance(cyl, bool) or not isinstance(cyl, int) or cyl < 1:
        raise _err(path, f + ".cylinders", f"expected a positive integer, got {cyl!r}")
    loaded = t.get("loaded", False)
    if not isinstance(loaded, bool):
        raise _err(path, f + ".loaded", f"expected true or false, got {loaded!r}")
    return JointSpec(name, kind, axis, centre, lo, hi, step, unit, cyl, loaded)


def load_robot_config(path: str | Path = DEFAULT_ROBOT_CONFIG) -> RobotModelConfig:
    """Read and validate a robot TOML file (default: the shipped Sunram7-like MODEL)."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError as exc:
        raise RobotConfigError(f"{p}: robot configuration file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise RobotConfigError(f"{p}: not valid TOML: {exc}") from exc

    model = _get(p, data, "model", "model")
    name = str(_get(p, model, "name", "model.name"))
    disclaimer = str(model.get("disclaimer", ""))

    raw_joints = _get(p, data, "joints", "joints")
    if not isinstance(raw_joints, list) or not raw_joints:
        raise _err(p, "joints", "expected a non-empty array of [[joints]] tables")
    joints = tuple(_joint(p, i, t) for i, t in enumerate(raw_joints))
    names = [j.name for j in joints]
    if len(set(names)) != len(names):
        raise _err(p, "joints", f"joint names must be unique, got {names}")
    kinds = [j.kind for j in joints]
    if kinds.count("insertion") != 1 or kinds[-1] != "insertion":
        raise _err(p, "joints", f"exactly one 'insertion' joint, listed last, is required; kinds are {kinds}")

    guide = _get(p, data, "guide", "guide")
    tip0 = _vec3(p, guide, "tip_at_zero_mm", "guide.tip_at_zero_mm")
    z = _vec3(p, guide, "neutral_direction", "guide.neutral_direction", unit=True)
    x = _vec3(p, guide, "neutral_x_axis", "guide.neutral_x_axis", unit=True)
    x = x - (x @ z) * z
    if np.linalg.norm(x) < 1e-6:
        raise _err(p, "guide.neutral_x_axis", "must not be parallel to guide.neutral_direction")
    x /= np.linalg.norm(x)
    T0 = np.eye(4)
    T0[:3, 0], T0[:3, 1], T0[:3, 2], T0[:3, 3] = x, np.cross(z, x), z, tip0
    standoff = _float(p, guide, "standoff_mm", "guide.standoff_mm")
    if standoff < 0:
        raise _err(p, "guide.standoff_mm", f"must be >= 0, got {standoff}")

    st = _get(p, data, "stepper", "stepper")
    vals = {
        k: _float(p, st, k, f"stepper.{k}")
        for k in (
            "step_rate_loaded_hz", "step_rate_unloaded_hz", "supply_nominal_kPa", "skip_prob_at_nominal",
            "skip_prob_max", "skip_pressure_min_kPa", "rack_hold_min_kPa",
        )
    }
    for k in ("step_rate_loaded_hz", "step_rate_unloaded_hz", "supply_nominal_kPa"):
        if vals[k] <= 0:
            raise _err(p, f"stepper.{k}", f"must be > 0, got {vals[k]}")
    for k in ("skip_prob_at_nominal", "skip_prob_max"):
        if not 0.0 <= vals[k] <= 1.0:
            raise _err(p, f"stepper.{k}", f"must be a probability in [0, 1], got {vals[k]}")
    if not vals["skip_pressure_min_kPa"] < vals["supply_nominal_kPa"]:
        raise _err(p, "stepper.skip_pressure_min_kPa", "must be below stepper.supply_nominal_kPa")
    supply_min: float | None = None
    if "supply_min_kPa" in st:
        supply_min = _float(p, st, "supply_min_kPa", "stepper.supply_min_kPa")
        if not 0.0 < supply_min <= vals["supply_nominal_kPa"]:
            raise _err(p, "stepper.supply_min_kPa",
                       f"must be > 0 and at most stepper.supply_nominal_kPa ({vals['supply_nominal_kPa']}), "
                       f"got {supply_min}")
    stepper = StepperSpec(**vals, supply_min_kPa=supply_min)

    fid = _get(p, data, "fiducials", "fiducials")
    pts = np.asarray(_get(p, fid, "positions_mm", "fiducials.positions_mm"), dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 4 or not np.all(np.isfinite(pts)):
        raise _err(p, "fiducials.positions_mm", f"expected >= 4 points of 3 numbers, got shape {pts.shape}")
    gap = _float(p, fid, "min_distance_gap_mm", "fiducials.min_distance_gap_mm")
    dists = sorted(float(np.linalg.norm(pts[a] - pts[b])) for a, b in itertools.combinations(range(len(pts)), 2))
    worst = float(np.min(np.diff(dists)))
    if worst < gap:
        raise _err(
            p, "fiducials.positions_mm",
            f"two pairwise distances differ by only {worst:.2f} mm (< min_distance_gap_mm {gap}); "
            "the layout could match in more than one order",
        )
    sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    if sv[2] < 1.0:
        raise _err(p, "fiducials.positions_mm", "the fiducials are (nearly) coplanar; a mirror match is possible")
    diameter = _float(p, fid, "diameter_mm", "fiducials.diameter_mm")

    sim = data.get("sim", {})
    T_pr = np.eye(4)
    if sim:
        from scipy.spatial.transform import Rotation

        eul = _vec3(p, sim, "placement_rotation_xyz_deg", "sim.placement_rotation_xyz_deg")
        T_pr[:3, :3] = Rotation.from_euler("xyz", eul, degrees=True).as_matrix()
        T_pr[:3, 3] = _vec3(p, sim, "placement_translation_mm", "sim.placement_translation_mm")

    return RobotModelConfig(
        path=p, name=name, disclaimer=disclaimer, joints=joints, T_chain_guide0=T0, standoff_mm=standoff,
        stepper=stepper, fiducials_robot_mm=pts, fiducial_diameter_mm=diameter, fiducial_min_gap_mm=gap,
        sim_T_patient_robot=T_pr,
    )
