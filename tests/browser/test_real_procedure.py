"""The console on the real procedure: ``BiopsyProcedure`` (Access-i client, robot link, tracker) against the
simulated suite (HTTPS + wss scanner, OpenIGTLink robot controller) on loopback, built the way ``serve``
builds it. The browser drives the guided flow, clicks the lesion on the axial plane and starts tracking;
live slices from the scanner must reach the page, and the procedure's end (reached, or stopped with its
reason) must be shown. Skipped until the procedure modules are in the tree."""

from __future__ import annotations

import argparse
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
from .helpers import click_button, screen_point, wait_state

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.timeout(300)]

pytest.importorskip("console.worker.procedure")
pytest.importorskip("console.sim_suite")
scenario_mod = pytest.importorskip("console.scenario")


@pytest.fixture()
def real_console() -> Iterator[tuple[ConsoleApp, ProcedureWorker, Any]]:
    from console.commands.serve import build_procedure

    args = argparse.Namespace(scanner="sim", robot="sim", scanner_ca=None, scanner_insecure=False, licence=None,
                              scenario=None, segmenter=None)
    procedure, release = build_procedure(args)
    worker = ProcedureWorker(procedure).start()
    app = ConsoleApp(worker).start()
    try:
        yield app, worker, scenario_mod.load_scenario(None)
    finally:
        app.stop()
        worker.stop()
        release()


def test_real_procedure_on_the_simulated_suite(browser: Any, real_console: tuple[ConsoleApp, ProcedureWorker, Any],
                                               artifacts: Path) -> None:
    app, worker, scenario = real_console
    page = open_console(browser, app.url)
    for button, state in (("Connect", "connected"), ("Acquire volume", "volume_acquired"),
                          ("Register robot", "registered")):
        click_button(page, button)
        wait_state(page, state, 120)
    page.wait_for_timeout(800)
    lesion = np.asarray(scenario.lesion.center_patient_mm, dtype=np.float64)
    set_value(app.display_panel.index["axial"], slice_index_of(app.display_volume, "axial", lesion))
    page.wait_for_timeout(1200)
    geo = app.scene.plane_geometry("/preop/axial")
    assert geo is not None
    on_plane = lesion.copy()
    on_plane[2] = geo[0][2, 3]
    page.mouse.click(*screen_point(app, page, on_plane))
    deadline = time.monotonic() + 20
    while app.selection.target is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert app.selection.target is not None and np.allclose(app.selection.target, on_plane, atol=3.0)
    page.screenshot(path=str(artifacts / "ui-real-01-target.png"))
    for button, state in (("Confirm target", "target_set"), ("Plan trajectory", "planned"), ("Move robot", "aligned"),
                          ("Insert 10 mm", "inserted")):
        click_button(page, button)
        wait_state(page, state, 120)
    page.get_by_role("tab", name="Live", exact=True).first.click()
    click_button(page, "Start tracking")
    page.get_by_text(re.compile(r"acq \d\d:\d\d:\d\d\.\d{3} · latency \d+ ms")).first.wait_for(timeout=90_000)
    page.get_by_role("tab", name="Live slices", exact=True).first.click()
    page.wait_for_timeout(600)
    page.screenshot(path=str(artifacts / "ui-real-02-tracking.png"))
    assert app.model.snapshot().counts.get("FrameReceived", 0) >= 1
    deadline = time.monotonic() + 150
    while not worker.state.is_terminal and time.monotonic() < deadline:
        time.sleep(0.5)
    assert worker.state.is_terminal, f"still {worker.state} after 150 s"
    wait_state(page, worker.state.value, 10)
    if worker.state is not State.TARGET_REACHED:
        reason = app.model.snapshot().state_reason
        assert reason and reason in page.locator("#worker-state").inner_text()  # the operator sees why
    page.screenshot(path=str(artifacts / "ui-real-03-end.png"))
    page.close()
