"""Needle artefact segmentation: the learned U-Net, a classical baseline, the ROI filter, evaluation, training.

Public entry point (DESIGN.md)::

    seg = load_segmenter()            # shipped weights; load_segmenter("classical") for the baseline
    dets = seg.segment(image, "axial")  # any numeric dtype / scale; best first
    dets[0].mask, dets[0].score

The dataset generator (:mod:`tracker_core.segmentation.dataset`) needs :mod:`tracker_core.mrsim` and is
imported on demand, not here.
"""

from .centre_refiner import DEFAULT_CENTRE_REFINER, CentreRefiner, load_centre_refiner, save_centre_refiner
from .classical import ClassicalParams, ClassicalSegmenter
from .detections import Detection, expected_iou, instances_from_probability
from .errors import SegmenterError, check_kind
from .evaluate import (
    CATEGORY_ID,
    EvalReport,
    EvalSample,
    coco_detections,
    coco_ground_truth,
    coco_map,
    evaluate_segmenter,
    yolo_map,
)
from .model import KIND_CHANNEL, KINDS, NeedleUNet, UNetConfig, count_parameters
from .normalize import ImageError, normalize_image
from .roi import RegionOfInterest, RoiError
from .segmenter import (
    DEFAULT_WEIGHTS,
    NeedleSegmenter,
    Segmenter,
    load_needle_segmenter,
    load_segmenter,
    load_weights,
    save_weights,
)
from .tip_refiner import DEFAULT_TIP_REFINER, TipRefiner, load_tip_refiner, save_tip_refiner

__all__ = [
    "CATEGORY_ID",
    "DEFAULT_CENTRE_REFINER",
    "DEFAULT_TIP_REFINER",
    "DEFAULT_WEIGHTS",
    "KINDS",
    "KIND_CHANNEL",
    "CentreRefiner",
    "ClassicalParams",
    "ClassicalSegmenter",
    "Detection",
    "EvalReport",
    "EvalSample",
    "ImageError",
    "NeedleSegmenter",
    "NeedleUNet",
    "RegionOfInterest",
    "RoiError",
    "Segmenter",
    "SegmenterError",
    "TipRefiner",
    "UNetConfig",
    "check_kind",
    "coco_detections",
    "coco_ground_truth",
    "coco_map",
    "count_parameters",
    "evaluate_segmenter",
    "expected_iou",
    "instances_from_probability",
    "load_centre_refiner",
    "load_needle_segmenter",
    "load_segmenter",
    "load_tip_refiner",
    "load_weights",
    "normalize_image",
    "save_centre_refiner",
    "save_tip_refiner",
    "save_weights",
    "yolo_map",
]
