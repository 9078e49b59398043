"""``bench timing``: per tracking update, acquisition vs processing time, and the update period with and
without orientation re-estimation, at the scanner's 289 ms per slice; plus one whole closed-loop procedure at
the simulated robot's real step rates, for the procedure time against the paper's 13.5 ± 2.5 min.

The tracking run holds the needle still (``act_on_estimates=False``) so that every period is the tracker's and
the scanner's, not the robot's: "full" updates acquire entry, tip and refined slices; "refined" updates only the
refined slice (every slice group then carries the refined plane). The simulated suite runs in a child process
for the tracking run (``suite=process``, the default: as a console meets a real scanner, nothing but the console's
work in its interpreter) or in the bench's own process (``suite=inprocess``: the simulator's numpy rendering then
holds the interpreter lock against the tracker's processing), or in a child process kept on a CPU of its own
(``suite=pinned``: the child on the last CPU, the console's threads and one torch thread on the others, the way a
real scanner computes its images on its own hardware; Linux only). ``window=0`` has the segmenter run on whole
slices instead of the ROI's window the tracker hands it (docs/tracking.md), for the comparison. Options:
``updates=40``, ``procedure=1``, ``suite=process``, ``window=1``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from console.headless import guided_requests
from console.scenario import Scenario
from console.sim_suite import suite_for_scenario
from console.worker import ProcedureWorker, State
from console.worker import events as ev
from console.worker import requests as rq
from console.worker.procedure import BiopsyProcedure, ProcedureConfig
from tracker_core.scanner import simulator_licence_path

from .procedure_runs import extra_options, randomised_scenario, run_trial


class TimedSegmenter:
    """Wraps the real segmenter and records how long each call takes (ms). ``use_window=False`` runs it on whole
    slices even where the tracker hands it the ROI's window (for the comparison; ``window=0``)."""

    def __init__(self, inner: Any, use_window: bool = True) -> None:
        self.inner = inner
        self.use_window = use_window
        self.ms: list[float] = []

    def segment(self, image: Any, kind: str, window: Any = None) -> Any:
        t0 = time.perf_counter()
        if window is None or not self.use_window:
            out = self.inner.segment(image, kind)
        else:
            out = self.inner.segment(image, kind, window=window)
        self.ms.append(1000 * (time.perf_counter() - t0))
        return out


def _start_suite(sc: Scenario, out_of_process: bool, tmp: Path, cpus: frozenset[int] | None = None) -> Any:
    """The simulated suite in this process (it then shares the interpreter lock with the tracker), or in a
    child process (``needle-console sim world``), as a console meets a real scanner and controller."""
    if not out_of_process:
        suite = suite_for_scenario(sc).start()
        return suite, suite.robot.port
    from console.sim_process import SimSuiteProcess

    path = tmp / "timing-scenario.json"
    path.write_text(json.dumps({"seed": sc.seed,
                                "robot": {"step_rate_loaded_hz": sc.step_rate_loaded_hz,
                                          "step_rate_unloaded_hz": sc.step_rate_unloaded_hz},
                                "scanner": {"volume_duration_s": sc.volume_duration_s}}))
    proc = SimSuiteProcess(path, cpus=cpus).start()
    return proc, proc.robot_port


def split_cpus() -> tuple[frozenset[int], frozenset[int]]:
    """(the console's CPUs, the simulated suite's CPU) for ``suite=pinned``: the last allowed CPU for the suite."""
    if not hasattr(os, "sched_getaffinity"):
        raise RuntimeError("bench timing: suite=pinned needs os.sched_setaffinity (Linux)")
    allowed = sorted(os.sched_getaffinity(0))
    if len(allowed) < 2:
        raise RuntimeError(f"bench timing: suite=pinned needs at least 2 CPUs, this process may use {allowed}")
    return frozenset(allowed[:-1]), frozenset(allowed[-1:])


def tracking_periods(n_updates: int, seed: int, out_of_process: bool = True, pinned: bool = False,
                     use_window: bool = True) -> dict[str, Any]:
    """``pinned`` (with ``out_of_process``): the suite's child on a CPU of its own, and this thread (so every thread
    the tracking starts from it) and torch (one thread) on the others, for the duration."""
    import torch

    from tracker_core.segmentation import load_segmenter

    sc = Scenario(seed=seed, step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, volume_duration_s=1.0,
                  source="timing")
    own_cpus, suite_cpus = split_cpus() if pinned else (None, None)
    threads_before = torch.get_num_threads()
    affinity_before = os.sched_getaffinity(0) if pinned else None
    seg = TimedSegmenter(load_segmenter(num_threads=len(own_cpus)) if own_cpus else load_segmenter(), use_window)
    est: list[ev.NeedleEstimate] = []
    with tempfile.TemporaryDirectory(prefix="needle-timing-") as tmp:
        suite, robot_port = _start_suite(sc, out_of_process, Path(tmp), cpus=suite_cpus)
        if own_cpus:
            os.sched_setaffinity(0, own_cpus)
        try:
            cfg = ProcedureConfig(scanner_url=suite.scanner_url, scanner_ws_url=suite.scanner_ws_url,
                                  scanner_ca_pem=suite.scanner_cert_pem, licence_file=simulator_licence_path(),
                                  robot_port=robot_port, act_on_estimates=False)
            proc = BiopsyProcedure(cfg, segmenter=seg)
            w = ProcedureWorker(proc, synchronous=True)
            w.subscribe(lambda e: est.append(e) if isinstance(e, ev.NeedleEstimate) else None)
            reqs = guided_requests(sc)
            for r in reqs[:-1]:
                w.submit(r)
            w.submit(rq.InsertStep(depth_mm=30.0))
            w.submit(reqs[-1])
            t0 = time.time()
            while w.state is State.TRACKING and len(est) < n_updates and time.time() - t0 < 300:
                w.step()
            assert proc.links is not None
            rtt = [1000 * r for r in proc.links.scanner.rtt_s]
            w.stop()
        finally:
            suite.stop()
            if affinity_before is not None:
                os.sched_setaffinity(0, affinity_before)
                torch.set_num_threads(threads_before)
    # A full update's period: from the start of its entry cross-section's acquisition to its estimate, i.e.
    # the frames it spans plus one slice's acquisition plus the processing of the last frame. (Refined frames
    # that arrive while a full update still waits for its cross-sections give refined-only estimates.)
    slice_s = 0.289
    full = [e.cycle_s + slice_s + e.processing_ms / 1000 for e in est[1:] if not e.refined_only and e.cycle_s > 0]
    refined = [e.update_period_s for e in est[1:] if e.update_period_s is not None and e.refined_only]
    return {"full": full, "refined": refined, "processing_ms": [e.processing_ms for e in est],
            "segmentation_ms": seg.ms, "rtt_ms": rtt, "n_estimates": len(est),
            "console_cpus": sorted(own_cpus) if own_cpus else None,
            "suite_cpus": sorted(suite_cpus) if suite_cpus else None}


def _median(x: list[float]) -> float | None:
    return float(np.median(x)) if x else None


def run(args: argparse.Namespace) -> dict[str, Any]:
    opts = extra_options(args)
    n = int(opts.get("updates", 12 if args.quick else 40))
    where = opts.get("suite", "process")
    if where not in ("process", "inprocess", "pinned"):
        raise ValueError(f"bench timing: suite must be 'process', 'pinned' or 'inprocess', got {where!r}")
    use_window = opts.get("window", "1") not in ("0", "false", "no")
    tp = tracking_periods(n, args.seed, out_of_process=where != "inprocess", pinned=where == "pinned",
                          use_window=use_window)
    trials: list[dict[str, Any]] = [{"kind": "tracking", "suite": where, **{k: v for k, v in tp.items()}}]
    summary: dict[str, Any] = {
        "update_period_s_full_median": _median(tp["full"]),
        "update_period_s_refined_median": _median(tp["refined"]),
        "processing_ms_median": _median(tp["processing_ms"]),
        "processing_ms_p95": float(np.percentile(tp["processing_ms"], 95)) if tp["processing_ms"] else None,
        "segmentation_ms_median": _median(tp["segmentation_ms"]),
        "command_rtt_ms_median": _median(tp["rtt_ms"]),
        "slice_period_s": 0.289,
        "simulated_suite": {"process": "child process", "inprocess": "in the console's process",
                            "pinned": f"child process on CPU {tp['suite_cpus']}, console on {tp['console_cpus']}"
                            }[where],
        "segmenter_input": "the ROI's window" if use_window else "whole slices",
        "n_full_updates": len(tp["full"]), "n_refined_updates": len(tp["refined"]),
        "paper_update_period_s_full": 11.98, "paper_update_period_s_refined": 1.63,
    }
    if int(opts.get("procedure", 0 if args.quick else 1)):
        sc = randomised_scenario(args.seed, lesion_kind="box", closed_loop=True, fast=False)
        rep = run_trial(sc).report
        trials.append({"kind": "procedure", **rep})
        summary["procedure_time_s"] = rep["procedure_time_s"]
        summary["procedure_outcome"] = rep["outcome"]
        summary["paper_procedure_time_min"] = "13.5 ± 2.5"
    return {"trials": trials, "summary": summary}
