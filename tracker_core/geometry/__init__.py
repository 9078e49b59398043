"""Frames, rigid transforms, slice planes and PCA. See docs/conventions.md for every convention."""

from .pca import PCAResult, pca
from .slice_pose import GeometryError, SlicePose, largest_component_index
from .transforms import (
    T_RAS_LPS,
    FloatArray,
    Frame,
    T_device_patient,
    TransformError,
    check_affine,
    check_transform,
    compose,
    invert_affine,
    invert_transform,
    lps_to_ras,
    make_transform,
    orientation_code,
    ras_to_lps,
    rotation_about_axis,
    transform_points,
    transform_vectors,
)

__all__ = [
    "T_RAS_LPS",
    "FloatArray",
    "Frame",
    "GeometryError",
    "PCAResult",
    "SlicePose",
    "T_device_patient",
    "TransformError",
    "check_affine",
    "check_transform",
    "compose",
    "invert_affine",
    "invert_transform",
    "largest_component_index",
    "lps_to_ras",
    "make_transform",
    "orientation_code",
    "pca",
    "ras_to_lps",
    "rotation_about_axis",
    "transform_points",
    "transform_vectors",
]
