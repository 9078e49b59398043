"""The paper's two evaluation phantoms, as analytic scenes for the simulated C-arm.

Phantom 1 ("printed"): a 3D-printed block screwed to the robot from below with six 2 mm metal target
balls (fixed in the robot frame). Phantom 2 ("spine"): a spine model in candle wax inside an acrylic
box (20 cm) with five 2 mm targets (fixed in the patient frame); the robot sits on top. Both carry the
robot's end-effector with five 5 mm metal spheres (plastic body around them). The patient frame's
origin is the C-arm isocentre; the robot's guide points posterior (+y, into the phantom from above).

Target-to-entry distances are 40–80 mm as in the paper. Positions are in mm; attenuation in 1/mm
(effective values for a ~70 kV beam: steel 0.5, bone 0.045, acrylic 0.024, wax 0.018, 20 % PLA infill 0.008).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from tracker_core.geometry import FloatArray

from .sim_carm import Box, Ellipsoid, Phantom, Sphere

MU_STEEL = 0.5
MU_BONE = 0.045
MU_ACRYLIC = 0.024
MU_WAX = 0.018
MU_PLA_INFILL = 0.008

#: robot frame → patient at zero placement error: robot x = patient L, robot y = patient F, robot z = patient P
R_PATIENT_ROBOT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
#: robot pivot in patient mm when nominally placed (end-effector and targets straddle the isocentre)
PIVOT_PATIENT = np.array([0.0, -37.0, 0.0])
#: z of the phantom surface (entry plane) in the robot frame, mm
SKIN_Z_ROBOT = 35.0

PHANTOM1_TARGETS_ROBOT = np.array(
    [
        [-15.0, 10.0, 85.0],
        [12.0, -8.0, 95.0],
        [0.0, 20.0, 105.0],
        [20.0, 15.0, 90.0],
        [-20.0, -15.0, 110.0],
        [5.0, -22.0, 100.0],
    ]
)
#: phantom 2 targets in patient mm (around the spine, 50–75 mm under the box top at y = −2)
PHANTOM2_TARGETS_PATIENT = np.array(
    [
        [-18.0, 55.0, 12.0],
        [15.0, 62.0, -10.0],
        [0.0, 70.0, 20.0],
        [22.0, 50.0, 18.0],
        [-10.0, 66.0, -22.0],
    ]
)

PhantomName = Literal["printed", "spine"]


@dataclass(frozen=True)
class Scene:
    """One set-up on the table: what is rendered and the truth the bench scores against."""

    name: str
    phantom: Phantom
    T_patient_robot: FloatArray
    """True robot pose (robot frame at home → patient mm)."""
    spheres_patient: FloatArray
    """True end-effector sphere centres (including manufacturing error), patient mm."""
    targets_patient: FloatArray
    """True target ball centres, patient mm."""
    skin_z_robot: float
    """Entry-plane height in the robot frame (mm)."""


def _pose(rotvec_deg: ArrayLike, t: ArrayLike) -> FloatArray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(np.asarray(rotvec_deg, float))).as_matrix() @ R_PATIENT_ROBOT
    T[:3, 3] = np.asarray(t, float)
    return T


def build_scene(
    name: PhantomName,
    layout_mm: ArrayLike,
    rng: np.random.Generator,
    *,
    placement_mm: float = 5.0,
    placement_deg: float = 3.0,
    sphere_error_mm: float = 0.05,
    sphere_diameter_mm: float = 5.0,
) -> Scene:
    """A phantom with the robot placed with random error (``placement_*`` SDs) and sphere positions
    deviating from the CAD layout by ``sphere_error_mm`` (SD per axis, the printed end-effector's tolerance)."""
    L = np.asarray(layout_mm, float)
    T = _pose(rng.normal(0, placement_deg, 3), PIVOT_PATIENT + rng.normal(0, placement_mm, 3) * [1, 0.3, 1])
    spheres = (L + rng.normal(0, sphere_error_mm, L.shape)) @ T[:3, :3].T + T[:3, 3]
    ph = Phantom()
    ph.spheres.extend(Sphere(c, sphere_diameter_mm / 2, MU_STEEL, f"fiducial {k}") for k, c in enumerate(spheres))
    # the printed end-effector body (plastic) around the spheres and guide
    ee_c = L.mean(axis=0)
    ph.boxes.append(Box(T[:3, :3] @ ee_c + T[:3, 3], np.array([40.0, 40.0, 22.0]), MU_PLA_INFILL, T[:3, :3]))
    if name == "printed":
        targets = PHANTOM1_TARGETS_ROBOT @ T[:3, :3].T + T[:3, 3]
        ph.boxes.append(
            Box(
                T[:3, :3] @ np.array([0.0, 0.0, 80.0]) + T[:3, 3],
                np.array([55.0, 55.0, 45.0]),
                MU_PLA_INFILL,
                T[:3, :3],
            )
        )
    elif name == "spine":
        targets = PHANTOM2_TARGETS_PATIENT.copy()
        top = -2.0
        outer = Box(np.array([0.0, top + 60.0, 0.0]), np.array([100.0, 60.0, 100.0]), MU_ACRYLIC)
        inner = Box(np.array([0.0, top + 63.0, 0.0]), np.array([95.0, 57.0, 95.0]), MU_WAX - MU_ACRYLIC)
        ph.boxes.extend([outer, inner])
        for z in np.arange(-84.0, 85.0, 28.0):
            ph.ellipsoids.append(Ellipsoid(np.array([0.0, top + 95.0, z]), np.array([22.0, 15.0, 11.0]), MU_BONE))
            ph.ellipsoids.append(Ellipsoid(np.array([0.0, top + 80.0, z + 4]), np.array([5.0, 12.0, 6.0]), MU_BONE))
        # the robot stands on the box: skin plane follows the box top, not the robot
    else:
        raise ValueError(f"unknown phantom {name!r}: 'printed' or 'spine'")
    ph.spheres.extend(Sphere(c, 1.0, MU_STEEL, f"target {k}") for k, c in enumerate(targets))
    return Scene(
        name=name,
        phantom=ph,
        T_patient_robot=T,
        spheres_patient=spheres,
        targets_patient=targets,
        skin_z_robot=SKIN_Z_ROBOT,
    )


def entry_for_target(
    scene: Scene, target_index: int, rng: np.random.Generator, *, pivot_range_mm: float = 15.0
) -> FloatArray:
    """A skin entry point (patient mm) for a target, as an operator would choose one the robot can reach.

    A pivot position is drawn uniformly in ±``pivot_range_mm`` (robot XY) and the entry is where the line
    pivot → target crosses the entry plane z = skin_z_robot (robot frame).
    """
    T = scene.T_patient_robot
    t_r = np.linalg.solve(T[:3, :3], scene.targets_patient[target_index] - T[:3, 3])
    pivot = np.array([rng.uniform(-pivot_range_mm, pivot_range_mm), rng.uniform(-pivot_range_mm, pivot_range_mm), 0.0])
    n = (t_r - pivot) / np.linalg.norm(t_r - pivot)
    e_r = pivot + (scene.skin_z_robot - pivot[2]) / n[2] * n
    return np.asarray(T[:3, :3] @ e_r + T[:3, 3], dtype=np.float64)
