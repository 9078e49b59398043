"""The page says when it stops being updated: a liveness line under the state badge, sent anew every second,
whose pure-CSS warning ("DISPLAY NOT UPDATING since …") appears when nothing restarted it for 3 s."""

from __future__ import annotations

import re
import time
from typing import Any

import pytest

from console.panels.status import STALE_AFTER_S
from console.ui import ConsoleApp
from console.worker import ProcedureWorker

from .conftest import open_console

pytestmark = [pytest.mark.browser, pytest.mark.timeout(180)]

_WARNING_VISIBLE = ("() => { const w = document.querySelector('#display-live .stale-warning');"
                    " return w !== null && getComputedStyle(w).visibility === 'visible'"
                    " && getComputedStyle(w).opacity === '1'; }")


def _beat(page: Any) -> int:
    return int(page.locator("#display-live").get_attribute("data-beat") or -1)


def test_live_page_shows_no_warning_and_a_stalled_one_does(browser: Any,
                                                           console: tuple[ConsoleApp, ProcedureWorker]) -> None:
    app, _ = console
    page = open_console(browser, app.url)
    try:
        # Updated: the line is replaced every second, so its warning never comes, however long one waits.
        first = _beat(page)
        page.wait_for_timeout(1000 * (STALE_AFTER_S + 1.5))
        assert _beat(page) >= first + 3
        assert not page.evaluate(_WARNING_VISIBLE)
        assert "NOT UPDATING" not in page.locator("#display-live").inner_text()

        # The console's refresh stops (a hung refresh thread; the server and the page stay connected):
        # the page's last liveness line is no longer replaced, and its warning appears after STALE_AFTER_S.
        app._stop.set()
        app.model.changed.set()
        assert app._thread is not None
        app._thread.join(5.0)
        stalled_at = time.monotonic()
        last = _beat(page)
        page.wait_for_function(_WARNING_VISIBLE, timeout=1000 * (STALE_AFTER_S + 5))
        waited = time.monotonic() - stalled_at
        assert waited >= STALE_AFTER_S - 1.0 - 0.5, waited  # not before (the line may be ≤ 1 s old)
        assert _beat(page) == last
        text = page.locator("#display-live").inner_text()
        clock = re.search(r"server (\d\d:\d\d:\d\d)", text)
        assert clock is not None and f"DISPLAY NOT UPDATING since {clock.group(1)}" in text, text
        # it lies over the panel without taking the clicks: the EMERGENCY button is still the click target
        assert page.evaluate("() => getComputedStyle(document.querySelector('#display-live .stale-warning'))"
                             ".pointerEvents") == "none"
    finally:
        page.close()
