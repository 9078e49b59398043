"""The fluoroscopy panel's logic without a browser: simulate → register → marks (epipolar snap) → plan → align over
the real robot link; overlays drawn; an unreachable plan refused with its reason; bad input named."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from console.panels.base import set_value
from console.panels.fluoro import FluoroPanelError, FluoroWorkbench, draw_overlays
from console.ui import ConsoleApp
from console.worker import ProcedureWorker
from robot_link.isys1 import UnreachablePlanError
from tests.browser.procedure_double import ProcedureDouble
from tracker_core.fluoro import epipolar_line
from tracker_core.fluoro.phantoms import entry_for_target


def _line_dist(line: np.ndarray, uv: np.ndarray) -> float:
    return float(abs(line @ np.append(uv, 1.0)) / np.linalg.norm(line[:2]))


@pytest.fixture(scope="module")
def wb() -> Iterator[FluoroWorkbench]:
    w = FluoroWorkbench(seed=3)
    try:
        yield w
    finally:
        w.close()


def test_workbench_end_to_end(wb: FluoroWorkbench) -> None:
    with pytest.raises(FluoroPanelError, match="load or simulate"):
        wb.register()
    paths = wb.simulate()
    assert len(paths) == 2 and wb.sim_scene is not None
    with pytest.raises(FluoroPanelError, match="register the end-effector"):
        wb.plan()
    reg = wb.register()
    assert reg.n_spheres_matched == 5 and reg.rms_mm < 0.3
    scene, ims = wb.sim_scene, wb.sim_images
    rng = np.random.default_rng(0)
    target, entry = scene.targets_patient[1], entry_for_target(scene, 1, rng)
    # image 1: the operator's marks are 2 px off; the target snaps onto its ball
    t0 = ims[0].view_true.project(target[None])[0]
    r = wb.mark("target", 0, *(t0 + np.array([2.0, -1.5])), snap_ball=True)
    assert r.snapped == "ball" and np.linalg.norm(np.subtract(r.uv, t0)) < 1.0
    wb.mark("entry", 0, *ims[0].view_true.project(entry[None])[0])
    # image 2: 4 px off the epipolar line of the image-1 mark → snapped onto it
    s = wb.session
    assert s is not None
    for name, p in (("target", target), ("entry", entry)):
        uv = ims[1].view_true.project(p[None])[0] + np.array([0.0, 4.0])
        r = wb.mark(name, 1, *uv)
        first = s.marks["target" if name == "target" else "entry"][0]
        assert first is not None
        line = epipolar_line(s.views[0], s.views[1], first)
        assert "epipolar" in r.snapped and _line_dist(line, np.array(r.uv)) < 1e-6
    sol = wb.plan()
    assert sol.reachable, sol.reasons
    ov = wb.overlays()
    for d in ov:
        assert {"detected_blobs", "spheres_projected", "planned_path", "xy_rectangle", "angulation_limit"} <= set(d)
        assert "guide_line" not in d  # before Align
    al = wb.align()
    assert al.reported_steps == al.setpoint_steps
    assert wb.robot_port is not None and wb.robot_port > 0
    T = al.T_patient_guide
    w = s.plan.target_patient - T[:3, 3] if s.plan is not None else None
    assert w is not None and np.linalg.norm(w - (w @ T[:3, 2]) * T[:3, 2]) < 0.2
    again = wb.align()  # a second Align on the same link: CALIBRATION from MANUAL, same set-points, no motion
    assert again.reported_steps == al.setpoint_steps
    err = wb.true_target_error_mm()
    assert err is not None and err < 0.6  # needle axis to the true ball, true robot placement
    ov = wb.overlays()
    for j, d in enumerate(ov):
        g = d["guide_line"]
        # the guide line is drawn through the planned path in each image
        pp = d["planned_path"]
        direction = (g[1] - g[0]) / np.linalg.norm(g[1] - g[0])
        for q in pp:
            off = q - g[0]
            assert abs(off[0] * direction[1] - off[1] * direction[0]) < 2.0, (j, q, g)
    img = wb.render(0)
    assert img.shape == (512, 512, 3) and img.dtype == np.uint8
    assert not np.array_equal(img, wb.display_image(0))  # overlays were drawn
    html = wb.snapshot_html()
    assert "fluoro-rms" in html["registration"] and "sphere 5" in html["registration"]
    assert "data-reachable='yes'" in html["plan"] and "fluoro-reported" in html["align"]


def test_unreachable_plan_is_refused_with_its_reason(wb: FluoroWorkbench) -> None:
    wb.simulate()
    wb.register()
    s, scene = wb.session, wb.sim_scene
    assert s is not None and scene is not None
    R, t = scene.T_patient_robot[:3, :3], scene.T_patient_robot[:3, 3]
    entry, target = R @ [0.0, 0.0, 40.0] + t, R @ [0.0, -45.0, 90.0] + t  # tilted ~42 deg about x: beyond ±30
    for j, im in enumerate(wb.sim_images):
        wb.mark("entry", j, *im.view_true.project(entry[None])[0])
        wb.mark("target", j, *im.view_true.project(target[None])[0])
    sol = wb.plan()
    assert not sol.reachable and any(r.startswith("A = ") and "outside ±30 deg" in r for r in sol.reasons)
    assert "data-reachable='no'" in wb.snapshot_html()["plan"]
    with pytest.raises(UnreachablePlanError, match="outside"):
        wb.align()


def test_bad_input_is_named(wb: FluoroWorkbench, tmp_path) -> None:
    with pytest.raises(FluoroPanelError, match="two DICOM files"):
        wb.load([tmp_path / "a.dcm"])
    with pytest.raises(FluoroPanelError, match="no such DICOM file"):
        wb.load([tmp_path / "a.dcm", tmp_path / "b.dcm"])
    paths = wb.simulate()
    wb.load(paths)  # the same files by path: no simulation truth any more
    assert wb.sim_scene is None and wb.session is not None and wb.true_target_error_mm() is None
    bad = tmp_path / "not_dicom.dcm"
    bad.write_text("not a DICOM file")
    with pytest.raises((ValueError, OSError)):
        wb.load([paths[0], bad])
    with pytest.raises(FluoroPanelError, match="outside image 2"):
        wb.mark("entry", 1, 5000.0, 3.0)
    with pytest.raises(FluoroPanelError, match="unknown point"):
        wb.mark("tip", 0, 3.0, 3.0)


def test_draw_overlays_clips_far_polylines() -> None:
    img = np.zeros((64, 64, 3), dtype=np.uint8)
    out = draw_overlays(img, {"xy_rectangle": np.array([[-1e9, 10.0], [1e9, 10.0]])}, 0.5, 0.5)
    assert out[5, 32].any()


def test_panel_in_the_console_headless() -> None:
    """The tab is wired into ConsoleApp: buttons (server-side clicks) drive the workbench, errors show as text."""
    worker = ProcedureWorker(ProcedureDouble(seed=2), synchronous=True)
    app = ConsoleApp(worker, refresh_hz=50.0).start()
    try:
        p = app.fluoro_panel
        set_value(p.register, True)  # nothing loaded yet: a message, no crash
        assert "load or simulate" in p.message.content and "data-error='yes'" in p.message.content
        assert p.run("Simulate two views", lambda: p.wb.simulate())
        assert p.run("Register", lambda: p.wb.register())
        assert "fluoro-rms" in p.reg_info.content
        assert p.images[0].image.shape == (512, 512, 3)
        set_value(p.u, 5000.0)
        assert not p.run("Set mark", lambda: p._mark("Target · 1"))
        assert "outside image 1" in p.message.content
    finally:
        app.stop()
        worker.stop()
    assert p.wb._controller is None  # stopped with the app


class _Viewer:
    """A browser that does not hold control (an id and a notification sink)."""

    client_id = 987

    def __init__(self) -> None:
        self.notes: list[str] = []

    def add_notification(self, title: str, body: str, **_: object) -> None:
        self.notes.append(f"{title}: {body}")


def test_a_viewer_is_refused() -> None:
    worker = ProcedureWorker(ProcedureDouble(seed=2), synchronous=True)
    app = ConsoleApp(worker, refresh_hz=50.0).start()
    try:
        p, viewer = app.fluoro_panel, _Viewer()
        assert not p.run("Simulate two views", lambda: p.wb.simulate(), viewer)  # type: ignore[arg-type]
        assert p.wb.session is None and any("View only" in n for n in viewer.notes)
    finally:
        app.stop()
        worker.stop()


class _Click:
    def __init__(self, o: np.ndarray, d: np.ndarray) -> None:
        self.ray_origin, self.ray_direction, self.client = tuple(o), tuple(d), None


def test_click_on_a_detector_plane_gives_the_pixel() -> None:
    worker = ProcedureWorker(ProcedureDouble(seed=2), synchronous=True)
    app = ConsoleApp(worker, refresh_hz=50.0).start()
    try:
        p = app.fluoro_panel
        assert p.run("Simulate two views", lambda: p.wb.simulate())
        assert len(p._planes) == 2  # both images are on their detector planes in the 3D scene
        for j in range(2):
            view = p.wb.session.views[j] if p.wb.session is not None else None
            assert view is not None
            T = p.wb.detector_T_patient_pixel(j)
            uv = np.array([300.25, 700.5])
            on_plane = T[:3, :3] @ np.array([uv[0], uv[1], 0.0]) + T[:3, 3]
            np.testing.assert_allclose(view.project(on_plane[None])[0], uv, atol=1e-6)  # on the pixel's ray
            eye = on_plane + np.array([30.0, -900.0, 40.0])  # any ray through the point, from far away
            d = (on_plane - eye) / np.linalg.norm(on_plane - eye)
            got = p.wb.pixel_of_click(j, eye, d)
            assert got is not None and np.allclose(got, uv, atol=1e-6)
        set_value(p.click_sets, "marks target")
        p._click_cb(1)(_Click(eye, d))
        assert p.wb.session is not None and p.wb.session.marks["target"][1] is not None
        assert abs(float(p.u.value) - 300.2) < 0.2 and abs(float(p.v.value) - 700.5) < 0.2
    finally:
        app.stop()
        worker.stop()
