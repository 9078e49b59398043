"""The Fluoroscopy tab in a real browser (Playwright + Debian chromium): simulate two views, register, type the
marks (the second image's snap onto the epipolar line), plan, align the simulated iSYS1 over the robot link; the
page's text shows the RMS, X/Y/A/B, reachability and the reported joints; a screenshot goes to artifacts/browser/."""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from console.ui import ConsoleApp
from console.worker import ProcedureWorker
from tracker_core.fluoro.phantoms import entry_for_target

from .conftest import open_console
from .helpers import click_button, screen_point
from .procedure_double import ProcedureDouble

pytestmark = [pytest.mark.browser, pytest.mark.timeout(120)]


@pytest.fixture()
def console() -> Iterator[ConsoleApp]:
    worker = ProcedureWorker(ProcedureDouble(seed=1)).start()
    app = ConsoleApp(worker).start()
    try:
        yield app
    finally:
        app.stop()
        worker.stop()


def _number(page: Any, label: str, value: float) -> None:
    """Type into the viser number input whose label is ``label``."""
    box = page.get_by_label(label, exact=True)
    box.fill(f"{value:.2f}")
    box.press("Enter")


def test_fluoro_simulate_register_plan_align(browser: Any, console: ConsoleApp, artifacts: Path) -> None:
    app = console
    page = open_console(browser, app.url, 1400, 1100)
    page.get_by_role("tab", name="Fluoroscopy", exact=True).first.click()
    click_button(page, "Simulate two views")
    page.locator("#fluoro-views").wait_for(timeout=30_000)
    click_button(page, "Register end-effector")
    rms = page.locator("#fluoro-rms")
    rms.wait_for(timeout=30_000)
    assert float(rms.get_attribute("data-rms") or "nan") < 0.3
    assert page.locator(".fluoro-residual").count() == 5  # per-sphere residuals

    wb = app.fluoro_panel.wb
    scene, ims = wb.sim_scene, wb.sim_images
    assert scene is not None
    target, entry = scene.targets_patient[1], entry_for_target(scene, 1, np.random.default_rng(0))
    # a mouse click on image 1's detector plane in the 3D view fills (u, v) with that pixel
    T = wb.detector_T_patient_pixel(0)
    uv_t = ims[0].view_true.project(target[None])[0]
    p3d = T[:3, :3] @ np.array([uv_t[0], uv_t[1], 0.0]) + T[:3, 3]
    src = wb.session.views[0].source_patient if wb.session is not None else None
    assert src is not None
    eye = p3d + 0.8 * (src - p3d)
    assert app.server is not None
    cam = next(iter(app.server.get_clients().values())).camera
    cam.up_direction = tuple(-T[:3, 1] / np.linalg.norm(T[:3, 1]))
    cam.position = tuple(eye)  # position first: setting it afterwards would carry look_at along
    cam.look_at = tuple(p3d)
    deadline = time.monotonic() + 10.0
    while (np.linalg.norm(np.asarray(cam.position) - eye) > 1.0 or np.linalg.norm(np.asarray(cam.look_at) - p3d) > 1.0
           ) and time.monotonic() < deadline:
        time.sleep(0.05)  # the browser reports its camera back
    page.wait_for_timeout(300)
    x, y = screen_point(app, page, p3d)
    page.mouse.click(x, y)
    page.locator("#fluoro-message").filter(has_text="Clicked image 1").wait_for(timeout=10_000)
    u_box, v_box = page.get_by_label("u (column px)", exact=True), page.get_by_label("v (row px)", exact=True)
    assert abs(float(u_box.input_value()) - uv_t[0]) < 4.0 and abs(float(v_box.input_value()) - uv_t[1]) < 4.0
    page.screenshot(path=str(artifacts / "fluoro-3d-click.png"))
    for j in (1, 2):
        for name, p in (("Target", target), ("Entry", entry)):
            uv = ims[j - 1].view_true.project(p[None])[0] + (np.array([0.0, 3.0]) if j == 2 else 0.0)
            _number(page, "u (column px)", float(uv[0]))
            _number(page, "v (row px)", float(uv[1]))
            page.wait_for_timeout(150)
            click_button(page, f"{name} · {j}")
            page.locator("#fluoro-message").filter(has_text=f"Set mark: {name.lower()} in image {j}").wait_for(
                timeout=10_000)
    # the image-2 marks were typed 3 px off: snapped onto the epipolar lines of the image-1 marks
    assert "epipolar" in page.locator("#fluoro-message").inner_text()
    click_button(page, "Plan path")
    page.locator("#fluoro-reachable[data-reachable='yes']").wait_for(timeout=15_000)
    xy, ab = page.locator("#fluoro-xy").inner_text(), page.locator("#fluoro-ab").inner_text()
    sol = wb.solution
    assert sol is not None
    assert re.fullmatch(r"[+-]\d+\.\d\d / [+-]\d+\.\d\d mm", xy) and f"{sol.q.x_mm:+.2f}" in xy
    assert f"{sol.q.a_deg:+.2f}" in ab and f"{sol.q.b_deg:+.2f}" in ab
    click_button(page, "Align robot")
    page.locator("#fluoro-reported").wait_for(timeout=30_000)
    al = wb.alignment
    assert al is not None and al.reported_steps == al.setpoint_steps
    assert page.locator("#fluoro-reported").inner_text() == str(list(al.reported_steps))
    axis_err = float(page.locator("#fluoro-axis-err").inner_text().split()[0])
    assert axis_err < 0.2
    page.wait_for_timeout(600)  # the images' textures land
    page.screenshot(path=str(artifacts / "fluoro-aligned.png"), full_page=True)
    page.close()
