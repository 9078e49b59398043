"""Drawing a slice for the operator: window/level, masks, needle entry (red), tip (yellow), axis (red
line) as in the seed paper's Fig. 13, the target, the planned trajectory, measurements, patient
orientation letters (L/R, A/P, H/F), a 10 mm scale bar and per-frame text. OpenCV only (no viser), so it
is unit-tested headless. The result is always ``(H, W, 3) uint8`` RGB, the only image shape viser takes.

Points are given in patient LPS mm and projected with the slice's ``T_patient_pixel`` (pixel
``(u, v, w)`` → patient; ``w`` is mm off the plane).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from tracker_core.geometry import FloatArray, invert_affine, transform_points

RGB = tuple[int, int, int]
RED: RGB = (235, 45, 45)
YELLOW: RGB = (255, 220, 0)
GREEN: RGB = (60, 220, 120)
CYAN: RGB = (60, 200, 255)
MAGENTA: RGB = (235, 90, 235)
WHITE: RGB = (235, 235, 235)
ORANGE: RGB = (255, 150, 40)

#: Points farther than this from the plane (mm) are drawn hollow, with their distance.
IN_PLANE_MM = 2.5
#: Points farther than this from the plane (mm) are not drawn at all (they would only clutter the slice).
NEARBY_MM = 15.0

_LETTERS = (("R", "L"), ("A", "P"), ("F", "H"))  # (negative, positive) along LPS x, y, z


def letters_for(direction: np.ndarray, *, min_component: float = 0.3) -> str:
    """Patient orientation letters of a direction in LPS (e.g. ``(1, 0, 0)`` → ``"L"``; oblique → ``"LH"``),
    largest component first, components below ``min_component`` dropped."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / (np.linalg.norm(d) or 1.0)
    out: list[str] = []
    for ax in np.argsort(-np.abs(d)):
        if abs(d[ax]) >= min_component or not out:
            out.append(_LETTERS[ax][1 if d[ax] > 0 else 0])
    return "".join(out[:2])


def orientation_letters(T_patient_pixel: np.ndarray) -> dict[str, str]:
    """Letters for the four image edges: ``left``, ``right`` (along −/+ columns), ``top``, ``bottom`` (rows)."""
    c = np.asarray(T_patient_pixel, dtype=np.float64)[:3, 0]
    r = np.asarray(T_patient_pixel, dtype=np.float64)[:3, 1]
    return {"left": letters_for(-c), "right": letters_for(c), "top": letters_for(-r), "bottom": letters_for(r)}


def window_level(image: np.ndarray, window: float, level: float) -> np.ndarray:
    """Map image values to 0..255: ``level − window/2`` → 0, ``level + window/2`` → 255 (clipped)."""
    if not window > 0:
        raise ValueError(f"window must be > 0 (image units), got {window}")
    a = (np.asarray(image, dtype=np.float32) - (level - 0.5 * window)) * (255.0 / window)
    return np.clip(a, 0, 255).astype(np.uint8)


def _as_mask_list(masks: object, shape: tuple[int, int]) -> list[np.ndarray]:
    if masks is None:
        return []
    if isinstance(masks, np.ndarray):
        arr = masks
        if arr.ndim == 2:
            return [arr.astype(bool)] if arr.shape == shape else []
        if arr.ndim == 3:
            return [m.astype(bool) for m in arr if m.shape == shape]
        return []
    if isinstance(masks, Sequence):
        out: list[np.ndarray] = []
        for m in masks:
            a = np.asarray(getattr(m, "mask", m))
            if a.shape == shape:
                out.append(a.astype(bool))
        return out
    return []


@dataclass
class SliceMarks:
    """What to draw on one slice (all points patient LPS mm, ``None`` = not known)."""

    masks: object = None
    """Predicted needle masks: a bool ``(H, W)`` array, ``(N, H, W)``, or a list of arrays/detections."""
    entry: np.ndarray | None = None
    tip: np.ndarray | None = None
    target: np.ndarray | None = None
    planned: tuple[np.ndarray, np.ndarray] | None = None
    """Planned trajectory (entry, target)."""
    kinematic: tuple[np.ndarray, np.ndarray] | None = None
    """The robot's forward-kinematics needle (hub side, tip), drawn dashed cyan."""
    measure: list[np.ndarray] = field(default_factory=list)
    """One or two measuring points; two draw the distance in mm (only on a slice that contains them)."""
    title: str = ""
    top_right: str = ""
    bottom_left: str = ""


class SliceView:
    """Projects patient points into one slice image upsampled by ``scale``."""

    def __init__(self, shape: tuple[int, int], T_patient_pixel: np.ndarray, scale: int) -> None:
        self.shape = shape
        self.T = np.asarray(T_patient_pixel, dtype=np.float64)
        self.inv = invert_affine(self.T)
        self.scale = scale

    def project(self, p_patient: np.ndarray) -> tuple[tuple[int, int], float]:
        """Display pixel ``(x, y)`` and the distance from the plane in mm."""
        u, v, w = transform_points(self.inv, np.asarray(p_patient, dtype=np.float64))
        s = self.scale
        return (round((u + 0.5) * s - 0.5), round((v + 0.5) * s - 0.5)), float(w)

    def line_crossing(self, a: np.ndarray, b: np.ndarray) -> FloatArray | None:
        """Where the line through ``a`` and ``b`` crosses the plane (patient mm), None if parallel."""
        ua, ub = transform_points(self.inv, np.stack([a, b]))
        dw = ub[2] - ua[2]
        if abs(dw) < 1e-6:
            return None
        t = -ua[2] / dw
        return np.asarray(a + t * (np.asarray(b) - a), dtype=np.float64)


def _text(img: np.ndarray, s: str, org: tuple[int, int], color: RGB = WHITE, scale: float = 0.45,
          anchor: str = "left") -> None:
    (w, _h), _ = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x, y = org
    if anchor == "right":
        x -= w
    elif anchor == "center":
        x -= w // 2
    cv2.putText(img, s, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, s, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def _dashed(img: np.ndarray, p0: tuple[int, int], p1: tuple[int, int], color: RGB, dash: int = 7) -> None:
    a, b = np.asarray(p0, float), np.asarray(p1, float)
    n = int(np.linalg.norm(b - a) // dash)
    for k in range(0, max(n, 1), 2):
        q0 = a + (b - a) * (k / max(n, 1))
        q1 = a + (b - a) * (min(k + 1, n) / max(n, 1))
        cv2.line(img, (int(q0[0]), int(q0[1])), (int(q1[0]), int(q1[1])), color, 1, cv2.LINE_AA)


def _point(img: np.ndarray, xy: tuple[int, int], w_mm: float, color: RGB, label: str | None) -> None:
    if abs(w_mm) <= IN_PLANE_MM:
        cv2.circle(img, xy, 5, color, -1, cv2.LINE_AA)
        cv2.circle(img, xy, 6, (0, 0, 0), 1, cv2.LINE_AA)
    else:
        cv2.circle(img, xy, 6, color, 1, cv2.LINE_AA)
        label = None if label is None else f"{label} {w_mm:+.0f}mm"
    if label is not None:
        _text(img, label, (xy[0] + 8, xy[1] - 6), color, 0.4)


def render_slice(image: np.ndarray, T_patient_pixel: np.ndarray, *, window: float, level: float,
                 marks: SliceMarks | None = None, scale: int = 2, annotate: bool = True) -> np.ndarray:
    """The slice as an RGB uint8 image ``(H·scale, W·scale, 3)`` with ``marks`` drawn on it.

    ``annotate=False`` leaves out the text (orientation letters, titles, scale bar): for the textures of the
    3D scene, where the scene's own axes give the orientation.
    """
    img2 = np.asarray(image)
    if img2.ndim != 2:
        raise ValueError(f"render_slice: expected a 2D image, got shape {img2.shape}")
    if scale < 1:
        raise ValueError(f"render_slice: scale must be >= 1, got {scale}")
    h, w = img2.shape
    g = window_level(img2, window, level)
    g = cv2.resize(g, (w * scale, h * scale), interpolation=cv2.INTER_LINEAR) if scale > 1 else g
    out = np.ascontiguousarray(np.repeat(g[:, :, None], 3, axis=2))
    m = marks or SliceMarks()
    view = SliceView((h, w), T_patient_pixel, scale)

    masks = _as_mask_list(m.masks, (h, w))
    if masks:
        union = np.zeros((h, w), dtype=np.uint8)
        for mk in masks:
            union |= mk.astype(np.uint8)
        big = cv2.resize(union, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
        tint = np.array(GREEN, dtype=np.float32)
        sel = big.astype(bool)
        out[sel] = (0.6 * out[sel] + 0.4 * tint).astype(np.uint8)
        contours, _ = cv2.findContours(big, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, GREEN, 1, cv2.LINE_AA)

    if m.planned is not None:
        (p0, _), (p1, _) = view.project(m.planned[0]), view.project(m.planned[1])
        _dashed(out, p0, p1, MAGENTA)
    if m.kinematic is not None:
        (k0, _), (k1, _) = view.project(m.kinematic[0]), view.project(m.kinematic[1])
        _dashed(out, k0, k1, CYAN, dash=4)
    if m.entry is not None and m.tip is not None:
        e, t = np.asarray(m.entry, float), np.asarray(m.tip, float)
        d = t - e
        (a, _), (b, _) = view.project(e - 0.15 * d), view.project(t + 0.15 * d)
        cv2.line(out, a, b, RED, 2, cv2.LINE_AA)  # axis (paper Fig. 13: red line)
        c = view.line_crossing(e, t)
        if c is not None:
            (cx, _) = view.project(c)
            if 0 <= cx[0] < w * scale and 0 <= cx[1] < h * scale:
                cv2.drawMarker(out, cx, RED, cv2.MARKER_CROSS, 12, 1, cv2.LINE_AA)
    if m.entry is not None:
        xy, dw = view.project(m.entry)
        if abs(dw) <= NEARBY_MM:
            _point(out, xy, dw, RED, "entry" if annotate else None)
    if m.tip is not None:
        xy, dw = view.project(m.tip)
        if abs(dw) <= NEARBY_MM:
            _point(out, xy, dw, YELLOW, "tip" if annotate else None)
    if m.target is not None and abs(view.project(m.target)[1]) <= NEARBY_MM:
        xy, dw = view.project(m.target)
        size = 16 if abs(dw) <= IN_PLANE_MM else 10
        cv2.drawMarker(out, xy, ORANGE, cv2.MARKER_TILTED_CROSS if abs(dw) > IN_PLANE_MM else cv2.MARKER_CROSS,
                       size, 1, cv2.LINE_AA)
        if annotate:
            _text(out, "target" if abs(dw) <= IN_PLANE_MM else f"target {dw:+.0f}mm", (xy[0] + 9, xy[1] + 14),
                  ORANGE, 0.4)
    if m.measure and all(abs(view.project(p)[1]) <= IN_PLANE_MM for p in m.measure[:2]):
        pts = [view.project(p)[0] for p in m.measure[:2]]
        for p in pts:
            cv2.drawMarker(out, p, CYAN, cv2.MARKER_DIAMOND, 9, 1, cv2.LINE_AA)
        if len(pts) == 2:
            cv2.line(out, pts[0], pts[1], CYAN, 1, cv2.LINE_AA)
            dist = float(np.linalg.norm(np.asarray(m.measure[1], float) - np.asarray(m.measure[0], float)))
            mid = ((pts[0][0] + pts[1][0]) // 2 + 6, (pts[0][1] + pts[1][1]) // 2 - 6)
            if annotate:
                _text(out, f"{dist:.1f} mm", mid, CYAN, 0.45)

    if not annotate:
        return out
    H, W = out.shape[:2]
    letters = orientation_letters(view.T)
    _text(out, letters["left"], (4, H // 2 + 5), YELLOW, 0.55)
    _text(out, letters["right"], (W - 4, H // 2 + 5), YELLOW, 0.55, anchor="right")
    _text(out, letters["top"], (W // 2, 16), YELLOW, 0.55, anchor="center")
    _text(out, letters["bottom"], (W // 2, H - 6), YELLOW, 0.55, anchor="center")
    if m.title:
        _text(out, m.title, (6, 16), WHITE, 0.45)
    if m.top_right:
        _text(out, m.top_right, (W - 6, 16), WHITE, 0.4, anchor="right")
    if m.bottom_left:
        _text(out, m.bottom_left, (6, H - 8), WHITE, 0.4)
    # 10 mm scale bar, bottom right
    col_mm = float(np.linalg.norm(view.T[:3, 0]))
    bar = round(10.0 / col_mm * scale)
    if 4 < bar < W // 2:
        x1, y = W - 10, H - 22
        cv2.line(out, (x1 - bar, y), (x1, y), WHITE, 2)
        cv2.line(out, (x1 - bar, y - 4), (x1 - bar, y + 4), WHITE, 1)
        cv2.line(out, (x1, y - 4), (x1, y + 4), WHITE, 1)
        _text(out, "10 mm", (x1, y + 15), WHITE, 0.35, anchor="right")
    return out


def display_scale(width_px: int, target_px: int = 380) -> int:
    """Integer upsampling that brings an image ``width_px`` wide to about ``target_px`` (at least 2)."""
    return max(2, round(target_px / max(int(width_px), 1)))


def blank_view(text: str, size: tuple[int, int] = (256, 256)) -> np.ndarray:
    """A dark placeholder ``(H, W, 3) uint8`` with a centred message (before any data arrives)."""
    out = np.full((size[0], size[1], 3), 18, dtype=np.uint8)
    (w, _h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    cv2.putText(out, text, ((size[1] - w) // 2, size[0] // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (150, 150, 150), 1,
                cv2.LINE_AA)
    return out
