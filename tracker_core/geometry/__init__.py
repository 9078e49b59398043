"""Frames, rigid transforms, slice planes and PCA. See docs/conventions.md for every convention."""

from .pca import PCAResult, pca
from .quaternion import quat_wxyz_from_rotation, rotation_from_quat_wxyz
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
    "quat_wxyz_from_rotation",
    "ras_to_lps",
    "rotation_about_axis",
    "rotation_from_quat_wxyz",
    "transform_points",
    "transform_vectors",
]
