"""Classical baseline: dark-structure enhancement + threshold + morphology + connected components.

The needle's susceptibility artefact is mostly a signal void, darker than the tissue around it and narrower
than the structuring element. Per slice:

1. normalise (robust percentiles, any dtype), smooth lightly (Gaussian σ = 1 px);
2. black top-hat (morphological closing minus image) with a disc a little wider than the artefact: dark
   structures narrower than the disc light up, slow shading and large dark regions do not;
3. threshold at ``max(abs_threshold, median + k·MAD)`` of the top-hat response;
4. open (drop 1-px specks), close (bridge gaps), fill holes;
5. connected components (grouped like the learned model's) → detections. Score: the component's mean
   top-hat response relative to ``2 × threshold``, times, for ``"refined"``, its elongation
   ``1 − λ₂/λ₁`` (a needle seen along its length is a line, a lesion or fiducial is not).

It exists so the learned model's value is measured against something, not assumed.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from .detections import Detection, instances_from_probability
from .errors import check_kind
from .normalize import normalize_image
from .roi import RegionOfInterest


@dataclass(frozen=True)
class ClassicalParams:
    """Per-kind settings (pixels, normalised intensity units)."""

    disc_radius_px: int
    abs_threshold: float
    mad_k: float
    min_area_px: int


DEFAULT_PARAMS: dict[str, ClassicalParams] = {
    "axial": ClassicalParams(disc_radius_px=8, abs_threshold=0.30, mad_k=8.0, min_area_px=6),
    "refined": ClassicalParams(disc_radius_px=7, abs_threshold=0.30, mad_k=8.0, min_area_px=15),
}


def _disc(r: int) -> NDArray[np.uint8]:
    se: NDArray[np.uint8] = np.asarray(cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)),
                                       dtype=np.uint8)
    return se


def _elongation(mask: NDArray[np.bool_]) -> float:
    v, u = np.nonzero(mask)
    if u.size < 3:
        return 0.0
    c = np.cov(np.stack([u, v]).astype(float))
    ev = np.sort(np.linalg.eigvalsh(c))
    return float(1.0 - np.sqrt(max(ev[0], 0.0) / max(ev[1], 1e-9)))


class ClassicalSegmenter:
    """The baseline behind the same interface as :class:`~tracker_core.segmentation.NeedleSegmenter`."""

    name = "classical (black top-hat)"

    def __init__(self, params: dict[str, ClassicalParams] | None = None, group_px: int = 2) -> None:
        self.params = dict(DEFAULT_PARAMS if params is None else params)
        self.group_px = group_px

    def response(self, image: object, kind: str) -> NDArray[np.float32]:
        """The black top-hat response (normalised intensity units) for ``kind``."""
        p = self.params[check_kind(kind)]
        x = cv2.GaussianBlur(normalize_image(image), (0, 0), 1.0)
        out: NDArray[np.float32] = np.asarray(cv2.morphologyEx(x, cv2.MORPH_BLACKHAT, _disc(p.disc_radius_px)),
                                              dtype=np.float32)
        return out

    def segment(self, image: object, kind: str, roi: RegionOfInterest | None = None,
                threshold: float | None = None,
                window: tuple[int, int, int, int] | None = None) -> list[Detection]:
        """Detections, best first. ``threshold`` overrides the absolute top-hat threshold; ``window``
        ``(row_start, row_stop, col_start, col_stop)`` keeps only what lies inside it (the whole slice is still
        filtered: its threshold comes from the whole response)."""
        p = self.params[check_kind(kind)]
        bth = self.response(image, kind)
        med = float(np.median(bth))
        mad = float(np.median(np.abs(bth - med))) * 1.4826
        thr = max(p.abs_threshold if threshold is None else threshold, med + p.mad_k * mad)
        fg = bth > thr
        fg = ndimage.binary_opening(fg, structure=np.ones((2, 2), bool))
        fg = ndimage.binary_closing(fg, structure=np.ones((3, 3), bool))
        fg = ndimage.binary_fill_holes(fg)
        if window is not None:
            r0, r1, c0, c1 = (max(int(v), 0) for v in window)
            inside = np.zeros_like(fg)
            inside[r0:r1, c0:c1] = True
            fg &= inside
        # Score map: response relative to twice the threshold, so a score of 0.5 sits at the threshold.
        score_map = np.where(fg, np.clip(bth / (2.0 * thr), 0.0, 1.0), 0.0)
        dets = instances_from_probability(np.where(fg, np.maximum(score_map, 0.5001), 0.0), kind, threshold=0.5,
                                          min_area_px=p.min_area_px, group_px=self.group_px)
        scored: list[Detection] = []
        for d in dets:
            s = float(score_map[d.mask].mean())
            if kind == "refined":
                s *= _elongation(d.mask)
            scored.append(Detection(mask=d.mask, score=float(np.clip(s, 0.0, 1.0)), kind=kind))
        scored.sort(key=lambda d: (-d.score, -d.area_px))
        return roi.filter(scored) if roi is not None else scored
