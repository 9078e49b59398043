"""The operator console: a viser server wired to a :class:`~console.worker.ProcedureWorker`.

* Every action is a worker request (``worker.submit``); the worker's state table decides what is
  possible, the browser's ``disabled`` flags only mirror it. EMERGENCY calls ``worker.emergency`` at once
  from the callback thread, for every browser.
* Worker events go to a :class:`~console.ui.model.ConsoleModel` (cheap, on the worker's thread); one UI
  thread pushes what changed to the browsers at ≤ ``refresh_hz`` (default 5 Hz), keeping only the newest
  frame per slice group.
* Binds 127.0.0.1 by default; the share button is hidden; dark theme.

Layout: the main panel (right) holds the state, the EMERGENCY button, the per-browser control toggle, the
guided steps and tabs (Pre-op, Live, View, Log, Fluoroscopy); the left panel holds the 2D views; the 3D scene is the
patient frame (LPS mm, see :mod:`console.ui.scene`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from console.panels.base import PanelContext, set_value
from console.panels.connect import ConnectPanel
from console.panels.display import DisplayPanel
from console.panels.emergency import EmergencyPanel
from console.panels.fluoro import FluoroPanel
from console.panels.log import LogPanel
from console.panels.plan import PlanPanel
from console.panels.preop_steps import RegistrationPanel, VolumePanel
from console.panels.robot import RobotPanel
from console.panels.slices import SlicesPanel, View2D
from console.panels.status import STEP_ACTIONS, StatusPanel, step_index
from console.panels.target import TargetPanel
from console.panels.tracking import TrackingPanel
from console.worker import GUIDED_STEPS, ProcedureWorker, State, refusal_reason
from console.worker import events as ev
from console.worker.requests import (
    AcquireVolume,
    Connect,
    InitialInsert,
    InsertStep,
    Move,
    PauseTracking,
    Plan,
    Register,
    Request,
    Retract,
    SetTarget,
    StartTracking,
)

from .control import ControlArbiter
from .model import GROUP_NAMES, ConsoleModel, Snapshot, kinematic_needle
from .mpr import (
    PLANES,
    PlaneImage,
    crop_around,
    crop_to_tissue,
    display_oriented,
    extract_plane,
    intensity_window,
    n_slices,
    slice_index_of,
)
from .overlays import SliceMarks, display_scale, render_slice
from .scene import ConsoleScene
from .selection import Selection
from .surface import body_surface, lesion_surface

log = logging.getLogger(__name__)

_TARGET_RGB = (255, 169, 77)
_ENTRY_RGB = (235, 45, 45)


class _ClientControls:
    """The per-browser part of the GUI: who controls, and the "Take control" toggle."""

    def __init__(self, app: ConsoleApp, client: viser.ClientHandle) -> None:
        self.client = client
        self.status = client.gui.add_html("", order=2.5)
        self.toggle = client.gui.add_checkbox("Take control", False, order=2.6,
                                              hint="Only the browser in control can act; EMERGENCY works for all.")
        self._app = app

        @self.toggle.on_update
        def _(event: Any) -> None:
            if event.client is None:
                return
            if self.toggle.value:
                app.take_control(client)
            else:
                app.release_control(client)

    def refresh(self, holder: int | None) -> None:
        mine = holder == self.client.client_id
        if self.toggle.value != mine:
            set_value(self.toggle, mine)  # programmatic: the callback sees client None and ignores it
        text = ("<div id='control-status' data-control='yes' style='font-size:12px;color:#3fb950'>"
                "● You have control</div>") if mine else (
            "<div id='control-status' data-control='no' style='font-size:12px;color:#d29922'>"
            f"○ View only — {'browser ' + str(holder) if holder is not None else 'nobody'} has control</div>")
        if self.status.content != text:
            self.status.content = text


class ConsoleApp:
    """The browser console for one worker. ``start()`` serves it; ``url`` is where to open it.

    The 2D views and panels refresh at ≤ ``refresh_hz`` (at once after a state change, a refusal or a fault);
    what streams into the 3D scene (live slices at their pose, estimated and kinematic needle) at ≤
    ``scene_stream_hz``: every message to the 3D scene makes the page render a frame, and while the page is
    rendering, the GUI's own updates wait behind it.
    """

    TRACKING_HIDES: tuple[str, ...] = ("preop", "body")
    """Layers hidden when tracking starts (the operator may show them again)."""
    LIVE_3D_MARGIN_MM = 30.0
    LIVE_3D_MIN_SIDE_MM = 80.0
    """How much of a live slice the 3D scene shows around the needle and the target (see ``crop_around``)."""

    def __init__(self, worker: ProcedureWorker, host: str = "127.0.0.1", port: int = 0, *,
                 refresh_hz: float = 5.0, scene_stream_hz: float = 1.0, title: str = "needle-console") -> None:
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be 0..65535, got {port}")
        if refresh_hz <= 0:
            raise ValueError(f"refresh_hz must be > 0, got {refresh_hz}")
        if scene_stream_hz <= 0:
            raise ValueError(f"scene_stream_hz must be > 0, got {scene_stream_hz}")
        self.worker = worker
        self.host = host
        self._port_requested = port
        self.refresh_period_s = 1.0 / refresh_hz
        self.title = title
        self.model = ConsoleModel()
        self.selection = Selection()
        self.control = ControlArbiter()
        self.server: viser.ViserServer | None = None
        self._clients: dict[int, _ClientControls] = {}
        self._clients_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._unsubscribe: Any = None
        self._planes: dict[str, PlaneImage] = {}
        self._render_key: dict[str, object] = {}
        self._volume_version = 0
        self.display_volume: Any = None
        """The pre-op volume cropped to the tissue (what the planes and surfaces show)."""
        self._scene_keys: dict[str, object] = {}
        self._tracking_layout = False
        self.scene_stream_period_s = 1.0 / scene_stream_hz
        self._last_stream = -1e9
        self._refresh_lock = threading.Lock()
        self._last_fault_note: dict[str, float] = {}
        self.refreshes = 0
        """UI refresh iterations done (for tests and the benchmark)."""

    # ------------------------------------------------------------------ lifecycle
    @property
    def url(self) -> str:
        if self.server is None:
            raise RuntimeError("ConsoleApp is not started")
        return f"http://{self.host}:{self.server.get_port()}"

    def start(self) -> ConsoleApp:
        if self.server is not None:
            return self
        server = viser.ViserServer(host=self.host, port=self._port_requested, label=self.title, verbose=False)
        self.server = server
        server.gui.configure_theme(dark_mode=True, show_share_button=False, show_logo=False,
                                   control_width="large", brand_color=(31, 111, 235),
                                   titlebar_content=None)
        server.gui.set_panel_label(self.title)
        self._build(server)
        server.on_client_connect(self._client_connected)
        server.on_client_disconnect(self._client_disconnected)
        self._unsubscribe = self.worker.subscribe(self.model.on_event)
        self._thread = threading.Thread(target=self._refresh_loop, name="console-ui-refresh", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.model.changed.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        if getattr(self, "fluoro_panel", None) is not None:
            self.fluoro_panel.close()  # its in-process iSYS1 controller and temp folder
        if self.server is not None:
            self.server.stop()
            self.server = None

    def __enter__(self) -> ConsoleApp:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ building
    def _build(self, server: viser.ViserServer) -> None:
        ctx = PanelContext(server=server, submit=self.submit, may_control=self.may_control, notify=self.notify,
                           emergency=self.emergency)
        self.scene = ConsoleScene(server, self._on_pick)
        self.target_gizmo = self.scene.add_target_gizmo(self._gizmo_moved)
        gui = server.gui
        self.status = StatusPanel(ctx)
        self.status.badge.order = 1.0
        self.emergency_panel = EmergencyPanel(ctx)
        self.emergency_panel.button.order = 2.0
        self.status.steps.order = 4.0
        tabs = gui.add_tab_group(order=5.0)
        with tabs.add_tab("Pre-op", viser.Icon.LIST_CHECK):
            self.connect_panel = ConnectPanel(ctx)
            self.volume_panel = VolumePanel(ctx)
            self.registration_panel = RegistrationPanel(ctx)
            self.target_panel = TargetPanel(ctx, self.selection)
            self.plan_panel = PlanPanel(ctx)
        with tabs.add_tab("Live", viser.Icon.ACTIVITY):
            self.tracking_panel = TrackingPanel(ctx)
            self.robot_panel = RobotPanel(ctx)
        with tabs.add_tab("View", viser.Icon.EYE):
            self.display_panel = DisplayPanel(ctx, self.selection)
            gui.add_html(_SHORTCUTS_HTML)
        with tabs.add_tab("Log", viser.Icon.NOTES):
            self.log_panel = LogPanel(ctx)
        with tabs.add_tab("Fluoroscopy", viser.Icon.RADIOACTIVE):  # two-view C-arm planning, iSYS1-like robot
            self.fluoro_panel = FluoroPanel(ctx)
        self.slices = SlicesPanel(server)
        gui.main_panel.dock_right()
        gui.main_panel.set_width(430)
        self._panels: list[Any] = [self.status, self.emergency_panel, self.connect_panel, self.volume_panel,
                                   self.registration_panel, self.target_panel, self.plan_panel,
                                   self.tracking_panel, self.robot_panel, self.log_panel]
        self._commands(gui)

    def _commands(self, gui: viser.GuiApi) -> None:
        def bind(label: str, hotkey: Any, fn: Any, modifier: Any = None, description: str = "") -> None:
            c = gui.add_command(label, hotkey=hotkey, modifier=modifier, description=description)
            c.on_trigger(lambda e: fn(e.client))

        bind("EMERGENCY STOP", "escape", self.emergency, description="stop all robot motion now")
        bind("EMERGENCY STOP (Shift+E)", "E", self.emergency, modifier="shift")
        bind("Next guided step", "N", self.next_step, description="do the next step of the guided flow")
        bind("Pause / resume tracking", "space", self._toggle_tracking)
        bind("Insert step", "I", lambda c: self.submit(InsertStep(depth_mm=float(self.tracking_panel.step_mm.value)),
                                                       c))
        bind("Retract", "R", lambda c: self.submit(Retract(depth_mm=float(self.tracking_panel.retract_mm.value)), c))
        bind("Click sets target", "T", lambda c: self._set_mode(c, "target"))
        bind("Click sets entry", "Y", lambda c: self._set_mode(c, "entry"))
        bind("Measure (two clicks)", "M", lambda c: self._set_mode(c, "measure"))

    # ------------------------------------------------------------------ clients and control
    def _client_connected(self, client: viser.ClientHandle) -> None:
        controls = _ClientControls(self, client)
        with self._clients_lock:
            self._clients[client.client_id] = controls
        self.control.offer(client.client_id)
        self._refresh_control()

    def _client_disconnected(self, client: viser.ClientHandle) -> None:
        with self._clients_lock:
            self._clients.pop(client.client_id, None)
        if self.control.release(client.client_id):
            self._refresh_control()

    def take_control(self, client: viser.ClientHandle) -> None:
        prev = self.control.take(client.client_id)
        if prev is not None and prev != client.client_id:
            with self._clients_lock:
                other = self._clients.get(prev)
            if other is not None:
                other.client.add_notification("Control taken", f"Browser {client.client_id} took control; "
                                              "this browser is now view-only.", color="yellow",
                                              auto_close_seconds=6.0)
        self._refresh_control()

    def release_control(self, client: viser.ClientHandle) -> None:
        self.control.release(client.client_id)
        self._refresh_control()

    def _refresh_control(self) -> None:
        holder = self.control.holder
        with self._clients_lock:
            clients = list(self._clients.values())
        for c in clients:
            c.refresh(holder)

    def may_control(self, client: viser.ClientHandle | None) -> bool:
        return self.control.is_controller(None if client is None else client.client_id)

    # ------------------------------------------------------------------ actions
    def submit(self, request: Request, client: viser.ClientHandle | None) -> bool:
        """Send ``request`` to the worker for ``client``; a viewer is refused politely (False)."""
        if not self.may_control(client):
            holder = self.control.holder
            self.notify(client, "View only", f"{request.kind}: browser {holder} has control. Tick "
                        "'Take control' to act from this browser.", "yellow")
            return False
        self.worker.submit(request)
        return True

    def emergency(self, client: viser.ClientHandle | None) -> None:
        who = "server" if client is None else f"browser {client.client_id}"
        self.worker.emergency(f"operator EMERGENCY ({who})")
        self.notify(None, "EMERGENCY STOP", f"All motion stopped by {who}.", "red")
        if self.server is not None:
            self.server.flush()

    def notify(self, client: viser.ClientHandle | None, title: str, body: str, colour: str = "blue") -> None:
        if self.server is None:
            return
        clients = list(self.server.get_clients().values()) if client is None else [client]
        for c in clients:
            try:
                c.add_notification(title, body, color=colour,  # type: ignore[call-overload]
                                   auto_close_seconds=None if colour == "red" else 6.0)
            except Exception:  # a browser that just left must not break the others
                log.debug("notification to client %s failed", c.client_id, exc_info=True)

    def next_request(self) -> Request | None:
        """The request of the next guided step (None when nothing is next or the target is not picked)."""
        state = self.worker.state
        if state is State.PAUSED:
            return StartTracking()
        cur = step_index(state)
        if cur < 0 or cur + 1 >= len(GUIDED_STEPS):
            return None
        kind = STEP_ACTIONS[GUIDED_STEPS[cur + 1]][1]
        if kind == "SetTarget":
            t = self.selection.target
            if t is None:
                return None
            e = self.selection.entry
            return SetTarget(tuple(t), None if e is None else tuple(e))
        makers: dict[str, Any] = {"Connect": Connect, "AcquireVolume": AcquireVolume,
                                  "Register": lambda: Register(max_rms_mm=float(self.registration_panel.max_rms.value)),
                                  "Plan": Plan, "Move": Move,
                                  "InitialInsert": lambda: InitialInsert(depth_mm=float(self.plan_panel.depth.value)),
                                  "StartTracking": StartTracking}
        return makers[kind]() if kind in makers else None

    def next_step(self, client: viser.ClientHandle | None) -> None:
        req = self.next_request()
        if req is None:
            why = "pick a target on a slice plane first" if step_index(self.worker.state) == 3 else \
                "nothing to do next in this state"
            self.notify(client, "No next step", why, "yellow")
            return
        self.submit(req, client)

    def _toggle_tracking(self, client: viser.ClientHandle | None) -> None:
        st = self.worker.state
        self.submit(PauseTracking() if st is State.TRACKING else StartTracking(), client)

    def _set_mode(self, client: viser.ClientHandle | None, mode: Any) -> None:
        if mode != "measure" and not self.may_control(client):
            self.notify(client, "View only", "Take control to pick the target.", "yellow")
            return
        self.selection.mode = mode

    def _on_pick(self, key: str, p: np.ndarray, client: viser.ClientHandle | None, modifier: str | None) -> None:
        mode = "entry" if modifier == "shift" else self.selection.mode
        if mode != "measure" and not self.may_control(client):
            self.notify(client, "View only", "Take control to pick the target.", "yellow")
            return
        if mode == "target" and refusal_reason("SetTarget", self.worker.state) is not None:
            why = refusal_reason("SetTarget", self.worker.state) or ""
            self.notify(client, "Target not possible yet", why, "yellow")
            return
        self.selection.pick(p, modifier)
        if mode != "measure" and self.display_panel.follow.value:
            self._planes_through(p, except_key=key)
        self.model.changed.set()

    def _gizmo_moved(self, p: np.ndarray, client: viser.ClientHandle | None) -> None:
        if not self.may_control(client):
            self.notify(client, "View only", "Take control to move the target.", "yellow")
            self._scene_keys.pop("target", None)  # put the gizmo back on the target
            self.model.changed.set()
            return
        self.selection.set_target(p)
        if self.display_panel.follow.value:
            self._planes_through(p)
        self.model.changed.set()

    def _planes_through(self, p: np.ndarray, except_key: str = "") -> None:
        vol = self.display_volume
        if vol is None:
            return
        for plane in PLANES:
            if except_key.endswith("/" + plane):
                continue
            idx = slice_index_of(vol, plane, p)
            slider = self.display_panel.index[plane]
            if int(slider.value) != idx:
                set_value(slider, idx)

    # ------------------------------------------------------------------ refresh
    def _refresh_loop(self) -> None:
        last = 0.0
        changed, urgent = self.model.changed, self.model.urgent
        while not self._stop.is_set():
            changed.wait(self.refresh_period_s)
            wait = self.refresh_period_s - (time.monotonic() - last)
            if wait > 0:
                urgent.wait(wait)  # a state change, refusal or fault is shown at once
            urgent.clear()
            changed.clear()
            last = time.monotonic()
            if self._stop.is_set():
                break
            try:
                self.refresh()
            except Exception:
                log.exception("console refresh failed")

    def refresh(self) -> None:
        """Push the model's current state to the browsers (the UI thread calls this at ≤ 5 Hz; callable
        from any thread, one refresh at a time)."""
        with self._refresh_lock:
            self._refresh()

    def _refresh(self) -> None:
        s = self.model.snapshot()
        now = time.monotonic()
        stream = now - self._last_stream >= self.scene_stream_period_s  # the stream's turn (used if it sends)
        # The 2D side first, flushed on its own: viser's page applies a batch of GUI-only messages at once,
        # but one that also touches the 3D scene waits for the next rendered frame (seconds with software GL).
        self._notices()
        if s.volume is not None and s.volume_version != self._volume_version:
            self._volume_version = s.volume_version
            self._new_volume(s)  # (once per volume: its camera and surfaces go out with the 2D side)
        for p in self._panels:
            p.update(s)
        self.display_panel.update_measure()
        scene_jobs: list[Callable[[], Callable[[], None]]] = []
        self._refresh_preop_views(s, scene_jobs)
        live_jobs: list[Callable[[], Callable[[], None]]] = []
        self._refresh_live_views(s, live_jobs, stream)
        if self.server is not None:
            self.server.flush()
        # Then the 3D scene: its textures rendered first, then every 3D message of this refresh sent as one
        # window. Each batch that touches 3D waits in the page for a frame, and GUI batches behind it wait too
        # (an acknowledgement among them): one such batch per refresh, not a trickle of them while the
        # textures render, keeps that wait short and rare.
        sends = [job() for job in scene_jobs + live_jobs]
        if self.server is not None and (sends or stream):
            time.sleep(0.005)  # (viser's event loop sends the 2D window before the 3D block holds windows back)
        with self.server.atomic() if self.server is not None else contextlib.nullcontext():
            if s.state is State.TRACKING and not self._tracking_layout:
                # Once tracking runs, the live slices at their true pose matter more than the pre-op planes
                # (which would hide them) and the skin surface (the most expensive thing to draw, over the
                # whole view); the operator can show them again under View → Layers.
                self._tracking_layout = True
                for layer in self.TRACKING_HIDES:
                    set_value(self.display_panel.layers[layer], False)
                if s.target is not None:  # and bring the needle's neighbourhood into view
                    self.scene.frame_volume(np.asarray(s.target.target_patient, dtype=np.float64), 220.0)
            streamed = self._refresh_scene(s, stream)
            for send in sends:
                send()
        if streamed or live_jobs:
            self._last_stream = now
        self.refreshes += 1

    def _notices(self) -> None:
        now = time.monotonic()
        for n in self.model.take_notices():
            if isinstance(n, ev.Fault):
                # fatal faults always; a non-fatal one at most every 10 s per source (all are in the Log tab)
                if not n.fatal and now - self._last_fault_note.get(n.source, -1e9) < 10.0:
                    continue
                self._last_fault_note[n.source] = now
                self.notify(None, f"Fault: {n.source}", n.reason, "red" if n.fatal else "orange")
            elif isinstance(n, ev.RequestRefused):
                holder = self.control.holder
                target = None
                if holder is not None and self.server is not None:
                    target = self.server.get_clients().get(holder)
                self.notify(target, f"{n.request} refused", n.reason, "orange")

    def _new_volume(self, s: Snapshot) -> None:
        vol = crop_to_tissue(s.volume)
        self.display_volume = vol
        counts = {p: n_slices(vol, p) for p in PLANES}
        self.display_panel.set_volume_extent(counts, {p: counts[p] // 2 for p in PLANES})
        w, lv = intensity_window(vol.array)
        span = w
        for p in PLANES:
            self.slices.views[p].set_range(w, lv, span)
        ijk_c = (np.asarray(vol.shape_ijk, dtype=np.float64) - 1) / 2
        centre = vol.T_patient_voxel[:3, :3] @ ijk_c + vol.T_patient_voxel[:3, 3]
        extent = float(np.max(np.asarray(vol.shape_ijk) * vol.spacing))
        self.scene.frame_volume(centre, 1.8 * extent)
        self._render_key.clear()
        threading.Thread(target=self._body_surface, args=(vol,), name="console-surface", daemon=True).start()

    def _body_surface(self, vol: Any) -> None:
        try:
            mesh = body_surface(vol)
            self.scene.show_mesh("/preop/body", mesh, (230, 190, 170), 0.18)
            self.scene.set_visible("/preop/body", self.display_panel.show("body"))
        except Exception:
            log.exception("body surface extraction failed")

    def _lesion_surface(self, vol: Any, target: np.ndarray) -> None:
        try:
            mesh = lesion_surface(vol, target)
            self.scene.show_mesh("/preop/lesion", mesh, (255, 120, 60), 0.55)
            self.scene.set_visible("/preop/lesion", self.display_panel.show("lesion"))
        except Exception:
            log.exception("lesion surface extraction failed")

    def _marks(self, s: Snapshot) -> SliceMarks:
        target = self.selection.target
        if target is None and s.target is not None:
            target = np.asarray(s.target.target_patient)
        planned = None
        if s.plan is not None and s.plan.reachable:
            planned = (np.asarray(s.plan.entry_patient), np.asarray(s.plan.target_patient))
        e = s.estimate
        return SliceMarks(target=target, planned=planned, kinematic=kinematic_needle(s),
                          entry=None if e is None else np.asarray(e.entry_patient),
                          tip=None if e is None else np.asarray(e.tip_patient),
                          measure=self.selection.measure)

    def _refresh_preop_views(self, s: Snapshot, scene_jobs: list[Callable[[], Callable[[], None]]]) -> None:
        """Re-render the pre-op 2D views that changed; their 3D planes are queued on ``scene_jobs``."""
        vol = self.display_volume
        if vol is None:
            return
        d = self.display_panel
        marks_key = (self.selection.version, s.plan.seq if s.plan else None, s.estimate.seq if s.estimate else None,
                     s.joints.seq if s.joints else None, s.target.seq if s.target else None)
        show3d = d.show("preop")
        for plane in PLANES:
            view = self.slices.views[plane]
            idx = int(d.index[plane].value)
            key = (s.volume_version, idx, view.wl(), marks_key, show3d)
            if self._render_key.get(plane) == key:
                continue
            self._render_key[plane] = key
            pi = extract_plane(vol, plane, idx)
            self._planes[plane] = pi
            marks = self._marks(s)
            marks.title = f"{plane.upper()} {idx + 1}/{n_slices(vol, plane)}"
            w, lv = view.wl()
            view.image.image = render_slice(pi.image, pi.T_patient_pixel, window=w, level=lv, marks=marks,
                                            scale=display_scale(pi.shape[1]))
            scene_jobs.append(functools.partial(self._preop_plane_3d, plane, pi, marks, w, lv, show3d))

    def _preop_plane_3d(self, plane: str, pi: PlaneImage, marks: SliceMarks, w: float, lv: float,
                        show3d: bool) -> Callable[[], None]:
        """Render a pre-op plane's 3D texture; returns what sends it (see ``_refresh``)."""
        if not show3d and self.scene.plane_geometry(f"/preop/{plane}") is not None:
            return functools.partial(self.scene.set_plane_visible, f"/preop/{plane}", False)  # not re-sent
        rgb3d = render_slice(pi.image, pi.T_patient_pixel, window=w, level=lv, marks=marks, scale=2,
                             annotate=False)
        return functools.partial(self.scene.show_plane, f"/preop/{plane}", rgb3d, pi.T_patient_pixel, pi.shape,
                                 pickable=True, visible=show3d)

    def _refresh_live_views(self, s: Snapshot, scene_jobs: list[Callable[[], Callable[[], None]]],
                            stream: bool) -> None:
        """Re-render the live 2D views that changed; when ``stream`` (the 3D scene's turn), their planes at
        their true pose are queued on ``scene_jobs`` too."""
        d = self.display_panel
        est_key = s.estimate.seq if s.estimate else None
        for g, f in s.frames.items():
            key_name = f"live{g}"
            view: View2D | None = self.slices.views.get(key_name)
            if view is None or f.image is None:
                continue
            img = np.asarray(f.image)
            if img.ndim != 2:
                continue
            if not view.ranged:
                w0, l0 = intensity_window(img)
                view.set_range(w0, l0, w0)
            key = (s.frame_versions.get(g), view.wl(), est_key, self.selection.version, d.show("live"))
            redo_2d = self._render_key.get(key_name) != key
            redo_3d = stream and self._render_key.get(key_name + "/3d") != key
            if not (redo_2d or redo_3d):
                continue
            T = np.asarray(f.T_patient_pixel, dtype=np.float64)
            img, T, masks = display_oriented(img, T, _mask_list(f.masks, img.shape))
            marks = self._marks(s)
            marks.masks = masks
            w, lv = view.wl()
            if redo_2d:
                self._render_key[key_name] = key
                lat = 1000.0 * (f.received_at_s - f.acquired_at_s)
                marks.title = GROUP_NAMES.get(g, f"group {g}")
                marks.top_right = time.strftime("%H:%M:%S", time.localtime(f.acquired_at_s))
                conf = "" if s.estimate is None else f" · conf {s.estimate.confidence:.2f}"
                marks.bottom_left = f"latency {lat:.0f} ms{conf}"
                view.image.image = render_slice(img, T, window=w, level=lv, marks=marks,
                                                scale=display_scale(int(img.shape[1])))
            if redo_3d:
                self._render_key[key_name + "/3d"] = key
                scene_jobs.append(functools.partial(self._live_slice_3d, g, img, T, marks, w, lv, d.show("live")))

    def _live_slice_3d(self, group: int, img: np.ndarray, T: np.ndarray, marks: SliceMarks, w: float, lv: float,
                       visible: bool) -> Callable[[], None]:
        """A live slice at its true pose in 3D, cut to the needle's neighbourhood (target, estimated and
        kinematic needle): the whole slice is in the 2D view, and in 3D its background would cost frame time.
        Renders it; returns what sends it (see ``_refresh``)."""
        near = [p for p in (marks.target, marks.entry, marks.tip) if p is not None]
        if marks.kinematic is not None:
            near += list(marks.kinematic)
        img_c, T_c, (rows, cols) = crop_around(img, T, near, margin_mm=self.LIVE_3D_MARGIN_MM,
                                               min_side_mm=self.LIVE_3D_MIN_SIDE_MM)
        masks = marks.masks if isinstance(marks.masks, list) else []
        m3 = dataclasses.replace(marks, masks=[m[rows, cols] for m in masks])
        rgb = render_slice(img_c, T_c, window=w, level=lv, marks=m3, scale=2, annotate=False)
        return functools.partial(self.scene.live_slice, group, rgb, T_c, (int(img_c.shape[0]), int(img_c.shape[1])),
                                 visible)

    def _refresh_scene(self, s: Snapshot, stream: bool) -> bool:
        """The 3D scene's nodes that changed. What streams (the needles, from joint states and estimates)
        goes out only when ``stream``; the rest (picks, plan, layers) at once. True if something streamed."""
        streamed = False
        d = self.display_panel
        sc = self.scene

        def changed(name: str, key: object, stream_value: bool = False) -> bool:
            """True (and ``key`` recorded) if ``key`` differs from the last one sent. With ``stream_value`` the
            key is ``(streamed value, *rest)``: a change of the streamed value alone waits for the stream's turn."""
            old = self._scene_keys.get(name)
            if old == key:
                return False
            nonlocal streamed
            if isinstance(old, tuple) and isinstance(key, tuple) and old[1:] == key[1:] and stream_value:
                if not stream:
                    return False
                streamed = True
            self._scene_keys[name] = key
            return True

        t = self.selection.target
        adjustable = (t is not None and self.selection.mode == "target"
                      and refusal_reason("SetTarget", s.state) is None)
        if changed("gizmo", (self.selection.version, adjustable)):
            if t is not None:
                self.target_gizmo.position = (float(t[0]), float(t[1]), float(t[2]))
            self.target_gizmo.visible = adjustable
        if changed("target", (self.selection.version,)):
            sc.marker("/plan/target", t, _TARGET_RGB, 2.5, "target")
            sc.marker("/plan/entry", self.selection.entry, _ENTRY_RGB, 2.0, "entry")
            m = self.selection.measure
            for n in range(2):
                sc.marker(f"/measure/p{n}", m[n] if n < len(m) else None, (116, 192, 252), 1.5)
            sc.segments("/measure/line", np.asarray([[m[0], m[1]]]) if len(m) == 2 else None, (116, 192, 252), 2.0)
        if s.target is not None and self.display_volume is not None and changed(
                "lesion", (s.target.seq, s.volume_version)):
            threading.Thread(target=self._lesion_surface,
                             args=(self.display_volume, np.asarray(s.target.target_patient)),
                             name="console-lesion", daemon=True).start()
        if changed("registration", s.registration.seq if s.registration else None) and s.registration:
            sc.fiducials(s.registration.fiducials_patient)
        if changed("plan", (s.plan.seq if s.plan else None, d.show("plan"))):
            if s.plan is not None and s.plan.reachable and d.show("plan"):
                e, tg = np.asarray(s.plan.entry_patient), np.asarray(s.plan.target_patient)
                dvec = np.asarray(s.plan.direction_patient, dtype=np.float64)
                dvec = dvec / (np.linalg.norm(dvec) or 1.0)
                sc.segments("/plan/trajectory", np.asarray([[e - 40.0 * dvec, tg]]), (235, 90, 235), 2.5)
            else:
                sc.segments("/plan/trajectory", None, (0, 0, 0))
        kin = kinematic_needle(s)
        if changed("kinematic", (s.joints.seq if s.joints else None, s.plan.seq if s.plan else None,
                                 d.show("kinematic")), stream_value=True):
            if kin is not None and d.show("kinematic"):
                hub = kin[0] - 40.0 * (kin[1] - kin[0]) / (np.linalg.norm(kin[1] - kin[0]) or 1.0)
                sc.needle("/robot/kinematic", hub, kin[1], (60, 200, 255), tip_colour=(60, 200, 255))
            else:
                sc.needle("/robot/kinematic", None, None, (0, 0, 0))
        est = s.estimate
        if changed("estimate", (est.seq if est else None, d.show("estimate")), stream_value=True):
            if est is not None and d.show("estimate"):
                sc.needle("/live/estimate", np.asarray(est.entry_patient), np.asarray(est.tip_patient), (235, 45, 45),
                          tip_colour=(255, 220, 0), entry_colour=(235, 45, 45))
            else:
                sc.needle("/live/estimate", None, None, (0, 0, 0))
        if changed("layers", d.version):
            sc.set_visible("/preop/body", d.show("body"))
            sc.set_visible("/preop/lesion", d.show("lesion"))
            for g in range(3):
                sc.set_plane_visible(f"/live/slice{g}", d.show("live"))
                sc.set_visible(f"/live/slice{g}_frame", d.show("live"))
        return streamed


def _mask_list(masks: Any, shape: tuple[int, ...]) -> list[np.ndarray]:
    """A frame's masks as a list of bool arrays of the image's shape (others dropped)."""
    if masks is None:
        return []
    items = list(masks) if isinstance(masks, list | tuple) or (isinstance(masks, np.ndarray) and masks.ndim == 3) \
        else [masks]
    out = []
    for m in items:
        a = np.asarray(getattr(m, "mask", m))
        if a.shape == tuple(shape):
            out.append(a.astype(bool))
    return out


_SHORTCUTS_HTML = (
    "<div style='font-size:12px;color:#c9d1d9'><b>Keyboard</b><table style='font-size:12px'>"
    "<tr><td><kbd>Esc</kbd> / <kbd>Shift+E</kbd></td><td style='color:#f85149'>EMERGENCY STOP</td></tr>"
    "<tr><td><kbd>N</kbd></td><td>next guided step</td></tr>"
    "<tr><td><kbd>Space</kbd></td><td>pause / resume tracking</td></tr>"
    "<tr><td><kbd>I</kbd> / <kbd>R</kbd></td><td>insert step / retract</td></tr>"
    "<tr><td><kbd>T</kbd> / <kbd>Y</kbd> / <kbd>M</kbd></td><td>click sets target / entry / measure</td></tr>"
    "<tr><td><kbd>Ctrl+K</kbd></td><td>command palette</td></tr></table></div>")
