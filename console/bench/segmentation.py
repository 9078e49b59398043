"""``needle-console bench segmentation``: mask mAP of the shipped model and the classical baseline on the
held-out synthetic test split, both AP flavours, and inference time per 192×192 slice.

Summary keys (DESIGN.md): ``axial_map50``, ``axial_map50_95``, ``refined_map50``, ``refined_map50_95``
(pycocotools, native resolution), ``inference_ms_median``; plus ``yolo_*`` (our re-implementation of the
Ultralytics AP integration), ``classical_*`` (the baseline) and ``forward_ms_median`` (network only).

Extra options (KEY=VALUE): ``n=600`` test slices (``--quick``: 60), ``weights=PATH``,
``cache=DIR`` (default out/segmentation), ``workers=2``, ``timing_runs=200``, ``threads=2``, ``oracle=N``
(default: all test slices; 0: none): the label's own rule applied to the noisy image by an oracle that knows the
needle-free signal (:mod:`tracker_core.segmentation.label_oracle`), beside the model's best mask IoU per label
on the same slices: ``oracle_{kind}_iou50_fraction`` / ``_iou75_fraction`` / ``_iou_mean`` and
``unet_{kind}_iou50_fraction`` / ...: how much of the gap to a perfect score the data leave and how much is the
model's.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tracker_core.segmentation import ClassicalSegmenter, evaluate_segmenter, load_needle_segmenter
from tracker_core.segmentation.dataset import cached_set
from tracker_core.segmentation.evaluate import EvalReport, mask_iou
from tracker_core.segmentation.label_oracle import oracle_ious

REPO = Path(__file__).resolve().parents[2]


def _extra(args: argparse.Namespace) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in getattr(args, "extra", None) or []:
        if "=" not in item:
            raise SystemExit(f"bench segmentation: extra option {item!r} is not KEY=VALUE")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    ex = _extra(args)
    quick = bool(getattr(args, "quick", False))
    n = int(ex.get("n", 60 if quick else 600))
    threads = int(ex.get("threads", 2))
    seg = load_needle_segmenter(ex.get("weights"), num_threads=threads)
    ds = cached_set("test", n, ex.get("cache", str(REPO / "out" / "segmentation")),
                    workers=int(ex.get("workers", 2)), progress=False)
    images, kinds, masks = list(ds.images), ds.kinds, list(ds.masks)
    unet = evaluate_segmenter(seg, images, kinds, masks)
    classical = evaluate_segmenter(ClassicalSegmenter(), images, kinds, masks)
    # Steady-state timing of the whole .segment() call and of the network alone, one slice at a time,
    # interleaving 2 and 1 torch threads so both see the same machine load.
    runs = int(ex.get("timing_runs", 50 if quick else 200))
    seg_ms: dict[int, list[float]] = {threads: [], 1: []}
    fwd_ms: dict[int, list[float]] = {threads: [], 1: []}
    x = torch.zeros(1, 1, *ds.images.shape[1:]).contiguous(memory_format=torch.channels_last)
    for i in range(runs):
        img = images[i % len(images)]
        for nt in (threads, 1):
            torch.set_num_threads(nt)
            t0 = time.perf_counter()
            seg.segment(img, kinds[i % len(images)])
            seg_ms[nt].append(1e3 * (time.perf_counter() - t0))
            with torch.inference_mode():
                t0 = time.perf_counter()
                seg._net(x)
                fwd_ms[nt].append(1e3 * (time.perf_counter() - t0))
    torch.set_num_threads(threads)
    summary: dict[str, Any] = unet.summary()
    summary["inference_ms_median"] = round(float(np.median(seg_ms[threads])), 3)
    summary["inference_ms_p95"] = round(float(np.percentile(seg_ms[threads], 95)), 3)
    summary["inference_ms_median_1thread"] = round(float(np.median(seg_ms[1])), 3)
    summary["inference_ms_median_first_pass"] = unet.summary()["inference_ms_median"]
    summary["forward_ms_median"] = round(float(np.median(fwd_ms[threads])), 3)
    summary["forward_ms_median_1thread"] = round(float(np.median(fwd_ms[1])), 3)
    summary["load_average_1min"] = round(os.getloadavg()[0], 2)
    summary.update(classical.summary(prefix="classical_"))
    for prefix, rep in (("", unet), ("classical_", classical)):
        free = [smp for smp in rep.samples if not smp.gt_masks]
        summary[f"{prefix}needle_free_fp_rate"] = round(
            sum(1 for smp in free if smp.det_masks) / max(1, len(free)), 4)
    summary.update({"n_slices": len(ds), "n_axial": kinds.count("axial"), "n_refined": kinds.count("refined"),
                    "n_needle_free": int(sum(1 for m in masks if not m.any())), "torch_threads": threads,
                    "weights": str(seg.name), "image_shape": list(ds.images.shape[1:])})
    n_oracle = int(ex.get("oracle", n))
    if n_oracle > 0:
        summary.update(_oracle_summary(unet, [int(m["index"]) for m in ds.meta[:n_oracle]]))  # type: ignore[call-overload]
    trials: list[dict[str, Any]] = []
    for model_name, rep in (("unet", unet), ("classical", classical)):
        for flavour, res in (("coco", rep.coco), ("yolo", rep.yolo)):
            for kind, vals in res.items():
                trials.append({"model": model_name, "ap": flavour, "kind": kind, **vals})
    return {"trials": trials, "summary": summary}


def _iou_stats(prefix: str, kind: str, ious: list[float]) -> dict[str, float]:
    a = np.asarray(ious, dtype=np.float64)
    if not a.size:
        return {}
    return {f"{prefix}_{kind}_iou50_fraction": round(float(np.mean(a >= 0.5)), 4),
            f"{prefix}_{kind}_iou75_fraction": round(float(np.mean(a >= 0.75)), 4),
            f"{prefix}_{kind}_iou_mean": round(float(a.mean()), 4)}


def _oracle_summary(unet: EvalReport, indices: list[int]) -> dict[str, Any]:
    """The oracle's IoU per labelled test slice, and the model's best detection IoU on the same slices."""
    rows = oracle_ious("test", indices)
    sample_of = {index: smp for index, smp in zip(indices, unet.samples, strict=False)}
    out: dict[str, Any] = {"oracle_n_labels": len(rows)}
    for kind in ("axial", "refined"):
        mine = [r for r in rows if r.kind == kind]
        model = [float(mask_iou(sample_of[r.index].gt_masks, sample_of[r.index].det_masks).max(initial=0.0))
                 for r in mine]
        out.update(_iou_stats("oracle", kind, [r.iou for r in mine]))
        out.update(_iou_stats("unet", kind, model))
    return out
