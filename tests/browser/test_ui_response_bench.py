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
    assert {"stale_badge_clicks", "webgl_context_losses", "page_errors"} <= set(s)  # the page was watched
    assert {"pause_ack_ms_median", "resume_state_ms_p95", "ack_under_200ms_fraction"} <= set(s)
