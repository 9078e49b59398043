"""``bench ui-response`` end to end, briefly: the real console and procedure on the simulated suite in a real
browser; the report carries a Pause, a Resume and the EMERGENCY STOP with their reactions (no timing is
asserted: the numbers are for docs/benchmarks.md)."""

from __future__ import annotations

import argparse
from typing import Any

import pytest

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.timeout(400)]


def test_ui_response_bench_quick_run(browser: Any) -> None:
    from console.ui.response_bench import run

    report = run(argparse.Namespace(quick=True, seed=0, extra=["clicks=2", "settle_ms=500"]), browser=browser)
    kinds = [t["click"] for t in report["trials"]]
    assert kinds[:2] == ["pause", "resume"] and kinds[-1] == "emergency", kinds
    for t in report["trials"]:
        assert t["state_ms"] is not None and t["state_ms"] >= 0  # the badge changed in the page
        if t["click"] != "emergency":
            assert t["ack_ms"] is not None and t["to_server_ms"] is not None
        assert t["worker_ms"] is not None  # the worker's state change was seen and matched to the click
    s = report["summary"]
    assert s["clicks"] == 2 and s["emergency_state_ms"] is not None
    assert {"stale_badge_clicks", "webgl_context_losses", "page_errors", "frame_stalls", "main_thread_stalls",
            "frame_stalls_ms_max", "stale_warnings"} <= set(s)  # the page was watched (what it records: the test below)
    assert {"pause_ack_ms_median", "resume_state_ms_p95", "ack_under_200ms_fraction"} <= set(s)
    assert s["browser_version"] == browser.version and s["browser_version"][0].isdigit(), s["browser_version"]


def test_page_watch_records_lost_contexts_and_stalls(browser: Any) -> None:
    """The bench's page watch in a real page: a WebGL context lost on purpose (WEBGL_lose_context), a main
    thread held for 1.5 s (which also holds back the frame asked for just before) and a stale-display warning
    shown for 0.8 s are each recorded; an idle page records nothing."""
    from console.ui.response_bench import _PAGE_WATCH_JS, page_watch

    page = browser.new_page()
    try:
        page.add_init_script(_PAGE_WATCH_JS)
        page.goto("data:text/html,<canvas id='c' width='64' height='64'></canvas>")
        page.wait_for_timeout(1500)
        idle = page_watch(page)
        assert idle == {"webgl_context_losses": [], "frame_stalls": [], "main_thread_stalls": [],
                        "stale_warnings": []}, idle
        # the console's stale-display warning (console.panels.status), shown for 0.8 s, then gone
        page.evaluate("""() => { const d = document.createElement('div'); d.id = 'display-live';
            d.innerHTML = "<div class='stale-warning' style='visibility:visible'>DISPLAY NOT UPDATING</div>";
            document.body.appendChild(d); }""")
        page.wait_for_timeout(800)
        page.evaluate("() => document.getElementById('display-live').remove()")
        page.wait_for_timeout(500)
        lost = page.evaluate("""() => new Promise(done => {
            const gl = document.getElementById('c').getContext('webgl');
            const ext = gl && gl.getExtension('WEBGL_lose_context');
            if (!ext) { done(false); return; }
            ext.loseContext();
            setTimeout(() => done(true), 300);
        })""")
        assert lost, "this chromium offers no WEBGL_lose_context"
        page.evaluate("""() => { window.__needleWatch.probe();
            const t = performance.now(); while (performance.now() - t < 1500) {} }""")
        page.wait_for_timeout(700)
        got = page_watch(page)
        assert len(got["webgl_context_losses"]) == 1, got
        assert len(got["main_thread_stalls"]) == 1 and got["main_thread_stalls"][0][1] >= 1400, got
        assert len(got["frame_stalls"]) == 1 and got["frame_stalls"][0][1] >= 1400, got
        assert len(got["stale_warnings"]) == 1 and 400 <= got["stale_warnings"][0][1] <= 1500, got
    finally:
        page.close()
