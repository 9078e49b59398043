"""Small helpers shared by the browser tests."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from console.browser import timed_click

__all__ = ["canvas_box", "click_button", "look_at", "screen_point", "timed_click", "wait_state"]


def wait_state(page: Any, state: str, timeout_s: float = 60.0) -> None:
    page.locator(f"#worker-state[data-state='{state}']").wait_for(timeout=timeout_s * 1000)


def click_button(page: Any, name: str) -> None:
    page.get_by_role("button", name=name, exact=True).first.click()


def canvas_box(page: Any) -> dict[str, float]:
    """Bounding box of the 3D viewer's canvas (the largest canvas on the page)."""
    boxes = [b for b in (c.bounding_box() for c in page.locator("canvas").all()) if b]
    return max(boxes, key=lambda b: b["width"] * b["height"])


def look_at(app: Any, point: np.ndarray, from_offset: tuple[float, float, float], up: tuple[float, float, float],
            timeout_s: float = 10.0) -> None:
    """Point every browser's camera at ``point`` (patient mm) from ``point + from_offset``."""
    assert app.server is not None
    p = np.asarray(point, dtype=np.float64)
    deadline = time.monotonic() + timeout_s
    while not app.server.get_clients() and time.monotonic() < deadline:
        time.sleep(0.05)
    for c in app.server.get_clients().values():
        c.camera.up_direction = up
        c.camera.look_at = tuple(p)
        c.camera.position = tuple(p + np.asarray(from_offset))


def screen_point(app: Any, page: Any, p_patient: np.ndarray, timeout_s: float = 10.0) -> tuple[float, float]:
    """Page coordinates where the (single) browser's current camera shows the patient point ``p_patient``.

    Pinhole projection with the camera the browser reports (viser: OpenCV convention, +Z forward, +X right,
    +Y down; ``fov`` vertical, radians), onto the 3D canvas.
    """
    assert app.server is not None
    deadline = time.monotonic() + timeout_s
    while not app.server.get_clients() and time.monotonic() < deadline:
        time.sleep(0.05)
    cam = next(iter(app.server.get_clients().values())).camera
    from tracker_core.geometry import rotation_from_quat_wxyz

    R = rotation_from_quat_wxyz(cam.wxyz)  # camera → world
    pc = R.T @ (np.asarray(p_patient, dtype=np.float64) - cam.position)
    if pc[2] <= 0:
        raise AssertionError(f"point {p_patient} is behind the camera")
    box = canvas_box(page)
    t = np.tan(cam.fov / 2.0)
    aspect = box["width"] / box["height"]
    x = 0.5 + 0.5 * pc[0] / (pc[2] * t * aspect)
    y = 0.5 + 0.5 * pc[1] / (pc[2] * t)
    return box["x"] + x * box["width"], box["y"] + y * box["height"]
