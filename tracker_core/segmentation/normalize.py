"""Intensity normalisation: any numeric dtype and scale → float32 roughly in 0..1.

A real scanner sends uint16 magnitudes in an arbitrary range (often 0..4095 or rescaled to 0..65535), the
simulator float32 in ~0..1. The network and the classical baseline see the same thing either way: the image
mapped so that its ``low_pct`` percentile is 0 and its ``high_pct`` percentile is 1 (robust to a few hot
pixels), clipped to ``[-CLIP, 1 + CLIP]``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: Percentiles mapped to 0 and 1.
LOW_PCT = 1.0
HIGH_PCT = 99.0
#: How far outside 0..1 values may stay after mapping.
CLIP = 0.5


class ImageError(ValueError):
    """An image that cannot be segmented (wrong dimensionality, dtype, non-finite values)."""


def as_2d_image(image: object) -> NDArray[np.float64]:
    """Validate ``image`` as a 2D real numeric array and return it as float64.

    Complex input (raw MR data) is reduced to its magnitude. Raises :class:`ImageError` naming what is wrong.
    """
    a = np.asarray(image)
    if a.ndim != 2:
        raise ImageError(f"image must be 2D (rows, columns), got shape {a.shape}")
    if a.shape[0] < 8 or a.shape[1] < 8:
        raise ImageError(f"image is too small to segment: shape {a.shape} (need at least 8×8)")
    if np.iscomplexobj(a):
        a = np.abs(a)
    if a.dtype == np.bool_ or not np.issubdtype(a.dtype, np.number):
        raise ImageError(f"image must have a numeric dtype, got {a.dtype}")
    f = a.astype(np.float64, copy=False)
    if not np.all(np.isfinite(f)):
        n_bad = int(np.count_nonzero(~np.isfinite(f)))
        raise ImageError(f"image contains {n_bad} NaN or infinite pixel(s)")
    return f


def normalize_image(image: object, low_pct: float = LOW_PCT, high_pct: float = HIGH_PCT) -> NDArray[np.float32]:
    """Map ``image`` to float32 with its ``low_pct``/``high_pct`` percentiles at 0/1 (see module doc).

    A constant image maps to all zeros. The result does not depend on the input's dtype, offset or gain
    (up to the quantisation of integer types).
    """
    f = as_2d_image(image)
    lo, hi = np.percentile(f, [low_pct, high_pct])
    span = float(hi - lo)
    if not span > 0:
        return np.zeros(f.shape, dtype=np.float32)
    out = (f - float(lo)) / span
    np.clip(out, -CLIP, 1.0 + CLIP, out=out)
    return out.astype(np.float32)
