"""The console's wiring without a browser: requests through ConsoleApp, events back into the panels, a click
ray on a slice plane picking the target, an unreachable plan showing its reason, viewers refused."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from console.panels.base import set_value
from console.ui import ConsoleApp
from console.worker import ProcedureWorker, State
from console.worker import requests as rq
from tests.browser.procedure_double import ProcedureDouble


class _FakeClient:
    """Stands in for a browser's ClientHandle (an id and a notification sink): the only fake, because a
    second real browser is what tests/browser does."""

    def __init__(self, client_id: int) -> None:
        self.client_id = client_id
        self.notes: list[tuple[str, str]] = []

    def add_notification(self, title: str, body: str, **_: Any) -> None:
        self.notes.append((title, body))


@pytest.fixture()
def app() -> Iterator[tuple[ConsoleApp, ProcedureWorker, ProcedureDouble]]:
    double = ProcedureDouble(seed=2)
    worker = ProcedureWorker(double, synchronous=True)
    a = ConsoleApp(worker, refresh_hz=50.0).start()
    try:
        yield a, worker, double
    finally:
        a.stop()
        worker.stop()


def _wait(cond: Any, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert cond()


def test_next_steps_pick_and_unreachable_plan(app: tuple[ConsoleApp, ProcedureWorker, ProcedureDouble]) -> None:
    a, worker, double = app
    for _ in range(3):
        a.next_step(None)  # Connect, AcquireVolume, Register (synchronous worker: done on return)
    assert worker.state is State.REGISTERED
    a.refresh()
    assert "REGISTERED" in a.status.badge.content
    assert "RMS" in a.registration_panel.info.content
    assert a.display_volume is not None
    # a click ray straight down onto the axial plane above the lesion picks a point on that plane
    _wait(lambda: a.scene.plane_geometry("/preop/axial") is not None)
    geo = a.scene.plane_geometry("/preop/axial")
    assert geo is not None
    z = geo[0][2, 3]
    lesion = double.lesion_center
    hit = a.scene.pick_ray("/preop/axial", np.array([lesion[0], lesion[1], z + 200.0]), np.array([0.0, 0.0, -1.0]),
                           None)
    assert hit is not None and np.allclose(hit, [lesion[0], lesion[1], z])
    assert np.allclose(a.selection.target, hit)  # type: ignore[arg-type]
    a.refresh()
    assert a.target_gizmo.visible and np.allclose(a.target_gizmo.position, hit)  # adjustable by dragging
    a._gizmo_moved(hit + np.array([1.0, 0.0, 0.0]), None)
    assert np.allclose(a.selection.target, hit + np.array([1.0, 0.0, 0.0]))  # type: ignore[arg-type]
    a.selection.set_target(hit)
    # window/level: a narrower window re-renders the axial view with more contrast
    a.refresh()
    view = a.slices.views["axial"]
    before = np.asarray(view.image.image).copy()
    set_value(view.window, float(view.window.value) / 4.0)
    a.refresh()
    after = np.asarray(view.image.image)
    assert after.shape == before.shape and float(after.std()) > float(before.std())
    # the other two planes moved through the pick
    assert a.display_panel.index["coronal"].value != 0
    # an entry far off the robot's axis: the plan is refused with the reason, shown in the plan panel
    a.selection.set_entry(lesion + np.array([0.0, 0.0, 60.0]))
    a.next_step(None)  # SetTarget with that entry
    a.next_step(None)  # Plan
    assert worker.state is State.TARGET_SET
    a.refresh()
    assert "NO" in a.plan_panel.info.content and "joint limit" in a.plan_panel.info.content
    assert "Plan refused" in " ".join(line.text for line in a.model.snapshot().log)


def test_viewer_requests_are_not_sent(app: tuple[ConsoleApp, ProcedureWorker, ProcedureDouble]) -> None:
    a, worker, _ = app
    assert a.server is not None and a.server.get_host() == "127.0.0.1"  # loopback only by default
    a.control.take(7)
    viewer = _FakeClient(8)
    assert not a.submit(rq.Connect(), viewer)  # type: ignore[arg-type]
    assert worker.state is State.IDLE
    assert viewer.notes and viewer.notes[0][0] == "View only" and "browser 7 has control" in viewer.notes[0][1]
    a.emergency(viewer)  # type: ignore[arg-type]  # EMERGENCY is for everyone
    assert worker.state is State.EMERGENCY


@contextlib.contextmanager
def _tracking(scene_stream_hz: float) -> Iterator[tuple[ConsoleApp, ProcedureWorker, ProcedureDouble]]:
    """A console (synchronous worker, 50 Hz refresh) taken through the guided flow into TRACKING."""
    double = ProcedureDouble(seed=2)
    worker = ProcedureWorker(double, synchronous=True)
    a = ConsoleApp(worker, refresh_hz=50.0, scene_stream_hz=scene_stream_hz).start()
    try:
        for _ in range(3):
            a.next_step(None)
        a.refresh()
        a.selection.set_target(double.lesion_center)
        for _ in range(5):  # SetTarget, Plan, Move, InitialInsert, StartTracking
            a.next_step(None)
        assert worker.state is State.TRACKING
        yield a, worker, double
    finally:
        a.stop()
        worker.stop()


def test_tracking_streams_the_3d_scene_at_its_own_rate() -> None:
    """While tracking, the 2D live views follow every frame but the 3D scene's live slices go out at ≤
    ``scene_stream_hz``, cut to the needle's neighbourhood; the pre-op planes
    and the skin surface are hidden when tracking starts."""
    with _tracking(1e-4) as (a, worker, _):
        sent_3d: list[tuple[int, tuple[int, int]]] = []
        real_live_slice = a.scene.live_slice

        def counting_live_slice(group: int, rgb: np.ndarray, T: np.ndarray, shape: tuple[int, int],
                                vis: bool) -> None:
            sent_3d.append((group, shape))
            real_live_slice(group, rgb, T, shape, vis)

        a.scene.live_slice = counting_live_slice  # type: ignore[method-assign]
        images_2d = set()
        for _ in range(12):
            worker.step()
            a.refresh()
            images_2d.add(np.asarray(a.slices.views["live2"].image.image).tobytes())
        assert len(images_2d) >= 4  # the 2D refined view changed with the frames
        assert sent_3d == []  # ... while the 3D scene's turn (once per 10^4 s, used before tracking) did not come
        a.scene_stream_period_s = 0.0  # now every refresh is the stream's turn
        a.refresh()
        groups = sorted(g for g, _ in sent_3d)
        assert groups and groups == sorted(set(groups)), sent_3d  # each live slice once
        snap = a.model.snapshot()
        for g, shape in sent_3d:
            full = np.asarray(snap.frames[g].image).shape
            assert shape[0] * shape[1] < full[0] * full[1], (g, shape, full)  # cut to the needle, not whole
        assert not a.display_panel.show("preop") and not a.display_panel.show("body")
        assert a.display_panel.show("live") and a.display_panel.show("lesion")


def test_a_refresh_sends_its_3d_messages_as_one_block_and_moves_needles_in_place() -> None:
    """viser's page draws a frame before it applies a batch that touches the 3D scene, and a GUI batch behind
    such a batch waits with it: so every 3D message of a refresh is queued inside one atomic block (one
    window), and a needle that only moved is updated in place, not added again."""
    with _tracking(1e-4) as (a, worker, _):
        assert a.server is not None
        ws = a.server._websock_server  # viser's message buffer: the only way to see windows without a browser
        buffer = ws.get_message_buffer()
        queued: list[tuple[str, str, bool]] = []
        real_queue = ws.queue_message

        def recording_queue(message: Any) -> None:
            queued.append((type(message).__name__, str(getattr(message, "name", "")), buffer.atomic_counter > 0))
            real_queue(message)

        ws.queue_message = recording_queue  # type: ignore[method-assign]
        a.scene_stream_period_s = 0.0
        streamed: list[tuple[str, str, bool]] = []
        for _ in range(6):
            worker.step()
            queued.clear()
            a.refresh()
            scene = [q for q in queued if not q[0].startswith(("Gui", "Notification", "RemoveNotification"))]
            assert scene, queued  # the stream's turn: the live slices and needles went out ...
            assert all(inside for _, _, inside in scene), [q for q in scene if not q[2]]  # ... in one block
            gui = [q for q in queued if q[0].startswith("Gui")]
            assert gui and not all(inside for _, _, inside in gui)  # (the 2D side went out before it)
            streamed += scene
        needle = [q for q in streamed if q[1].startswith(("/live/estimate", "/robot/kinematic"))]
        moved = [q for q in needle if q[0] in ("SceneNodeUpdateMessage", "SetPositionMessage")]
        assert moved, sorted(set(streamed))  # the needles moved in these refreshes ...
        adds = [q[1] for q in needle if q[0] in ("LineSegmentsMessage", "IcosphereMessage")]
        assert len(adds) == len(set(adds)), adds  # ... in place: each node added once (when it first appears)


def test_a_tracking_click_is_acknowledged_at_once_and_says_when_it_waits_for_the_robot() -> None:
    """The acknowledgement is written by the click's own callback (not at the next UI refresh) and, while the
    robot moves, says that the request waits for the needle's current motion."""
    from types import SimpleNamespace

    from console.worker import events as ev

    def click(button: Any) -> None:  # viser's click callbacks, run on an event loop of their own (in a thread:
        for cb in button._impl.update_cb:  # this one may hold a running loop, e.g. Playwright's)
            t = threading.Thread(target=asyncio.run, args=(cb(SimpleNamespace(client=None)),))
            t.start()
            t.join(10.0)

    with _tracking(1e-4) as (a, worker, _):
        panel = a.tracking_panel
        a.model.on_event(ev.JointState(q_steps=[0, 0, 0, 0, 0], moving=True, supply_kPa=600.0))
        a.refresh()
        click(panel.pause)
        assert "Pause requested" in panel.ack.content
        assert "after the needle's current motion" in panel.ack.content
        assert worker.state is State.PAUSED  # (the synchronous worker takes it at once)
        a.model.on_event(ev.JointState(q_steps=[0, 0, 0, 0, 0], moving=False, supply_kPa=600.0))
        a.refresh()
        click(panel.start)
        assert "Resume tracking requested" in panel.ack.content
        assert "after the needle" not in panel.ack.content


def test_the_robot_panel_flags_a_supply_below_the_procedures_minimum() -> None:
    """The joint-state card shows the supply; below the minimum the procedure moves at, it says so in red (the
    events' sequence numbers as the worker would give them, past the double's own)."""
    from console.worker import events as ev

    with _tracking(1e-4) as (a, _, _):
        a.model.on_event(ev.JointState(seq=10**6, q_steps=[0, 0, 0, 0, 0], moving=False, supply_kPa=650.0,
                                       supply_min_kPa=585.0))
        a.refresh()
        assert "650 kPa" in a.robot_panel.info.content and "LOW" not in a.robot_panel.info.content
        a.model.on_event(ev.JointState(seq=10**6 + 1, q_steps=[0, 0, 0, 0, 0], moving=False, supply_kPa=400.0,
                                       supply_min_kPa=585.0))
        a.refresh()
        assert "400 kPa: LOW" in a.robot_panel.info.content and "no motion below 585 kPa" in a.robot_panel.info.content
