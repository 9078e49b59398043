"""Registration: fiducial spheres found in a volume, matched without knowing the order, Kabsch → T_patient_robot."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from robot_volumes import oblique_T_patient_voxel, render_spheres
from scipy.spatial.transform import Rotation

from robot_link import (
    AmbiguousFiducialsError,
    RegistrationError,
    TooFewFiducialsError,
    detect_fiducials,
    kabsch,
    load_robot_config,
    match_layout,
    register_points,
    register_robot,
)
from robot_link.registration import FiducialDetections
from tracker_core.geometry import transform_points

CFG = load_robot_config()
LAYOUT = CFG.fiducials_robot_mm


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error mm at the fiducials' centroid, rotation error deg)."""
    c = transform_points(T_true, LAYOUT.mean(axis=0))
    dT = np.linalg.inv(T_true) @ T_est
    ang = float(np.rad2deg(Rotation.from_matrix(dT[:3, :3]).magnitude()))
    return float(np.linalg.norm(transform_points(T_est, LAYOUT.mean(axis=0)) - c)), ang


def placement(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = CFG.sim_T_patient_robot.copy()
    T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.15, 3)).as_matrix() @ T[:3, :3]
    T[:3, 3] += rng.uniform(-5, 5, 3)
    return T


@pytest.mark.parametrize("seed", [0, 1])
def test_synthetic_volume_gives_the_placement_within_half_a_mm_and_degree(seed: int) -> None:
    T_true = placement(seed)
    fid = transform_points(T_true, LAYOUT)
    c = fid.mean(axis=0)
    T_pv = oblique_T_patient_voxel((0.9, 1.1, 1.4), c - np.array([55.0, 50.0, 45.0]), [4.0, -3.0, 6.0 + seed])
    distractor = c + np.array([0.0, 0.0, 30.0])  # a bright sphere that is not a fiducial
    vol = render_spheres((70, 100, 130), T_pv, np.vstack([fid, distractor]), CFG.fiducial_diameter_mm, seed=seed)
    res = register_robot(vol, T_pv, CFG)
    dt, dang = pose_error(res.T_patient_robot, T_true)
    assert dt < 0.5 and dang < 0.5
    assert res.n_matched == 6 and res.rms_mm < 0.3
    assert np.all(res.residuals_mm < 0.5)
    np.testing.assert_allclose(res.T_robot_patient @ res.T_patient_robot, np.eye(4), atol=1e-12)
    # Each detection was labelled with the right fiducial, in whatever order it was found.
    found = res.detections.centres_patient_mm[res.assignment]
    np.testing.assert_allclose(found, fid, atol=0.5)


def test_detection_is_sub_voxel() -> None:
    T_pv = oblique_T_patient_voxel((1.5, 1.5, 1.5), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    centres = np.array([[20.3, 21.7, 22.45], [50.8, 30.1, 40.6]])
    vol = render_spheres((50, 50, 50), T_pv, centres, 5.0, noise_sd=5.0)
    det = detect_fiducials(vol, T_pv, 5.0)
    d = np.linalg.norm(det.centres_patient_mm[:, None] - centres[None], axis=-1)
    assert d.shape[0] == 2 and np.all(d.min(axis=0) < 0.2)  # 1.5 mm voxels, < 0.2 mm error


def test_matching_ignores_order_missing_fiducials_and_spurious_points() -> None:
    T_true = placement(3)
    fid = transform_points(T_true, LAYOUT)
    rng = np.random.default_rng(0)
    order = rng.permutation(6)[:5]  # one fiducial missing, order shuffled
    pts = np.vstack([fid[order], np.add(fid.mean(axis=0), [7.0, -11.0, 13.0])])
    a = match_layout(pts, LAYOUT)
    for layout_i, det_i in enumerate(a):
        if det_i >= 0:
            assert det_i < 5 and order[det_i] == layout_i
    assert (a < 0).sum() == 1
    res = register_points(FiducialDetections(pts, np.ones(6), np.ones(6)), LAYOUT)
    assert pose_error(res.T_patient_robot, T_true)[0] < 1e-6
    assert np.isnan(res.residuals_mm).sum() == 1


def test_too_few_fiducials_is_a_clear_error() -> None:
    fid = transform_points(CFG.sim_T_patient_robot, LAYOUT)
    with pytest.raises(TooFewFiducialsError, match="at least 4"):
        match_layout(fid[:3], LAYOUT)
    noise = fid[:4] + np.array([[0, 0, 0], [9, 0, 0], [0, 9, 0], [0, 0, 9.0]])
    with pytest.raises(TooFewFiducialsError, match="match"):
        match_layout(noise, LAYOUT)
    T_pv = oblique_T_patient_voxel((1.0, 1.0, 1.0), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(TooFewFiducialsError):
        register_robot(render_spheres((30, 30, 30), T_pv, np.zeros((0, 3)), 5.0), T_pv, CFG)


def test_a_symmetric_layout_is_reported_ambiguous() -> None:
    square = np.array([[0.0, 0, 0], [40, 0, 0], [40, 30, 0], [0, 30, 0], [20, 15, 25]])
    with pytest.raises(AmbiguousFiducialsError, match="ways"):
        match_layout(square + 100.0, square)


def test_kabsch_recovers_a_rigid_transform_and_rejects_degenerate_input() -> None:
    T = placement(5)
    T_est, res, rms = kabsch(LAYOUT, transform_points(T, LAYOUT))
    np.testing.assert_allclose(T_est, T, atol=1e-9)
    assert rms < 1e-9 and res.shape == (6,)
    with pytest.raises(RegistrationError, match="collinear"):
        kabsch([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 0, 0], [1, 0, 0], [2, 0, 0]])
    with pytest.raises(RegistrationError, match="3D array"):
        detect_fiducials(np.zeros((4, 4)), np.eye(4), 5.0)


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("tracker_core.mrsim") is None, reason="tracker_core.mrsim not present")
def test_mrsim_volume_gives_the_placement_within_half_a_mm_and_degree() -> None:
    from tracker_core.mrsim import MRSimulator, Phantom

    T_true = CFG.sim_T_patient_robot
    fid = transform_points(T_true, LAYOUT)
    sim = MRSimulator(Phantom.breast(seed=0), seed=0)
    vol = sim.volume(fiducials_patient=fid, fiducial_radius_mm=CFG.fiducial_diameter_mm / 2.0, spacing_mm=1.5)
    res = register_robot(np.asarray(vol.array), vol.T_patient_voxel, CFG)
    dt, dang = pose_error(res.T_patient_robot, T_true)
    assert dt < 0.5 and dang < 0.5
    assert res.n_matched == 6 and res.rms_mm < 0.3
