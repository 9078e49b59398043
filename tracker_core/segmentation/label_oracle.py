"""How much of a label the noisy image determines at all: the label's own rule applied to the noisy image.

The label (:attr:`tracker_core.mrsim.SliceResult.artifact_mask`) is defined on the noise-free signal: pixels near
the needle whose signal fell below :data:`~tracker_core.mrsim.ARTIFACT_FRACTION` of the needle-free signal,
connected to the needle. The *oracle* knows what no segmenter is told — the needle-free, noise-free signal of
the slice and where the label lies — and applies the same rule to the noisy magnitude image: the 8-connected
components of ``image < ARTIFACT_FRACTION · background`` (where the background is above the label's floor)
that touch the label, cut to within ``reach_px`` of it. Its IoU with the label is what noise alone leaves
undetermined at the mask's boundary. A segmenter that sees only the image must also infer the background, so
this is a reference for how far a model is from what the data allow, not a bound it cannot pass.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from tracker_core.mrsim import artifact_dark

from .dataset import generate_slice
from .evaluate import mask_iou


def oracle_mask(image: NDArray[np.floating], background: NDArray[np.floating], label: NDArray[np.bool_],
                floor: float, reach_px: int = 3) -> NDArray[np.bool_]:
    """The label's rule on the noisy ``image`` with the known ``background`` (see module doc)."""
    img = np.asarray(image, dtype=np.float64)
    bg = np.asarray(background, dtype=np.float64)
    lab_gt = np.asarray(label, dtype=bool)
    if img.shape != bg.shape or img.shape != lab_gt.shape:
        raise ValueError(f"oracle_mask: shapes differ: image {img.shape}, background {bg.shape}, "
                         f"label {lab_gt.shape}")
    if not lab_gt.any():
        return np.zeros(img.shape, dtype=bool)
    dark = artifact_dark(img, bg, floor)
    comp, _ = ndimage.label(dark, structure=np.ones((3, 3), dtype=bool))
    keep = np.unique(comp[lab_gt])
    keep = keep[keep > 0]
    near = ndimage.binary_dilation(lab_gt, iterations=int(reach_px)) if reach_px > 0 else lab_gt
    return np.asarray(np.isin(comp, keep) & near)


@dataclass(frozen=True)
class OracleRow:
    index: int
    kind: str
    label_px: int
    iou: float


def oracle_ious(split: str, indices: Iterable[int], reach_px: int = 3) -> list[OracleRow]:
    """The oracle's IoU for each sample of ``split`` at ``indices`` that has a label (regenerated with its
    background: about twice a plain sample's cost)."""
    rows = []
    for i in indices:
        smp = generate_slice(split, int(i), background=True)
        if smp.background is None or smp.background_floor is None or not smp.mask.any():
            continue
        o = oracle_mask(smp.image, smp.background, smp.mask, smp.background_floor, reach_px)
        iou = float(mask_iou([smp.mask], [o])[0, 0])
        rows.append(OracleRow(int(i), smp.kind, int(np.count_nonzero(smp.mask)), iou))
    return rows
