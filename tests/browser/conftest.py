"""Playwright + Debian chromium fixtures for the console's browser tests (``-m browser``).

Chromium: ``/usr/bin/chromium`` (``NEEDLE_CHROMIUM`` overrides), software WebGL through SwiftShader.
Screenshots go to ``$NEEDLE_ARTIFACTS/browser`` (default ``<repo>/artifacts/browser``, gitignored).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from console.browser import CHROMIUM_ARGS, chromium_path, launched_chromium

__all__ = ["CHROMIUM_ARGS", "chromium_path", "open_console"]


@pytest.fixture(scope="session")
def artifacts() -> Path:
    root = Path(os.environ.get("NEEDLE_ARTIFACTS", Path(__file__).resolve().parents[2] / "artifacts"))
    out = root / "browser"
    out.mkdir(parents=True, exist_ok=True)
    return out


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    if chromium_path() is None:
        pytest.skip("chromium not found (install Debian's chromium or set NEEDLE_CHROMIUM)")
    with launched_chromium() as b:
        yield b


def open_console(browser: Any, url: str, width: int = 1600, height: int = 1000) -> Any:
    """A page on the console, connected (viser's "Connecting..." gone) and showing the state badge."""
    page = browser.new_page(viewport={"width": width, "height": height})
    page.goto(url)
    page.wait_for_function("() => !document.body.innerText.includes('Connecting')", timeout=60_000)
    page.locator("#worker-state").wait_for(timeout=60_000)
    # SwiftShader makes viser warn about software WebGL; close that toast so it does not cover the view.
    page.wait_for_timeout(800)
    for b in page.locator(".mantine-Notification-closeButton").all():
        try:
            b.click(timeout=1000)
        except Exception:
            pass
    return page


@pytest.fixture()
def console() -> Iterator[tuple[Any, Any]]:
    """The console on the procedure double (tests/browser/procedure_double.py), started and stopped."""
    from console.ui import ConsoleApp
    from console.worker import ProcedureWorker

    from .procedure_double import ProcedureDouble

    worker = ProcedureWorker(ProcedureDouble(seed=1)).start()
    app = ConsoleApp(worker).start()
    try:
        yield app, worker
    finally:
        app.stop()
        worker.stop()
