"""Two-view fluoroscopy planning for the iSYS1-like robot (paper 001; docs/fluoro.md, docs/ui.md).

:class:`FluoroWorkbench` is the panel's logic without a browser: load two C-arm views (DICOM paths, or a pair
simulated by :mod:`tracker_core.fluoro.sim_carm`), register the end-effector, take the operator's marks (the
second image's mark of a point snaps onto the epipolar line of the first), triangulate, solve the iSYS1
inverse kinematics with reachability, and "Align": the set-points go over :class:`robot_link.client.RobotClient`
to a simulated iSYS1-like controller started in-process (loopback, OS-chosen port) and the joint state it reports
is mapped back to the guide line, drawn over both images. :meth:`FluoroWorkbench.render` draws each image
(uint8 RGB, downscaled) with every overlay.

:class:`FluoroPanel` is its viser face (the "Fluoroscopy" tab). viser cannot click GUI images, so marks are
numeric pixel fields (u = column, v = row of the full-resolution image) with the epipolar snap and an optional
snap of the target onto the nearest ball (LoG blob).
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import viser

from robot_link.client import RobotClient
from robot_link.isys1 import ISys1Model, ISys1Solution, UnreachablePlanError, joints_to_steps
from robot_link.isys1_link import AlignResult, align_isys1, start_sim_isys1
from robot_link.sim_controller import SimController
from tracker_core.fluoro import (
    FluoroSession,
    PlanningError,
    RegistrationResult,
    SimulatedImage,
    attenuation_image,
    expected_radius_px,
    snap_to_blob,
    write_pair,
)
from tracker_core.fluoro.errors import FluoroError
from tracker_core.fluoro.phantoms import Scene, build_scene
from tracker_core.fluoro.sim_carm import SimulatedCArm

from .base import PanelContext, card, esc, set_if_changed, set_value

log = logging.getLogger(__name__)

#: Default scan directions of the simulated pair (primary, secondary deg): AP and lateral, as in the paper.
SIM_ANGLES: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.0), (-90.0, 0.0))
#: The mark buttons: point · image number.
MARK_BUTTONS = ("Entry · 1", "Target · 1", "Entry · 2", "Target · 2")
#: What a click on an image plane in the 3D view does.
CLICK_MODES = ("fills u, v", "marks entry", "marks target")
#: Depth (robot z, mm) where reachability is drawn before a plan exists.
DEFAULT_REACH_DEPTH_MM = 80.0

_RGB = {
    "blob": (255, 214, 10), "matched": (63, 185, 80), "projected": (88, 166, 255), "entry": (248, 81, 73),
    "target": (255, 169, 77), "path": (219, 97, 219), "rect": (56, 139, 253), "angle": (121, 192, 255),
    "guide": (57, 255, 20),
}


class FluoroPanelError(ValueError):
    """An operator action that cannot be done now (names what is missing)."""


@dataclass(frozen=True)
class MarkResult:
    name: str
    image_index: int
    requested_uv: tuple[float, float]
    uv: tuple[float, float]
    snapped: str
    """What moved the mark: '' (nothing), 'ball', 'epipolar' or 'ball+epipolar'."""


class FluoroWorkbench:
    """State and actions of one fluoroscopy planning session (thread-safe; every action takes the lock)."""

    def __init__(self, model: ISys1Model | None = None, *, display_px: int = 512, seed: int = 0) -> None:
        if display_px < 64:
            raise ValueError(f"display_px must be ≥ 64, got {display_px}")
        self.model = model if model is not None else ISys1Model()
        self.display_px = display_px
        self.seed = seed
        self.lock = threading.RLock()
        self.session: FluoroSession | None = None
        self.paths: list[str] = []
        self.sim_scene: Scene | None = None
        """Ground truth of the simulated pair (None for loaded DICOM)."""
        self.sim_images: list[SimulatedImage] = []
        self.solution: ISys1Solution | None = None
        self.alignment: AlignResult | None = None
        self.version = 0
        """Bumped by every change (the panel redraws when it moves)."""
        self._tmp: Path | None = None
        self._controller: SimController | None = None
        self._client: RobotClient | None = None
        self._n_sim = 0

    # ------------------------------------------------------------------ views
    def simulate(self, angles: Sequence[tuple[float, float]] = SIM_ANGLES, phantom: str = "printed") -> list[str]:
        """Simulate a two-view XA DICOM pair (1024², perturbed geometry) into a temp folder and load it."""
        with self.lock:
            rng = np.random.default_rng(self.seed + self._n_sim)
            self._n_sim += 1
            scene = build_scene(phantom, self.model.config.spheres_mm, rng)  # type: ignore[arg-type]
            carm = SimulatedCArm()
            images = [carm.acquire(scene.phantom, a, b, rng) for a, b in angles]
            if self._tmp is None:
                self._tmp = Path(tempfile.mkdtemp(prefix="fluoro-sim-"))
            folder = self._tmp / f"pair{self._n_sim}"
            folder.mkdir()
            paths = write_pair(images, folder)
            self._load(paths)
            self.sim_scene, self.sim_images = scene, images
            return paths

    def load(self, paths: Sequence[str | Path]) -> None:
        """Load two XA/RF DICOM files (their C-arm geometry tags are validated there)."""
        with self.lock:
            self._load([str(p) for p in paths])
            self.sim_scene, self.sim_images = None, []

    def _load(self, paths: list[str]) -> None:
        if len(paths) != 2:
            raise FluoroPanelError(f"two DICOM files are needed, got {len(paths)}: {paths}")
        for p in paths:
            if not Path(p).is_file():
                raise FluoroPanelError(f"no such DICOM file: {p}")
        self.session = FluoroSession.from_dicom(paths)
        self._close_link()  # a new set-up: the next Align starts a fresh simulated controller
        self.paths = list(paths)
        self.solution = None
        self.alignment = None
        self.version += 1

    def _need_session(self) -> FluoroSession:
        if self.session is None:
            raise FluoroPanelError("load or simulate two views first")
        return self.session

    # ------------------------------------------------------------------ registration and marks
    def register(self) -> RegistrationResult:
        with self.lock:
            s = self._need_session()
            try:
                reg = s.register(self.model.config.spheres_mm, self.model.config.sphere_diameter_mm)
            finally:
                self.solution = None
                self.alignment = None
                self.version += 1
            return reg

    def mark(self, name: str, image_index: int, u: float, v: float, *, snap_epipolar: bool = True,
             snap_ball: bool = False) -> MarkResult:
        """Mark ``name`` ('entry' or 'target') at pixel (u, v) of image ``image_index`` (0 or 1)."""
        with self.lock:
            s = self._need_session()
            if name not in ("entry", "target"):
                raise FluoroPanelError(f"unknown point {name!r}: use 'entry' or 'target'")
            if image_index not in (0, 1):
                raise FluoroPanelError(f"image index must be 0 or 1, got {image_index}")
            rows, cols = s.images[image_index].shape
            if not (np.isfinite(u) and np.isfinite(v) and -0.5 <= u <= cols - 0.5 and -0.5 <= v <= rows - 0.5):
                raise FluoroPanelError(f"mark ({u}, {v}) px is outside image {image_index + 1} ({cols}×{rows} px)")
            uv = np.array([u, v], dtype=np.float64)
            how = []
            if snap_ball:
                r = expected_radius_px(s.views[image_index], 2.0)
                b = snap_to_blob(attenuation_image(s.images[image_index]), uv, r)
                if b is not None:
                    uv = np.asarray(b, dtype=np.float64)
                    how.append("ball")
            other = s.marks[name][1 - image_index]  # type: ignore[index]
            p = s.mark(name, image_index, uv, snap_to_epipolar=snap_epipolar)  # type: ignore[arg-type]
            if snap_epipolar and other is not None and float(np.linalg.norm(p - uv)) > 1e-9:
                how.append("epipolar")
            self.solution = None
            self.version += 1
            return MarkResult(name, image_index, (float(u), float(v)), (float(p[0]), float(p[1])), "+".join(how))

    # ------------------------------------------------------------------ planning and alignment
    def plan(self) -> ISys1Solution:
        """Triangulate and solve the IK; an unreachable plan is kept with its reasons (Align refuses it)."""
        with self.lock:
            s = self._need_session()
            if s.registration is None:
                raise FluoroPanelError("register the end-effector before planning")
            path = s.make_plan()
            self.solution = self.model.solve_path(path.entry_patient, path.target_patient,
                                                  s.registration.T_patient_layout)
            self.version += 1
            return self.solution

    def align(self, timeout_s: float = 15.0) -> AlignResult:
        """Command the reachable plan over the robot link and read back the reported joints."""
        with self.lock:
            s = self._need_session()
            sol = self.solution
            if sol is None or s.registration is None:
                raise FluoroPanelError("plan a reachable path before aligning")
            if not sol.reachable:
                raise UnreachablePlanError(sol.reasons)
            T_pr = s.registration.T_patient_layout
            client = self._link(T_pr)
            self.alignment = align_isys1(client, self.model, sol.q, T_pr, timeout_s=timeout_s)
            self.version += 1
            return self.alignment

    def _link(self, T_patient_robot: np.ndarray) -> RobotClient:
        if self._client is not None and self._client.link_ok:
            return self._client
        self._close_link()
        truth = self.sim_scene.T_patient_robot if self.sim_scene is not None else T_patient_robot
        self._controller = start_sim_isys1(truth)
        self._client = RobotClient(port=self._controller.port, timeout_s=3.0).connect()
        return self._client

    @property
    def robot_port(self) -> int | None:
        return None if self._controller is None else self._controller.port

    def _close_link(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._controller is not None:
            self._controller.stop()
            self._controller = None

    def close(self) -> None:
        with self.lock:
            self._close_link()
            if self._tmp is not None:
                shutil.rmtree(self._tmp, ignore_errors=True)
                self._tmp = None

    # ------------------------------------------------------------------ what is drawn
    def detector_T_patient_pixel(self, j: int) -> np.ndarray:
        """Pixel grid of image ``j`` on its detector plane (patient mm): columns 0–1 = one column / row step,
        column 3 = the centre of pixel (0, 0). From the (refined) projection's back-projection rays at
        depth SID along the central ray."""
        s = self._need_session()
        v = s.views[j]
        src, dirs = v.rays(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
        z = v.central_ray_patient
        pts = src + dirs * (v.sid_mm / (dirs @ z))[:, None]
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 3] = pts[1] - pts[0], pts[2] - pts[0], pts[0]
        return T

    def pixel_of_click(self, j: int, ray_origin: np.ndarray, ray_direction: np.ndarray) -> tuple[float, float] | None:
        """Pixel (u, v) of image ``j`` where a click ray (patient mm) meets its detector plane, or None."""
        from console.ui.picking import ray_hits_plane  # here: console.ui imports the app, which imports this

        with self.lock:
            s = self._need_session()
            hit = ray_hits_plane(ray_origin, ray_direction, self.detector_T_patient_pixel(j), s.images[j].shape)
            return None if hit is None else (hit[1], hit[2])

    def true_target_error_mm(self) -> float | None:
        """Simulation only: distance (mm) from the guide axis to the nearest true target ball, with the guide
        where the reported joints put it on the TRUE robot placement (the registration's patient frame carries
        the C-arm's geometry error; the robot frame does not)."""
        if self.sim_scene is None or self.alignment is None:
            return None
        T = self.sim_scene.T_patient_robot @ self.model.forward(self.alignment.q_reported)
        w = self.sim_scene.targets_patient - T[:3, 3]
        d = np.linalg.norm(w - np.outer(w @ T[:3, 2], T[:3, 2]), axis=1)
        return float(d.min())

    def overlays(self) -> list[dict[str, Any]]:
        """:meth:`FluoroSession.overlays` plus reachability (XY rectangle, angulation limit) and the guide line."""
        with self.lock:
            s = self._need_session()
            extra: dict[str, np.ndarray] = {}
            if s.registration is not None:
                T_pr = s.registration.T_patient_layout
                sol = self.solution
                depth = DEFAULT_REACH_DEPTH_MM
                pivot = None
                if sol is not None and np.all(np.isfinite(sol.q.as_list())):
                    depth = float(sol.target_robot[2]) if sol.target_robot[2] > 1.0 else depth
                    lim = self.model.config.limits
                    pivot = np.array([np.clip(sol.q.x_mm, -lim.x_mm, lim.x_mm),
                                      np.clip(sol.q.y_mm, -lim.y_mm, lim.y_mm), 0.0])
                reach = self.model.reachability_polylines_patient(T_pr, depth, pivot)
                extra["xy_rectangle"] = reach["xy_rectangle"]
                extra["angulation_limit"] = reach["angulation_limit"]
                if self.alignment is not None:
                    extra["guide_line"] = self.alignment.guide_line_patient
            return s.overlays(extra)

    def display_image(self, j: int) -> np.ndarray:
        """Image ``j`` windowed (0.5–99.5 %) to uint8 RGB at ``display_px`` (area-averaged)."""
        s = self._need_session()
        img = np.asarray(s.images[j], dtype=np.float64)
        lo, hi = np.percentile(img, [0.5, 99.5])
        g = np.clip((img - lo) / max(hi - lo, 1e-9) * 255.0, 0, 255).astype(np.uint8)
        g = cv2.resize(g, (self.display_px, self.display_px), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(np.repeat(g[:, :, None], 3, axis=2))

    def render(self, j: int) -> np.ndarray:
        """Image ``j`` (uint8 RGB, display_px²) with every overlay drawn."""
        with self.lock:
            s = self._need_session()
            rgb = self.display_image(j)
            d = self.overlays()[j]
            rows, cols = s.images[j].shape
            sx, sy = self.display_px / cols, self.display_px / rows
            return draw_overlays(rgb, d, sx, sy)

    def snapshot_html(self) -> dict[str, str]:
        """HTML cards the panel shows: 'views', 'registration', 'marks', 'plan', 'align'."""
        with self.lock:
            return _cards(self)


# ---------------------------------------------------------------------------------------------------- drawing
def _px(uv: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Full-resolution pixel centres (u, v) → display pixel coordinates (cv2 points, 4 fractional bits)."""
    a = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    out = np.column_stack([(a[:, 0] + 0.5) * sx - 0.5, (a[:, 1] + 0.5) * sy - 0.5])
    return np.clip(out, -1e4, 1e4)


def _ipt(x: float, y: float) -> tuple[int, int]:
    return int(np.rint(x)), int(np.rint(y))


def _fixed(p: np.ndarray) -> np.ndarray:
    return np.round(p * 16.0).astype(np.int32)


def _polyline(img: np.ndarray, pts: np.ndarray, sx: float, sy: float, rgb: tuple[int, int, int], w: int) -> None:
    p = _px(pts, sx, sy)
    ok = np.all(np.isfinite(p), axis=1)
    if ok.sum() >= 2:
        cv2.polylines(img, [_fixed(p[ok])], False, rgb, w, cv2.LINE_AA, shift=4)


def draw_overlays(rgb: np.ndarray, d: dict[str, Any], sx: float, sy: float) -> np.ndarray:
    """Draw one image's overlays (pixels of the full-resolution image, scaled by ``sx``, ``sy``)."""
    img = rgb.copy()
    for name, colour in (("xy_rectangle", _RGB["rect"]), ("angulation_limit", _RGB["angle"])):
        if name in d:
            _polyline(img, d[name], sx, sy, colour, 1)
    for name, seg in d.get("epipolar_lines", {}).items():
        if seg is not None:
            _polyline(img, seg, sx, sy, _RGB[name], 1)
    if "planned_path" in d:
        _polyline(img, d["planned_path"], sx, sy, _RGB["path"], 2)
    if "guide_line" in d:
        _polyline(img, d["guide_line"], sx, sy, _RGB["guide"], 2)
    if "detected_blobs" in d:
        for (x, y), r in zip(_px(d["detected_blobs"], sx, sy), d["blob_radius_px"], strict=True):
            cv2.circle(img, tuple(_fixed(np.array([x, y]))), int(max(3.0, r * sx + 2) * 16), _RGB["blob"], 1,
                       cv2.LINE_AA, shift=4)
    if "spheres_projected" in d:
        for k, (x, y) in enumerate(_px(d["spheres_projected"], sx, sy)):
            if np.isfinite(x) and np.isfinite(y):
                cv2.drawMarker(img, _ipt(x, y), _RGB["projected"], cv2.MARKER_CROSS, 7, 1)
                cv2.putText(img, str(k + 1), (int(x) + 6, int(y) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                            _RGB["projected"], 1, cv2.LINE_AA)
    if "spheres_matched" in d:
        for x, y in _px(d["spheres_matched"], sx, sy):
            if np.isfinite(x) and np.isfinite(y):
                cv2.drawMarker(img, _ipt(x, y), _RGB["matched"], cv2.MARKER_TILTED_CROSS, 5, 1)
    for name, m in d.get("marks", {}).items():
        if m is not None:
            x, y = _px(m, sx, sy)[0]
            cv2.drawMarker(img, _ipt(x, y), _RGB[name], cv2.MARKER_DIAMOND, 9, 2)
            cv2.putText(img, name, (int(x) + 7, int(y) + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, _RGB[name], 1,
                        cv2.LINE_AA)
    return img


# ---------------------------------------------------------------------------------------------------- cards
def _fmt3(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.1f}" for x in np.asarray(p).reshape(3)) + ") mm"


def _cards(wb: FluoroWorkbench) -> dict[str, str]:
    s = wb.session
    out: dict[str, str] = {}
    if s is None:
        grey = "<div style='font-size:12px;color:#8b949e'>{}</div>"
        return {"views": grey.format("No views: simulate a pair or load two DICOM files."), "registration": "",
                "marks": "", "plan": "", "align": ""}
    rows = [(f"image {j + 1}", esc(Path(p).name) + f" · {v.columns}×{v.rows} px · SID {v.sid_mm:.0f} mm")
            for j, (p, v) in enumerate(zip(wb.paths, s.views_dicom, strict=True))]
    if wb.sim_scene is not None:
        rows.append(("source", "simulated C-arm (geometry perturbed)"))
    out["views"] = "<div id='fluoro-views'>" + card("Views", rows) + "</div>"
    reg = s.registration
    if reg is None:
        out["registration"] = "<div id='fluoro-registration' style='font-size:12px;color:#8b949e'>Not registered.</div>"
    else:
        rr = [("RMS", f"<b id='fluoro-rms' data-rms='{reg.rms_mm:.4f}'>{reg.rms_mm:.3f} mm</b>"),
              ("spheres matched", f"{reg.n_spheres_matched} / {len(reg.sphere_pixels)}")]
        rr.append(("reprojection RMS", f"{reg.rms_px:.2f} px"))

        def num(x: float, unit: str) -> str:
            return "—" if not np.isfinite(x) else f"{x:.2f} {unit}"

        for k in range(len(reg.sphere_pixels)):
            rr.append((f"sphere {k + 1}", f"<span class='fluoro-residual'>FRE {num(float(reg.fre_mm[k]), 'mm')} · "
                       f"reproj {num(float(reg.reprojection_px[k, 0]), 'px')} / "
                       f"{num(float(reg.reprojection_px[k, 1]), 'px')}</span>"))
        out["registration"] = "<div id='fluoro-registration'>" + card("Registration", rr, accent="#3fb950") + "</div>"
    mrows: list[tuple[str, str]] = []
    for name, ms in s.marks.items():
        txt = " · ".join("—" if m is None else f"img {j + 1} ({m[0]:.1f}, {m[1]:.1f})" for j, m in enumerate(ms))
        mrows.append((name, txt))
    out["marks"] = "<div id='fluoro-marks'>" + card("Marks (px)", mrows, accent="#d29922") + "</div>"
    sol = wb.solution
    if sol is None or s.plan is None:
        out["plan"] = "<div id='fluoro-plan' style='font-size:12px;color:#8b949e'>No plan yet.</div>"
    else:
        q = sol.q
        ok = sol.reachable
        prow = [("entry", _fmt3(s.plan.entry_patient)), ("target", _fmt3(s.plan.target_patient)),
                ("ray gap entry / target", f"{s.plan.entry.ray_gap_mm:.2f} / {s.plan.target.ray_gap_mm:.2f} mm"),
                ("X / Y", f"<span id='fluoro-xy'>{q.x_mm:+.2f} / {q.y_mm:+.2f} mm</span>"),
                ("A / B", f"<span id='fluoro-ab'>{q.a_deg:+.2f} / {q.b_deg:+.2f} deg</span>"),
                ("insertion", f"{sol.insertion_mm:.1f} mm beyond the guide tip"),
                ("reachable", f"<b id='fluoro-reachable' data-reachable='{'yes' if ok else 'no'}' "
                              f"style='color:{'#3fb950' if ok else '#f85149'}'>{'yes' if ok else 'NO'}</b>")]
        if ok:
            prow.append(("set-point", esc(joints_to_steps(q, wb.model)) + " steps"))
        else:
            prow.append(("refused", "<span id='fluoro-refusal'>" + esc("; ".join(sol.reasons)) + "</span>"))
        out["plan"] = "<div id='fluoro-plan'>" + card("Plan (iSYS1 IK)", prow,
                                                    accent="#3fb950" if ok else "#f85149") + "</div>"
    al = wb.alignment
    if al is None:
        out["align"] = "<div id='fluoro-align' style='font-size:12px;color:#8b949e'>Not aligned.</div>"
    else:
        arow = [("sent", esc(list(al.setpoint_steps)) + " steps"),
                ("reported", f"<span id='fluoro-reported'>{esc(list(al.reported_steps))}</span> steps"),
                ("guide tip", _fmt3(al.T_patient_guide[:3, 3]))]
        if s.plan is not None:
            T = al.T_patient_guide
            w = s.plan.target_patient - T[:3, 3]
            dist = float(np.linalg.norm(w - (w @ T[:3, 2]) * T[:3, 2]))
            arow.append(("axis → planned target", f"<span id='fluoro-axis-err'>{dist:.2f} mm</span>"))
        err = wb.true_target_error_mm()
        if err is not None:
            arow.append(("axis → true ball (sim)", f"{err:.2f} mm"))
        out["align"] = "<div id='fluoro-align'>" + card("Aligned (robot link)", arow, accent="#57ff14") + "</div>"
    return out


# ---------------------------------------------------------------------------------------------------- panel
class FluoroPanel:
    """The "Fluoroscopy" tab: views, registration, marks, plan, align (widgets built in the open container)."""

    def __init__(self, ctx: PanelContext, workbench: FluoroWorkbench | None = None) -> None:
        self.ctx = ctx
        self.wb = workbench if workbench is not None else FluoroWorkbench()
        gui = ctx.server.gui
        with gui.add_folder("Two views"):
            self.simulate = gui.add_button("Simulate two views", icon=viser.Icon.RADIOACTIVE,
                                           hint="simulated C-arm: AP + lateral 1024² XA DICOM into a temp folder")
            self.paths = gui.add_text("DICOM files", "", hint="two paths, separated by a comma")
            self.load = gui.add_button("Load DICOM", icon=viser.Icon.FOLDER_OPEN)
            self.views_info = gui.add_html("")
            self.register = gui.add_button("Register end-effector", icon=viser.Icon.TARGET)
            self.reg_info = gui.add_html("")
        with gui.add_folder("Images"):
            blank = np.zeros((64, 64, 3), dtype=np.uint8)
            self.images = [gui.add_image(blank, label=f"Image {j + 1}", format="jpeg", jpeg_quality=85)
                           for j in range(2)]
            gui.add_html("<div style='font-size:11px;color:#8b949e'>yellow ○ detected · green × matched · blue + "
                         "reprojected spheres · red/orange ◇ entry/target and their epipolar lines · magenta plan · "
                         "blue rectangle XY limits · light blue angulation limit · bright green guide after Align"
                         "</div>")
        with gui.add_folder("Marks"):
            self.u = gui.add_number("u (column px)", 512.0, min=-0.5, max=4095.5, step=0.1)
            self.v = gui.add_number("v (row px)", 512.0, min=-0.5, max=4095.5, step=0.1)
            self.snap_epi = gui.add_checkbox("Snap to epipolar line", True,
                                             hint="a point already marked in the other image: project onto its line")
            self.snap_ball = gui.add_checkbox("Snap target to ball", True, hint="target only: nearest LoG blob")
            self.set_mark = gui.add_button_group("Set mark at (u, v)", MARK_BUTTONS, hint="point · image")
            self.click_sets = gui.add_dropdown("Click on a 3D image", CLICK_MODES, initial_value=CLICK_MODES[0],
                                               hint="the detector planes in the 3D view: a click fills u, v "
                                                    "(and sets the mark in that image if chosen)")
            self.look = gui.add_button("Look at the C-arm set-up", icon=viser.Icon.EYE)
            self.marks_info = gui.add_html("")
        with gui.add_folder("Plan and align"):
            self.plan = gui.add_button("Plan path", icon=viser.Icon.ROUTE)
            self.plan_info = gui.add_html("")
            self.align = gui.add_button("Align robot", icon=viser.Icon.ARROWS_MOVE)
            self.align_info = gui.add_html("")
        self.message = gui.add_html("")
        self._drawn = -1
        self._planes: list[Any] = []

        @self.look.on_click
        def _(event: Any) -> None:
            self.look_at_setup(event.client)

        self._bind(self.simulate, "Simulate two views", lambda: self.wb.simulate())
        self._bind(self.load, "Load DICOM", self._load)
        self._bind(self.register, "Register", lambda: self.wb.register())
        @self.set_mark.on_click
        def _(event: Any) -> None:
            label = str(event.target.value)
            self.run(f"Set mark ({label})", lambda: self._mark(label), event.client)

        self._bind(self.plan, "Plan", lambda: self.wb.plan())
        self._bind(self.align, "Align", lambda: self.wb.align())
        self.refresh()

    def _bind(self, button: viser.GuiButtonHandle, what: str, fn: Callable[[], object]) -> None:
        def cb(event: Any) -> None:
            self.run(what, fn, event.client)

        button.on_click(cb)

    def run(self, what: str, fn: Callable[[], object], client: viser.ClientHandle | None = None) -> bool:
        """Do one action for ``client`` (refused for a view-only browser); errors become a message, not a crash."""
        if not self.ctx.may_control(client):
            self.ctx.notify(client, "View only", f"{what}: take control to act from this browser.", "yellow")
            return False
        try:
            result = fn()
        except (FluoroError, FluoroPanelError, UnreachablePlanError, PlanningError, ValueError, OSError) as exc:
            self._message(f"{what}: {exc}", error=True)
            self.ctx.notify(client, f"{what} failed", str(exc), "orange")
            self.refresh()
            return False
        except Exception as exc:  # the robot link's errors (refused, timeout, disconnected) and anything else
            log.exception("fluoro %s failed", what)
            self._message(f"{what}: {type(exc).__name__}: {exc}", error=True)
            self.ctx.notify(client, f"{what} failed", str(exc), "red")
            self.refresh()
            return False
        self._message(result if isinstance(result, str) else f"{what}: done")
        self.refresh()
        return True

    def _message(self, text: str, error: bool = False) -> None:
        colour = "#f85149" if error else "#8b949e"
        self.message.content = (f"<div id='fluoro-message' data-error='{'yes' if error else 'no'}' "
                                f"style='font-size:12px;color:{colour}'>{esc(text)}</div>")

    def _load(self) -> None:
        paths = [p.strip() for p in str(self.paths.value).split(",") if p.strip()]
        self.wb.load(paths)

    def _mark(self, label: str) -> str:
        """``label`` is one of :data:`MARK_BUTTONS`: 'Entry · 1' … 'Target · 2'."""
        if label not in MARK_BUTTONS:
            raise FluoroPanelError(f"unknown mark button {label!r}: one of {MARK_BUTTONS}")
        point, image = label.split(" · ")
        name = point.lower()
        r = self.wb.mark(name, int(image) - 1, float(self.u.value), float(self.v.value),
                         snap_epipolar=bool(self.snap_epi.value), snap_ball=bool(self.snap_ball.value) and
                         name == "target")
        how = f" (snapped: {r.snapped})" if r.snapped else ""
        return f"Set mark: {name} in image {r.image_index + 1} at ({r.uv[0]:.1f}, {r.uv[1]:.1f}) px{how}"

    def refresh(self) -> None:
        """Redraw the images and cards when the workbench changed."""
        with self.wb.lock:
            if self.wb.version == self._drawn:
                return
            self._drawn = self.wb.version
            html = self.wb.snapshot_html()
            imgs = [self.wb.render(j) for j in range(2)] if self.wb.session is not None else None
        set_if_changed(self.views_info, "content", html["views"])
        set_if_changed(self.reg_info, "content", html["registration"])
        set_if_changed(self.marks_info, "content", html["marks"])
        set_if_changed(self.plan_info, "content", html["plan"])
        set_if_changed(self.align_info, "content", html["align"])
        if imgs is not None:
            for h, im in zip(self.images, imgs, strict=True):
                h.image = im
            self._scene(imgs)

    def _scene(self, imgs: list[np.ndarray]) -> None:
        """The two images on their detector planes (clickable), the plan and the guide line, in patient mm."""
        from console.ui.picking import plane_placement

        sc = self.ctx.server.scene
        with self.wb.lock:
            s = self.wb.session
            if s is None:
                return
            geo = [(self.wb.detector_T_patient_pixel(j), s.images[j].shape) for j in range(2)]
            plan = None if s.plan is None else np.array([[s.plan.entry_patient, s.plan.target_patient]])
            al = self.wb.alignment
            guide = None if al is None else al.guide_line_patient[None]
        for j, ((T, shape), im) in enumerate(zip(geo, imgs, strict=True)):
            pl = plane_placement(T, shape)
            if j < len(self._planes):
                h = self._planes[j]
                with self.ctx.server.atomic():
                    h.image = im
                    h.wxyz, h.position = pl.wxyz, pl.position
                    h.render_width, h.render_height = pl.render_width, pl.render_height
                continue
            h = sc.add_image(f"/fluoro/image{j + 1}", im, pl.render_width, pl.render_height, format="jpeg",
                             jpeg_quality=85, wxyz=pl.wxyz, position=pl.position, cast_shadow=False,
                             receive_shadow=False)
            h.on_click(self._click_cb(j))
            self._planes.append(h)
        for name, seg, rgb in (("plan", plan, _RGB["path"]), ("guide", guide, _RGB["guide"])):
            if seg is None:
                sc.remove_by_name(f"/fluoro/{name}")
            else:
                sc.add_line_segments(f"/fluoro/{name}", seg, rgb, thickness=3.0, thickness_units="screen")

    def _click_cb(self, j: int) -> Callable[[Any], None]:
        def cb(event: Any) -> None:
            uv = self.wb.pixel_of_click(j, np.asarray(event.ray_origin), np.asarray(event.ray_direction))
            if uv is None:
                return
            set_value(self.u, round(uv[0], 1))
            set_value(self.v, round(uv[1], 1))
            mode = str(self.click_sets.value)
            if mode == CLICK_MODES[0]:
                self._message(f"Clicked image {j + 1} at ({uv[0]:.1f}, {uv[1]:.1f}) px")
                return
            label = f"{'Entry' if mode == CLICK_MODES[1] else 'Target'} · {j + 1}"
            self.run(f"Set mark ({label})", lambda: self._mark(label), event.client)

        return cb

    def look_at_setup(self, client: viser.ClientHandle | None = None) -> None:
        """Point the camera (one browser, or all) at both detector planes from in front of them."""
        from console.ui.picking import plane_placement

        with self.wb.lock:
            if self.wb.session is None:
                return
            Ts = [self.wb.detector_T_patient_pixel(j) for j in range(2)]
            shapes = [self.wb.session.images[j].shape for j in range(2)]
            src = [self.wb.session.views[j].source_patient for j in range(2)]
        centres = [np.asarray(plane_placement(T, sh).position) for T, sh in zip(Ts, shapes, strict=True)]
        mid = 0.5 * (centres[0] + centres[1])
        back = sum((s_ - c) / np.linalg.norm(s_ - c) for s_, c in zip(src, centres, strict=True))
        eye = mid + 1800.0 * np.asarray(back) / (np.linalg.norm(back) or 1.0)
        clients = [client] if client is not None else list(self.ctx.server.get_clients().values())
        for c in clients:
            c.camera.look_at = (float(mid[0]), float(mid[1]), float(mid[2]))
            c.camera.position = (float(eye[0]), float(eye[1]), float(eye[2]))

    def update(self, _snapshot: object) -> None:
        """The app's refresh hook (the fluoro tab does not follow the MRI worker's state)."""
        self.refresh()

    def close(self) -> None:
        self.wb.close()
