"""Calibrate the artifact-to-physical offset table from simulation (tracker_core.mrsim).

For each angle θ to B0 and each readout relation, random needles (gauge, field strength as given) are
placed in the breast phantom at that angle; the refined slice the planner would choose (the plane through
the needle and B0) is simulated with its readout along the needle toward the tip, toward the entry, or
across it; ``locate_needle`` runs on the simulator's artifact mask without correction, and the offsets
of the physical needle (the simulator's truth) from the artifact's ends are recorded. The table holds
smooth robust fits in θ (per-cell medians, spreads and counts go into its metadata).

Run it with ``python -m tracker_core.tracking.tip_offset_calibration [--out static/tracking/tip_offset.json]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tracker_core.geometry import FloatArray, SlicePose
from tracker_core.localization import (
    DEFAULT_TABLE_PATH,
    READOUTS,
    LocalizationError,
    NeedlePrior,
    Readout,
    TipOffsetTable,
    locate_needle,
)

from .slice_planner import NeedleLine, PlannerConfig, SlicePlanner

#: Angles to B0 (degrees) the shipped table is tabulated at.
DEFAULT_ANGLES_DEG: tuple[float, ...] = (5.0, 15.0, 25.0, 35.0, 45.0, 55.0, 65.0, 75.0, 85.0)


@dataclass(frozen=True)
class OffsetSample:
    """One simulated slice's measured offsets (mm, along the located axis / across it)."""

    angle_deg: float
    readout: Readout
    tip_offset_mm: float
    entry_offset_mm: float
    lateral_offset_mm: float
    depth_mm: float
    n_pixels: int


def _direction_at_angle(theta_deg: float, phi: float, b0: FloatArray) -> FloatArray:
    """A unit direction at ``theta_deg`` to the line of ``b0``, azimuth ``phi`` about it."""
    b = b0 / np.linalg.norm(b0)
    e = np.array([1.0, 0.0, 0.0]) if abs(b[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = e - float(e @ b) * b
    u /= np.linalg.norm(u)
    v = np.cross(b, u)
    th = np.radians(theta_deg)
    d = np.cos(th) * b + np.sin(th) * (np.cos(phi) * u + np.sin(phi) * v)
    out: FloatArray = d / np.linalg.norm(d)
    return out


def calibration_pose(line: NeedleLine, readout: Readout, planner: SlicePlanner) -> SlicePose:
    """The planner's refined plane for ``line`` with its readout set to the given relation.

    (The tracker's own poses are normalised for Access-i, which decides whether the readout or the phase
    runs along the needle; here each relation is imaged on purpose so the table covers all three.)
    """
    a = line.direction_patient
    n = planner.refined_normal(a)
    centre = line.entry_patient + 0.5 * line.depth_mm * a
    if readout == "along_tip":
        read = a
    elif readout == "along_entry":
        read = -a
    else:
        read = np.cross(n, a)
    phase = np.cross(read, n)
    return SlicePose(centre, n, phase, read)


def collect_offset_samples(
    *,
    angles_deg: Sequence[float] = DEFAULT_ANGLES_DEG,
    readouts: Sequence[Readout] = READOUTS,
    n_per_cell: int = 6,
    field_strength_T: float = 1.5,
    gauge: int = 14,
    seed: int = 0,
    depth_range_mm: tuple[float, float] = (18.0, 65.0),
    planner: SlicePlanner | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[OffsetSample]:
    """Simulate ``n_per_cell`` refined slices per (angle, readout) and measure the offsets."""
    from tracker_core.mrsim import MRSimulator, Needle, Phantom  # imported here: mrsim is optional

    planner = planner or SlicePlanner(PlannerConfig())
    b0 = np.asarray(planner.config.b0_patient, dtype=np.float64)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x71F0]))
    zero = TipOffsetTable.zero()
    out: list[OffsetSample] = []
    phantoms: dict[int, Any] = {}
    for theta in angles_deg:
        for ro in readouts:
            got, tries = 0, 0
            while got < n_per_cell and tries < 40 * n_per_cell:
                tries += 1
                ph_seed = int(rng.integers(0, 4))
                if ph_seed not in phantoms:
                    phantoms[ph_seed] = Phantom.breast(seed=ph_seed)
                ph = phantoms[ph_seed]
                d = _direction_at_angle(float(theta), float(rng.uniform(0, 2 * np.pi)), b0)
                if float(d[1]) < 0.0:
                    d = -d  # the robot stands anterior/lateral: the needle points posterior, never from the chest
                tip = np.array([0.0, -12.0, 0.0]) + rng.uniform([-25, -15, -20], [25, 15, 20])
                if not bool(ph.contains(tip[None, :])[0]):
                    continue
                needle = Needle(tip, d, length_mm=150.0, gauge=gauge)
                entry = needle.entry_in(ph)
                if entry is None:
                    continue
                depth = float(np.linalg.norm(tip - entry))
                if not depth_range_mm[0] <= depth <= depth_range_mm[1]:
                    continue
                line = NeedleLine(entry, d, depth)
                pose = calibration_pose(line, ro, planner)
                sim = MRSimulator(ph, field_strength_T=field_strength_T, seed=int(rng.integers(0, 2**31)))
                res = sim.slice(pose, needle, shape=(192, 192), spacing=(1.5, 1.5),
                                thickness_mm=planner.config.thickness_mm)
                mask = res.artifact_mask
                if int(mask.sum()) < 10 or res.truth is None:
                    continue
                try:
                    est = locate_needle(mask, res.T_patient_pixel, prior=NeedlePrior(entry, d, depth),
                                        tip_offset=zero, b0_patient=b0)
                except LocalizationError:
                    continue
                a = est.axis_patient
                r_perp = pose.read - float(pose.read @ a) * a
                rn = float(np.linalg.norm(r_perp))
                lat = float((res.truth.tip_patient - est.artifact_tip_patient) @ (r_perp / rn)) if rn > 0.3 else 0.0
                out.append(OffsetSample(
                    angle_deg=float(theta), readout=ro,
                    tip_offset_mm=float((res.truth.tip_patient - est.artifact_tip_patient) @ a),
                    entry_offset_mm=float((res.truth.entry_patient - est.artifact_entry_patient) @ a),
                    lateral_offset_mm=lat, depth_mm=depth, n_pixels=est.n_pixels))
                got += 1
            if progress is not None:
                progress(f"θ={theta:4.1f}° {ro:11s}: {got} slices")
    return out


#: Below this angle to B0 the shaft has almost no artifact (sin²θ): the entry is not seen, only the tip's
#: bloom. Entry offsets are fitted on samples at or above it; the table says so in its metadata.
MIN_ENTRY_ANGLE_DEG = 12.0


def _robust_fit(theta_deg: FloatArray, y: FloatArray, at_deg: FloatArray) -> FloatArray:
    """Huber-IRLS fit of ``y ≈ c0 + c1·cosθ + c2·cos²θ``, evaluated at ``at_deg``.

    The tip's bloom and the shaft's field scale with cosθ and sin²θ = 1 − cos²θ, so a quadratic in cosθ
    is the natural smooth shape; the robust weights keep a broken mask from pulling the curve.
    """
    c = np.cos(np.radians(theta_deg))
    X = np.column_stack([np.ones_like(c), c, c * c])
    w = np.ones_like(y)
    coef = np.zeros(3)
    for _ in range(20):
        sw = np.sqrt(w)
        coef = np.linalg.lstsq(X * sw[:, None], y * sw, rcond=None)[0]
        r = y - X @ coef
        scale = max(1.4826 * float(np.median(np.abs(r))), 0.05)
        k = 1.345 * scale
        w = np.where(np.abs(r) <= k, 1.0, k / np.maximum(np.abs(r), 1e-12))
    ca = np.cos(np.radians(at_deg))
    out: FloatArray = np.column_stack([np.ones_like(ca), ca, ca * ca]) @ coef
    return out


def table_from_samples(samples: Sequence[OffsetSample], angles_deg: Sequence[float],
                       meta: dict[str, Any] | None = None) -> TipOffsetTable:
    """Smooth robust fits per readout relation, tabulated at ``angles_deg``; per-cell medians and robust
    spreads go into the metadata (so the table's residual scatter is visible)."""
    ang = np.asarray(angles_deg, dtype=np.float64)
    cols: dict[str, dict[str, FloatArray]] = {}
    cells: dict[str, dict[str, dict[str, list[float]]]] = {}
    counts: dict[str, list[int]] = {}
    for ro in READOUTS:
        cols[ro] = {}
        cells[ro] = {}
        ss = [s for s in samples if s.readout == ro]
        counts[ro] = [sum(1 for s in ss if s.angle_deg == th) for th in ang]
        for col in ("tip_offset_mm", "entry_offset_mm", "lateral_offset_mm"):
            use = [s for s in ss if col != "entry_offset_mm" or s.angle_deg >= MIN_ENTRY_ANGLE_DEG]
            if col == "lateral_offset_mm" and ro != "across":
                use = []  # a readout along the needle shifts it along itself: no lateral offset
            if len(use) >= 3:
                th = np.array([s.angle_deg for s in use])
                y = np.array([getattr(s, col) for s in use])
                fit = _robust_fit(th, y, ang)
                if col == "entry_offset_mm":
                    lo = float(_robust_fit(th, y, np.array([MIN_ENTRY_ANGLE_DEG]))[0])
                    fit = np.where(ang < MIN_ENTRY_ANGLE_DEG, lo, fit)
                cols[ro][col] = fit
            else:
                cols[ro][col] = np.zeros(ang.size)
            med, sd = [], []
            for th0 in ang:
                v = np.array([getattr(s, col) for s in ss if s.angle_deg == th0])
                m = float(np.median(v)) if v.size else float("nan")
                med.append(round(m, 3) if v.size else -999.0)
                sd.append(round(float(1.4826 * np.median(np.abs(v - m))), 3) if v.size else -1.0)
            cells[ro][col] = {"median": med, "robust_sd": sd}
    out_meta: dict[str, Any] = dict(meta or {})
    out_meta["cells"] = cells
    out_meta["n_samples"] = counts
    out_meta["min_entry_angle_deg"] = MIN_ENTRY_ANGLE_DEG
    out_meta["fit"] = "Huber IRLS, offset = c0 + c1·cosθ + c2·cos²θ per readout relation"
    return TipOffsetTable(ang, cols, out_meta)


def calibrate_tip_offset(*, angles_deg: Sequence[float] = DEFAULT_ANGLES_DEG, n_per_cell: int = 6,
                         field_strength_T: float = 1.5, gauge: int = 14, seed: int = 0,
                         planner: SlicePlanner | None = None, out_path: str | Path | None = None,
                         progress: Callable[[str], None] | None = None) -> TipOffsetTable:
    """Build the offset table from mrsim simulations; optionally write it to ``out_path`` (JSON)."""
    t0 = time.perf_counter()
    samples = collect_offset_samples(angles_deg=angles_deg, n_per_cell=n_per_cell, field_strength_T=field_strength_T,
                                     gauge=gauge, seed=seed, planner=planner, progress=progress)
    meta = {
        "source": "tracker_core.tracking.calibrate_tip_offset on tracker_core.mrsim artifact masks",
        "field_strength_T": field_strength_T, "gauge": gauge, "seed": seed, "n_per_cell": n_per_cell,
        "sequence": "mrsim default 2D bSSFP, 192x192, 1.5x1.5 mm, 5 mm slice",
        "refined_plane": "planner's B0 roll; readout set per relation",
        "elapsed_s": round(time.perf_counter() - t0, 1),
        "command": "python -m tracker_core.tracking.tip_offset_calibration",
    }
    table = table_from_samples(samples, angles_deg, meta)
    if out_path is not None:
        table.save(out_path)
    return table


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--out", default=str(DEFAULT_TABLE_PATH), help="where to write the table (JSON)")
    p.add_argument("--n-per-cell", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--field-strength", type=float, default=1.5)
    p.add_argument("--gauge", type=int, default=14)
    a = p.parse_args(argv)
    table = calibrate_tip_offset(n_per_cell=a.n_per_cell, seed=a.seed, field_strength_T=a.field_strength,
                                 gauge=a.gauge, out_path=a.out, progress=lambda s: print(s, file=sys.stderr))
    print(f"wrote {a.out} ({table.meta.get('elapsed_s')} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
