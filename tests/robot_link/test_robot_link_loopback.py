"""The real client against the real simulated controller on loopback: commands, refusals, EMERGENCY, watchdog."""

from __future__ import annotations

import threading
import time

import numpy as np
import pyigtl
import pytest
from robot_link_helpers import FAST_HZ, drive_to, registration_of, target_pose_patient

from robot_link import (
    STATES,
    LinkEvent,
    RobotClient,
    RobotDisconnected,
    RobotRefused,
    SimController,
    SimControllerConfig,
    needle_from_truth,
)
from tracker_core.geometry import transform_points


def refused(fn: object, *args: object) -> RobotRefused:
    with pytest.raises(RobotRefused) as ei:
        fn(*args)  # type: ignore[operator]
    return ei.value


def test_joint_state_and_current_position_stream_without_asking(client: RobotClient, controller: SimController) -> None:
    seen: list[float] = []
    unsub = client.subscribe("JOINT_STATE", lambda js: seen.append(js.received_at))
    deadline = time.monotonic() + 3.0
    while len(seen) < 4 and time.monotonic() < deadline:
        time.sleep(0.02)
    unsub()
    assert len(seen) >= 4
    js = client.joint_state
    assert js is not None and js.q == (0,) * 6 and js.supply_kPa == 650.0 and not js.moving
    T = client.current_position
    assert T is not None  # robot frame before registration: FK of q = 0
    np.testing.assert_allclose(T, controller.robot.guide_pose_steps([0] * 6), atol=1e-4)


def test_full_workflow_every_command(client: RobotClient, controller: SimController) -> None:
    st = client.set_state("CALIBRATION")
    assert (st.state, st.ok, st.frame) == ("CALIBRATION", True, "robot")
    st = client.send_registration(registration_of(controller))
    assert st.ok and st.frame == "patient"
    assert client.set_state("PLANNING").state == "PLANNING"
    assert client.set_state("TARGETING").state == "TARGETING"
    target_robot = [5.0, 3.0, 120.0]
    st, reach = client.send_target(target_pose_patient(controller, target_robot, [0.1, 0.0, 1.0]))
    assert st.ok
    np.testing.assert_allclose(reach[:3, 3], transform_points(controller.T_patient_robot_true, target_robot), atol=0.6)
    st = client.set_state("MOVE_TO_TARGET")
    assert st.state == "MOVE_TO_TARGET"
    client.wait_until_idle(10.0)
    q = client.joint_state.q  # type: ignore[union-attr]
    assert q[-1] == 0 and any(q[:5])  # guide positioned, needle not yet in
    assert client.insert(20.0).ok
    js = client.wait_until_idle(10.0)
    assert js.q[-1] == q[-1] + 80
    assert client.insert(-5.0).ok
    assert client.wait_until_idle(10.0).q[-1] == q[-1] + 60
    # CURRENT_POSITION is now in the patient frame: the believed guide pose.
    time.sleep(0.15)
    T = client.current_position
    expected = controller.T_patient_robot_true @ controller.robot.guide_pose_steps(client.joint_state.q)  # type: ignore[union-attr]
    np.testing.assert_allclose(T, expected, atol=1e-3)
    new_q = list(js.q)
    new_q[0] += 8
    assert client.move_joints(new_q).ok
    assert client.wait_until_idle(10.0).q == tuple(new_q)
    assert client.send_needle_pose(expected).ok
    assert len(controller.needle_log) == 1
    assert client.rereference([0, 0, 0, 0, 0, 0]).ok
    assert controller.truth().q_believed == (0,) * 6 and controller.truth().q_real == tuple(new_q)
    assert client.set_state("MANUAL").state == "MANUAL"
    assert client.set_state("STOP").state == "STOP"
    assert client.set_state("START_UP").state == "START_UP"


def test_wrong_state_refusals_change_nothing(client: RobotClient, controller: SimController) -> None:
    e = refused(client.set_state, "TARGETING")  # START_UP → TARGETING is not a transition
    assert e.reason == "wrongState" and e.status["state"] == "START_UP"
    assert refused(client.move_joints, [1, 0, 0, 0, 0, 0]).reason == "wrongState"
    assert refused(client.insert, 5.0).reason == "wrongState"
    assert refused(client.send_registration, np.eye(4)).reason == "wrongState"  # only in CALIBRATION
    assert refused(client.send_target, np.eye(4)).reason == "wrongState"  # only in TARGETING
    client.set_state("CALIBRATION")
    assert refused(client.set_state, "PLANNING").reason == "notRegistered"
    assert refused(client.set_state, "MOVE_TO_TARGET").reason == "wrongState"
    assert controller.state == "CALIBRATION" and controller.truth().q_believed == (0,) * 6


def test_out_of_limits_refused_never_clipped(client: RobotClient, controller: SimController) -> None:
    client.set_state("MANUAL")
    e = refused(client.move_joints, [201, 0, 0, 0, 0, 0])
    assert e.reason == "outOfLimits" and "lateral_x" in e.status["detail"]
    assert refused(client.move_joints, [0, 0, 0, 0, 0, -4]).reason == "outOfLimits"
    assert refused(client.insert, 150.0).reason == "outOfLimits"
    assert refused(client.rereference, [0, 0, 0, 61 * 2, 0, 0]).reason == "outOfLimits"
    time.sleep(0.05)
    assert controller.truth().q_believed == (0,) * 6 and not controller.bank.moving


def test_unreachable_target_answers_nearest_reachable_pose(client: RobotClient, controller: SimController) -> None:
    drive_to(client, controller, "TARGETING")
    e = refused(client.send_target, target_pose_patient(controller, [80.0, 0.0, 100.0], [0.0, 0.0, 1.0]))
    assert e.reason == "unreachable" and "lateral_x" in e.status["detail"]
    reach = np.asarray(e.status["reachable_target"])
    reach_robot = np.linalg.inv(controller.T_patient_robot_true) @ reach
    # The nearest pose within the limits tilts the needle (yaw) to get closer than the slide alone (30 mm).
    miss = float(np.linalg.norm(reach_robot[:3, 3] - [80.0, 0.0, 100.0]))
    assert 1.0 < miss < 30.0
    assert refused(client.set_state, "MOVE_TO_TARGET").reason == "wrongState"  # nothing was accepted


def test_unknown_commands_and_device_names_are_refused(client: RobotClient, controller: SimController) -> None:
    assert refused(client.send_raw, "FOO", pyigtl.StringMessage("x")).reason == "unknownCommand"
    e = refused(client.send_raw, "CMD", pyigtl.StringMessage("DANCE"))
    assert e.reason == "unknownCommand" and "DANCE" in e.status["detail"]
    e = refused(client.send_raw, "CMD", pyigtl.TransformMessage(np.eye(4)))
    assert e.reason == "unknownCommand" and "STRING" in e.status["detail"]
    client.set_state("MANUAL")
    for body in ("not json", '{"q": [1, 2], "unit": "steps"}', '{"q": [0,0,0,0,0,0], "unit": "mm"}',
                 '{"q": [0.5,0,0,0,0,0], "unit": "steps"}'):
        assert refused(client.send_raw, "JOINTS", pyigtl.StringMessage(body)).reason == "unknownCommand"
    assert refused(client.send_raw, "INSERT", pyigtl.StringMessage('{"depth_mm": "deep"}')).reason == "unknownCommand"
    assert refused(client.send_raw, "SIM", pyigtl.StringMessage('{"inject": "meteor"}')).reason == "unknownCommand"
    assert controller.state == "MANUAL"


@pytest.mark.parametrize("state", STATES)
def test_emergency_from_every_state_holds_until_start_up(
    client: RobotClient, controller: SimController, state: str
) -> None:
    drive_to(client, controller, state)
    assert controller.state == state
    st = client.emergency()
    assert st.state == "EMERGENCY" and st.ok and not st.moving
    for fn, arg in ((client.set_state, "CALIBRATION"), (client.set_state, "MANUAL"), (client.insert, 1.0),
                    (client.rereference, [0] * 6), (client.move_joints, [0] * 6)):
        assert refused(fn, arg).reason == "emergency"
    assert client.emergency().state == "EMERGENCY"  # accepted again
    assert client.set_state("START_UP").state == "START_UP"
    assert client.set_state("MANUAL").ok


def test_emergency_stops_motion_at_once_even_while_another_command_waits() -> None:
    with SimController(SimControllerConfig(port=0, step_rate_loaded_hz=20.0, step_rate_unloaded_hz=20.0)) as ctl, \
            RobotClient(port=ctl.port) as c:
        c.set_state("MANUAL")
        c.move_joints([200, 0, 0, 0, 0, 0])  # 10 s at 20 Hz
        c.wait_for_joint_state(lambda js: js.q[0] >= 2, 3.0)
        # While moving: new set-points, insertion, re-referencing and state changes are refused as busy.
        assert refused(c.move_joints, [0] * 6).reason == "busy"
        assert refused(c.insert, 1.0).reason == "busy"
        assert refused(c.rereference, [0] * 6).reason == "busy"
        assert refused(c.set_state, "CALIBRATION").reason == "busy"
        results: list[object] = []
        # A command in flight on another thread must not delay EMERGENCY.
        t = threading.Thread(target=lambda: results.append(c.sim_truth()))
        t.start()
        st = c.emergency()
        t.join(5.0)
        assert st.state == "EMERGENCY" and not st.moving
        q_stop = ctl.truth().q_believed[0]
        time.sleep(0.3)
        assert ctl.truth().q_believed[0] == q_stop < 200
        assert results  # the concurrent command completed too


def test_watchdog_fires_when_the_controller_goes_silent(controller: SimController) -> None:
    events: list[LinkEvent] = []
    got = {k: threading.Event() for k in ("silent", "restored")}

    def on_event(ev: LinkEvent) -> None:
        events.append(ev)
        if ev.kind in got:
            got[ev.kind].set()

    with RobotClient(port=controller.port, watchdog_s=0.5) as client:  # the contract's 0.5 s
        client.subscribe("event", on_event)
        assert client.sim_inject("disconnect", duration_s=1.2).ok
        assert got["silent"].wait(3.0), events
        assert not client.link_ok
        with pytest.raises(RobotDisconnected):
            client.set_state("MANUAL")
        assert got["restored"].wait(5.0), events
        assert client.link_ok
        assert [e.kind for e in events if e.kind != "connected"][:2] == ["silent", "restored"]
        assert client.set_state("MANUAL").ok


def test_closed_link_is_reported(client: RobotClient, controller: SimController) -> None:
    closed = threading.Event()
    client.subscribe("event", lambda ev: closed.set() if ev.kind == "closed" else None)
    client.sim_inject("disconnect", duration_s=0.2, close=True)
    assert closed.wait(3.0)
    with pytest.raises(RobotDisconnected):
        client.set_state("MANUAL")
    time.sleep(0.3)  # the controller listens again
    # EMERGENCY reconnects by itself; afterwards the client works as before.
    assert client.emergency().state == "EMERGENCY"
    assert client.set_state("START_UP").ok and client.link_ok


def test_second_client_may_only_listen(client: RobotClient, controller: SimController) -> None:
    with RobotClient(port=controller.port) as listener:
        listener.wait_for_joint_state(lambda js: True, 2.0)
        assert listener.status is not None and listener.status.reason == "busy"
        assert refused(listener.set_state, "MANUAL").reason == "busy"
        assert listener.sim_truth().q_real == (0,) * 6  # the simulator-only channel is open to listeners
        seen = threading.Event()
        listener.subscribe("STATUS", lambda st: seen.set() if st.state == "MANUAL" else None)
        client.set_state("MANUAL")
        assert seen.wait(2.0)  # listeners see state changes


def test_truth_reports_the_real_needle_in_patient_frame(client: RobotClient, controller: SimController) -> None:
    client.set_state("MANUAL")
    client.move_joints([20, -8, 4, 10, -6, 120])
    client.wait_until_idle(10.0)
    tr = client.sim_truth()
    local = controller.truth()
    assert tr.q_real == local.q_real == (20, -8, 4, 10, -6, 120)
    np.testing.assert_allclose(tr.T_patient_guide, local.T_patient_guide, atol=1e-9)
    tip, d = needle_from_truth(tr.to_json())
    q_mm = controller.robot.from_steps(tr.q_real)
    tip_true = transform_points(controller.T_patient_robot_true, controller.robot.needle_tip(q_mm))
    np.testing.assert_allclose(tip, tip_true)
    assert np.linalg.norm(d) == pytest.approx(1.0)
    np.testing.assert_allclose(tr.fiducials_patient_mm,
                               transform_points(controller.T_patient_robot_true,
                                                controller.model_config.fiducials_robot_mm))


def test_real_step_rate_is_bounded_by_the_config() -> None:
    # 30 Hz unloaded: after ~0.5 s a 200-step move has made at most ~0.6 s worth of steps.
    with SimController(SimControllerConfig(port=0)) as ctl, RobotClient(port=ctl.port) as c:
        c.set_state("MANUAL")
        t0 = time.monotonic()
        c.move_joints([200, 0, 0, 0, 0, 0])
        js = c.wait_for_joint_state(lambda js: js.q[0] >= 10, 3.0)
        elapsed = time.monotonic() - t0
        assert js.moving
        assert js.q[0] <= 30.0 * elapsed + 2  # never faster than the configured rate
        c.emergency()


def test_fast_fixture_rates_are_used(controller: SimController) -> None:
    assert all(j.rate_hz == FAST_HZ for j in controller.bank.joints)


def test_non_rigid_registration_is_refused(client: RobotClient, controller: SimController) -> None:
    client.set_state("CALIBRATION")
    sheared = np.eye(4)
    sheared[0, 1] = 0.2
    e = refused(client.send_raw, "CLB", pyigtl.TransformMessage(sheared))
    assert e.reason == "unknownCommand" and "rigid" in e.status["detail"]
    assert refused(client.set_state, "PLANNING").reason == "notRegistered"  # nothing was stored


def test_targets_in_the_robot_frame_before_registration() -> None:
    cfg = SimControllerConfig(port=0, step_rate_loaded_hz=FAST_HZ, step_rate_unloaded_hz=FAST_HZ,
                              require_registration=False)
    with SimController(cfg) as ctl, RobotClient(port=ctl.port) as c:
        c.set_state("CALIBRATION")
        assert c.set_state("PLANNING").frame == "robot"
        c.set_state("TARGETING")
        T = np.eye(4)
        T[:3, 3] = [4.0, -2.0, 110.0]
        st, reach = c.send_target(T)
        assert st.ok and st.frame == "robot"
        np.testing.assert_allclose(reach[:3, 3], T[:3, 3], atol=0.5)


def test_garbage_on_the_wire_drops_only_that_connection(controller: SimController) -> None:
    import socket

    s = socket.create_connection(("127.0.0.1", controller.port))
    s.sendall(b"\x00\x01" + b"X" * 56 + b"\xff" * 16)  # a header claiming an absurd body size
    s.settimeout(0.5)
    closed = False
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        try:
            if not s.recv(65536):
                closed = True  # the controller hung up on the bad stream
                break
        except TimeoutError:
            continue
        except OSError:
            closed = True
            break
    s.close()
    assert closed
    with RobotClient(port=controller.port) as c:
        assert c.set_state("MANUAL").ok
