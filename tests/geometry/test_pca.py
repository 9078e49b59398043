"""PCA of point sets as the tracker uses it on needle masks: noisy line points."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tracker_core.geometry import pca

from .strategies import translations, unit_vectors

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True)


@SETTINGS
@given(unit_vectors(), translations, st.floats(10.0, 80.0), st.floats(0.0, 0.5), st.integers(0, 2**31 - 1))
def test_axis_of_noisy_line_points(d: np.ndarray, c: np.ndarray, length: float, sigma: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    t = rng.uniform(-length / 2, length / 2, size=400)
    pts = c + t[:, None] * d + rng.normal(scale=sigma, size=(400, 3))
    r = pca(pts, orient=d)
    # orientation: axis · d >= 0 and the angle is small (a 1-sigma bound scaled by noise over extent)
    assert r.axis @ d > 0
    angle = np.degrees(np.arccos(min(1.0, float(r.axis @ d))))
    assert angle < 0.5 + 60.0 * sigma / length
    np.testing.assert_allclose(r.centroid, pts.mean(axis=0), atol=1e-9)
    assert abs(np.linalg.norm(r.axis) - 1) < 1e-12
    assert np.all(np.diff(r.eigenvalues) <= 1e-12)  # descending
    # variance along the line ~ L²/12; across it ~ σ²
    assert r.explained_variance_ratio > 0.97
    np.testing.assert_allclose(r.components @ r.components.T, np.eye(3), atol=1e-9)


def test_exact_line_and_orientation_flip() -> None:
    d = np.array([1.0, 2.0, 2.0]) / 3.0
    pts = np.array([[0, 0, 0]]) + np.linspace(-5, 5, 11)[:, None] * d
    r = pca(pts, orient=-d)
    np.testing.assert_allclose(r.axis, -d, atol=1e-12)
    np.testing.assert_allclose(r.components[0], r.axis)
    assert r.explained_variance_ratio == pytest.approx(1.0)
    np.testing.assert_allclose(r.eigenvalues[0], np.var(np.linspace(-5, 5, 11)), rtol=1e-12)


def test_weights_pull_the_centroid() -> None:
    pts = np.array([[0.0, 0, 0], [10.0, 0, 0], [20.0, 0, 0]])
    r = pca(pts, weights=[0, 1, 1])
    np.testing.assert_allclose(r.centroid, [15.0, 0, 0])
    np.testing.assert_allclose(np.abs(r.axis), [1, 0, 0], atol=1e-12)


def test_pca_in_2d() -> None:
    pts = np.column_stack([np.arange(10.0), 2 * np.arange(10.0)])
    r = pca(pts, orient=[1, 1])
    np.testing.assert_allclose(r.axis, np.array([1, 2]) / np.sqrt(5), atol=1e-12)


@pytest.mark.parametrize(("points", "kwargs", "match"), [
    ([[0, 0, 0]], {}, "N >= 2"),
    ([[1, 1, 1], [1, 1, 1]], {}, "identical"),
    ([[0, 0, np.nan], [1, 1, 1]], {}, "NaN"),
    ([[0, 0, 0], [1, 1, 1]], {"weights": [1, -1]}, "non-negative"),
    ([[0, 0, 0], [1, 1, 1]], {"weights": [1]}, "one per point"),
])
def test_pca_refuses_bad_input(points: list, kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        pca(points, **kwargs)
