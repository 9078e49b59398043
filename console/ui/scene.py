"""The 3D scene of the console (viser), in the **patient frame: LPS, millimetres**.

One scene unit is 1 mm; scene +x = patient left, +y = posterior, +z = head. viser's default +Z-up is kept,
so the head points up on screen, and the initial camera looks from the patient's anterior side (−y) at the
volume centre: the patient's right appears on the viewer's left (radiological convention, as on the
coronal view). Nodes:

* ``/preop/{axial,coronal,sagittal}`` — the pre-op volume as three orthogonal textured slices (clickable:
  a click picks the target, with shift the entry, in measure mode a measuring point);
* ``/preop/body`` and ``/preop/lesion`` — translucent iso-surfaces (skin; lesion grown from the target);
* ``/plan/{target,entry,trajectory}``, ``/registration/fiducials/*``;
* ``/robot/kinematic`` — the needle where the robot's forward kinematics puts it (cyan);
* ``/live/estimate`` — the needle estimated from the images (red axis, yellow tip, red entry);
* ``/live/slice{0,1,2}`` — the scanner's three tracking slices at their true pose;
* ``/measure`` — the measuring tool's points and segment.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np
import viser

from .picking import plane_placement, ray_hits_plane
from .surface import Mesh

PickCallback = Callable[[str, np.ndarray, "viser.ClientHandle | None", "str | None"], None]
"""``(plane_key, p_patient, client, modifier)``."""

_LIVE_COLOURS = {0: (255, 120, 120), 1: (255, 220, 0), 2: (120, 200, 255)}


class ConsoleScene:
    """Owns every 3D node; all methods are safe to call from any thread."""

    def __init__(self, server: viser.ViserServer, on_pick: PickCallback) -> None:
        self.server = server
        self.scene = server.scene
        self._on_pick = on_pick
        self._lock = threading.Lock()
        self._planes: dict[str, tuple[np.ndarray, tuple[int, int]]] = {}
        self._images: dict[str, viser.ImageHandle] = {}
        self._nodes: dict[str, tuple[object, viser.SceneNodeHandle]] = {}
        """Markers and line segments by name, with what fixes their look: a node that only moves is updated in
        place (one small message; the page keeps its three.js object) instead of being added again."""
        self.scene.set_up_direction("+z")
        self.scene.world_axes.visible = False
        self.scene.add_frame("/patient_axes", axes_length=30.0, axes_radius=0.8, origin_radius=1.5)
        self.scene.add_label("/patient_axes/L", "L", position=(34.0, 0.0, 0.0))
        self.scene.add_label("/patient_axes/P", "P", position=(0.0, 34.0, 0.0))
        self.scene.add_label("/patient_axes/H", "H", position=(0.0, 0.0, 34.0))
        cam = server.initial_camera
        cam.position = (120.0, -420.0, 160.0)
        cam.look_at = (0.0, 0.0, 0.0)
        cam.up = (0.0, 0.0, 1.0)
        cam.near = 1.0
        cam.far = 5000.0

    # ------------------------------------------------------------------ target gizmo
    def add_target_gizmo(self, on_moved: Callable[[np.ndarray, viser.ClientHandle | None], None]
                         ) -> viser.TransformControlsHandle:
        """A translate-only gizmo at the pending target; dragging it calls ``on_moved(p_patient, client)``
        when the drag ends. Hidden until there is a target to adjust."""
        g = self.scene.add_transform_controls("/plan/target_gizmo", scale=25.0, disable_rotations=True,
                                              depth_test=False, visible=False,
                                              translation_limits=((-2000.0, 2000.0),) * 3)

        @g.on_update
        def _(event: viser.TransformControlsEvent) -> None:
            if event.client is not None and event.phase == "end":
                on_moved(np.asarray(g.position, dtype=np.float64), event.client)

        return g

    # ------------------------------------------------------------------ framing
    def frame_volume(self, centre: np.ndarray, extent_mm: float) -> None:
        """Aim the default camera at ``centre`` from anterior, the patient's left and above."""
        c = np.asarray(centre, dtype=np.float64)
        d = 0.85 * extent_mm
        cam = self.server.initial_camera
        cam.look_at = tuple(c)
        cam.position = tuple(c + np.array([0.35, -1.0, 0.45]) * d)
        for client in self.server.get_clients().values():
            client.camera.look_at = tuple(c)
            client.camera.position = tuple(c + np.array([0.35, -1.0, 0.45]) * d)

    # ------------------------------------------------------------------ textured planes
    def show_plane(self, key: str, rgb: np.ndarray, T_patient_pixel: np.ndarray, shape: tuple[int, int], *,
                   pickable: bool, visible: bool = True) -> None:
        """Show ``rgb`` (any resolution covering the pixel grid of ``shape``) at its true pose."""
        pl = plane_placement(T_patient_pixel, shape)
        with self._lock:
            self._planes[key] = (np.asarray(T_patient_pixel, dtype=np.float64).copy(), shape)
            h = self._images.get(key)
            if h is None:
                h = self.scene.add_image(key, rgb, pl.render_width, pl.render_height, format="jpeg",
                                         jpeg_quality=85, wxyz=pl.wxyz, position=pl.position, visible=visible,
                                         cast_shadow=False, receive_shadow=False)
                if pickable:
                    h.on_click(self._click_cb(key))
                    h.on_click(modifier="shift")(self._click_cb(key))
                self._images[key] = h
            else:
                with self.server.atomic():
                    h.image = rgb
                    h.render_width, h.render_height = pl.render_width, pl.render_height
                    h.wxyz, h.position = pl.wxyz, pl.position
                    h.visible = visible

    def set_plane_visible(self, key: str, visible: bool) -> None:
        with self._lock:
            h = self._images.get(key)
        if h is not None:
            h.visible = visible

    def plane_geometry(self, key: str) -> tuple[np.ndarray, tuple[int, int]] | None:
        with self._lock:
            return self._planes.get(key)

    def _click_cb(self, key: str) -> Callable[[viser.SceneNodePointerEvent[viser.ImageHandle]], None]:
        def cb(event: viser.SceneNodePointerEvent[viser.ImageHandle]) -> None:
            self.pick_ray(key, np.asarray(event.ray_origin), np.asarray(event.ray_direction), event.client,
                          event.modifier)
        return cb

    def pick_ray(self, key: str, origin: np.ndarray, direction: np.ndarray, client: viser.ClientHandle | None,
                 modifier: str | None = None) -> np.ndarray | None:
        """Intersect a click ray with plane ``key``; calls the pick callback with the patient point."""
        geo = self.plane_geometry(key)
        if geo is None:
            return None
        hit = ray_hits_plane(origin, direction, geo[0], geo[1])
        if hit is None:
            return None
        self._on_pick(key, hit[0], client, modifier)
        return hit[0]

    # ------------------------------------------------------------------ surfaces
    def show_mesh(self, name: str, mesh: Mesh, colour: tuple[int, int, int], opacity: float) -> None:
        if mesh.empty:
            self.remove(name)
            return
        self.scene.add_mesh_simple(name, mesh.vertices.astype(np.float32), mesh.faces, color=colour,
                                   opacity=opacity, side="double", cast_shadow=False, receive_shadow=False)

    def remove(self, name: str) -> None:
        """Remove node ``name`` and everything under it."""
        with self._lock:
            for n in [n for n in self._nodes if n == name or n.startswith(name + "/")]:
                del self._nodes[n]
        self.scene.remove_by_name(name)

    def _reusable(self, name: str, look: object) -> viser.SceneNodeHandle | None:
        with self._lock:
            entry = self._nodes.get(name)
        return entry[1] if entry is not None and entry[0] == look else None

    def _keep(self, name: str, look: object, handle: viser.SceneNodeHandle) -> None:
        with self._lock:
            self._nodes[name] = (look, handle)

    def set_visible(self, name: str, visible: bool) -> None:
        h = self.scene.get_handle_by_name(name)
        if h is not None:
            h.visible = visible

    # ------------------------------------------------------------------ markers and lines
    def marker(self, name: str, p: np.ndarray | None, colour: tuple[int, int, int], radius: float = 2.0,
               label: str | None = None) -> None:
        if p is None:
            self.remove(name)
            return
        a = np.asarray(p, dtype=np.float64).reshape(3)
        pos = (float(a[0]), float(a[1]), float(a[2]))
        look = ("marker", colour, radius, label)
        h = self._reusable(name, look)
        if h is not None:
            h.position = pos
            return
        self._keep(name, look, self.scene.add_icosphere(name, radius=radius, color=colour, position=pos,
                                                        cast_shadow=False, receive_shadow=False))
        if label:
            self.scene.add_label(name + "/label", label, position=(radius + 1.0, 0.0, radius + 1.0))

    def segments(self, name: str, points: np.ndarray | None, colour: tuple[int, int, int],
                 thickness_px: float = 3.0) -> None:
        """Line segments ``(N, 2, 3)`` patient mm, drawn ``thickness_px`` screen pixels wide."""
        if points is None or len(points) == 0:
            self.remove(name)
            return
        pts = np.asarray(points, dtype=np.float32)
        look = ("segments", colour, thickness_px, pts.shape)
        h = self._reusable(name, look)
        if isinstance(h, viser.LineSegmentsHandle):
            h.points = pts
            return
        self._keep(name, look, self.scene.add_line_segments(name, pts, colour, thickness=thickness_px,
                                                            thickness_units="screen"))

    def fiducials(self, points: list[list[float]]) -> None:
        self.remove("/registration")
        for n, p in enumerate(points):
            self.marker(f"/registration/fiducials/f{n}", np.asarray(p), (200, 120, 255), 2.5)

    def needle(self, name: str, hub: np.ndarray | None, tip: np.ndarray | None, colour: tuple[int, int, int],
               tip_colour: tuple[int, int, int] | None = None, entry_colour: tuple[int, int, int] | None = None
               ) -> None:
        if hub is None or tip is None:
            self.remove(name)
            return
        self.segments(name + "/axis", np.asarray([[hub, tip]]), colour, 4.0)
        if tip_colour is not None:
            self.marker(name + "/tip", tip, tip_colour, 1.6)
        if entry_colour is not None:
            self.marker(name + "/entry", hub, entry_colour, 1.6)

    def live_slice(self, group: int, rgb: np.ndarray, T_patient_pixel: np.ndarray, shape: tuple[int, int],
                   visible: bool) -> None:
        key = f"/live/slice{group}"
        self.show_plane(key, rgb, T_patient_pixel, shape, pickable=True, visible=visible)
        # a thin coloured frame around each live slice so the three groups can be told apart in 3D
        T = np.asarray(T_patient_pixel, dtype=np.float64)
        h, w = shape
        c = [T[:3, :3] @ np.array(uv) + T[:3, 3] for uv in ((-0.5, -0.5, 0), (w - 0.5, -0.5, 0),
                                                               (w - 0.5, h - 0.5, 0), (-0.5, h - 0.5, 0))]
        seg = np.array([[c[i], c[(i + 1) % 4]] for i in range(4)])
        if visible:
            self.segments(key + "_frame", seg, _LIVE_COLOURS.get(group, (200, 200, 200)), 2.0)
        else:
            self.remove(key + "_frame")
