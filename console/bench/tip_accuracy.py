"""``bench tip-accuracy``: the paper's experiment — 11 insertions at depths 18.43–60.98 mm; the tracker's
estimated physical tip vs the simulator's physical tip (3D Euclidean), and the axis angle error.

Each trial: a fresh simulated suite (phantom seed and a lesion target varying with the trial), the guided
pre-op flow, the initial 10 mm insertion, a manual insertion to the trial's depth, then tracking with
``act_on_estimates=False`` until ``updates`` estimates (default 3) have arrived; the last one is scored.
A drawn lesion whose plan is refused is replaced by the next draw for the same depth (``refused_draws``
in the trial's row). Each row also counts the tracker's searches for a needle shallower than predicted
(``n_tip_retreats``, ``n_tip_backoffs``: docs/tracking.md).
Options: ``trials=11``, ``updates=3``, ``segmenter=PATH|classical``, ``axis_in_plane_fusion=0|1``
(``ProcedureConfig.axis_in_plane_fusion``; default: its default, on), ``tip_refiner=none|PATH``
(``ProcedureConfig.tip_refiner``; default: the shipped refiner with the shipped segmenter), ``centre_refiner=none|PATH``
(the same for ``ProcedureConfig.centre_refiner``).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
from tqdm import tqdm

from console.headless import guided_requests
from console.scenario import LesionSpec, Scenario
from console.sim_suite import suite_for_scenario
from console.worker import ProcedureWorker, State
from console.worker import events as ev
from console.worker import requests as rq
from console.worker.procedure import BiopsyProcedure, ProcedureConfig
from tracker_core.scanner import simulator_licence_path

from .procedure_runs import extra_options, random_lesion_centre

PAPER_DEPTHS_MM = (18.43, 60.98)


#: Lesions drawn per trial before giving up: a drawn target the plan refuses (no room for the guide outside the
#: skin, or beyond the insertion's travel) is no insertion, and the next one is drawn for the same depth.
MAX_DRAWS = 5


class _PlanRefusedError(RuntimeError):
    """The drawn lesion's plan (or an insertion to the trial's depth) was refused."""


def one_trial(seed: int, depth_mm: float, updates: int, segmenter: str | None,
              axis_in_plane_fusion: bool = ProcedureConfig.axis_in_plane_fusion,
              tip_refiner: str | None = None, centre_refiner: str | None = None) -> dict[str, Any]:
    refusals: list[str] = []
    for draw in range(MAX_DRAWS):
        try:
            row = _one_draw(seed, draw, depth_mm, updates, segmenter, axis_in_plane_fusion, tip_refiner,
                            centre_refiner)
        except _PlanRefusedError as exc:
            refusals.append(str(exc))
            continue
        row["refused_draws"] = refusals
        return row
    raise RuntimeError(f"trial seed={seed}: {MAX_DRAWS} lesions drawn, every plan refused; last: {refusals[-1]}")


def _one_draw(seed: int, draw: int, depth_mm: float, updates: int, segmenter: str | None,
              axis_in_plane_fusion: bool, tip_refiner: str | None = None,
              centre_refiner: str | None = None) -> dict[str, Any]:
    rng = np.random.default_rng([seed, 11] if draw == 0 else [seed, 11, draw])
    sc = Scenario(seed=seed, lesion=LesionSpec(center_patient_mm=random_lesion_centre(rng)),
                  step_rate_loaded_hz=200.0, step_rate_unloaded_hz=400.0, volume_duration_s=1.0,
                  source=f"tip-accuracy(seed={seed}, draw={draw}, depth={depth_mm:.2f})")
    suite = suite_for_scenario(sc).start()
    estimates: list[ev.NeedleEstimate] = []
    try:
        cfg = ProcedureConfig(scanner_url=suite.scanner_url, scanner_ws_url=suite.scanner_ws_url,
                              scanner_ca_pem=suite.scanner_cert_pem, licence_file=simulator_licence_path(),
                              robot_port=suite.robot.port, act_on_estimates=False, segmenter=segmenter,
                              axis_in_plane_fusion=axis_in_plane_fusion, tip_refiner=tip_refiner,
                              centre_refiner=centre_refiner)
        proc = BiopsyProcedure(cfg)
        w = ProcedureWorker(proc, synchronous=True)
        refused: list[str] = []
        w.subscribe(lambda e: estimates.append(e) if isinstance(e, ev.NeedleEstimate) else
                    refused.append(e.reason) if isinstance(e, ev.RequestRefused) else None)
        reqs = guided_requests(sc)
        for r in reqs[:-1]:
            w.submit(r)
        rest = depth_mm - sc.initial_insert_mm
        while rest > 1e-6:  # manual insertion steps are at most 30 mm each
            step = min(rest, 25.0)
            w.submit(rq.InsertStep(depth_mm=step))
            rest -= step
        w.submit(reqs[-1])
        if refused:
            w.stop()
            raise _PlanRefusedError(f"trial seed={seed}, draw {draw}: {refused[0]}")
        t0 = time.time()
        while w.state is State.TRACKING and len(estimates) < updates and time.time() - t0 < 60:
            w.step()
        truth = suite.robot.truth()
        trk = proc.tracker
        searched = {"n_tip_retreats": 0 if trk is None else trk.tip_retreats_total,
                    "n_tip_backoffs": 0 if trk is None else trk.tip_backoffs_total,
                    "n_tip_sections_refused": 0 if trk is None else trk.tip_sections_refused_total}
        w.stop()
    finally:
        suite.stop()
    tip_true = np.asarray(truth.tip_patient_mm)
    d_true = np.asarray(truth.T_patient_guide[:3, 2])
    row: dict[str, Any] = {"seed": seed, "draw": draw, "depth_mm": depth_mm, "n_estimates": len(estimates),
                           "truth_tip_patient_mm": tip_true.tolist(), **searched}
    if estimates:
        e = estimates[-1]
        tip = np.asarray(e.tip_patient)
        ax = np.asarray(e.axis_patient)
        row.update(tip_patient_mm=tip.tolist(), tip_error_mm=float(np.linalg.norm(tip - tip_true)),
                   axis_error_deg=float(np.degrees(np.arccos(np.clip(abs(ax @ d_true), -1, 1)))),
                   confidence=e.confidence, processing_ms=e.processing_ms, tip_offset_source=e.tip_offset_source)
    return row


def run(args: argparse.Namespace) -> dict[str, Any]:
    opts = extra_options(args)
    n = int(opts.get("trials", 3 if args.quick else 11))
    updates = int(opts.get("updates", 3))
    depths = np.linspace(*PAPER_DEPTHS_MM, n)
    fusion = opts.get("axis_in_plane_fusion", "1" if ProcedureConfig.axis_in_plane_fusion else "0")
    if fusion not in ("0", "1"):
        raise ValueError(f"axis_in_plane_fusion must be 0 or 1, got {fusion!r}")
    trials = [one_trial(args.seed * 1000 + i, float(d), updates, opts.get("segmenter"), fusion == "1",
                        opts.get("tip_refiner"), opts.get("centre_refiner"))
              for i, d in enumerate(tqdm(depths, desc="tip-accuracy"))]
    errs = np.array([t["tip_error_mm"] for t in trials if "tip_error_mm" in t])
    angs = np.array([t["axis_error_deg"] for t in trials if "axis_error_deg" in t])
    found = len(errs)
    summary = {
        "tip_error_mm_mean": float(errs.mean()) if found else None,
        "tip_error_mm_sd": float(errs.std(ddof=1)) if found > 1 else None,
        "tip_error_mm_max": float(errs.max()) if found else None,
        "axis_error_deg_mean": float(angs.mean()) if found else None,
        "n_trials": n, "n_trials_with_estimate": found,
        "paper_tip_error_mm": "1.179 ± 0.385",
        "axis_in_plane_fusion": fusion == "1",
        "tip_offset_sources": sorted({str(t.get("tip_offset_source")) for t in trials if "tip_offset_source" in t}),
    }
    return {"trials": trials, "summary": summary}
