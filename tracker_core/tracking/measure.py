"""Measure the tracker core on simulated insertions: tip/axis error per estimate and processing time.

``python -m tracker_core.tracking.measure [--trials 6] [--segmenter artifact|classical|default] [--out F.json]``;
``python -m tracker_core.tracking.measure --localisation``: the single-slice held-out localisation accuracy.

Each trial: a random needle in the mrsim breast phantom (14G, 1.5 T, the lesion region as target), a
kinematic prior off by a few mm and degrees (as skipped steps leave it), an insertion in 6 mm steps from
20 mm to about 50 mm, the tracker driven slice by slice exactly as the worker drives it. ``artifact``
segments with the simulator's own artifact mask (measures the tracker and localisation alone);
``classical`` / ``default`` use tracker_core.segmentation. Processing time is the wall time of
``on_frame`` (segmentation included); the simulator's rendering is not counted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from tracker_core.localization import NeedlePrior

from .tracker import EstimateEvent, ThreeSliceTracker


class _ArtifactMaskSegmenter:
    """The simulator's artifact mask of the frame just rendered, as a single detection."""

    def __init__(self) -> None:
        from tracker_core.segmentation import Detection  # imported here, not per frame (it loads torch)

        self._detection = Detection
        self.mask: np.ndarray | None = None

    def segment(self, image: np.ndarray, kind: str) -> list[Any]:
        if self.mask is None or not self.mask.any():
            return []
        return [self._detection(self.mask, 0.9, kind)]


def run_trials(n_trials: int = 6, seed: int = 0, segmenter: str = "artifact") -> dict[str, Any]:
    from tracker_core.mrsim import MRSimulator, Needle, Phantom

    rng = np.random.default_rng(seed)
    trials: list[dict[str, Any]] = []
    proc_ms: dict[str, list[float]] = {"entry": [], "tip": [], "refined": [], "search": []}
    for k in range(n_trials):
        ph = Phantom.breast(seed=int(rng.integers(0, 8)))
        sim = MRSimulator(ph, seed=int(rng.integers(1 << 30)))
        target = np.array([10.0, -15.0, 5.0]) + rng.uniform(-8, 8, 3)
        for _ in range(100):
            d = rng.normal(size=3) + np.array([0.0, 2.0, 0.0])  # from the anterior side, mostly
            d /= np.linalg.norm(d)
            entry = Needle(target, d, length_mm=150.0, gauge=14).entry_in(ph)
            if entry is not None and 45.0 <= float(np.linalg.norm(target - entry)) <= 80.0:
                break
        assert entry is not None
        w = np.cross(d, rng.normal(size=3))
        w /= np.linalg.norm(w)
        turn = np.cross(d, w)
        fk_dir = d + np.tan(np.radians(rng.uniform(1.0, 3.0))) * turn
        fk_entry = entry + rng.uniform(1.0, 3.0) * w
        seg: Any
        art = _ArtifactMaskSegmenter()
        if segmenter == "artifact":
            seg = art
        else:
            from tracker_core.segmentation import load_segmenter

            seg = load_segmenter("classical") if segmenter == "classical" else load_segmenter()
        trk = ThreeSliceTracker(seg)
        t = 0.0
        rows: list[dict[str, Any]] = []
        for depth in np.arange(20.0, float(np.linalg.norm(target - entry)) - 5.0, 6.0):
            tip = entry + depth * d
            needle = Needle(tip, d, length_mm=150.0, gauge=14)
            trk.update_prior(NeedlePrior(fk_entry, fk_dir, float(depth)))
            for _ in range(8):
                acqs = trk.next_acquisitions()
                if not acqs:
                    break
                acq = acqs[0]
                res = sim.slice(acq.pose, needle)
                art.mask = res.artifact_mask
                t0 = time.perf_counter()
                ev = trk.on_frame(acq.group, res.image, res.T_patient_pixel, t)
                proc_ms[acq.purpose].append(1e3 * (time.perf_counter() - t0))
                t += 0.289
                if isinstance(ev, EstimateEvent):
                    e = ev.estimate
                    nrm = ev.plane.normal
                    oop = float(np.degrees(np.arcsin(np.clip(float(e.axis_patient @ nrm), -1, 1))
                                           - np.arcsin(np.clip(float(d @ nrm), -1, 1))))
                    rows.append({
                        "axis_out_of_plane_error_deg": abs(oop),
                        "depth_mm": float(depth), "path": ev.path,
                        "tip_error_mm": float(np.linalg.norm(e.tip_patient - tip)),
                        "axis_error_deg": float(np.degrees(np.arccos(min(1.0, abs(float(e.axis_patient @ d)))))),
                        "angle_to_b0_deg": e.angle_to_b0_deg, "confidence": e.confidence,
                    })
                    break
        trials.append({"trial": k, "estimates": rows,
                       "angle_to_b0_deg": float(np.degrees(np.arccos(abs(float(d[2])))))})
    tip = [r["tip_error_mm"] for tr in trials for r in tr["estimates"]]
    ang = [r["axis_error_deg"] for tr in trials for r in tr["estimates"]]
    last = [tr["estimates"][-1]["tip_error_mm"] for tr in trials if tr["estimates"]]
    summary = {
        "n_trials": n_trials, "segmenter": segmenter, "n_estimates": len(tip),
        "tip_error_mm_mean": float(np.mean(tip)) if tip else None,
        "tip_error_mm_median": float(np.median(tip)) if tip else None,
        "tip_error_mm_max": float(np.max(tip)) if tip else None,
        "final_tip_error_mm_mean": float(np.mean(last)) if last else None,
        "axis_error_deg_mean": float(np.mean(ang)) if ang else None,
        "processing_ms_median": {k: float(np.median(v)) for k, v in proc_ms.items() if v},
        "refined_only_fraction": float(np.mean([r["path"] == "refined_only" for tr in trials
                                                for r in tr["estimates"]])) if tip else None,
    }
    return {"trials": trials, "summary": summary}


def localisation_accuracy(seed: int = 999, n_per_cell: int = 6,
                          angles_deg: Sequence[float] = (10, 20, 30, 40, 50, 60, 70, 80, 90)) -> dict[str, Any]:
    """Single refined slices through held-out needles (every readout relation): the shipped table's
    corrected tip error (along and across the needle, mm) per angle to B0, and the uncorrected one."""
    from tracker_core.localization import TipOffsetTable

    from .tip_offset_calibration import collect_offset_samples

    samples = collect_offset_samples(angles_deg=[float(a) for a in angles_deg], n_per_cell=n_per_cell, seed=seed)
    table = TipOffsetTable.load()
    per: dict[float, list[float]] = {}
    raw: list[float] = []
    for smp in samples:
        off = table.lookup(smp.angle_deg, smp.readout)
        lat = smp.lateral_offset_mm - (off["lateral_offset_mm"] if smp.readout == "across" else 0.0)
        per.setdefault(smp.angle_deg, []).append(float(np.hypot(smp.tip_offset_mm - off["tip_offset_mm"], lat)))
        raw.append(float(np.hypot(smp.tip_offset_mm, smp.lateral_offset_mm)))
    allv = np.concatenate([np.asarray(v) for v in per.values()])
    return {
        "trials": [{"angle_to_b0_deg": th, "tip_error_mm": v} for th, v in per.items()],
        "summary": {
            "n_slices": int(allv.size),
            "tip_error_mm_mean": float(allv.mean()), "tip_error_mm_median": float(np.median(allv)),
            "uncorrected_tip_error_mm_mean": float(np.mean(raw)),
            "by_angle_deg": {str(th): {"mean": float(np.mean(v)), "median": float(np.median(v))}
                             for th, v in per.items()},
        },
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    """The bench interface (``console.bench``): ``args.quick``, ``args.seed``, ``args.extra`` (KEY=VALUE:
    ``trials``, ``segmenter``) → ``{"trials": [...], "summary": {...}}``."""
    opts: dict[str, str] = {}
    for kv in getattr(args, "extra", None) or []:
        if "=" not in kv:
            raise SystemExit(f"bench tracking-core: option {kv!r} is not KEY=VALUE")
        k, v = kv.split("=", 1)
        opts[k.strip()] = v.strip()
    n = int(opts.get("trials", "3" if getattr(args, "quick", False) else "16"))
    seg = opts.get("segmenter", "artifact")
    if seg not in ("artifact", "classical", "default"):
        raise SystemExit(f"bench tracking-core: segmenter must be artifact|classical|default, got {seg!r}")
    return run_trials(n, int(getattr(args, "seed", 0) or 0), seg)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="measure the tracker core on simulated insertions")
    p.add_argument("--trials", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--segmenter", choices=("artifact", "classical", "default"), default="artifact")
    p.add_argument("--localisation", action="store_true",
                   help="instead: single-slice localisation accuracy on held-out needles (seed 999 unless --seed)")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    rep = localisation_accuracy(seed=a.seed or 999) if a.localisation else run_trials(a.trials, a.seed, a.segmenter)
    text = json.dumps(rep, indent=2)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")
    print(json.dumps(rep["summary"], indent=2), file=sys.stdout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
