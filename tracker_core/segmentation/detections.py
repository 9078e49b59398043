"""Detections: instance masks with a confidence, cut out of a probability map by connected components."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

Kind = str  # "axial" | "refined"

#: 8-connectivity in 2D.
_EIGHT = np.ones((3, 3), dtype=bool)


@dataclass(frozen=True, eq=False)
class Detection:
    """One needle artefact found in a slice.

    ``mask`` is a bool array with the image's shape (rows, columns); pixel ``(u, v)`` is ``mask[v, u]``.
    """

    mask: NDArray[np.bool_]
    """Instance mask, the image's shape."""
    score: float
    """Confidence in 0..1: the learned segmenter's is the mask's expected IoU under its own probability map
    (:func:`expected_iou`); :func:`instances_from_probability` without a ring gives the mean probability."""
    kind: Kind
    """``"axial"`` (cross-section) or ``"refined"`` (the needle as a line)."""
    area_px: int = field(default=0)
    """Number of mask pixels."""

    def __post_init__(self) -> None:
        if self.mask.dtype != np.bool_ or self.mask.ndim != 2:
            raise ValueError(f"Detection.mask must be a 2D bool array, got {self.mask.dtype} {self.mask.shape}")
        if not 0.0 <= self.score <= 1.0:
            raise ValueError(f"Detection.score must be in 0..1, got {self.score}")
        object.__setattr__(self, "area_px", int(np.count_nonzero(self.mask)))

    @property
    def centroid_pixel(self) -> tuple[float, float]:
        """Mask centroid ``(u, v)`` in pixels (column, row)."""
        v, u = np.nonzero(self.mask)
        return float(u.mean()), float(v.mean())

    @property
    def bbox_pixel(self) -> tuple[int, int, int, int]:
        """``(u_min, v_min, u_max, v_max)``, inclusive pixel indices."""
        v, u = np.nonzero(self.mask)
        return int(u.min()), int(v.min()), int(u.max()), int(v.max())

    def __repr__(self) -> str:
        return f"Detection(kind={self.kind!r}, score={self.score:.3f}, area_px={self.area_px})"


def expected_iou(prob: NDArray[np.floating], mask: NDArray[np.bool_], ring_px: int) -> float:
    """The expected IoU of ``mask`` with the true one if each pixel is needle with probability ``prob``.

    ``E|M ∩ G| / (|M| + E|G| − E|M ∩ G|)`` (the ratio of the expectations), with ``E|M ∩ G|`` the probability summed
    over the mask and ``E|G|`` summed over the mask grown by ``ring_px`` pixels (8-connected): the probability just
    outside the threshold is needle the mask may have missed. A mask whose map is crisp (p ≈ 1 inside, ≈ 0 around)
    scores near 1; one cut out of a blurred or lobed map, where the boundary is uncertain, scores lower, whatever its
    mean probability. Computed inside the mask's bounding box grown by the ring.
    """
    if prob.shape != mask.shape:
        raise ValueError(f"expected_iou: probability map {prob.shape} and mask {mask.shape} differ in shape")
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return 0.0
    r = max(int(ring_px), 0)
    r0, r1 = max(int(rows[0]) - r, 0), min(int(rows[-1]) + r + 1, mask.shape[0])
    c0, c1 = max(int(cols[0]) - r, 0), min(int(cols[-1]) + r + 1, mask.shape[1])
    m, p = mask[r0:r1, c0:c1], np.asarray(prob[r0:r1, c0:c1], dtype=np.float64)
    # r 8-connected dilation steps grow a mask by the (2r+1)-square: one separable maximum filter (zeros outside).
    grown = ndimage.maximum_filter(m, size=2 * r + 1, mode="constant", cval=False) if r > 0 else m
    inter = float(p[m].sum())
    union = float(np.count_nonzero(m)) + float(p[grown].sum()) - inter
    return float(np.clip(inter / union, 0.0, 1.0)) if union > 0 else 0.0


def instances_from_probability(prob: NDArray[np.floating], kind: Kind, threshold: float = 0.5,
                               min_area_px: int = 3, group_px: int = 2,
                               max_instances: int = 20, score_ring_px: int = 0) -> list[Detection]:
    """Connected components of ``prob > threshold`` as detections, best first.

    Components closer than ``group_px`` pixels are one instance (a needle artefact can break into lobes, e.g.
    the cos 2φ pattern of the cross-section); the instance's mask is still only the above-threshold pixels.
    Components smaller than ``min_area_px`` are dropped. The score is the mean probability over the instance, or
    with ``score_ring_px`` > 0 its :func:`expected_iou` with that ring (what COCO's mask AP rewards: a ranking by
    the masks' quality, not only by the network's certainty that a needle is there).
    """
    if prob.ndim != 2:
        raise ValueError(f"probability map must be 2D, got shape {prob.shape}")
    fg_full = prob > threshold
    rows, cols = np.flatnonzero(fg_full.any(axis=1)), np.flatnonzero(fg_full.any(axis=0))
    if rows.size == 0:
        return []
    # Work inside the foreground's bounding box grown by the grouping distance: two foreground pixels are grouped
    # through the overlap of their dilations, which lies between them, so the components are exactly the whole
    # map's (tested against it) at a fraction of the cost when the needle covers a few hundred of ~37 000 pixels.
    m = max(group_px, 0)
    r0, r1 = max(int(rows[0]) - m, 0), min(int(rows[-1]) + m + 1, prob.shape[0])
    c0, c1 = max(int(cols[0]) - m, 0), min(int(cols[-1]) + m + 1, prob.shape[1])
    fg, p = fg_full[r0:r1, c0:c1], prob[r0:r1, c0:c1]
    grouped = ndimage.binary_dilation(fg, structure=_EIGHT, iterations=group_px) if group_px > 0 else fg
    labels, n = ndimage.label(grouped, structure=_EIGHT)
    labels = np.where(fg, labels, 0)
    idx = np.arange(1, n + 1)
    areas = ndimage.sum_labels(fg, labels, idx)
    means = ndimage.mean(p, labels, idx)
    keep = [(float(np.clip(mu, 0.0, 1.0)), int(a), int(lab)) for lab, a, mu in zip(idx, areas, means, strict=True)
            if a >= min_area_px]
    if score_ring_px > 0 and keep:
        # Scored in the crop grown by the ring (the ring may reach past the foreground's box), each component
        # inside its own box: a noisy map can have hundreds of small components.
        ring = int(score_ring_px)
        g0, g1 = max(r0 - ring, 0), min(r1 + ring, prob.shape[0])
        h0, h1 = max(c0 - ring, 0), min(c1 + ring, prob.shape[1])
        big = np.zeros((g1 - g0, h1 - h0), dtype=labels.dtype)
        big[r0 - g0:r1 - g0, c0 - h0:c1 - h0] = labels
        pg = prob[g0:g1, h0:h1]
        boxes = ndimage.find_objects(big)
        keep = [(expected_iou(pg[_grow(boxes[lab - 1], ring, big.shape)],
                              big[_grow(boxes[lab - 1], ring, big.shape)] == lab, ring), a, lab)
                for _, a, lab in keep]
    keep.sort(key=lambda t: (-t[0], -t[1]))
    # Masks only for the instances returned (a noisy map can have hundreds of components).
    out: list[Detection] = []
    for sc, _, lab in keep[:max_instances]:
        mask = np.zeros(prob.shape, dtype=bool)
        mask[r0:r1, c0:c1] = labels == lab
        out.append(Detection(mask=mask, score=sc, kind=kind))
    return out


def _grow(box: tuple[slice, slice] | None, by: int, shape: tuple[int, ...]) -> tuple[slice, slice]:
    """A ``find_objects`` box grown by ``by`` pixels on every side, clipped to ``shape``."""
    if box is None:
        raise ValueError("a kept component has no bounding box")
    return (slice(max(box[0].start - by, 0), min(box[0].stop + by, shape[0])),
            slice(max(box[1].start - by, 0), min(box[1].stop + by, shape[1])))
