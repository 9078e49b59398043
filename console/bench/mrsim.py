"""``needle-console bench mrsim``: speed and physics figures of the simulated MRI (tracker_core.mrsim).

Trials: (1) one 192×192 bSSFP slice with a needle at random poses (cross-sections and oblique slices along
the needle, as the tracker requests them); (2) the 3D TrueFISP volume; (3) closed-form field vs Fourier
dipole convolution at 1.5–3 radii; (4) artifact diameters (< 50 % region) for 14G/18G at θ = 90/45/20° at
1.5 and 3 T against physics.md's table; (5) how far the visible artifact ends from the physical tip.
Extra options: ``slices=N`` (default 24, quick 8), ``volumes=N`` (default 3, quick 1).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from typing import Any

import numpy as np
from scipy import ndimage

from tracker_core.geometry import SlicePose, rotation_about_axis
from tracker_core.mrsim import (
    DELTA_CHI_TITANIUM,
    MRSimulator,
    Needle,
    Phantom,
    SequenceParams,
    dipole_field,
    infinite_cylinder_field,
    needle_mask,
)

PHYSICS_TABLE_1P5T = {(14, 90): 12.6, (14, 45): 8.6, (14, 20): 5.0, (18, 90): 7.8, (18, 45): 5.3, (18, 20): 3.9}


def _extra(args: argparse.Namespace) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in getattr(args, "extra", None) or []:
        if "=" not in item:
            raise SystemExit(f"bench mrsim: extra option {item!r} is not KEY=VALUE")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def random_needle(rng: np.random.Generator, phantom: Phantom) -> Needle:
    """A needle whose tip is inside the breast, inserted from the anterior/lateral side."""
    c = phantom.breast_center_patient
    ax = phantom.semi_axes_mm
    while True:
        tip = c + rng.uniform(-0.55, 0.55, 3) * ax * np.array([1.0, 1.0, 1.0])
        tip[1] = c[1] - rng.uniform(0.25, 0.7) * ax[1]
        if not phantom.contains(tip[None, :])[0]:
            continue
        d = rng.normal(size=3)
        d[1] = abs(d[1]) + 0.3  # from anterior (−y) toward posterior (+y)
        d /= np.linalg.norm(d)
        n = Needle(tip_patient=tip, direction_patient=d, gauge=int(rng.choice([9, 11, 14, 16, 18])))
        if n.entry_in(phantom) is not None:
            return n


def random_pose(rng: np.random.Generator, needle: Needle, kind: str) -> SlicePose:
    d = needle.direction_patient
    if kind == "axial":
        depth = rng.uniform(5.0, 40.0)
        centre = needle.tip_patient - depth * d
        return SlicePose.from_normal(centre, (0.0, 0.0, 1.0), read_hint=(0.0, 1.0, 0.0))
    if kind == "cross":
        centre = needle.tip_patient - rng.uniform(3.0, 30.0) * d
        return SlicePose.from_normal(centre, d, read_hint=(0.0, 0.0, 1.0))
    # refined oblique slice containing the axis, with ±3 mm / ±5° jitter
    normal = np.cross(d, rng.normal(size=3))
    normal /= np.linalg.norm(normal)
    normal = rotation_about_axis(d, 0.0) @ normal
    tilt = rotation_about_axis(np.cross(normal, d), math.radians(rng.uniform(-5, 5)))
    normal = tilt @ normal
    centre = needle.tip_patient - 20.0 * d + rng.uniform(-3, 3) * normal
    return SlicePose.from_normal(centre, normal, read_hint=d)


def bench_slices(n: int, seed: int) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    rng = np.random.default_rng(seed)
    phantom = Phantom.breast(seed=seed)
    sim = MRSimulator(phantom, seed=seed)
    # warm-up (imports, caches)
    w = random_needle(rng, phantom)
    sim.slice(random_pose(rng, w, "cross"), w)
    trials = []
    kinds = ("axial", "oblique", "cross")
    for i in range(n):
        needle = random_needle(rng, phantom)
        kind = kinds[i % 3]
        pose = random_pose(rng, needle, kind)
        c0 = time.process_time()
        t0 = time.perf_counter()
        res = sim.slice(pose, needle, noise_seed=i)
        ms = 1e3 * (time.perf_counter() - t0)
        cpu_ms = 1e3 * (time.process_time() - c0)
        trials.append({"what": "slice", "kind": kind, "gauge": needle.gauge, "ms": round(ms, 2),
                       "cpu_ms": round(cpu_ms, 2),
                       "angle_to_b0_deg": round(needle.angle_to_deg(sim.b0_dir_patient), 1),
                       "artifact_px": int(res.artifact_mask.sum())})
    ms_all = np.array([t["ms"] for t in trials])
    cpu_all = np.array([t["cpu_ms"] for t in trials])
    summary = {"slice_ms_median": round(float(np.median(ms_all)), 1),
               "slice_cpu_ms_median": round(float(np.median(cpu_all)), 1),
               "slice_cpu_ms_p90": round(float(np.percentile(cpu_all, 90)), 1),
               "slice_ms_p90": round(float(np.percentile(ms_all, 90)), 1),
               "slice_ms_max": round(float(ms_all.max()), 1), "slices": n}
    for k in kinds:
        sel = np.array([t["ms"] for t in trials if t["kind"] == k])
        if sel.size:
            summary[f"slice_ms_median_{k}"] = round(float(np.median(sel)), 1)
    return trials, summary


def bench_volume(n: int, seed: int) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    rng = np.random.default_rng(seed + 1)
    phantom = Phantom.breast(seed=seed)
    sim = MRSimulator(phantom, seed=seed)
    trials = []
    fids = np.array([[95.0, -40.0, -30.0], [95.0, -40.0, 30.0], [95.0, 10.0, 0.0], [-95.0, -40.0, 0.0]])
    for _ in range(n):
        needle = random_needle(rng, phantom)
        c0 = time.process_time()
        t0 = time.perf_counter()
        vol = sim.volume(needle, fiducials_patient=fids)
        s = time.perf_counter() - t0
        trials.append({"what": "volume", "s": round(s, 3), "cpu_s": round(time.process_time() - c0, 3),
                       "shape_kji": list(vol.array.shape)})
    ts = np.array([t["s"] for t in trials])
    cs = np.array([t["cpu_s"] for t in trials])
    return trials, {"volume_s_median": round(float(np.median(ts)), 2), "volume_s_max": round(float(ts.max()), 2),
                    "volume_cpu_s_median": round(float(np.median(cs)), 2)}


def bench_dipole() -> tuple[list[dict[str, Any]], dict[str, Any]]:
    trials: list[dict[str, Any]] = []
    vox, a, n = 0.1, 1.0, 256
    c = (n - 1) / 2
    kk, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    r = np.hypot((kk - c) * vox, (jj - c) * vox)
    occ = 1.0 / (1.0 + np.exp(-2.0 * 20.0 * (a - r)))
    mask = np.repeat(occ[:, :, None], 2, axis=2)
    for theta in (90.0, 60.0, 45.0, 20.0):
        th = math.radians(theta)
        f = dipole_field(mask, vox, (math.cos(th), 0.0, math.sin(th)), pad_factor=(1, 2, 2))
        for rr in (1.5, 2.0, 2.5, 3.0):
            k = round(c + rr * a / vox)
            ref = float(infinite_cylinder_field((k - c) * vox, 0.0, th, a))
            fv = float(f[k, int(c), 0])
            trials.append({"what": "dipole-vs-closed-form", "part": "shaft", "theta_deg": theta, "r_over_a": rr,
                           "dipole": fv / DELTA_CHI_TITANIUM, "closed_form": ref / DELTA_CHI_TITANIUM,
                           "rel_err": round(abs(ref - fv) / abs(fv), 4)})
    # finite rod with a flat tip, 3D grid: the tip on its axis for θ = 0 (the "blooming ball")
    vox3, n3, a3 = 0.2, 128, 1.055
    tip_idx = np.array([63.5, 63.5, 80.0])
    m = needle_mask((n3, n3, n3), vox3, a3, tip_index_ijk=tip_idx, axis_ijk=(0, 0, 1))
    tip_mm = tip_idx * vox3
    rod = Needle(tip_patient=tip_mm, direction_patient=(0, 0, 1), length_mm=tip_mm[2] + 0.5 * vox3,
                 diameter_mm=2 * a3)
    for theta in (0.0, 45.0, 90.0):
        th = math.radians(theta)
        b = np.array([math.sin(th), 0.0, math.cos(th)])
        f3 = dipole_field(m, vox3, b)
        for part, off in (("shaft-3d", lambda rr: np.array([rr * a3, 0.0, -8.0])),
                          ("tip-axis", lambda rr: np.array([0.0, 0.0, rr * a3]))):
            if part == "tip-axis" and theta != 0.0:
                continue
            for rr in (1.5, 2.0, 2.5, 3.0):
                p = tip_mm + off(rr)
                idx = p / vox3
                fv = float(ndimage.map_coordinates(f3, [[idx[2]], [idx[1]], [idx[0]]], order=1)[0])
                cf = float(rod.field_relative(p[None, :], b)[0])
                trials.append({"what": "dipole-vs-closed-form", "part": part, "theta_deg": theta, "r_over_a": rr,
                               "dipole": fv / DELTA_CHI_TITANIUM, "closed_form": cf / DELTA_CHI_TITANIUM,
                               "rel_err": round(abs(cf - fv) / abs(fv), 4)})
    shaft = [t["rel_err"] for t in trials if t["part"] in ("shaft", "shaft-3d")]
    tip = [t["rel_err"] for t in trials if t["part"] == "tip-axis"]
    summary: dict[str, Any] = {"dipole_shaft_max_rel_err": max(shaft), "dipole_tip_axis_max_rel_err": max(tip)}
    # near the tip, off axis: closed form alone vs closed form + dipole tip correction, against an
    # independent convolution on a 0.15 mm grid (error relative to max(|field|, 1 % of Δχ))
    vox4, n4 = 0.15, 160
    tip4 = np.array([79.5, 79.5, 100.0])
    for shape in ("flat", "conical", "bevel"):
        m4 = needle_mask((n4, n4, n4), vox4, a3, tip_index_ijk=tip4, axis_ijk=(0, 0, 1), tip=shape)  # type: ignore[arg-type]
        t_mm = tip4 * vox4
        L4 = t_mm[2] + 0.5 * vox4
        cf_n = Needle(t_mm, (0, 0, 1), length_mm=L4, diameter_mm=2 * a3)
        dp_n = Needle(t_mm, (0, 0, 1), length_mm=L4, diameter_mm=2 * a3, tip_shape=shape, tip_model="dipole")
        for theta in (90.0, 45.0, 0.0):
            th = math.radians(theta)
            b = np.array([math.sin(th), 0.0, math.cos(th)])
            f4 = dipole_field(m4, vox4, b)
            e_cf, e_dp = [], []
            for rr in (1.5, 2.0, 3.0):
                for dv in ((0, 0, 1), (1, 0, 1), (1, 0, 0.3), (0, 1, 0.5), (-1, 0, 0.5)):
                    p = t_mm + rr * a3 * np.asarray(dv, float) / np.linalg.norm(dv)
                    idx = p / vox4
                    ref = float(ndimage.map_coordinates(f4, [[idx[2]], [idx[1]], [idx[0]]], order=1)[0])
                    sc = max(abs(ref), 0.01 * DELTA_CHI_TITANIUM)
                    e_cf.append(abs(float(cf_n.field_relative(p[None, :], b)[0]) - ref) / sc)
                    e_dp.append(abs(float(dp_n.field_relative(p[None, :], b)[0]) - ref) / sc)
            trials.append({"what": "tip-model", "tip": shape, "theta_deg": theta,
                           "closed_form_max_rel_err": round(max(e_cf), 3),
                           "with_dipole_tip_max_rel_err": round(max(e_dp), 3)})
    tm = [t for t in trials if t["what"] == "tip-model"]
    summary["tip_closed_form_max_rel_err"] = max(t["closed_form_max_rel_err"] for t in tm)
    summary["tip_dipole_model_max_rel_err"] = max(t["with_dipole_tip_max_rel_err"] for t in tm)
    return trials, summary


def artifact_diameter(gauge: int, theta: float, b0: float) -> float:
    sim = MRSimulator(Phantom.uniform(), field_strength_T=b0, b0_inhomogeneity_hz=0.0, coil_shading=False)
    prm = SequenceParams.bssfp_2d(TR_ms=4.0, TE_ms=2.0, flip_deg=60.0, bandwidth_hz_per_px=1000.0, noise_sigma=0.0)
    t = math.radians(theta)
    d = np.array([-math.sin(t), 0.0, -math.cos(t)])
    n = Needle(tip_patient=60.0 * d, direction_patient=d, gauge=gauge)
    pose = SlicePose.from_normal((0.0, 0.0, 0.0), d, read_hint=(0.0, 1.0, 0.0))
    res = sim.slice(pose, n, params=prm, shape=(64, 64), spacing=(1.0, 1.0))
    return 2.0 * math.sqrt(float(res.artifact_mask.sum()) / math.pi)


def bench_sizes() -> tuple[list[dict[str, Any]], dict[str, Any]]:
    trials = []
    errs = []
    for b0 in (1.5, 3.0):
        for g in (14, 18):
            for th in (90, 45, 20, 0):
                dia = artifact_diameter(g, float(th), b0)
                ref = PHYSICS_TABLE_1P5T.get((g, th)) if b0 == 1.5 else None
                trials.append({"what": "artifact-diameter", "field_T": b0, "gauge": g, "theta_deg": th,
                               "diameter_mm": round(dia, 1), "physics_md_mm": ref})
                if ref:
                    errs.append(abs(dia - ref) / ref)
    return trials, {"artifact_size_max_rel_dev_vs_physics_md": round(max(errs), 3)}


def bench_tip_offset(seed: int) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Signed distance (mm) along the axis from the physical tip to the end of the labelled artifact."""
    sim = MRSimulator(Phantom.breast(seed=seed), seed=seed)
    trials = []
    for th in (90.0, 60.0, 45.0, 30.0, 15.0):
        t = math.radians(th)
        d = np.array([-math.sin(t) * 0.8, 0.6 * math.sin(t), -math.cos(t)])
        d /= np.linalg.norm(d)
        tip = np.array([10.0, -15.0, 5.0])
        n = Needle(tip_patient=tip, direction_patient=d, gauge=14)
        normal = np.cross(d, [0.0, 0.0, 1.0]) if th > 1 else np.array([1.0, 0.0, 0.0])
        pose = SlicePose.from_normal(tip - 15 * d, normal, read_hint=d)
        res = sim.slice(pose, n, params=SequenceParams.bssfp_2d(noise_sigma=0.0))
        tr = res.truth
        assert tr is not None
        vs, us = np.nonzero(res.artifact_mask)
        if us.size == 0:
            continue
        ax = (tr.tip_pixel - tr.entry_pixel) / np.linalg.norm(tr.tip_pixel - tr.entry_pixel)
        along = (np.stack([us, vs], 1) - tr.tip_pixel) @ ax * 1.5
        trials.append({"what": "artifact-tip-offset", "theta_deg": round(n.angle_to_deg(sim.b0_dir_patient), 1),
                       "artifact_end_minus_tip_mm": round(float(along.max()), 2)})
    return trials, {}


def run(args: argparse.Namespace) -> dict[str, Any]:
    ex = _extra(args)
    quick = bool(getattr(args, "quick", False))
    seed = int(getattr(args, "seed", 0))
    n_slices = int(ex.get("slices", 8 if quick else 24))
    n_vol = int(ex.get("volumes", 1 if quick else 3))
    trials: list[dict[str, Any]] = []
    summary: dict[str, Any] = {}
    for part in (lambda: bench_slices(n_slices, seed), lambda: bench_volume(n_vol, seed), bench_dipole,
                 bench_sizes, lambda: bench_tip_offset(seed)):
        t, s = part()
        trials += t
        summary.update(s)
    try:
        summary["load_average_1min_at_end"] = round(os.getloadavg()[0], 2)
    except OSError:
        pass
    summary["budget_slice_ms"] = 150
    summary["budget_volume_s"] = 10
    return {"trials": trials, "summary": summary}
