"""The three-slice planner: two cross-sections (entry, tip) and the refined slice that contains the needle.

Everything is patient LPS mm; every pose returned is normalised for Access-i
(:meth:`SlicePose.normalized_for_access_i`: unit, orthogonal, ``normal = phase × read``, each vector's
largest-magnitude component positive). The choices and why are in docs/tracking.md:

* cross-sections perpendicular to the predicted needle (or strictly axial), at ``entry_inset_mm`` inside
  the skin and ``tip_backoff_mm`` behind the tip, centred on the predicted needle;
* the refined slice contains the axis, rolled about it so that it also contains B0 (the bore axis),
  blending smoothly to the standard plane that best contains the needle when the needle runs nearly
  parallel to B0; its readout runs along the needle (or its phase, where the Access-i sign rule forbids a
  readout along the needle), and its centre is the needle's midpoint so the FOV holds the whole needle;
* a bounded neighbour search: a fixed, small set of tilts about the entry and parallel offsets.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray, SlicePose, rotation_about_axis

CrossSectionMode = Literal["perpendicular", "axial"]
RefinedRoll = Literal["b0", "sagittal", "coronal", "axial"]

#: Patient-frame normals of the standard planes (LPS): sagittal ⟂ x (L), coronal ⟂ y (P), axial ⟂ z (S).
STANDARD_NORMALS: dict[str, FloatArray] = {
    "sagittal": np.array([1.0, 0.0, 0.0]),
    "coronal": np.array([0.0, 1.0, 0.0]),
    "axial": np.array([0.0, 0.0, 1.0]),
}


class PlanningError(ValueError):
    """A plan that cannot be made from the given needle (the message says what and why)."""


@dataclass(frozen=True)
class PlannerConfig:
    """How the planner places the three slices (mm, degrees)."""

    cross_section_mode: CrossSectionMode = "perpendicular"
    """``perpendicular``: cross-sections normal to the predicted needle; ``axial``: strictly axial planes."""
    entry_inset_mm: float = 5.0
    """The entry cross-section cuts the needle this far inside the skin, along the needle."""
    tip_backoff_mm: float = 6.0
    """The tip cross-section cuts the needle this far behind the tip (clear of the tip's bloom and the
    slab's half thickness, so it sees the shaft, not the tip)."""
    min_baseline_mm: float = 8.0
    """If the two cuts would be closer than this (short insertion), they go to 25 % and 75 % of the depth."""
    min_cut_gap_mm: float = 2.0
    """A tip cut moved back toward the entry (``plan_cross_sections(tip_retreat_mm=...)``) stays at least this
    far beyond the entry cut, and an entry cut moved deeper (``entry_advance_mm=...``) this far short of the tip
    cut."""
    refined_roll: RefinedRoll = "b0"
    """Rotation of the refined plane about the needle: ``b0`` (contains B0) or the standard plane closest
    to ``sagittal`` / ``coronal`` / ``axial`` that contains the needle."""
    b0_patient: tuple[float, float, float] = (0.0, 0.0, -1.0)
    """B0 direction in patient LPS (head-first supine: device +z = patient −z)."""
    b0_blend_deg: float = 10.0
    """Below about this angle between needle and B0 the B0 plane fades into the best standard plane."""
    min_axial_angle_deg: float = 20.0
    """In ``axial`` mode, a needle within this angle of the axial plane is cut perpendicularly instead
    (an axial plane would slice it lengthwise, not across)."""
    fov_mm: tuple[float, float] = (288.0, 288.0)
    """Field of view (read, phase) of every slice; the refined slice must hold the whole needle."""
    fov_margin_mm: float = 10.0
    """Needle ends must lie at least this far inside the refined FOV."""
    search_tilts_deg: tuple[float, ...] = (3.0, -3.0)
    """Neighbour search: tilts of the refined plane about the in-plane perpendicular through the entry."""
    search_offsets_mm: tuple[float, ...] = (2.5, -2.5)
    """Neighbour search: parallel offsets of the refined plane along its normal."""
    thickness_mm: float = 5.0
    """Slice thickness (informational for the plan; the scanner's template sets it)."""

    def __post_init__(self) -> None:
        if self.cross_section_mode not in ("perpendicular", "axial"):
            raise PlanningError(f"cross_section_mode must be 'perpendicular' or 'axial', got "
                                f"{self.cross_section_mode!r}")
        if self.refined_roll not in ("b0", "sagittal", "coronal", "axial"):
            raise PlanningError(f"refined_roll must be b0/sagittal/coronal/axial, got {self.refined_roll!r}")
        for name in ("entry_inset_mm", "tip_backoff_mm", "min_baseline_mm", "min_cut_gap_mm", "fov_margin_mm"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v < 0:
                raise PlanningError(f"PlannerConfig.{name} must be finite and >= 0, got {v}")
        if len(self.fov_mm) != 2 or min(self.fov_mm) <= 0:
            raise PlanningError(f"PlannerConfig.fov_mm must be two positive numbers, got {self.fov_mm}")
        if float(np.linalg.norm(self.b0_patient)) < 1e-9:
            raise PlanningError("PlannerConfig.b0_patient must be a non-zero vector")
        if len(self.search_tilts_deg) + len(self.search_offsets_mm) > 8:
            raise PlanningError("the neighbour search is bounded to 8 planes; give fewer tilts/offsets")


@dataclass(frozen=True)
class NeedleLine:
    """The needle the planner plans for: an entry point, a unit direction and a depth (patient mm)."""

    entry_patient: FloatArray
    direction_patient: FloatArray
    depth_mm: float

    def __post_init__(self) -> None:
        e = np.asarray(self.entry_patient, dtype=np.float64).reshape(-1)
        d = np.asarray(self.direction_patient, dtype=np.float64).reshape(-1)
        if e.shape != (3,) or d.shape != (3,) or not (np.all(np.isfinite(e)) and np.all(np.isfinite(d))):
            raise PlanningError(f"needle entry/direction must be finite 3-vectors, got {e.tolist()}, {d.tolist()}")
        nd = float(np.linalg.norm(d))
        if nd < 1e-9:
            raise PlanningError("needle direction has zero length")
        depth = float(self.depth_mm)
        if not np.isfinite(depth) or depth < 0:
            raise PlanningError(f"needle depth must be finite and >= 0, got {self.depth_mm}")
        object.__setattr__(self, "entry_patient", e)
        object.__setattr__(self, "direction_patient", d / nd)
        object.__setattr__(self, "depth_mm", depth)

    @classmethod
    def from_points(cls, entry: ArrayLike, tip: ArrayLike) -> NeedleLine:
        e = np.asarray(entry, dtype=np.float64).reshape(3)
        t = np.asarray(tip, dtype=np.float64).reshape(3)
        d = t - e
        n = float(np.linalg.norm(d))
        if n < 1e-9:
            raise PlanningError("needle entry and tip coincide; no direction")
        return cls(e, d / n, n)

    @property
    def tip_patient(self) -> FloatArray:
        out: FloatArray = self.entry_patient + self.depth_mm * self.direction_patient
        return out

    def point_at(self, s_mm: float) -> FloatArray:
        """The point ``s_mm`` past the entry along the needle."""
        out: FloatArray = self.entry_patient + float(s_mm) * self.direction_patient
        return out


@dataclass(frozen=True)
class CrossSectionPlan:
    """The two cross-sections and where they are meant to cut the needle."""

    entry: SlicePose
    tip: SlicePose
    entry_cut_mm: float
    """Distance past the entry (along the needle) where the entry cross-section cuts it."""
    tip_cut_mm: float
    """Distance past the entry where the tip cross-section cuts it."""
    mode_used: CrossSectionMode
    notes: tuple[str, ...] = field(default_factory=tuple)


def _unit(v: FloatArray) -> FloatArray:
    out: FloatArray = v / float(np.linalg.norm(v))
    return out


def _any_perp(a: FloatArray) -> FloatArray:
    e = np.zeros(3)
    e[int(np.argmin(np.abs(a)))] = 1.0
    return _unit(e - float(e @ a) * a)


def _best_standard_normal(a: FloatArray, candidates: tuple[str, ...] = ("sagittal", "coronal", "axial")) -> FloatArray:
    """Of the standard planes, the normal most perpendicular to the needle (the plane best containing it)."""
    best = min(candidates, key=lambda k: (abs(float(STANDARD_NORMALS[k] @ a)), k))
    return STANDARD_NORMALS[best]


def _in_plane_from_normal(a: FloatArray, e: FloatArray) -> FloatArray:
    """The plane containing ``a`` whose normal is closest to ``e``: normal = e − (e·a)a, normalised."""
    n = e - float(e @ a) * a
    nn = float(np.linalg.norm(n))
    if nn < 1e-6:
        raise PlanningError("the needle is parallel to the requested standard normal; no such plane")
    return n / nn


class SlicePlanner:
    """Plans SlicePoses from a :class:`NeedleLine` (the FK prior or the latest estimate)."""

    def __init__(self, config: PlannerConfig | None = None) -> None:
        self.config = config or PlannerConfig()
        self._b0 = _unit(np.asarray(self.config.b0_patient, dtype=np.float64))

    # ------------------------------------------------------------------ cross-sections
    def cut_depths(self, depth_mm: float, *, entry_advance_mm: float = 0.0) -> tuple[float, float]:
        """Where (mm past the entry) the entry and tip cross-sections cut a needle inserted ``depth_mm``.

        ``entry_advance_mm`` moves the entry cut that much deeper, toward the tip (never closer to the tip cut than
        ``min_cut_gap_mm``): the tracker's way past a stretch near the skin where the needle cannot be seen."""
        c = self.config
        if not np.isfinite(entry_advance_mm) or entry_advance_mm < 0:
            raise PlanningError(f"entry_advance_mm must be finite and >= 0, got {entry_advance_mm}")
        s_entry, s_tip = c.entry_inset_mm, depth_mm - c.tip_backoff_mm
        if s_tip - s_entry < c.min_baseline_mm:
            s_entry, s_tip = 0.25 * depth_mm, 0.75 * depth_mm
        if entry_advance_mm > 0:
            s_entry = min(s_entry + float(entry_advance_mm), max(s_entry, s_tip - c.min_cut_gap_mm))
        return float(s_entry), float(s_tip)

    def _cross_section(self, p: FloatArray, a: FloatArray, mode: CrossSectionMode) -> SlicePose:
        if mode == "axial":
            n = STANDARD_NORMALS["axial"]
            read_hint = np.array([0.0, 1.0, 0.0])  # A–P readout: the usual axial read direction
        else:
            n = a
            # Read along B0's projection (or the patient axis least aligned with the needle): deterministic.
            h = self._b0 - float(self._b0 @ a) * a
            read_hint = h if float(np.linalg.norm(h)) > 0.2 else _any_perp(a)
        pose = SlicePose.from_normal(p, n, read_hint=read_hint)
        return pose.normalized_for_access_i()

    def plan_cross_sections(self, needle: NeedleLine, *, tip_retreat_mm: float = 0.0,
                            entry_advance_mm: float = 0.0) -> CrossSectionPlan:
        """The entry and tip cross-sections for ``needle``; each centred where it cuts the needle.

        ``tip_retreat_mm`` moves the tip cut that much back toward the entry (never closer to the entry cut
        than ``min_cut_gap_mm``): the tracker's search for a needle shallower than predicted.
        ``entry_advance_mm`` moves the entry cut that much deeper first (:meth:`cut_depths`): the tracker's way
        past a needle that its entry cut cannot see near the skin."""
        c = self.config
        a = needle.direction_patient
        s_entry, s_tip = self.cut_depths(needle.depth_mm, entry_advance_mm=entry_advance_mm)
        if not np.isfinite(tip_retreat_mm) or tip_retreat_mm < 0:
            raise PlanningError(f"tip_retreat_mm must be finite and >= 0, got {tip_retreat_mm}")
        if tip_retreat_mm > 0:
            s_tip = max(s_tip - float(tip_retreat_mm), min(s_tip, s_entry + c.min_cut_gap_mm))
        mode: CrossSectionMode = c.cross_section_mode
        notes: list[str] = []
        if mode == "axial":
            # An axial plane at the height of the cut point cuts the needle line exactly there.
            elev = float(np.degrees(np.arcsin(min(1.0, abs(float(a[2]))))))
            if elev < c.min_axial_angle_deg:
                notes.append(f"needle only {elev:.1f}° out of the axial plane (< {c.min_axial_angle_deg}°): "
                             "cut perpendicularly instead")
                mode = "perpendicular"
        entry = self._cross_section(needle.point_at(s_entry), a, mode)
        tip = self._cross_section(needle.point_at(s_tip), a, mode)
        return CrossSectionPlan(entry, tip, s_entry, s_tip, mode, tuple(notes))

    # ------------------------------------------------------------------ refined slice
    def refined_normal(self, a: FloatArray) -> FloatArray:
        """Unit normal of the refined plane containing direction ``a`` (see the module docstring)."""
        c = self.config
        a = _unit(np.asarray(a, dtype=np.float64))
        if c.refined_roll != "b0":
            return _in_plane_from_normal(a, STANDARD_NORMALS[c.refined_roll])
        # In-plane perpendicular w: B0's part across the needle, blended with the best standard plane's
        # in-plane perpendicular so the plane stays defined (and continuous) as the needle nears B0.
        b_perp = self._b0 - float(self._b0 @ a) * a
        n_std = _in_plane_from_normal(a, _best_standard_normal(a))
        w_std = np.cross(n_std, a)
        if float(w_std @ b_perp) < 0:
            w_std = -w_std
        # The blend weight fades fast with the angle to B0: it only matters within ~2× b0_blend_deg.
        eps = float(np.sin(np.radians(c.b0_blend_deg)))
        k = eps * float(np.exp(-((float(np.linalg.norm(b_perp)) / max(eps, 1e-9)) ** 2)))
        w = b_perp + k * w_std
        w = _unit(w - float(w @ a) * a)
        return _unit(np.cross(a, w))

    def plan_refined(self, needle: NeedleLine) -> SlicePose:
        """The refined slice: contains the needle line, read (or phase) along it, centred on its midpoint."""
        c = self.config
        a = needle.direction_patient
        half = 0.5 * needle.depth_mm
        if needle.depth_mm + 2 * c.fov_margin_mm > min(c.fov_mm):
            raise PlanningError(f"needle of {needle.depth_mm:.1f} mm does not fit a {min(c.fov_mm):.0f} mm FOV "
                                f"with {c.fov_margin_mm:.0f} mm margins")
        n = self.refined_normal(a)
        centre = needle.entry_patient + half * a
        pose = SlicePose.from_normal(centre, n, read_hint=a)  # read = a exactly (a ⟂ n)
        return pose.normalized_for_access_i()

    def search_planes(self, needle: NeedleLine, refined: SlicePose) -> list[SlicePose]:
        """The neighbour planes tried when the needle is not seen whole in ``refined``.

        Tilts pivot about the entry (the robot's guide holds the needle there) about the in-plane
        perpendicular to the needle; offsets shift the plane along its normal. Bounded by the config.
        """
        c = self.config
        a = needle.direction_patient
        n = refined.normal
        w = np.cross(n, a)
        if float(np.linalg.norm(w)) < 1e-6:
            raise PlanningError("the refined plane does not contain the needle direction")
        w = _unit(w)
        E = needle.entry_patient
        centre = refined.position
        out: list[SlicePose] = []
        for tilt in c.search_tilts_deg:
            R = rotation_about_axis(w, np.radians(tilt))
            a2 = R @ a
            out.append(SlicePose.from_normal(E + R @ (centre - E), R @ n, read_hint=a2).normalized_for_access_i())
        for off in c.search_offsets_mm:
            out.append(SlicePose.from_normal(centre + off * n, n, read_hint=a).normalized_for_access_i())
        return out


def plane_contains_line(pose: SlicePose, point: ArrayLike, direction: ArrayLike, length_mm: float) -> float:
    """Largest distance (mm) from ``pose``'s plane of the segment ``point`` → ``point + length·direction``."""
    p = np.asarray(point, dtype=np.float64).reshape(3)
    d = _unit(np.asarray(direction, dtype=np.float64).reshape(3))
    ends = np.stack([p, p + float(length_mm) * d])
    return float(np.max(np.abs(pose.signed_distance(ends))))
