"""``bench scanner`` runs end to end and reports the keys docs/benchmarks.md quotes (no timing asserted)."""

from __future__ import annotations

import argparse

import pytest

from console.bench import scanner as bench

pytestmark = pytest.mark.timeout(60)


def test_bench_scanner_reports_round_trip_and_frame_latency() -> None:
    args = argparse.Namespace(quick=True, seed=0, report=None,
                              extra=["calls=12", "frames=3", "period=0.03", "renderer=reslice", "matrix=64"])
    rep = bench.run(args)
    s = rep["summary"]
    assert s["n_calls"] == 12 and s["n_frames"] == 6
    for k in ("command_rtt_ms_median", "frame_latency_ms_median", "frame_latency_ms_median_dicom", "render_ms_median"):
        assert s[k] > 0
    frames = [t for t in rep["trials"] if t["kind"] == "frame"]
    assert {t["format"] for t in frames} == {"raw16bit", "dicom"} and all(t["matrix"] == [64, 64] for t in frames)
