"""Principal component analysis of a point set, as the tracker uses it on needle masks."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .transforms import FloatArray


@dataclass(frozen=True)
class PCAResult:
    centroid: FloatArray
    """Mean of the points (same frame and units as the input)."""
    axis: FloatArray
    """Unit principal axis (direction of largest variance). Its sign is arbitrary unless ``orient`` was
    given: then ``axis · orient >= 0``."""
    eigenvalues: FloatArray
    """Variances along the principal directions, descending."""
    components: FloatArray
    """Rows are the principal directions, matching ``eigenvalues``."""

    @property
    def explained_variance_ratio(self) -> float:
        """Fraction of the total variance along ``axis`` (1.0 for points on a line)."""
        total = float(self.eigenvalues.sum())
        return float(self.eigenvalues[0] / total) if total > 0 else 0.0


def pca(points: ArrayLike, weights: ArrayLike | None = None, orient: ArrayLike | None = None) -> PCAResult:
    """PCA of ``(N, D)`` points (D = 2 or 3), optionally weighted; needs at least two distinct points."""
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[0] < 2:
        raise ValueError(f"PCA needs an (N, D) array with N >= 2, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError("PCA input contains NaN or infinite values")
    if weights is None:
        w = np.ones(P.shape[0])
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape[0] != P.shape[0] or np.any(w < 0) or w.sum() <= 0:
            raise ValueError("weights must be non-negative, one per point, with a positive sum")
    w = w / w.sum()
    c = (w[:, None] * P).sum(axis=0)
    X = P - c
    cov = (w[:, None] * X).T @ X
    evals, evecs = np.linalg.eigh(cov)
    order = np.argsort(evals)[::-1]
    evals = np.clip(evals[order], 0.0, None)
    comps = evecs[:, order].T
    if evals[0] <= 0:
        raise ValueError("PCA input points are all identical; no axis")
    axis = comps[0].copy()
    if orient is not None:
        o = np.asarray(orient, dtype=np.float64).reshape(-1)
        if float(axis @ o) < 0:
            axis = -axis
            comps[0] = axis
    return PCAResult(centroid=c, axis=axis, eigenvalues=evals, components=comps)
