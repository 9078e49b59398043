"""``bench axis-insertion``: the needle axis while a needle whose guide joints skipped is inserted step by step.

A paired diagnostic of the estimator, not a biopsy. Each trial is the hit-rate bench's randomised sphere
scenario (the same lesion, skip probability and whole tooth pitches lost by three guide joints during the
alignment, injected as the hit-rate runs inject them, so the FK direction is a few degrees off), run with
``act_on_estimates=False``: after the 10 mm initial insertion the needle is inserted ``steps`` times by
``step_mm`` (10 → 60 mm past the skin by default; each step as an operator makes it: pause tracking, insert,
resume), and at each depth ``estimates`` estimates of the still needle are scored against the simulator's true
needle (axis angle, 3D tip distance; each row also carries the simulator's insertion joint,
``insertion_joint_mm``). Nothing acts on the estimates, so the needle goes where the FK sends it whatever the
estimator says, and two settings of the estimator see the same needle — only the slices planned from their own
estimates differ.

Options (KEY=VALUE): ``trials=6`` (``--quick``: 2), ``seeds=a,b,...`` (the hit-rate bench's sphere seeds;
default ``--seed``·1000 + 0 … trials−1), ``steps=10``, ``step_mm=5``, ``estimates=3``,
``axis_in_plane_fusion=0|1``, ``fit_width_tilt=K`` and ``centre_sigma_mm=S`` (default: the tracker's choice,
0.3 mm with the centre refiner, 0.7 with centroids),
``segmenter=PATH``.
Summary: ``axis_error_deg_mean`` / ``_median`` / ``_p90`` over all estimates, ``tip_error_mm_mean``, the same
per depth step (``axis_error_deg_by_step``), and the FK's own direction error at the start (``fk_axis_error_deg``).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
from tqdm import tqdm

from console.headless import guided_requests
from console.sim_faults import FaultInjector
from console.sim_suite import suite_for_scenario
from console.worker import ProcedureWorker, State
from console.worker import events as ev
from console.worker import requests as rq
from console.worker.procedure import BiopsyProcedure, ProcedureConfig
from tracker_core.scanner import simulator_licence_path

from .procedure_runs import extra_options, randomised_scenario


def _angle_deg(a: Any, b: Any) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    c = abs(float(a @ b)) / (float(np.linalg.norm(a)) * float(np.linalg.norm(b)))
    return float(np.degrees(np.arccos(min(1.0, c))))


def one_trial(seed: int, steps: int, step_mm: float, estimates: int, fusion: bool, width_tilt: float,
              segmenter: str | None, centre_sigma_mm: float | None = None) -> dict[str, Any]:
    sc = randomised_scenario(seed, lesion_kind="sphere", closed_loop=True)
    suite = suite_for_scenario(sc).start()
    got: list[ev.NeedleEstimate] = []
    rows: list[dict[str, Any]] = []
    fk_err = None
    try:
        cfg = ProcedureConfig(scanner_url=suite.scanner_url, scanner_ws_url=suite.scanner_ws_url,
                              scanner_ca_pem=suite.scanner_cert_pem, licence_file=simulator_licence_path(),
                              robot_port=suite.robot.port, act_on_estimates=False, segmenter=segmenter,
                              axis_in_plane_fusion=fusion, fit_width_tilt=width_tilt, centre_sigma_mm=centre_sigma_mm)
        proc = BiopsyProcedure(cfg)
        w = ProcedureWorker(proc, synchronous=True)
        w.subscribe(lambda e: got.append(e) if isinstance(e, ev.NeedleEstimate) else None)
        refused: list[str] = []
        w.subscribe(lambda e: refused.append(f"{e.request}: {e.reason}") if isinstance(e, ev.RequestRefused)
                    else None)
        # The scenario's guide skips (whole tooth pitches lost during the alignment), as the hit-rate runs
        # inject them: without them the FK direction would be all but exact.
        w.subscribe(FaultInjector(suite, sc.faults))
        for r in guided_requests(sc):
            w.submit(r)
        if w.state is not State.TRACKING:
            raise RuntimeError(f"trial seed={seed}: the procedure did not start tracking (state {w.state.name})")
        refused.clear()
        j_ins = proc.robot_model.joints[-1]
        truth = suite.robot.truth()
        assert proc.T_patient_robot is not None  # registered: the procedure is tracking
        guide_fk = proc.robot_model.guide_pose(proc.robot_model.from_steps(truth.q_believed))
        fk_err = _angle_deg(proc.T_patient_robot[:3, :3] @ guide_fk[:3, 2], truth.T_patient_guide[:3, 2])
        for k in range(steps + 1):
            n0, t0 = len(got), time.time()
            while w.state is State.TRACKING and len(got) < n0 + estimates and time.time() - t0 < 60:
                w.step()
            truth = suite.robot.truth()
            d_true, tip_true = np.asarray(truth.T_patient_guide[:3, 2]), np.asarray(truth.tip_patient_mm)
            # The real insertion joint (mm; the guide-to-skin gap included).
            inserted = float(truth.q_real[-1]) * j_ins.step
            for e in got[n0:]:
                rows.append({"step": k, "axis_error_deg": _angle_deg(e.axis_patient, d_true),
                             "tip_error_mm": float(np.linalg.norm(np.asarray(e.tip_patient) - tip_true)),
                             "insertion_joint_mm": inserted})
            if k < steps and w.state is State.TRACKING:
                # An insertion step is an operator request of a paused procedure (refused while tracking).
                for r in (rq.PauseTracking(), rq.InsertStep(depth_mm=step_mm), rq.StartTracking()):
                    w.submit(r)
                if refused:
                    raise RuntimeError(f"trial seed={seed}: insertion step {k + 1} refused: {refused[-1]}")
        w.stop()
    finally:
        suite.stop()
    ax = [r["axis_error_deg"] for r in rows]
    return {"seed": seed, "fk_axis_error_deg": fk_err, "n_estimates": len(rows),
            "axis_error_deg_mean": float(np.mean(ax)) if ax else None,
            "tip_error_mm_mean": float(np.mean([r["tip_error_mm"] for r in rows])) if rows else None,
            "estimates": rows}


def run(args: argparse.Namespace) -> dict[str, Any]:
    opts = extra_options(args)
    n = int(opts.get("trials", 2 if args.quick else 6))
    seeds = [int(s) for s in opts["seeds"].split(",")] if "seeds" in opts else \
        [args.seed * 1000 + i for i in range(n)]
    steps, step_mm, per = int(opts.get("steps", 10)), float(opts.get("step_mm", 5.0)), int(opts.get("estimates", 3))
    fusion_opt = opts.get("axis_in_plane_fusion", "1" if ProcedureConfig.axis_in_plane_fusion else "0")
    if fusion_opt not in ("0", "1"):
        raise ValueError(f"axis_in_plane_fusion must be 0 or 1, got {fusion_opt!r}")
    width_tilt = float(opts.get("fit_width_tilt", ProcedureConfig.fit_width_tilt))
    centre_sigma = float(opts["centre_sigma_mm"]) if "centre_sigma_mm" in opts else None
    trials = [one_trial(s, steps, step_mm, per, fusion_opt == "1", width_tilt, opts.get("segmenter"), centre_sigma)
              for s in tqdm(seeds, desc="axis-insertion")]
    est = [r for t in trials for r in t["estimates"]]
    ax = np.array([r["axis_error_deg"] for r in est])
    by_step = {str(k): round(float(np.mean([r["axis_error_deg"] for r in est if r["step"] == k])), 3)
               for k in range(steps + 1) if any(r["step"] == k for r in est)}
    fk = [t["fk_axis_error_deg"] for t in trials if t["fk_axis_error_deg"] is not None]
    summary = {
        "axis_error_deg_mean": float(ax.mean()) if ax.size else None,
        "axis_error_deg_median": float(np.median(ax)) if ax.size else None,
        "axis_error_deg_p90": float(np.percentile(ax, 90)) if ax.size else None,
        "tip_error_mm_mean": float(np.mean([r["tip_error_mm"] for r in est])) if est else None,
        "axis_error_deg_by_step": by_step,
        "fk_axis_error_deg_mean": float(np.mean(fk)) if fk else None,
        "n_trials": len(trials), "n_estimates": len(est), "seeds": seeds,
        "axis_in_plane_fusion": fusion_opt == "1", "fit_width_tilt": width_tilt, "centre_sigma_mm": centre_sigma,
        "insertion_mm": [10.0 + step_mm * k for k in range(steps + 1)],
    }
    return {"trials": trials, "summary": summary}
