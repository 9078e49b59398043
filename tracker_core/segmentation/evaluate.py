"""Mask mAP50 and mAP50-95, two ways, on the same detections.

* :func:`coco_map` — **COCO** mask AP with ``pycocotools`` (``COCOeval(iouType="segm")``) at the images'
  native resolution, RLE masks, area range "all", maxDets 100. Per IoU threshold: detections matched greedily
  in score order to the best unmatched GT; precision made monotone and **sampled at 101 recall points, 0
  beyond the largest recall reached; AP = the mean of the 101 samples**.
* :func:`yolo_map` — our re-implementation of the **Ultralytics (YOLOv8 ``yolo val``) AP integration**
  (``ultralytics/utils/metrics.py``: ``match_predictions``, ``ap_per_class``, ``compute_ap``): matches are
  all (GT, detection) pairs with IoU ≥ t, taken in descending IoU order, one per detection and then one per
  GT (their ``np.unique`` trick); the PR curve is padded with (r=0, p=1) and (r=1, p=0), made monotone and
  **integrated with the trapezoid rule over 101 interpolated recall points**, so above the largest recall it
  ramps linearly to 0 instead of dropping to 0: YOLO AP ≥ COCO AP when recall saturates below 1. IoUs here are
  at native resolution (``yolo val`` computes mask IoU at 1/4 resolution by default — a difference in the
  masks, not in the integration, that we do not reproduce).

mAP50 is the AP at IoU 0.5; mAP50-95 the mean over IoU 0.50:0.05:0.95. Classes are the slice kinds
(``"axial"`` = category 1, ``"refined"`` = category 2); each is reported separately.
"""

from __future__ import annotations

import contextlib
import io
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from .model import KINDS

CATEGORY_ID: dict[str, int] = {k: i + 1 for i, k in enumerate(KINDS)}
IOU_THRESHOLDS: NDArray[np.float64] = np.linspace(0.5, 0.95, 10)


@dataclass
class EvalSample:
    """One image: its kind, ground-truth instance masks and scored detections (all bool, image shape)."""

    kind: str
    shape: tuple[int, int]
    gt_masks: list[NDArray[np.bool_]] = field(default_factory=list)
    det_masks: list[NDArray[np.bool_]] = field(default_factory=list)
    det_scores: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.kind not in CATEGORY_ID:
            raise ValueError(f"EvalSample.kind must be one of {list(CATEGORY_ID)}, got {self.kind!r}")
        if len(self.det_masks) != len(self.det_scores):
            raise ValueError(f"{len(self.det_masks)} detection masks but {len(self.det_scores)} scores")
        for name, masks in (("gt_masks", self.gt_masks), ("det_masks", self.det_masks)):
            for m in masks:
                if m.shape != tuple(self.shape):
                    raise ValueError(f"{name}: mask shape {m.shape} != image shape {self.shape}")


# ------------------------------------------------------------------------------------------------ COCO export
def _rle(mask: NDArray[np.bool_]) -> dict[str, object]:
    r = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    r["counts"] = r["counts"].decode("ascii")
    return dict(r)


def coco_ground_truth(samples: Sequence[EvalSample], file_names: Sequence[str] | None = None) -> dict[str, object]:
    """A COCO instance-segmentation dataset dict (RLE masks) for ``samples``; image ids are 1-based indices."""
    images: list[dict[str, object]] = []
    anns: list[dict[str, object]] = []
    for i, s in enumerate(samples, start=1):
        images.append({"id": i, "width": int(s.shape[1]), "height": int(s.shape[0]),
                       "file_name": file_names[i - 1] if file_names else f"{i:06d}.npz", "kind": s.kind})
        for m in s.gt_masks:
            rle = _rle(m)
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": CATEGORY_ID[s.kind],
                         "segmentation": rle, "area": float(mask_utils.area(rle)),
                         "bbox": [float(b) for b in mask_utils.toBbox(rle)], "iscrowd": 0})
    cats = [{"id": cid, "name": k, "supercategory": "needle"} for k, cid in CATEGORY_ID.items()]
    return {"info": {"description": "needle-console synthetic needle artefacts"}, "images": images,
            "annotations": anns, "categories": cats}


def coco_detections(samples: Sequence[EvalSample]) -> list[dict[str, object]]:
    """COCO results list (RLE masks, scores) for ``samples``."""
    out: list[dict[str, object]] = []
    for i, s in enumerate(samples, start=1):
        for m, sc in zip(s.det_masks, s.det_scores, strict=True):
            rle = _rle(m)
            out.append({"image_id": i, "category_id": CATEGORY_ID[s.kind], "segmentation": rle,
                        "score": float(sc), "bbox": [float(b) for b in mask_utils.toBbox(rle)]})
    return out


# --------------------------------------------------------------------------------------------------- COCO AP
def coco_map(samples: Sequence[EvalSample]) -> dict[str, dict[str, float]]:
    """pycocotools mask AP per kind: ``{kind: {"map50": .., "map50_95": .., "n_gt": .., "n_det": ..}}``.

    A kind with no ground truth in ``samples`` is left out.
    """
    gt = coco_ground_truth(samples)
    dets = coco_detections(samples)
    quiet = io.StringIO()
    with contextlib.redirect_stdout(quiet):
        coco_gt = COCO()
        coco_gt.dataset = gt
        coco_gt.createIndex()
        coco_dt = coco_gt.loadRes(dets) if dets else None
    out: dict[str, dict[str, float]] = {}
    anns = gt["annotations"]
    assert isinstance(anns, list)
    for kind, cid in CATEGORY_ID.items():
        n_gt = sum(1 for a in anns if a["category_id"] == cid)
        if n_gt == 0:
            continue
        n_det = sum(1 for d in dets if d["category_id"] == cid)
        if coco_dt is None or n_det == 0:
            out[kind] = {"map50": 0.0, "map50_95": 0.0, "n_gt": float(n_gt), "n_det": 0.0}
            continue
        with contextlib.redirect_stdout(quiet):
            ev = COCOeval(coco_gt, coco_dt, iouType="segm")
            ev.params.catIds = [cid]
            ev.evaluate()
            ev.accumulate()
            ev.summarize()
        out[kind] = {"map50": float(ev.stats[1]), "map50_95": float(ev.stats[0]), "n_gt": float(n_gt),
                     "n_det": float(n_det)}
    return out


# --------------------------------------------------------------------------------------------------- YOLO AP
def mask_iou(gt: Sequence[NDArray[np.bool_]], det: Sequence[NDArray[np.bool_]]) -> NDArray[np.float64]:
    """IoU matrix ``(len(gt), len(det))`` of bool masks."""
    if not gt or not det:
        return np.zeros((len(gt), len(det)))
    G = np.stack([g.ravel() for g in gt]).astype(np.float32)
    D = np.stack([d.ravel() for d in det]).astype(np.float32)
    inter = G @ D.T
    union = G.sum(1)[:, None] + D.sum(1)[None, :] - inter
    return np.asarray(np.where(union > 0, inter / np.maximum(union, 1e-9), 0.0), dtype=np.float64)


def yolo_match(iou: NDArray[np.float64], thresholds: NDArray[np.float64] = IOU_THRESHOLDS) -> NDArray[np.bool_]:
    """Ultralytics ``match_predictions`` for one image and class: ``correct[D, T]``.

    ``iou`` is ``(n_gt, n_det)``; detections are expected in descending-confidence order.
    """
    n_det = iou.shape[1]
    correct = np.zeros((n_det, len(thresholds)), dtype=bool)
    for i, t in enumerate(thresholds):
        matches = np.array(np.nonzero(iou >= t)).T  # (gt, det)
        if matches.shape[0]:
            if matches.shape[0] > 1:
                matches = matches[iou[matches[:, 0], matches[:, 1]].argsort()[::-1]]
                matches = matches[np.unique(matches[:, 1], return_index=True)[1]]
                matches = matches[np.unique(matches[:, 0], return_index=True)[1]]
            correct[matches[:, 1].astype(int), i] = True
    return correct


def yolo_compute_ap(recall: NDArray[np.float64], precision: NDArray[np.float64]) -> float:
    """Ultralytics ``compute_ap`` ("interp" method): 101-point interpolated trapezoid integral."""
    mrec = np.concatenate(([0.0], recall, [1.0]))
    mpre = np.concatenate(([1.0], precision, [0.0]))
    mpre = np.flip(np.maximum.accumulate(np.flip(mpre)))
    x = np.linspace(0, 1, 101)
    return float(np.trapezoid(np.interp(x, mrec, mpre), x))


def yolo_ap_from_matches(correct: NDArray[np.bool_], conf: NDArray[np.float64], n_gt: int) -> NDArray[np.float64]:
    """Ultralytics ``ap_per_class`` for one class: AP per IoU threshold from pooled TP flags."""
    n_t = correct.shape[1] if correct.ndim == 2 else len(IOU_THRESHOLDS)
    ap = np.zeros(n_t)
    if n_gt == 0 or correct.shape[0] == 0:
        return ap
    order = np.argsort(-conf, kind="stable")
    tp = correct[order].astype(np.float64)
    tpc = tp.cumsum(0)
    fpc = (1.0 - tp).cumsum(0)
    recall = tpc / (n_gt + 1e-16)
    precision = tpc / (tpc + fpc)
    for j in range(n_t):
        ap[j] = yolo_compute_ap(recall[:, j], precision[:, j])
    return ap


def yolo_map(samples: Sequence[EvalSample]) -> dict[str, dict[str, float]]:
    """YOLO-style mask AP per kind (see module doc); same keys as :func:`coco_map`."""
    out: dict[str, dict[str, float]] = {}
    for kind in CATEGORY_ID:
        sel = [s for s in samples if s.kind == kind]
        n_gt = sum(len(s.gt_masks) for s in sel)
        if n_gt == 0:
            continue
        corrects, confs = [], []
        for s in sel:
            order = np.argsort(-np.asarray(s.det_scores, dtype=float), kind="stable")
            dm = [s.det_masks[i] for i in order]
            corrects.append(yolo_match(mask_iou(s.gt_masks, dm)) if dm else np.zeros((0, len(IOU_THRESHOLDS)), bool))
            confs.append(np.asarray(s.det_scores, dtype=float)[order])
        ap = yolo_ap_from_matches(np.concatenate(corrects), np.concatenate(confs), n_gt)
        out[kind] = {"map50": float(ap[0]), "map50_95": float(ap.mean()), "n_gt": float(n_gt),
                     "n_det": float(sum(len(c) for c in confs))}
    return out


# ------------------------------------------------------------------------------------------- run a segmenter
class _SegmenterLike(Protocol):
    def segment(self, image: object, kind: str, roi: Any = None, threshold: float | None = None) -> list[Any]: ...


@dataclass
class EvalReport:
    """Both AP flavours per kind, and the per-slice inference times."""

    coco: dict[str, dict[str, float]]
    yolo: dict[str, dict[str, float]]
    inference_ms: list[float]
    samples: list[EvalSample]

    def summary(self, prefix: str = "") -> dict[str, float]:
        """Flat numbers: ``{prefix}axial_map50`` … (COCO), ``{prefix}yolo_axial_map50`` … (YOLO), timing."""
        out: dict[str, float] = {}
        for kind in CATEGORY_ID:
            for key in ("map50", "map50_95"):
                if kind in self.coco:
                    out[f"{prefix}{kind}_{key}"] = round(self.coco[kind][key], 4)
                if kind in self.yolo:
                    out[f"{prefix}yolo_{kind}_{key}"] = round(self.yolo[kind][key], 4)
        if self.inference_ms:
            out[f"{prefix}inference_ms_median"] = round(float(np.median(self.inference_ms)), 3)
            out[f"{prefix}inference_ms_p95"] = round(float(np.percentile(self.inference_ms, 95)), 3)
        return out


def evaluate_segmenter(segmenter: _SegmenterLike, images: Sequence[NDArray[Any]], kinds: Sequence[str],
                       gt_masks: Sequence[NDArray[np.bool_]], threshold: float | None = None) -> EvalReport:
    """Segment every slice (timed, one at a time, as the tracker does) and score both AP flavours.

    ``gt_masks[i]`` is slice i's needle artefact (one instance; all False = no needle in that slice).
    """
    if not len(images) == len(kinds) == len(gt_masks):
        raise ValueError(f"{len(images)} images, {len(kinds)} kinds, {len(gt_masks)} masks: lengths differ")
    samples: list[EvalSample] = []
    times: list[float] = []
    for img, kind, gt in zip(images, kinds, gt_masks, strict=True):
        t0 = time.perf_counter()
        dets = segmenter.segment(img, kind, threshold=threshold)
        times.append(1e3 * (time.perf_counter() - t0))
        samples.append(EvalSample(kind=kind, shape=tuple(gt.shape),  # type: ignore[arg-type]
                                  gt_masks=[gt] if gt.any() else [], det_masks=[d.mask for d in dets],
                                  det_scores=[float(d.score) for d in dets]))
    return EvalReport(coco=coco_map(samples), yolo=yolo_map(samples), inference_ms=times, samples=samples)
