"""Several browsers watch, one controls; EMERGENCY works from every browser, in every state, also by key."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from console.ui import ConsoleApp
from console.worker import ProcedureWorker, State

from .conftest import open_console
from .helpers import canvas_box, click_button, wait_state

pytestmark = [pytest.mark.browser, pytest.mark.timeout(180)]


def _focus_viewer(page: Any) -> None:
    """Click an empty corner of the 3D view so that key presses go to the page, not to a widget."""
    box = canvas_box(page)
    page.mouse.click(box["x"] + 8, box["y"] + box["height"] - 8)


def test_viewer_is_refused_politely_then_takes_control(browser: Any, console: tuple[ConsoleApp, ProcedureWorker],
                                                       artifacts: Path) -> None:
    app, worker = console
    operator = open_console(browser, app.url, 1280, 900)
    operator.locator("#control-status[data-control='yes']").wait_for()
    viewer = open_console(browser, app.url, 1280, 900)
    viewer.locator("#control-status[data-control='no']").wait_for()
    assert viewer.get_by_role("button", name=re.compile("share", re.IGNORECASE)).count() == 0  # no share tunnel

    click_button(viewer, "Connect")
    viewer.get_by_text("View only").first.wait_for(timeout=10_000)
    viewer.wait_for_timeout(500)
    assert worker.state is State.IDLE  # nothing was sent to the worker
    viewer.screenshot(path=str(artifacts / "ui-viewer-refused.png"))

    # the operator uses the keyboard: N = next guided step (Connect)
    _focus_viewer(operator)
    operator.keyboard.press("n")
    wait_state(operator, "connected")
    wait_state(viewer, "connected")  # every browser watches the same state

    viewer.get_by_label("Take control").check()
    viewer.locator("#control-status[data-control='yes']").wait_for()
    operator.locator("#control-status[data-control='no']").wait_for()
    click_button(viewer, "Acquire volume")
    wait_state(viewer, "volume_acquired")
    operator.close()
    viewer.close()


def test_emergency_from_a_viewer_and_by_key(browser: Any, console: tuple[ConsoleApp, ProcedureWorker],
                                            artifacts: Path) -> None:
    app, worker = console
    operator = open_console(browser, app.url, 1280, 900)
    operator.locator("#control-status[data-control='yes']").wait_for()
    click_button(operator, "Connect")
    wait_state(operator, "connected")
    viewer = open_console(browser, app.url, 1280, 900)
    viewer.locator("#control-status[data-control='no']").wait_for()
    _focus_viewer(viewer)
    viewer.keyboard.press("Escape")
    wait_state(operator, "emergency")
    assert worker.state is State.EMERGENCY
    operator.get_by_role("button", name="EMERGENCY ACTIVE — restart required").wait_for()
    # nothing else is possible now, and the page says so
    assert operator.get_by_role("button", name="Acquire volume", exact=True).is_disabled()
    operator.screenshot(path=str(artifacts / "ui-emergency.png"))
    operator.close()
    viewer.close()
