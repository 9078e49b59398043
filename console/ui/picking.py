"""Slice planes in the 3D scene: where a textured slice goes, and which pixel / patient point a click ray
hits. The scene frame is the patient frame (LPS, mm); see docs/ui.md. No viser here.

viser draws an image node as a ``render_width × render_height`` plane centred on the node origin, local +X
along increasing column and local +Y along increasing row. So a slice with ``T_patient_pixel`` goes at the
centre of its pixel grid with rotation ``[col_dir | row_dir | col_dir × row_dir]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracker_core.geometry import FloatArray, quat_wxyz_from_rotation


@dataclass(frozen=True)
class PlanePlacement:
    wxyz: tuple[float, float, float, float]
    position: tuple[float, float, float]
    """Patient LPS mm of the centre of the pixel grid."""
    render_width: float
    """mm along the columns (``W · column spacing``)."""
    render_height: float
    """mm along the rows (``H · row spacing``)."""


def plane_placement(T_patient_pixel: np.ndarray, shape: tuple[int, int]) -> PlanePlacement:
    """Pose and size of the textured plane for an image of ``shape = (rows, columns)``."""
    T = np.asarray(T_patient_pixel, dtype=np.float64)
    h, w = int(shape[0]), int(shape[1])
    col, row = T[:3, 0], T[:3, 1]
    dc, dr = float(np.linalg.norm(col)), float(np.linalg.norm(row))
    cu, ru = col / dc, row / dr
    R = np.column_stack([cu, ru, np.cross(cu, ru)])
    centre = T[:3, 3] + 0.5 * (w - 1) * col + 0.5 * (h - 1) * row
    q = quat_wxyz_from_rotation(R)
    return PlanePlacement((float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                          (float(centre[0]), float(centre[1]), float(centre[2])), w * dc, h * dr)


def ray_hits_plane(ray_origin: np.ndarray, ray_direction: np.ndarray, T_patient_pixel: np.ndarray,
                   shape: tuple[int, int]) -> tuple[FloatArray, float, float] | None:
    """Where a ray (patient mm) meets the slice: ``(p_patient, u, v)`` with continuous pixel indices,
    or None when the ray is parallel to the plane, points away from it, or misses the image."""
    o = np.asarray(ray_origin, dtype=np.float64).reshape(3)
    d = np.asarray(ray_direction, dtype=np.float64).reshape(3)
    T = np.asarray(T_patient_pixel, dtype=np.float64)
    col, row = T[:3, 0], T[:3, 1]
    n = np.cross(col, row)
    denom = float(d @ n)
    if abs(denom) < 1e-12:
        return None
    s = float((T[:3, 3] - o) @ n) / denom
    if s < 0:
        return None
    p = o + s * d
    A = np.column_stack([col, row])
    uv, *_ = np.linalg.lstsq(A, p - T[:3, 3], rcond=None)
    u, v = float(uv[0]), float(uv[1])
    h, w = shape
    if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
        return None
    return p, u, v
