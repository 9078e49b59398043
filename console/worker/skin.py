"""Where a straight needle path enters tissue, from the pre-op volume.

The robot's forward kinematics knows the guide tip and the needle direction, not where the skin is; the tracker's
prior wants the skin entry (the needle is invisible in air). The pre-op volume shows the skin: walk along the
path and take the first point whose intensity exceeds a tissue threshold for a few consecutive samples.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import FloatArray
from tracker_core.volume import Volume


def tissue_threshold(volume: Volume, fraction: float = 0.3) -> float:
    """Intensity above which a voxel counts as tissue: ``fraction`` of the 95th percentile of the volume."""
    a = np.asarray(volume.array, dtype=np.float32)
    return float(fraction * np.percentile(a[:: max(1, a.shape[0] // 32)], 95.0))


def skin_entry(volume: Volume, start_patient: ArrayLike, direction_patient: ArrayLike, *, max_mm: float = 200.0,
               step_mm: float = 0.5, run: int = 4, threshold: float | None = None) -> FloatArray | None:
    """First point (patient mm) along ``start + s·direction`` (s ≥ 0) that is inside tissue for ``run``
    consecutive samples; None if the path never enters tissue within ``max_mm``."""
    p0 = np.asarray(start_patient, dtype=np.float64).reshape(3)
    d = np.asarray(direction_patient, dtype=np.float64).reshape(3)
    d = d / float(np.linalg.norm(d))
    thr = tissue_threshold(volume) if threshold is None else float(threshold)
    s = np.arange(0.0, max_mm, step_mm)
    vals = volume.sample(p0[None, :] + s[:, None] * d[None, :], order=1, fill_value=0.0)
    inside = np.asarray(vals) > thr
    if inside.size < run:
        return None
    windows = np.lib.stride_tricks.sliding_window_view(inside, run).all(axis=1)
    idx = np.flatnonzero(windows)
    if idx.size == 0:
        return None
    out: FloatArray = p0 + float(s[int(idx[0])]) * d
    return out
