"""Robot-link benchmark: IK speed and rounding, loopback command latency, stream rate, watchdog latency,
correction success after injected step loss. Bench interface: ``run(args) -> {"trials", "summary"}``
(``args.quick``, ``args.seed``, ``args.extra``), so ``console.bench`` can register it as ``robot-link``;
standalone: ``python -m robot_link.link_bench [--quick] [--report OUT.json]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from .client import LinkEvent, RobotClient
from .correction import NeedleObservation, apply_correction, plan_correction
from .kinematics import load_default_robot
from .sim_controller import SimController, SimControllerConfig
from .sim_world import needle_from_truth


def _ik(n: int, rng: np.random.Generator) -> dict[str, Any]:
    robot = load_default_robot()
    times, rounding, target_err = [], [], []
    for _ in range(n):
        q = np.array([rng.uniform(j.min, j.max) for j in robot.joints])
        q[-1] = rng.uniform(5.0, 100.0)
        o, d, tip = robot.needle_pose(q)
        t0 = time.perf_counter()
        res = robot.solve(tip, entry_robot=o + robot.config.standoff_mm * d)
        times.append(time.perf_counter() - t0)
        rounding.append(res.rounding_error_mm)
        target_err.append(res.target_error_mm)
    return {"ik_ms_mean": 1e3 * float(np.mean(times)), "ik_ms_max": 1e3 * float(np.max(times)),
            "ik_rounding_error_mm_mean": float(np.mean(rounding)), "ik_rounding_error_mm_max": float(np.max(rounding)),
            "n_ik": n}


def _link(n_cmd: int, stream_s: float) -> dict[str, Any]:
    with SimController(SimControllerConfig(port=0, step_rate_loaded_hz=4000.0, step_rate_unloaded_hz=4000.0)) as ctl, \
            RobotClient(port=ctl.port) as c:
        c.wait_for_joint_state(lambda js: True, 2.0)
        lat = []
        for i in range(n_cmd):
            t0 = time.perf_counter()
            c.set_state("MANUAL" if i % 2 else "STOP")
            lat.append(time.perf_counter() - t0)
        stamps: list[float] = []
        unsub = c.subscribe("JOINT_STATE", lambda js: stamps.append(js.received_at))
        time.sleep(stream_s)
        unsub()
        rate = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 else 0.0
        silent = threading.Event()
        c.subscribe("event", lambda ev: silent.set() if isinstance(ev, LinkEvent) and ev.kind == "silent" else None)
        t0 = time.perf_counter()
        c.sim_inject("disconnect", duration_s=1.5)
        silent.wait(3.0)
        watchdog_s = time.perf_counter() - t0
    return {"cmd_roundtrip_ms_mean": 1e3 * float(np.mean(lat)),
            "cmd_roundtrip_ms_p95": 1e3 * float(np.percentile(lat, 95)), "joint_state_hz": rate,
            "watchdog_detect_s": watchdog_s, "n_cmd": n_cmd}


def _correction(n: int, rng: np.random.Generator) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    trials: list[dict[str, Any]] = []
    with SimController(SimControllerConfig(port=0, step_rate_loaded_hz=4000.0, step_rate_unloaded_hz=4000.0)) as ctl, \
            RobotClient(port=ctl.port) as c:
        c.set_state("MANUAL")
        for k in range(n):
            start = [int(rng.integers(-80, 80)), int(rng.integers(-60, 60)), int(rng.integers(-40, 40)),
                     int(rng.integers(-30, 30)), int(rng.integers(-30, 30)), 0]
            c.rereference(ctl.truth().q_real)  # a trusted reference
            c.move_joints(start)
            c.wait_until_idle(10.0)
            moved = [int(i) for i in rng.choice(5, size=2, replace=False)]
            goal = list(start)
            for j in moved:
                goal[j] += int(rng.integers(10, 30)) * (1 if rng.random() < 0.5 else -1)
                c.sim_inject("skip", joint=j, steps=int(rng.integers(1, 7)))
            goal[-1] = int(rng.integers(80, 300))
            c.move_joints(goal)
            c.wait_until_idle(10.0)
            tr = c.sim_truth()
            before = int(np.max(np.abs(np.subtract(tr.q_believed, tr.q_real))))
            tip, d = needle_from_truth(tr)
            obs = NeedleObservation(tr.T_patient_guide[:3, 3] + 3.0 * d, tip, d, time.time(), 0.95)
            t0 = time.perf_counter()
            plan = plan_correction(ctl.robot, tr.T_patient_robot, tr.q_believed, obs, tip + 10.0 * d,
                                   suspect_joints=[*moved, 5])
            plan_ms = 1e3 * (time.perf_counter() - t0)
            apply_correction(c, plan)
            tr2 = c.sim_truth()
            err_after = int(np.max(np.abs(np.subtract(tr2.q_believed, tr2.q_real))))
            trials.append({"trial": k, "max_error_steps_before": before, "max_error_steps_after": err_after,
                           "plan_ms": plan_ms, "decision": plan.decision})
    after = [t["max_error_steps_after"] for t in trials]
    return ({"correction_within_1_step_fraction": float(np.mean([a <= 1 for a in after])),
             "correction_max_error_steps_after": int(np.max(after)),
             "correction_plan_ms_mean": float(np.mean([t["plan_ms"] for t in trials])), "n_correction": n}, trials)


def run(args: Any) -> dict[str, Any]:
    rng = np.random.default_rng(int(getattr(args, "seed", 0) or 0))
    quick = bool(getattr(args, "quick", False))
    summary: dict[str, Any] = {}
    summary.update(_ik(50 if quick else 500, rng))
    summary.update(_link(20 if quick else 200, 1.0 if quick else 3.0))
    corr, trials = _correction(5 if quick else 30, rng)
    summary.update(corr)
    return {"trials": trials, "summary": summary}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--report", type=Path)
    a = ap.parse_args(argv)
    out = run(SimpleNamespace(quick=a.quick, seed=a.seed, extra=[], report=a.report))
    out = {"bench": "robot-link", "machine": {"platform": platform.platform(), "python": platform.python_version()},
           **out}
    text = json.dumps(out, indent=2)
    if a.report:
        a.report.write_text(text)
    print(json.dumps(out["summary"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
