"""The whole guided flow in a real browser (Playwright + Debian chromium): connect, scan, register, click the
target on a slice plane with the mouse, plan, move, insert, track until the target is reached. Each step's
screenshot is saved under the artifacts folder and the page is checked for the expected panels and
overlays (DOM text, not pixels)."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from console.panels.base import set_value
from console.ui import ConsoleApp
from console.ui.mpr import slice_index_of
from console.worker import ProcedureWorker, State

from .conftest import open_console
from .helpers import click_button, screen_point, timed_click, wait_state
from .procedure_double import ProcedureDouble

pytestmark = [pytest.mark.browser, pytest.mark.timeout(240)]


@pytest.fixture()
def console() -> Iterator[tuple[ConsoleApp, ProcedureWorker, ProcedureDouble]]:
    # Frames at about a scanner's pace, so that tracking is still running when the test pauses it.
    double = ProcedureDouble(seed=0, slice_shape=(80, 80), slice_spacing=(1.6, 1.6), advance_mm=4.0,
                             out_of_process=True, frame_pause_s=0.2)
    worker = ProcedureWorker(double).start()
    app = ConsoleApp(worker).start()
    try:
        yield app, worker, double
    finally:
        app.stop()
        worker.stop()


def _shot(page: Any, artifacts: Path, name: str) -> None:
    page.wait_for_timeout(400)  # let the last ≤ 5 Hz refresh land
    page.screenshot(path=str(artifacts / f"ui-{name}.png"))


def test_guided_flow_to_target(browser: Any, console: tuple[ConsoleApp, ProcedureWorker, ProcedureDouble],
                               artifacts: Path) -> None:
    app, worker, double = console
    page = open_console(browser, app.url)
    wait_state(page, "idle")
    assert page.locator("#control-status[data-control='yes']").count() == 1  # first browser gets control
    assert "not yet" in page.locator(".steps").inner_text()  # why the later steps are not possible yet
    _shot(page, artifacts, "01-idle")

    click_button(page, "Connect")
    wait_state(page, "connected")
    page.get_by_text("Simulated 1.5 T (mrsim)").first.wait_for()
    _shot(page, artifacts, "02-connected")

    click_button(page, "Acquire volume")
    wait_state(page, "volume_acquired")
    page.get_by_text("orientation").first.wait_for()
    click_button(page, "Register robot")
    wait_state(page, "registered")
    page.get_by_text("4 fiducials found").wait_for()
    assert page.get_by_text("RMS").count() >= 1
    _shot(page, artifacts, "03-registered")

    # Click the lesion on the axial plane with the mouse: move the axial plane to the lesion's slice, project
    # the lesion (on that plane) through the browser's camera onto the canvas, click there.
    lesion = double.lesion_center
    vol = app.display_volume
    set_value(app.display_panel.index["axial"], slice_index_of(vol, "axial", lesion))
    page.wait_for_timeout(1200)
    on_plane = lesion.copy()
    geo = app.scene.plane_geometry("/preop/axial")
    assert geo is not None
    on_plane[2] = geo[0][2, 3]  # the axial plane's z
    x, y = screen_point(app, page, on_plane)
    page.mouse.click(x, y)
    deadline = time.monotonic() + 20
    while app.selection.target is None and time.monotonic() < deadline:
        time.sleep(0.05)
    picked = app.selection.target
    assert picked is not None, "the click on the slice plane did not pick a target"
    assert np.allclose(picked, on_plane, atol=3.0), (picked, on_plane)
    assert double.phantom.lesion is not None
    assert bool(double.phantom.lesion.contains(picked[None, :])[0]), "the picked point is not in the lesion"
    page.get_by_text("pending target").wait_for()

    # the measuring tool: M, then two clicks on the axial plane 20 mm apart → the distance in mm (both on the
    # camera's side of the coronal and sagittal planes, which now pass through the target)
    page.keyboard.press("m")
    deadline = time.monotonic() + 10
    while app.selection.mode != "measure" and time.monotonic() < deadline:
        time.sleep(0.05)
    assert app.selection.mode == "measure"
    for offset in ((5.0, -5.0, 0.0), (17.0, -21.0, 0.0)):
        x, y = screen_point(app, page, on_plane + np.array(offset))
        page.mouse.click(x, y)
        page.wait_for_timeout(300)
    deadline = time.monotonic() + 10
    while app.selection.measured_mm() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    d = app.selection.measured_mm()
    assert d is not None and abs(d - 20.0) < 1.0, d
    page.get_by_role("tab", name="View", exact=True).first.click()
    page.get_by_text(f"{d:.1f} mm").first.wait_for()
    _shot(page, artifacts, "04b-measure")
    page.keyboard.press("t")
    page.get_by_role("tab", name="Pre-op", exact=True).first.click()
    assert np.allclose(app.selection.target, picked)  # type: ignore[arg-type]  # measuring left the target alone
    _shot(page, artifacts, "04-target-picked")

    click_button(page, "Confirm target")
    wait_state(page, "target_set")
    click_button(page, "Plan trajectory")
    wait_state(page, "planned")
    page.get_by_text("joint set-point").wait_for()
    _shot(page, artifacts, "05-planned")

    click_button(page, "Move robot")
    wait_state(page, "aligned")
    click_button(page, "Insert 10 mm")
    wait_state(page, "inserted")
    page.get_by_text("insertion").first.wait_for()

    page.get_by_role("tab", name="Live", exact=True).first.click()
    click_button(page, "Start tracking")
    wait_state(page, "tracking")
    page.get_by_text("Needle estimate").wait_for(timeout=60_000)
    page.get_by_text(re.compile(r"acq \d\d:\d\d:\d\d\.\d{3} · latency \d+ ms")).first.wait_for()

    # responsiveness while tracking runs: button → acknowledgement in the page, and → the new state
    # (the page renders its 3D view in software, SwiftShader, on the same loaded cores: that is in the numbers)
    paused = timed_click(page, "Pause", "#ui-ack[data-ack='Pause']", "#worker-state[data-state='paused']")
    _shot(page, artifacts, "06-tracking-paused")
    # The procedure may reach the target within one UI refresh of resuming, so "tracking" may never be painted.
    resumed = timed_click(page, "Resume tracking", "#ui-ack[data-ack='Resume tracking']",
                          "#worker-state[data-state='tracking'],#worker-state[data-state='target_reached']")
    (artifacts / "responsiveness.json").write_text(json.dumps(
        {"pause": paused, "resume": resumed,
         "note": "button click to DOM change (ms, browser clock) while tracking runs; to_server_ms: click to the "
                 "server's callback"}, indent=1))

    wait_state(page, "target_reached", 150)
    assert worker.state is State.TARGET_REACHED
    page.get_by_text("outcome").wait_for(timeout=10_000)
    page.get_by_role("tab", name="Live slices", exact=True).first.click()
    _shot(page, artifacts, "07-target-reached")
    counts = app.model.snapshot().counts
    assert counts.get("FrameReceived", 0) >= 3 and counts.get("NeedleEstimate", 0) >= 1
    page.close()
