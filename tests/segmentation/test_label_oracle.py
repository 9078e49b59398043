"""The label oracle: the label's own rule applied to the noisy image with the known needle-free signal."""

from __future__ import annotations

import numpy as np
import pytest

from tracker_core.mrsim import ARTIFACT_FRACTION
from tracker_core.segmentation.dataset import generate_slice
from tracker_core.segmentation.evaluate import mask_iou
from tracker_core.segmentation.label_oracle import oracle_ious, oracle_mask


def _first_labelled(split: str = "test", kind: str | None = None, start: int = 0) -> int:
    for i in range(start, start + 40):
        s = generate_slice(split, i)
        if s.mask.any() and (kind is None or s.kind == kind):
            return i
    raise AssertionError("no labelled slice in 40")


def test_the_background_leaves_the_sample_as_it_is_and_has_no_needle() -> None:
    i = _first_labelled()
    plain, withbg = generate_slice("test", i), generate_slice("test", i, background=True)
    assert plain.background is None and withbg.background is not None and withbg.background_floor is not None
    np.testing.assert_array_equal(plain.image, withbg.image)
    np.testing.assert_array_equal(plain.mask, withbg.mask)
    # The label is where the needle took the signal away: the needle-free signal is far higher there.
    bg, img, m = withbg.background, withbg.image, withbg.mask
    assert float(np.median(img[m])) < ARTIFACT_FRACTION * float(np.median(bg[m]))
    # In tissue away from the needle the two renders agree up to the noise.
    from scipy import ndimage
    far = (bg > withbg.background_floor) & ~ndimage.binary_dilation(m, iterations=15)
    assert abs(float(np.median(img[far] - bg[far]))) < 0.05 * float(np.median(bg[far]))


def test_a_needle_free_slice_has_no_background_render() -> None:
    for i in range(60):
        s = generate_slice("test", i, background=True)
        if s.meta["no_needle"]:
            assert s.background is None and not s.mask.any()
            return
    pytest.skip("no needle-free slice in the first 60")


def test_the_oracle_recovers_the_label_from_the_noisy_image() -> None:
    rows = oracle_ious("test", range(12))
    assert rows and {r.kind for r in rows} <= {"axial", "refined"}
    assert all(r.label_px > 0 for r in rows)
    assert np.mean([r.iou >= 0.5 for r in rows]) >= 0.9


def test_the_oracle_finds_nothing_without_a_needle_and_refuses_mismatched_shapes() -> None:
    i = _first_labelled()
    s = generate_slice("test", i, background=True)
    assert s.background is not None and s.background_floor is not None
    # The needle-free render as the "image": nothing falls below half of itself.
    assert not oracle_mask(s.background, s.background, s.mask, s.background_floor).any()
    # An image dark exactly inside the label gives the label back (but for the few label pixels whose needle-free
    # signal the simulator's coarser label render put above the floor and this render below it).
    dark = np.where(s.mask, 0.0, s.background)
    assert mask_iou([s.mask], [oracle_mask(dark, s.background, s.mask, s.background_floor, reach_px=0)])[0, 0] > 0.9
    with pytest.raises(ValueError, match="shapes differ"):
        oracle_mask(s.image[:-1], s.background, s.mask, s.background_floor)
