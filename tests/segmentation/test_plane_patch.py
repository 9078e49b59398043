"""The refiners' shared sampler: a grid laid out in patient mm read back from a slice's pixels."""

from __future__ import annotations

import numpy as np
import pytest

from tracker_core.geometry import SlicePose, invert_affine
from tracker_core.segmentation.plane_patch import sample_plane_grid


def _T() -> np.ndarray:
    pose = SlicePose.from_normal(np.array([12.0, -30.0, 7.0]), np.array([0.3, 0.9, -0.2]),
                                 read_hint=np.array([0.0, 0.0, 1.0]))
    return pose.normalized_for_access_i().T_patient_pixel((160, 192), (1.25, 1.25))


def test_a_linear_image_is_read_back_exactly_at_every_grid_point() -> None:
    T = _T()
    v, u = np.mgrid[0:160, 0:192].astype(np.float64)
    ramp_u, ramp_v = 2.0 * u + 1.0, -3.0 * v + 500.0  # bilinear interpolation is exact on linear maps
    Tinv = invert_affine(T)  # independent of the sampler's least squares
    a = T[:3, 0] / np.linalg.norm(T[:3, 0])
    b = T[:3, 1] / np.linalg.norm(T[:3, 1])
    d1, d2 = (a + b) / np.sqrt(2), (a - b) / np.sqrt(2)  # a grid turned 45° in the plane
    origin = (T @ [90.0, 70.0, 0.0, 1.0])[:3]
    rows, cols = np.arange(-6.0, 6.01, 1.5), np.arange(-3.0, 3.01, 0.75)
    out = sample_plane_grid((ramp_u, ramp_v), T, origin, d1, d2, rows, cols)
    assert out.shape == (2, len(rows), len(cols)) and out.dtype == np.float32
    for i, r in enumerate(rows):
        for j, c in enumerate(cols):
            p = origin + r * d1 + c * d2
            uu, vv = (Tinv @ np.append(p, 1.0))[:2]
            assert out[0, i, j] == pytest.approx(2.0 * uu + 1.0, abs=1e-3)
            assert out[1, i, j] == pytest.approx(-3.0 * vv + 500.0, abs=1e-3)


def test_beyond_the_image_the_edge_value_is_read() -> None:
    T = _T()
    img = np.zeros((160, 192))
    img[:, -1] = 7.0  # the last column
    origin = (T @ [191.0, 80.0, 0.0, 1.0])[:3]
    a = T[:3, 0] / np.linalg.norm(T[:3, 0])
    b = T[:3, 1] / np.linalg.norm(T[:3, 1])
    out = sample_plane_grid((img,), T, origin, a, b, np.array([0.0, 5.0, 40.0]), np.array([0.0]))
    assert out[0, :, 0] == pytest.approx([7.0, 7.0, 7.0])


def test_maps_of_other_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match="2D arrays of one shape"):
        sample_plane_grid((np.zeros((10, 10)), np.zeros((10, 11))), _T(), [0, 0, 0], [1, 0, 0], [0, 1, 0],
                          np.zeros(1), np.zeros(1))
    with pytest.raises(ValueError, match="2D arrays of one shape"):
        sample_plane_grid((np.zeros(10),), _T(), [0, 0, 0], [1, 0, 0], [0, 1, 0], np.zeros(1), np.zeros(1))
