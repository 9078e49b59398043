"""Needle localisation in a refined slice: mask → patient-mm entry, tip and axis (artifact offset corrected).

Public face (DESIGN.md)::

    est = locate_needle(mask, T_patient_pixel, prior=NeedlePrior(entry, direction, depth_mm))
    est.tip_patient, est.entry_patient, est.axis_patient, est.confidence
"""

from .locate import B0_PATIENT_HFS, CONFIDENCE_WEIGHTS, FIT_WIDTH_TILT, combine_confidence, locate_needle
from .mask_line import MaskLine, check_mask, fit_mask_line, mask_points_patient
from .needle_types import LocalizationError, NeedleEstimate, NeedlePrior
from .tip_offset import (
    DEFAULT_TABLE_PATH,
    READOUTS,
    Readout,
    TipOffsetError,
    TipOffsetTable,
    angle_to_b0_deg,
    default_tip_offset_table,
    readout_relation,
)

__all__ = [
    "B0_PATIENT_HFS",
    "CONFIDENCE_WEIGHTS",
    "DEFAULT_TABLE_PATH",
    "FIT_WIDTH_TILT",
    "READOUTS",
    "LocalizationError",
    "MaskLine",
    "NeedleEstimate",
    "NeedlePrior",
    "Readout",
    "TipOffsetError",
    "TipOffsetTable",
    "angle_to_b0_deg",
    "check_mask",
    "combine_confidence",
    "default_tip_offset_table",
    "fit_mask_line",
    "locate_needle",
    "mask_points_patient",
    "readout_relation",
]
