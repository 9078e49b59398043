"""``needle-console bench scanner``: the scanner link on loopback (real client, real simulated scanner).

* command round trip: wall time of Access-i REST calls (HTTPS, verified TLS, keep-alive), ms;
* frame delivery latency: acquisition end (the frame's time stamp, scanner clock) → frame decoded in
  the client (same machine, same clock), ms. Rendering happens inside the acquisition window, so this
  is the delivery time beyond rendering; the render time is reported beside it.

Options (KEY=VALUE): ``calls`` (default 300; quick 60), ``frames`` (per format, default 40; quick 10),
``period`` (slice period s, default 0.289), ``renderer`` (mrsim | reslice, default mrsim),
``matrix`` (default 192), ``needle`` (1: a needle crosses the slices, default 1).
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from tracker_core.geometry import SlicePose
from tracker_core.scanner import AccessIClient, simulator_licence_path
from tracker_core.scanner.sim_render import MRSimRenderer, NeedleState, StaticWorld, VolumeResliceRenderer
from tracker_core.scanner.sim_server import SimScannerConfig, SimulatedScanner

RTT_BUDGET_MS = 5.0
LATENCY_BUDGET_MS = 20.0


def _extra(args: argparse.Namespace) -> dict[str, str]:
    out = {}
    for kv in getattr(args, "extra", None) or []:
        if "=" not in kv:
            raise SystemExit(f"bench scanner: option {kv!r} is not KEY=VALUE")
        k, v = kv.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def run(args: argparse.Namespace) -> dict[str, Any]:
    ex = _extra(args)
    quick = bool(getattr(args, "quick", False))
    n_calls = int(ex.get("calls", 60 if quick else 300))
    n_frames = int(ex.get("frames", 10 if quick else 40))
    period = float(ex.get("period", 0.289))
    matrix = int(ex.get("matrix", 192))
    renderer_name = ex.get("renderer", "mrsim")
    world = StaticWorld()
    if int(ex.get("needle", 1)):
        world.set_needle(NeedleState(tip_patient=np.array([5.0, -10.0, 0.0]),
                                     direction_patient=np.array([0.5, 0.8, 0.3]), gauge=14))
    renderer = (MRSimRenderer(world, seed=int(getattr(args, "seed", 0))) if renderer_name == "mrsim"
                else VolumeResliceRenderer(world=world))
    trials: list[dict[str, Any]] = []
    with SimulatedScanner(renderer=renderer, world=world,
                          config=SimScannerConfig(port=0, ws_port=0, slice_period_s=period)) as sim:
        c = AccessIClient(sim.base_url, ws_url=sim.ws_url, ca_file=sim.cert_path)
        try:
            c.register(simulator_licence_path())
            c.request_control()
            rt = c.find_template(interactive=True)
            c.open_template(rt.id)
            for g in range(c.number_of_slice_groups()):
                c.set_base_resolution(g, matrix)
                c.set_field_of_view_read(g, 1.5 * matrix)
            pose = SlicePose.from_normal([0.0, -10.0, 0.0], [0.0, 0.0, 1.0])
            calls = [("templateExecution/getState", c.execution_state),
                     ("hostControl/getState", c.host_control_state),
                     ("parameter/standard/setSlicePositionPcs", lambda: c.set_slice_position_pcs(0, pose.position))]
            for _ in range(10):  # warm the connection
                c.execution_state()
            for i in range(n_calls):
                name, fn = calls[i % len(calls)]
                t0 = time.perf_counter()
                fn()
                trials.append({"kind": "command", "call": name, "rtt_ms": (time.perf_counter() - t0) * 1e3})
            c.close_template()
            latencies: dict[str, list[float]] = {}
            renders: list[float] = []
            for fmt in ("raw16bit", "dicom"):
                stream = c.open_image_stream(fmt)
                c.start(rt.id)
                got = 0
                first = True
                while got < n_frames:
                    f = stream.get(timeout_s=10.0 + 3 * period)
                    if first:  # the first frame may have been acquired before the format took effect
                        first = False
                        continue
                    lat_ms = (f.receive_time_s - f.acquisition_time.timestamp()) * 1e3
                    rec = next((r for r in reversed(sim.records) if r.instance_number == f.instance_number), None)
                    render_ms = rec.render_s * 1e3 if rec is not None else float("nan")
                    trials.append({"kind": "frame", "format": fmt, "group": f.slice_group_index,
                                   "instance": f.instance_number, "latency_ms": lat_ms, "render_ms": render_ms,
                                   "matrix": list(f.shape)})
                    latencies.setdefault(fmt, []).append(lat_ms)
                    renders.append(render_ms)
                    got += 1
                c.stop()
                stream.stop()
            c.release_control()
            c.deregister()
        finally:
            c.close()
    rtts = [t["rtt_ms"] for t in trials if t["kind"] == "command"]
    raw = latencies.get("raw16bit", [])
    dcm = latencies.get("dicom", [])
    summary = {
        "command_rtt_ms_median": statistics.median(rtts),
        "command_rtt_ms_p95": _pct(rtts, 95),
        "command_rtt_budget_ms": RTT_BUDGET_MS,
        "frame_latency_ms_median": statistics.median(raw),
        "frame_latency_ms_p95": _pct(raw, 95),
        "frame_latency_ms_median_dicom": statistics.median(dcm),
        "frame_latency_ms_p95_dicom": _pct(dcm, 95),
        "frame_latency_budget_ms": LATENCY_BUDGET_MS,
        "render_ms_median": statistics.median(renders),
        "slice_period_s": period,
        "matrix": matrix,
        "renderer": renderer_name,
        "n_calls": len(rtts),
        "n_frames": len(raw) + len(dcm),
        "within_budget": bool(statistics.median(rtts) <= RTT_BUDGET_MS
                              and statistics.median(raw) <= LATENCY_BUDGET_MS),
    }
    return {"trials": trials, "summary": summary}
