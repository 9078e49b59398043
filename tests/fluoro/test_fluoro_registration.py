"""Correspondence (rays → candidates → RANSAC/ICP), LM refinement and the whole registration."""

from __future__ import annotations

import numpy as np
import pytest
from fluoro_helpers import small_carm

from tracker_core.fluoro import (
    Blob,
    RegistrationError,
    kabsch,
    refine_poses,
    register_end_effector,
    triangulate,
)
from tracker_core.fluoro.phantoms import build_scene
from tracker_core.fluoro.sim_carm import SimulatedCArm


def _blobs(px: np.ndarray) -> list[Blob]:
    return [Blob(u=float(u), v=float(v), radius_px=13.0, response=1.0, contrast=2.0) for u, v in px]


def _setup(layout, seed: int, pair=((0.0, 0.0), (-90.0, 0.0))):
    rng = np.random.default_rng(seed)
    scene = build_scene("printed", layout, rng, sphere_error_mm=0.0)
    cam = SimulatedCArm()
    nominal = [cam.nominal_view(*a) for a in pair]
    true = [cam.true_view(*a, rng) for a in pair]
    return rng, scene, nominal, true


def test_kabsch_recovers_a_rigid_motion() -> None:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 3)) * 30
    from scipy.spatial.transform import Rotation

    R = Rotation.random(random_state=1).as_matrix()
    B = A @ R.T + [5.0, -3.0, 8.0]
    T = kabsch(A, B)
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-10)
    np.testing.assert_allclose(T[:3, 3], [5.0, -3.0, 8.0], atol=1e-9)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_correspondence_under_permuted_and_partly_missing_detections(layout, seed: int) -> None:
    rng, scene, nominal, true = _setup(layout, seed)
    px = [v.project(scene.spheres_patient) + rng.normal(0, 0.05, (5, 2)) for v in true]
    perm_a, perm_b = rng.permutation(5), rng.permutation(5)
    hidden = int(rng.integers(5))
    keep_b = [i for i in perm_b if i != hidden]  # one sphere hidden in image 2
    dets_a = _blobs(px[0][perm_a])
    dets_b = _blobs(px[1][keep_b]) + _blobs(np.array([[100.0, 900.0]]))  # plus a spurious blob
    reg = register_end_effector(nominal, layout, detections=[dets_a, dets_b], rng=rng)
    for k in range(5):
        assert perm_a[reg.assignment[k, 0]] == k
        if k == hidden:
            assert reg.assignment[k, 1] == -1
        else:
            assert keep_b[reg.assignment[k, 1]] == k
    assert reg.n_spheres_matched == 5
    # the fitted pose matches the truth where it matters: at the targets, in the robot frame
    T_err = np.linalg.inv(scene.T_patient_robot) @ reg.T_patient_layout
    tg = np.c_[scene.targets_patient, np.ones(len(scene.targets_patient))]
    for view_est, view_true in [(reg.views, true)]:
        for t in scene.targets_patient:
            p = triangulate(view_est, np.array([vt.project(t[None])[0] for vt in view_true])).point
            p_robot_est = np.linalg.solve(reg.T_patient_layout[:3, :3], p - reg.T_patient_layout[:3, 3])
            p_robot_true = np.linalg.solve(scene.T_patient_robot[:3, :3], t - scene.T_patient_robot[:3, 3])
            assert np.linalg.norm(p_robot_est - p_robot_true) < 0.3
    assert np.isfinite(T_err).all() and tg.shape[1] == 4


def test_fewer_than_three_spheres_is_a_clear_error(layout) -> None:
    _, scene, nominal, true = _setup(layout, 5)
    px = [v.project(scene.spheres_patient) for v in true]
    with pytest.raises(RegistrationError, match="fewer than three spheres found in image 2"):
        register_end_effector(nominal, layout, detections=[_blobs(px[0]), _blobs(px[1][:2])])
    # three blobs each, but of different spheres: at most two spheres can be matched
    with pytest.raises(RegistrationError, match="fewer than 3 spheres found"):
        register_end_effector(nominal, layout, detections=[_blobs(px[0][[0, 1, 2]]), _blobs(px[1][[2, 3, 4]])])
    with pytest.raises(RegistrationError, match="exactly two"):
        register_end_effector(nominal[:1], layout, detections=[_blobs(px[0])])


@pytest.mark.parametrize("intrinsics", [False, True])
def test_levenberg_marquardt_reduces_reprojection_error_from_a_perturbed_start(layout, intrinsics: bool) -> None:
    _, scene, nominal, true = _setup(layout, 7)
    obs = np.stack([v.project(scene.spheres_patient) for v in true], axis=1)
    T0 = scene.T_patient_robot.copy()
    T0[:3, 3] += np.array([1.5, -1.0, 2.0])  # a start off by ~2.7 mm, as from the rough DICOM geometry
    res = refine_poses(nominal, T0, layout, obs, refine_intrinsics=intrinsics)
    assert res.initial_rms_px > 3.0
    assert res.rms_px < 0.02
    assert res.success
    # the refined camera sees the layout the way the true camera does, relative to the robot
    for v_est, v_true in zip(res.views, true, strict=True):
        rel_est = v_est.T_camera_patient @ res.T_patient_layout
        rel_true = v_true.T_camera_patient @ scene.T_patient_robot
        assert np.linalg.norm(rel_est[:3, 3] - rel_true[:3, 3]) < 5.0  # depth along the beam is weakly determined
        ang = np.degrees(np.arccos(np.clip((np.trace(rel_est[:3, :3].T @ rel_true[:3, :3]) - 1) / 2, -1, 1)))
        assert ang < 0.5


def test_registration_on_small_simulated_images_with_perturbed_dicom_geometry(layout) -> None:
    rng = np.random.default_rng(21)
    scene = build_scene("spine", layout, rng)
    cam = small_carm()
    imgs = [cam.acquire(scene.phantom, a, b, rng) for a, b in ((-60.0, 0.0), (45.0, 0.0))]
    reg = register_end_effector([im.view_dicom for im in imgs], layout, images=[im.intensity() for im in imgs])
    assert reg.n_spheres_matched == 5
    assert reg.refine.initial_rms_px > reg.rms_px
    assert reg.rms_px < 0.3 and reg.rms_mm < 0.3
    assert np.all(reg.fre_mm[np.isfinite(reg.fre_mm)] < 0.5)
    assert set(reg.to_dict()) >= {"registration_rms_mm", "per_sphere_fre_mm", "per_sphere_residual_mm"}
