"""Interoperability: pyigtl's own OpenIGTLinkClient / OpenIGTLinkServer, used directly, against our peers."""

from __future__ import annotations

import json
import signal
import threading
import time
from collections.abc import Iterator

import numpy as np
import pyigtl
import pytest

from robot_link import RobotClient, RobotRefused, SimController


def _wait(client: pyigtl.OpenIGTLinkClient, name: str, timeout: float = 3.0) -> pyigtl.MessageBase:
    msg = client.wait_for_message(name, timeout=timeout)
    assert msg is not None, f"no {name} within {timeout} s"
    return msg


def test_pyigtl_client_drives_our_controller(controller: SimController) -> None:
    peer = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=controller.port)
    try:
        js = json.loads(_wait(peer, "JOINT_STATE").string)
        assert js["unit"] == "steps" and js["q"] == [0] * 6
        pos = _wait(peer, "CURRENT_POSITION")
        np.testing.assert_allclose(pos.matrix, controller.robot.guide_pose_steps([0] * 6), atol=1e-4)

        peer.send_message(pyigtl.StringMessage("MANUAL", device_name="CMD_7"))
        assert _wait(peer, "ACK_7").string == "MANUAL"
        st = json.loads(_wait(peer, "STATUS").string)
        assert st["state"] == "MANUAL" and st["ok"] is True and st["frame"] == "robot"

        peer.send_message(pyigtl.StringMessage(json.dumps({"q": [12, 0, 0, 0, 0, 0], "unit": "steps"}),
                                               device_name="JOINTS_8"))
        _wait(peer, "ACK_8")
        assert json.loads(_wait(peer, "STATUS").string)["ok"] is True
        deadline = time.monotonic() + 3.0
        while controller.truth().q_believed[0] != 12 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert controller.truth().q_believed[0] == 12

        peer.send_message(pyigtl.StringMessage("hello", device_name="BOGUS"))  # no id: refused, not ignored
        st = json.loads(_wait(peer, "STATUS").string)
        assert st["ok"] is False and st["reason"] == "unknownCommand"

        peer.send_message(pyigtl.StringMessage(json.dumps({"truth": True}), device_name="SIM_9"))
        _wait(peer, "ACK_9")
        truth = json.loads(_wait(peer, "TRUTH").string)
        assert truth["q_real"][0] == 12 and len(truth["fiducials_patient_mm"]) == 6
    finally:
        peer.stop()


@pytest.fixture()
def pyigtl_server() -> Iterator[pyigtl.OpenIGTLinkServer]:
    # pyigtl's server installs SIGINT/SIGTERM handlers; put the previous ones back afterwards.
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    server = pyigtl.OpenIGTLinkServer(port=0, local_server=True)
    try:
        yield server
    finally:
        server.stop()
        for s, h in saved.items():
            signal.signal(s, h)


def test_our_client_talks_to_a_pyigtl_server(pyigtl_server: pyigtl.OpenIGTLinkServer) -> None:
    """A minimal controller written with pyigtl's server: our client's handshake and typed refusals work."""
    server = pyigtl_server
    port = server.server_address[1]
    stop = threading.Event()
    state = {"state": "START_UP"}

    def status(ok: bool, reason: str | None = None, **extra: object) -> pyigtl.StringMessage:
        body = {"state": state["state"], "ok": ok, "reason": reason, "frame": "robot", "moving": False, **extra}
        return pyigtl.StringMessage(json.dumps(body), device_name="STATUS")

    def controller_loop() -> None:
        last_js = 0.0
        while not stop.is_set():
            now = time.time()
            if now - last_js > 0.1:
                js = {"q": [1, 2, 3, 4, 5, 6], "unit": "steps", "moving": False, "supply_kPa": 600.0, "t": now}
                server.send_message(pyigtl.StringMessage(json.dumps(js), device_name="JOINT_STATE"), wait=False)
                last_js = now
            for msg in server.get_latest_messages():
                _, _, ident = msg.device_name.partition("_")
                server.send_message(pyigtl.StringMessage(msg.string, device_name=f"ACK_{ident}"), wait=False)
                if msg.device_name.startswith("CMD_") and msg.string in ("MANUAL", "STOP"):
                    if msg.string == "STOP":  # a STATUS naming another command must not be taken as the answer
                        server.send_message(status(False, "busy", device="CMD_999"), wait=False)
                    state["state"] = msg.string
                    server.send_message(status(True), wait=False)
                else:
                    server.send_message(status(False, "wrongState"), wait=False)
            time.sleep(0.01)

    t = threading.Thread(target=controller_loop, daemon=True)
    t.start()
    try:
        with RobotClient(port=port, timeout_s=3.0) as c:
            js = c.wait_for_joint_state(lambda js: True, 3.0)
            assert js.q == (1, 2, 3, 4, 5, 6) and js.supply_kPa == 600.0
            st = c.set_state("MANUAL")
            assert st.ok and st.state == "MANUAL"
            with pytest.raises(RobotRefused) as ei:
                c.set_state("TARGETING")
            assert ei.value.reason == "wrongState"
            with pytest.raises(RobotRefused):
                c.move_joints([0] * 6)
            assert c.set_state("STOP").state == "STOP"
            time.sleep(0.7)  # JOINT_STATE at 10 Hz keeps the watchdog quiet
            assert c.link_ok
    finally:
        stop.set()
        t.join(2.0)
