"""The observation the correction acts on: the window's needle lines averaged by how much each axis is worth.

The window holds estimates of one needle line (the guide has not moved) taken while the needle went deeper.
A shallow needle's axis is mostly the FK's (the tracker fuses a short cross-section baseline with it), so a
plain mean let three shallow estimates outvote two deep ones; the average now weighs each by the inverse
variance of its axis, from its length in tissue (``BiopsyProcedure._axis_sigma_rad``).
"""

from __future__ import annotations

import itertools

import numpy as np

from console.worker.procedure import BiopsyProcedure, ProcedureConfig


def _rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def _procedure(**kw: object) -> BiopsyProcedure:
    return BiopsyProcedure(ProcedureConfig(**kw))  # type: ignore[arg-type]  # nothing connects here


def _fill(proc: BiopsyProcedure) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Three estimates of the needle 15–25 mm deep along a line 5° off, then two at 45 and 50 mm along the
    true line (the skipped FK, and the image that sees past it once the needle is deep); the odometer reads
    the depth + 5 mm at each."""
    entry = np.array([60.0, -10.0, 5.0])
    true_axis = np.array([-1.0, 0.0, 0.0])
    fk_axis = _rot_y(5.0) @ true_axis
    rows = [(15.0, fk_axis), (20.0, fk_axis), (25.0, fk_axis), (45.0, true_axis), (50.0, true_axis)]
    proc._window.clear()
    for depth, axis in rows:
        proc._inserted_mm = depth + 5.0
        proc._window.append((entry.copy(), entry + depth * axis, axis.copy(), 0.9, proc._inserted_mm))
    return entry, true_axis, fk_axis


def test_deep_estimates_set_the_averaged_axis() -> None:
    proc = _procedure()
    entry, true_axis, _ = _fill(proc)
    e, tip, axis, conf = proc._smoothed()
    # σ of each axis by its length (15, 20, 25, 45, 50 mm): 13.9°, 6.3°, 4.0°, 1.7°, 1.5° (the floor), so the
    # shallow three carry 10 % of the weight: 0.51° off the true line, against 3.0° for the plain mean (below).
    assert abs(_angle_deg(axis, true_axis) - 0.51) < 0.05
    np.testing.assert_allclose(e, entry)
    assert conf == 0.9
    # The tip: the median of the depths, each advanced by the insertion since (50 + 0, 45 + 5, 25 + 25, ...).
    assert abs(float((tip - e) @ axis) - 50.0) < 0.1


def test_the_plain_mean_is_kept_as_an_option_and_leans_on_the_shallow_estimates() -> None:
    proc = _procedure(weight_window_by_depth=False)
    _, true_axis, fk_axis = _fill(proc)
    _, _, axis, _ = proc._smoothed()
    # Three of five at 5°: the plain mean is about 3° off, what the weighting removes.
    assert 2.5 < _angle_deg(axis, true_axis) < 3.5
    assert _angle_deg(axis, fk_axis) < 2.5


def test_the_axis_sigma_falls_with_depth_to_the_deep_needles_floor() -> None:
    proc = _procedure()
    c = proc.config
    s = [np.degrees(proc._axis_sigma_rad(L)) for L in (5.0, 15.0, 25.0, 45.0, 80.0)]
    assert all(a >= b for a, b in itertools.pairwise(s))
    # Short: √2·σ_centre / 3 mm (the baseline's minimum); deep: the floor.
    assert abs(s[0] - np.degrees(np.arctan(np.sqrt(2.0) * c.centre_sigma_mm / 3.0))) < 1e-9
    assert abs(s[-1] - c.axis_sigma_deg) < 1e-9
