"""Iso-surfaces, the operator's picks, control arbitration and the event model (no browser)."""

from __future__ import annotations

import numpy as np
import pytest

from console.panels.status import steps_html
from console.ui.control import ControlArbiter
from console.ui.model import ConsoleModel, kinematic_needle
from console.ui.selection import Selection
from console.ui.surface import body_surface, lesion_surface, surface_nets
from console.worker import State
from console.worker import events as ev
from tracker_core.volume import Volume


def test_surface_nets_sphere_is_closed_round_and_outward() -> None:
    k, j, i = np.meshgrid(*(np.arange(24),) * 3, indexing="ij")
    c = np.array([11.5, 12.0, 10.7])
    f = -np.sqrt((i - c[0]) ** 2 + (j - c[1]) ** 2 + (k - c[2]) ** 2)
    v, t = surface_nets(f, -7.0)
    r = np.linalg.norm(v - c, axis=1)
    assert np.all(np.abs(r - 7.0) < 0.3)
    edges = {tuple(sorted(e)) for tri in t for e in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[0], tri[2]))}
    assert len(v) - len(edges) + len(t) == 2  # Euler characteristic of a sphere
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    assert np.all(np.einsum("ij,ij->i", n, v[t].mean(axis=1) - c) > 0)
    with pytest.raises(ValueError, match="3D field"):
        surface_nets(np.zeros((4, 4)), 0.5)


def test_body_and_lesion_surfaces_in_patient_mm() -> None:
    k, j, i = np.meshgrid(np.arange(40), np.arange(40), np.arange(40), indexing="ij")
    a = np.full((40, 40, 40), 5.0, dtype=np.float32)
    a[(i - 20) ** 2 + (j - 20) ** 2 + (k - 20) ** 2 < 15 ** 2] = 600.0
    a[(i - 24) ** 2 + (j - 20) ** 2 + (k - 20) ** 2 < 4 ** 2] = 150.0  # a dark lesion
    vol = Volume.from_axes(a, (-40.0, -40.0, -40.0), (2.0, 2.0, 2.0))
    body = body_surface(vol, step=2)
    assert not body.empty
    assert np.allclose(np.median(np.linalg.norm(body.vertices, axis=1)), 30.0, atol=3.0)  # 15 voxels × 2 mm
    lesion = lesion_surface(vol, np.array([8.0, 0.0, 0.0]))
    assert not lesion.empty
    centre = lesion.vertices.mean(axis=0)
    assert np.allclose(centre, [8.0, 0.0, 0.0], atol=2.0)
    assert lesion.vertices[:, 0].max() - lesion.vertices[:, 0].min() < 20.0
    assert lesion_surface(vol, np.array([500.0, 0.0, 0.0])).empty  # seed outside the volume


def test_selection_modes_and_measurement() -> None:
    s = Selection()
    assert s.pick([1, 2, 3]) == "target" and np.allclose(s.target, [1, 2, 3])  # type: ignore[arg-type]
    assert s.pick([4, 5, 6], modifier="shift") == "entry" and np.allclose(s.entry, [4, 5, 6])  # type: ignore
    s.mode = "measure"
    s.pick([0, 0, 0])
    assert s.measured_mm() is None
    s.pick([3, 4, 0])
    assert s.measured_mm() == pytest.approx(5.0)
    s.pick([9, 9, 9])  # a third point starts a new measurement
    assert len(s.measure) == 1
    with pytest.raises(ValueError, match="target: expected 3 finite"):
        s.set_target([1.0, float("nan"), 0.0])
    with pytest.raises(ValueError, match="pick mode"):
        s.mode = "lasso"  # type: ignore[assignment]


def test_one_browser_controls() -> None:
    c = ControlArbiter()
    assert c.offer(1) and not c.offer(2)
    assert c.is_controller(1) and not c.is_controller(2) and c.is_controller(None)
    assert c.take(2) == 1 and c.is_controller(2) and not c.is_controller(1)
    assert not c.release(1) and c.release(2) and c.holder is None


def test_model_keeps_latest_frame_per_group_and_history() -> None:
    m = ConsoleModel()
    m.on_event(ev.StateChanged(old="idle", new="connected", seq=1))
    for n in range(3):
        m.on_event(ev.FrameReceived(group=1, acquired_at_s=n, received_at_s=n + 0.1, T_patient_pixel=np.eye(4).tolist(),
                                    image=np.full((4, 4), n), seq=2 + n))
    m.on_event(ev.NeedleEstimate(entry_patient=[0, 0, 0], tip_patient=[0, 0, 10], axis_patient=[0, 0, 1],
                                 confidence=0.9, movement="advancing", tip_to_target_mm=12.0, processing_ms=5.0))
    m.on_event(ev.RequestRefused(request="Plan", reason="choose a target first"))
    m.on_event(ev.FinalApproach(decision="look again", reason="tip not yet confirmed (1 of the 3 estimates needed)"))
    # A refined-only update: group 0 carries the refined plane, so the frame lands in the refined view (2)
    # and the entry view keeps nothing from it.
    m.on_event(ev.FrameReceived(group=0, acquired_at_s=9, received_at_s=9.1, T_patient_pixel=np.eye(4).tolist(),
                                image=np.full((4, 4), 9), role=2, seq=9))
    s = m.snapshot()
    assert s.state is State.CONNECTED
    assert s.frame_versions[1] == 3 and int(s.frames[1].image[0, 0]) == 2
    assert 0 not in s.frames and int(s.frames[2].image[0, 0]) == 9
    assert s.history_tip_to_target_mm == (12.0,)
    assert any("Plan refused" in line.text and line.level == "warn" for line in s.log)
    # The final approach's decisions reach the operator's log with their reason.
    assert any(line.text == "final approach: look again (tip not yet confirmed (1 of the 3 estimates needed))"
               for line in s.log)
    notices = m.take_notices()
    assert len(notices) == 1 and m.take_notices() == []
    assert kinematic_needle(s) is None
    m.on_event(ev.PlanReady(reachable=True, reason="", q_steps=[1], entry_patient=[0, 0, 0], target_patient=[0, 0, 50],
                            direction_patient=[0, 0, 2], rounding_error_mm=0.1))
    m.on_event(ev.JointState(q_steps=[1], moving=False, supply_kPa=600.0))
    assert kinematic_needle(m.snapshot()) is None  # no FK and no insertion depth: unknown, not guessed


def test_steps_say_what_is_done_next_and_why_not() -> None:
    html = steps_html(State.VOLUME_ACQUIRED)
    assert html.count("✓") == 2 and "▶" in html and "Register robot" in html
    assert "not yet: register the robot first" in html
    assert "✓" not in steps_html(State.EMERGENCY)
