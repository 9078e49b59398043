"""Epipolar lines, triangulation, plans from marks, the session a panel draws, end to end on DICOM."""

from __future__ import annotations

import numpy as np
import pytest

from robot_link.isys1 import UnreachablePlanError, joints_setpoint_body
from tracker_core.fluoro import (
    CArmProjection,
    FluoroSession,
    PlanningError,
    attenuation_image,
    epipolar_line,
    epipolar_segment,
    expected_radius_px,
    plan_from_marks,
    snap_to_blob,
    triangulate,
    write_pair,
)
from tracker_core.fluoro.phantoms import build_scene, entry_for_target
from tracker_core.fluoro.sim_carm import SimulatedCArm


def _cross2(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _views() -> list[CArmProjection]:
    kw = dict(sid_mm=1000.0, sod_mm=620.0, pixel_spacing_mm=(0.3, 0.3), rows=1024, columns=1024, flip_columns=True)
    return [CArmProjection.from_angles(primary_deg=-60.0, secondary_deg=0.0, **kw),
            CArmProjection.from_angles(primary_deg=45.0, secondary_deg=10.0, **kw)]


def test_epipolar_line_contains_the_corresponding_point_and_is_clipped_to_the_image() -> None:
    va, vb = _views()
    for p in ([10.0, -20.0, 30.0], [-40.0, 35.0, -10.0]):
        xa, xb = va.project([p])[0], vb.project([p])[0]
        line = epipolar_line(va, vb, xa)
        assert abs(line @ np.append(xb, 1.0)) < 1e-6
        seg = epipolar_segment(va, vb, xa)
        assert seg is not None
        on_border = (np.isclose(seg, -0.5) | np.isclose(seg, 1023.5)).any(axis=1)
        assert on_border.all()
        assert abs(_cross2(seg[1] - seg[0], xb - seg[0])) / np.linalg.norm(seg[1] - seg[0]) < 1e-6


def test_triangulation_and_plan_from_marks() -> None:
    views = _views()
    entry, target = np.array([5.0, -30.0, 4.0]), np.array([-8.0, 35.0, 12.0])
    m_e = np.array([v.project([entry])[0] for v in views])
    m_t = np.array([v.project([target])[0] for v in views])
    np.testing.assert_allclose(triangulate(views, m_t).point, target, atol=1e-6)
    # the second mark is 3 px off its epipolar line (perpendicular): snapped back onto it, the plan is exact
    normal = epipolar_line(views[0], views[1], m_t[0])[:2]
    plan = plan_from_marks(views, m_e, m_t + np.array([[0.0, 0.0], 3.0 * normal]))
    np.testing.assert_allclose(plan.entry_patient, entry, atol=1e-6)
    np.testing.assert_allclose(plan.target_patient, target, atol=1e-6)
    with pytest.raises(PlanningError, match="miss each other"):
        plan_from_marks(views, m_e, m_t + np.array([[0.0, 0.0], 60.0 * normal]), snap=False)
    with pytest.raises(PlanningError, match="outside image"):
        plan_from_marks(views, m_e, m_t + np.array([[2000.0, 0.0], [0.0, 0.0]]))
    with pytest.raises(PlanningError, match="apart"):
        plan_from_marks(views, m_e, m_e)


def test_end_to_end_on_1024_dicom_images(tmp_path, model, layout) -> None:
    """Simulated two-view DICOM → registration → marks → plan → IK → needle axis within 0.5 mm of the target."""
    rng = np.random.default_rng(2)
    scene = build_scene("printed", layout, rng, sphere_error_mm=0.0)  # the pipeline alone: exact end-effector
    images = [SimulatedCArm().acquire(scene.phantom, a, b, rng) for a, b in ((0.0, 0.0), (-90.0, 0.0))]
    session = FluoroSession.from_dicom(write_pair(images, tmp_path))
    with pytest.raises(PlanningError, match="register"):
        session.make_plan()
    reg = session.register(layout, 5.0)
    assert reg.n_spheres_matched == 5 and reg.rms_mm < 0.2
    target, entry = scene.targets_patient[1], entry_for_target(scene, 1, rng)
    for j, im in enumerate(images):
        click = im.view_true.project(target[None])[0] + [1.0, -1.0]
        snapped = snap_to_blob(attenuation_image(session.images[j]), click, expected_radius_px(im.view_dicom, 2.0))
        assert snapped is not None
        session.mark("target", j, snapped)
        session.mark("entry", j, im.view_true.project(entry[None])[0])
    plan = session.make_plan()
    sol = model.solve_path(plan.entry_patient, plan.target_patient, reg.T_patient_layout)
    assert sol.reachable, sol.reasons
    T = scene.T_patient_robot @ model.forward(sol.q)
    w = target - T[:3, 3]
    assert np.linalg.norm(w - (w @ T[:3, 2]) * T[:3, 2]) < 0.5
    body = joints_setpoint_body(sol.q, model)
    assert body["unit"] == "steps" and len(body["q"]) == 5 and all(isinstance(v, int) for v in body["q"])
    # what a panel draws: all in pixels of each image
    extra = {"guide_line": model.guide_line_patient(sol.q, reg.T_patient_layout, 100.0)}
    extra.update(model.reachability_polylines_patient(reg.T_patient_layout, float(sol.target_robot[2])))
    ov = session.overlays(extra)
    for j, d in enumerate(ov):
        assert d["detected_blobs"].shape == (5, 2)
        np.testing.assert_allclose(d["spheres_projected"], reg.sphere_pixels[:, j], atol=1.0)
        seg = d["epipolar_lines"]["target"]
        assert seg is not None and seg.shape == (2, 2)
        mark = d["marks"]["target"]
        # the mark in this image lies on the epipolar line of the other image's mark
        dist = abs(_cross2(seg[1] - seg[0], mark - seg[0])) / np.linalg.norm(seg[1] - seg[0])
        assert dist < 0.5
        assert d["planned_path"].shape[1] == 2 and np.isfinite(d["planned_path"]).all()
        assert {"guide_line", "xy_rectangle", "angulation_limit"} <= set(d)
    # a target the robot cannot reach is refused with the reason
    far = plan.target_patient + scene.T_patient_robot[:3, :3] @ np.array([80.0, 0.0, 0.0])
    with pytest.raises(UnreachablePlanError, match="outside"):
        model.plan_or_refuse(plan.entry_patient + scene.T_patient_robot[:3, :3] @ np.array([60.0, 0.0, 0.0]), far,
                             reg.T_patient_layout)
