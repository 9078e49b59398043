"""Synthetic needles for the tracker tests: rasterised bars in a slice and a simple slab renderer.

These are test fixtures (ground truth by construction), not a simulator: the physics-based slices come
from :mod:`tracker_core.mrsim` where the tests use it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tracker_core.geometry import SlicePose
from tracker_core.segmentation import Detection

SHAPE = (192, 192)
SPACING = (1.5, 1.5)


def unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    out: NDArray[np.float64] = np.asarray(v, dtype=float) / np.linalg.norm(v)
    return out


def random_direction(rng: np.random.Generator) -> NDArray[np.float64]:
    return unit(rng.normal(size=3))


def pixel_centres(pose: SlicePose, shape: tuple[int, int] = SHAPE, spacing: tuple[float, float] = SPACING,
                  supersample: int = 1) -> NDArray[np.float64]:
    """Patient points of pixel (sub-)centres, shape (rows, cols, s*s, 3)."""
    T = pose.T_patient_pixel(shape, spacing)
    off = (np.arange(supersample) + 0.5) / supersample - 0.5
    du, dv = np.meshgrid(off, off)
    vv, uu = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    U = uu[:, :, None] + du.ravel()[None, None, :]
    V = vv[:, :, None] + dv.ravel()[None, None, :]
    P = U[..., None] * T[:3, 0] + V[..., None] * T[:3, 1] + T[:3, 3]
    out: NDArray[np.float64] = P
    return out


def bar_mask(pose: SlicePose, start: NDArray[np.float64], end: NDArray[np.float64], radius_mm: float,
             rng: np.random.Generator | None = None, ragged_mm: float = 0.0,
             shape: tuple[int, int] = SHAPE, spacing: tuple[float, float] = SPACING) -> NDArray[np.bool_]:
    """Pixels ≥ 50 % covered by a flat-ended bar (in 3D, cut by the plane) from ``start`` to ``end``.

    ``ragged_mm`` > 0 jitters each end per across-the-bar strip of 1 mm by a uniform ±ragged_mm (mean 0).
    """
    P = pixel_centres(pose, shape, spacing, supersample=4)
    a = unit(end - start)
    L = float(np.linalg.norm(end - start))
    X = P - start
    t = X @ a
    perp = X - t[..., None] * a
    d = np.linalg.norm(perp, axis=-1)
    lo = np.zeros_like(t)
    hi = np.full_like(t, L)
    if ragged_mm > 0 and rng is not None:
        w = unit(np.cross(pose.normal, a)) if np.linalg.norm(np.cross(pose.normal, a)) > 1e-6 else pose.phase
        strip = np.floor(perp @ w).astype(int) + 1000
        jit_hi = rng.uniform(-ragged_mm, ragged_mm, size=2001)
        jit_lo = rng.uniform(-ragged_mm, ragged_mm, size=2001)
        hi = hi + jit_hi[strip]
        lo = lo + jit_lo[strip]
    inside = (t >= lo) & (t <= hi) & (d <= radius_mm)
    out: NDArray[np.bool_] = inside.mean(axis=-1) >= 0.5
    return out


def in_plane_pose(entry: NDArray[np.float64], tip: NDArray[np.float64], rng: np.random.Generator) -> SlicePose:
    """A slice containing the segment, at a random roll about it, normalised for Access-i."""
    a = unit(tip - entry)
    w = unit(np.cross(a, random_direction(rng)))
    n = unit(np.cross(a, w))
    centre = 0.5 * (entry + tip) + rng.uniform(-20, 20) * a + rng.uniform(-20, 20) * w
    return SlicePose.from_normal(centre, n, read_hint=a if rng.uniform() < 0.5 else w).normalized_for_access_i()


def render_slice(pose: SlicePose, entry: NDArray[np.float64], tip: NDArray[np.float64], radius_mm: float = 2.5,
                 thickness_mm: float = 5.0, rng: np.random.Generator | None = None, noise: float = 0.03,
                 blobs: tuple[tuple[NDArray[np.float64], float], ...] = (),
                 shape: tuple[int, int] = SHAPE, spacing: tuple[float, float] = SPACING
                 ) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
    """A slab image (bright tissue, dark void where the slab meets the flat-ended needle bar or a blob).

    Returns ``(image, T_patient_pixel)``. The void is averaged over 2×2 in-plane sub-pixels and 5 depths
    through the slab, so a needle leaving the slab fades out as it would.
    """
    P = pixel_centres(pose, shape, spacing, supersample=2)
    ws = np.linspace(-0.5 * thickness_mm, 0.5 * thickness_mm, 5)
    Q = P[..., None, :] + ws[None, None, None, :, None] * pose.normal
    a = unit(tip - entry)
    L = float(np.linalg.norm(tip - entry))
    X = Q - entry
    t = X @ a
    d = np.linalg.norm(X - t[..., None] * a, axis=-1)
    void = (t >= 0) & (t <= L) & (d <= radius_mm)
    for centre, r in blobs:
        void |= np.linalg.norm(Q - centre, axis=-1) <= r
    cover = void.reshape(shape[0], shape[1], -1).mean(axis=-1)
    img = 1.0 - 0.9 * cover
    if rng is not None and noise > 0:
        img = img + rng.normal(0.0, noise, size=img.shape)
    return img.astype(np.float32), pose.T_patient_pixel(shape, spacing)


class ThresholdSegmenter:
    """A plain classical segmenter for the synthetic slab images: dark pixels, 8-connected components.

    Detections are :class:`tracker_core.segmentation.Detection`, largest first (the tracker's ROI gate
    must cope with a distractor ranked first).
    """

    def __init__(self, threshold: float = 0.55, min_area_px: int = 3) -> None:
        self.threshold = threshold
        self.min_area_px = min_area_px
        self.calls: list[str] = []

    def segment(self, image: NDArray[np.generic], kind: str) -> list[Detection]:
        from scipy import ndimage

        self.calls.append(kind)
        lab, n = ndimage.label(np.asarray(image) < self.threshold, structure=np.ones((3, 3), dtype=bool))
        out = []
        for k in range(1, n + 1):
            m = lab == k
            if int(m.sum()) >= self.min_area_px:
                out.append(Detection(mask=m, score=0.9, kind=kind))
        out.sort(key=lambda d: -d.area_px)
        return out
