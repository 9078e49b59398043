"""Shared machinery of the procedure benchmarks: one headless biopsy on a fresh simulated suite.

Every trial runs the real procedure over the real Access-i and OpenIGTLink links against the simulated suite,
exactly as ``needle-console run --headless`` does; only the scoring reads the simulator's truth.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Any

import numpy as np

from console.headless import RunResult, run_procedure
from console.scenario import FaultSpec, LesionSpec, Scenario
from console.sim_suite import suite_for_scenario
from console.worker.procedure import ProcedureConfig
from tracker_core.scanner import simulator_licence_path

from .trial_trace import TrialTrace

log = logging.getLogger(__name__)


def extra_options(args: Any) -> dict[str, str]:
    """``KEY=VALUE`` benchmark options from ``bench NAME ... KEY=VALUE``."""
    out: dict[str, str] = {}
    for item in getattr(args, "extra", []) or []:
        if "=" not in item:
            raise ValueError(f"benchmark option {item!r} must be KEY=VALUE")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def run_trial(scenario: Scenario, *, segmenter: Any = None, keep_events: bool = False,
              procedure_overrides: dict[str, Any] | None = None, log_path: Any = None,
              trace: bool = False) -> RunResult:
    """One headless procedure on a fresh suite set up from ``scenario``. ``trace``: the report's ``trace`` holds
    the trial's :class:`~console.bench.trial_trace.TrialTrace` records (each estimate against the truth)."""
    suite = suite_for_scenario(scenario).start()
    tracer = TrialTrace(suite, scenario.target) if trace else None
    try:
        config = ProcedureConfig(scanner_url=suite.scanner_url, scanner_ws_url=suite.scanner_ws_url,
                                 scanner_ca_pem=suite.scanner_cert_pem, licence_file=simulator_licence_path(),
                                 robot_port=suite.robot.port, closed_loop=scenario.closed_loop,
                                 insert_step_mm=scenario.insert_step_mm,
                                 target_tolerance_mm=scenario.target_tolerance_mm,
                                 acquisition_s=scenario.slice_period_s)
        if procedure_overrides:
            config = replace(config, **procedure_overrides)
        result = run_procedure(config, scenario, sim=suite, segmenter=segmenter, keep_events=keep_events,
                               log_path=log_path, on_event=tracer)
        if tracer is not None:
            result.report["trace"] = tracer.records
        return result
    finally:
        suite.stop()


def random_lesion_centre(rng: np.random.Generator) -> tuple[float, float, float]:
    """A lesion centre inside the default phantom's breast, reachable by the default robot placement."""
    c = np.array([10.0, -15.0, 5.0]) + rng.uniform([-15, -8, -10], [15, 8, 10])
    return (float(c[0]), float(c[1]), float(c[2]))


def randomised_scenario(seed: int, *, lesion_kind: str, closed_loop: bool, fast: bool = True,
                        skip_prob: float | None = None) -> Scenario:
    """A biopsy with random stepper skipping and whole tooth pitches lost during the alignment (documented in
    docs/benchmarks.md): the kind of fault the paper's correction loop exists for."""
    rng = np.random.default_rng([seed, 7])
    centre = random_lesion_centre(rng)
    lesion = LesionSpec(kind="sphere", center_patient_mm=centre, diameter_mm=5.0) if lesion_kind == "sphere" \
        else LesionSpec(kind="box", center_patient_mm=centre, size_mm=(23.0, 14.0, 7.0))
    # Pressure dips during the alignment: three guide joints each lose one to three whole tooth pitches
    # (2 × cylinders = 4 steps), as the pneumatic steppers do when the supply falls.
    joints = rng.choice(["yaw", "pitch", "lateral_x", "height_y", "craniocaudal_z"], size=3, replace=False)
    skips = tuple(FaultSpec(kind="skip", after_state="planned",
                            params={"joint": str(j), "steps": int(4 * rng.integers(1, 4))}) for j in joints)
    # The operator's tolerance for the lateral miss: half the lesion's smallest extent, less 1 mm for the
    # error of the tip estimate itself (1.2 mm mean, docs/benchmarks.md: tip-accuracy): the box's 7 mm →
    # 2.5 mm, the 5 mm sphere → 1.5 mm.
    smallest = 5.0 if lesion_kind == "sphere" else 7.0
    return Scenario(seed=int(seed), lesion=lesion, target_tolerance_mm=smallest / 2 - 1.0,
                    skip_prob=float(rng.uniform(0.005, 0.02)) if skip_prob is None else skip_prob,
                    step_rate_loaded_hz=200.0 if fast else None, step_rate_unloaded_hz=400.0 if fast else None,
                    slice_period_s=0.289, volume_duration_s=1.0,
                    # At the real 8 Hz step rates a procedure takes minutes (the paper's: 13.5 ± 2.5 min).
                    closed_loop=closed_loop, faults=skips, max_time_s=240.0 if fast else 1800.0,
                    source=f"randomised(seed={seed}, lesion={lesion_kind}, closed_loop={closed_loop})")


def timed(fn: Any, *a: Any, **kw: Any) -> tuple[Any, float]:
    t0 = time.perf_counter()
    out = fn(*a, **kw)
    return out, time.perf_counter() - t0
