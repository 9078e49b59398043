"""``needle-console bench fluoro``: the paper's evaluation of two-view registration on the simulator.

Two phantoms (printed block, 6 targets; spine in wax, 5 targets), 11 targets × 5 repetitions. Each
trial is the paper's procedure: place the robot (random placement error), take two 1024² XA images
from the target's pair of scan directions with the C-arm geometry perturbed away from its DICOM tags,
write and re-read them as DICOM, register the end-effector (LoG → rays → candidates → RANSAC/ICP → LM),
mark the target (click snapped to the 2 mm ball) and an entry on both images (second mark on the
epipolar line), triangulate, map into robot coordinates, solve the iSYS1-like IK, execute the joints
(with joint repeatability noise) and measure the true needle axis's distance to the true target centre.

KEY=VALUE extras: ``reps`` (5), ``click_sd_px`` (1.0), ``joint_noise_mm`` (0.05), ``joint_noise_deg``
(0.05), ``sphere_error_mm`` (0.05), ``perturb_scale`` (1.0: multiplies every geometry perturbation SD).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from dataclasses import replace
from typing import Any

import numpy as np

from robot_link.isys1 import ISys1Model, JointTarget, joints_setpoint_body
from tracker_core.fluoro.blobs import attenuation_image, expected_radius_px, snap_to_blob
from tracker_core.fluoro.phantoms import Scene, build_scene, entry_for_target
from tracker_core.fluoro.session import FluoroSession
from tracker_core.fluoro.sim_carm import GeometryPerturbation, SimulatedCArm, write_pair
from tracker_core.fluoro.triangulation import triangulate

#: pairs of (primary, secondary) scan directions in degrees; target i uses pair i mod len
DIRECTION_PAIRS: list[tuple[tuple[float, float], tuple[float, float]]] = [
    ((0.0, 0.0), (-90.0, 0.0)),  # AP + lateral (the paper's best for phantom 1)
    ((-60.0, 0.0), (45.0, 0.0)),  # the paper's best for phantom 2
    ((0.0, 0.0), (90.0, 0.0)),
    ((-30.0, 0.0), (60.0, 0.0)),
    ((0.0, 25.0), (-90.0, 0.0)),  # cranial tilt + lateral
    ((30.0, -20.0), (-45.0, 10.0)),
]


def _extra(args: argparse.Namespace) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in getattr(args, "extra", None) or []:
        if "=" not in item:
            raise SystemExit(f"bench fluoro: extra option {item!r} must be KEY=VALUE")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def _point_line_distance(p: np.ndarray, origin: np.ndarray, direction: np.ndarray) -> float:
    w = p - origin
    return float(np.linalg.norm(w - (w @ direction) * direction))


def _trial(
    scene: Scene,
    target_index: int,
    pair: Any,
    cam: SimulatedCArm,
    model: ISys1Model,
    rng: np.random.Generator,
    folder: str,
    opts: dict[str, float],
    keep_overlays: bool,
) -> dict[str, Any]:
    t0 = time.perf_counter()
    layout = model.config.spheres_mm
    images = [cam.acquire(scene.phantom, a, b, rng) for a, b in pair]
    t_render = time.perf_counter() - t0
    files = write_pair(images, folder)
    session = FluoroSession.from_dicom(files)
    t1 = time.perf_counter()
    reg = session.register(layout, model.config.sphere_diameter_mm, rng=rng)
    t_reg = time.perf_counter() - t1
    target = scene.targets_patient[target_index]
    entry = entry_for_target(scene, target_index, rng)
    sd = opts["click_sd_px"]
    marks_target = []
    for j, im in enumerate(images):
        click = im.view_true.project(target[None])[0] + rng.normal(0, sd, 2)
        r_t = expected_radius_px(session.views_dicom[j], 2.0)
        snapped = snap_to_blob(attenuation_image(session.images[j]), click, r_t)
        marks_target.append(click if snapped is None else snapped)
        session.mark("target", j, marks_target[-1])
    for j, im in enumerate(images):
        session.mark("entry", j, im.view_true.project(entry[None])[0] + rng.normal(0, sd, 2))
    plan = session.make_plan()
    sol = model.solve_path(plan.entry_patient, plan.target_patient, reg.T_patient_layout)
    rec: dict[str, Any] = {
        "phantom": scene.name,
        "target": target_index,
        "directions_deg": [list(p) for p in pair],
        "registration_rms_mm": reg.rms_mm,
        "reprojection_rms_px": reg.rms_px,
        "reprojection_rms_px_dicom_geometry": reg.refine.initial_rms_px,
        "ransac_rms_mm": reg.ransac.rms_mm,
        "n_spheres_matched": reg.n_spheres_matched,
        "n_blobs": [len(d) for d in reg.detections],
        "per_sphere_fre_mm": [None if not math.isfinite(x) else round(x, 4) for x in reg.fre_mm.tolist()],
        "view_corrections_deg_mm": [list(c) for c in reg.refine.view_corrections],
        "path_length_mm": plan.length_mm,
        "reachable": sol.reachable,
        "refusal": list(sol.reasons),
        "render_s": t_render,
        "registration_s": t_reg,
    }
    # the same marks with the DICOM geometry and the RANSAC pose only (what LM refinement buys)
    views0 = reg.views_dicom
    e0 = triangulate(views0, plan.marks_px[0]).point
    t0p = triangulate(views0, plan.marks_px[1]).point
    sol0 = model.solve_path(e0, t0p, reg.ransac.T_patient_layout)
    if sol0.reachable or math.isfinite(sol0.q.x_mm):
        T0 = scene.T_patient_robot @ model.forward(sol0.q)
        rec["targeting_error_mm_without_lm"] = _point_line_distance(target, T0[:3, 3], T0[:3, 2])
    if not sol.reachable:
        return rec
    q = sol.q
    body = joints_setpoint_body(q, model)
    q_real = JointTarget(
        q.x_mm + rng.normal(0, opts["joint_noise_mm"]),
        q.y_mm + rng.normal(0, opts["joint_noise_mm"]),
        q.a_deg + rng.normal(0, opts["joint_noise_deg"]),
        q.b_deg + rng.normal(0, opts["joint_noise_deg"]),
    )
    T_true_guide = scene.T_patient_robot @ model.forward(q_real)
    tip0, n = T_true_guide[:3, 3], T_true_guide[:3, 2]
    tip = tip0 + sol.insertion_mm * n
    rec.update(
        {
            "joints_setpoint": body,
            "targeting_error_mm": _point_line_distance(target, tip0, n),
            "tip_error_mm": float(np.linalg.norm(tip - target)),
            "target_triangulation_error_mm": float(
                np.linalg.norm(
                    np.linalg.solve(reg.T_patient_layout[:3, :3], plan.target_patient - reg.T_patient_layout[:3, 3])
                    - np.linalg.solve(scene.T_patient_robot[:3, :3], target - scene.T_patient_robot[:3, 3])
                )
            ),
        }
    )
    if keep_overlays:
        extra = {"guide_line": model.guide_line_patient(q, reg.T_patient_layout, sol.insertion_mm + 20.0)}
        extra.update(
            model.reachability_polylines_patient(
                reg.T_patient_layout, float(sol.target_robot[2]), np.array([q.x_mm, q.y_mm, 0.0])
            )
        )
        ov = session.overlays(extra)
        rec["overlay_keys"] = sorted(ov[0].keys())
    rec["trial_s"] = time.perf_counter() - t0
    return rec


def _stats(vals: list[float], prefix: str) -> dict[str, float]:
    v = np.array([x for x in vals if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {}
    return {
        f"{prefix}_mean": float(v.mean()),
        f"{prefix}_sd": float(v.std(ddof=1)) if v.size > 1 else 0.0,
        f"{prefix}_min": float(v.min()),
        f"{prefix}_max": float(v.max()),
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    ex = _extra(args)
    quick = bool(getattr(args, "quick", False))
    reps = int(ex.get("reps", 1 if quick else 5))
    opts = {
        "click_sd_px": float(ex.get("click_sd_px", 1.0)),
        "joint_noise_mm": float(ex.get("joint_noise_mm", 0.05)),
        "joint_noise_deg": float(ex.get("joint_noise_deg", 0.05)),
    }
    sphere_err = float(ex.get("sphere_error_mm", 0.05))
    scale = float(ex.get("perturb_scale", 1.0))
    base = GeometryPerturbation()
    pert = replace(base, **{f: getattr(base, f) * scale for f in base.__dataclass_fields__})
    cam = SimulatedCArm(perturbation=pert)
    model = ISys1Model()
    rng = np.random.default_rng(int(getattr(args, "seed", 0)))
    plan_list: list[tuple[str, int]] = [("printed", i) for i in range(6)] + [("spine", i) for i in range(5)]
    if quick:
        plan_list = [("printed", 0), ("spine", 1)]
    trials: list[dict[str, Any]] = []
    failures: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_fluoro_") as tmp:
        for gi, (phantom, ti) in enumerate(plan_list):
            pair = DIRECTION_PAIRS[gi % len(DIRECTION_PAIRS)]
            for r in range(reps):
                scene = build_scene(phantom, model.config.spheres_mm, rng, sphere_error_mm=sphere_err)  # type: ignore[arg-type]
                try:
                    rec = _trial(scene, ti, pair, cam, model, rng, f"{tmp}/{gi}_{r}", opts, keep_overlays=(r == 0))
                except ValueError as exc:  # registration / planning refused: recorded, never hidden
                    failures.append(
                        {"phantom": phantom, "target": ti, "rep": r, "error": f"{type(exc).__name__}: {exc}"}
                    )
                    continue
                rec["rep"] = r
                trials.append(rec)
    total = time.perf_counter() - t_start
    done = [t for t in trials if "targeting_error_mm" in t]
    summary: dict[str, Any] = {
        "n_trials": len(plan_list) * reps,
        "n_completed": len(done),
        "n_refused_unreachable": sum(1 for t in trials if not t["reachable"]),
        "n_registration_or_planning_failures": len(failures),
    }
    summary.update(_stats([t["targeting_error_mm"] for t in done], "targeting_error_mm"))
    summary.update(_stats([t["registration_rms_mm"] for t in trials], "registration_rms_mm"))
    summary.update(_stats([t["reprojection_rms_px"] for t in trials], "reprojection_rms_px"))
    summary.update(_stats([t["tip_error_mm"] for t in done], "tip_error_mm"))
    summary.update(
        _stats([t.get("targeting_error_mm_without_lm", math.nan) for t in trials], "targeting_error_mm_without_lm")
    )
    summary.update(
        _stats([t["reprojection_rms_px_dicom_geometry"] for t in trials], "reprojection_rms_px_dicom_geometry")
    )
    for ph in ("printed", "spine"):
        sub = [t for t in done if t["phantom"] == ph]
        summary.update(_stats([t["targeting_error_mm"] for t in sub], f"{ph}_targeting_error_mm"))
        summary.update(_stats([t["registration_rms_mm"] for t in sub], f"{ph}_registration_rms_mm"))
    by_pair: dict[str, float] = {}
    for pair in DIRECTION_PAIRS:
        errs = [float(t["targeting_error_mm"]) for t in done if t["directions_deg"] == [list(p) for p in pair]]
        if errs:
            by_pair[f"{pair[0][0]:+.0f}/{pair[0][1]:+.0f} & {pair[1][0]:+.0f}/{pair[1][1]:+.0f}"] = float(np.mean(errs))
    summary["targeting_error_mm_mean_by_directions"] = by_pair
    summary["trial_s_median"] = float(np.median([t["trial_s"] for t in done])) if done else math.nan
    summary["registration_s_median"] = float(np.median([t["registration_s"] for t in trials])) if trials else math.nan
    summary["total_s"] = total
    summary["settings"] = {
        "reps": reps,
        **opts,
        "sphere_error_mm": sphere_err,
        "perturbation_sd": pert.__dict__,
        "image_px": [cam.rows, cam.columns],
        "pixel_spacing_mm": list(cam.pixel_spacing_mm),
        "sid_mm": cam.sid_mm,
        "sod_mm": cam.sod_mm,
    }
    return {"trials": trials, "failures": failures, "summary": summary}
