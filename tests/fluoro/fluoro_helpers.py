"""Helpers for the fluoroscopy tests (importable: tests/fluoro is on sys.path under pytest's default mode)."""

from __future__ import annotations

from tracker_core.fluoro.sim_carm import GeometryPerturbation, SimulatedCArm


def small_carm(perturbed: bool = True) -> SimulatedCArm:
    """384² px at 0.8 mm: a 5 mm sphere is ~5 px in radius (fast, still sub-pixel accurate)."""
    return SimulatedCArm(rows=384, columns=384, pixel_spacing_mm=(0.8, 0.8),
                         perturbation=GeometryPerturbation() if perturbed else GeometryPerturbation.none())
