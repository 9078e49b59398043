"""The simulated scanner's state machine and its refusal reasons (no network)."""

from __future__ import annotations

import datetime as dt
from typing import Any

import numpy as np
import pytest

from tracker_core.scanner.envelope import pcs
from tracker_core.scanner.licence import load_licence, simulator_licence_path
from tracker_core.scanner.sim_state import ScannerState

LIC = load_licence(simulator_licence_path()).block


def ok(reply: dict[str, Any]) -> dict[str, Any]:
    assert reply["result"]["success"], reply
    return reply


def reason(reply: dict[str, Any]) -> str:
    assert not reply["result"]["success"], reply
    return str(reply["result"]["reason"])


@pytest.fixture()
def st() -> ScannerState:
    return ScannerState(prepare_s=0.0)


def register(st: ScannerState) -> str:
    return str(ok(st.handle("authorization", "register", {"license": LIC, "name": "t"}))["sessionId"])


def templates(st: ScannerState, sid: str) -> dict[bool, str]:
    ts = ok(st.handle("templateExecution", "getTemplates", {"sessionId": sid}))["value"]
    return {t["isInteractive"]: t["id"] for t in ts}


def test_sessions_and_licence_reasons(st: ScannerState) -> None:
    assert reason(st.handle("hostControl", "getState", {})) == "notRegistered"
    assert reason(st.handle("hostControl", "getState", {"sessionId": "nope"})) == "invalidSession"
    assert reason(st.handle("authorization", "register", {"license": {"Name": "x"}})) == "invalidLicense"
    expired = ScannerState(today=lambda: dt.date(2040, 1, 1))
    assert reason(expired.handle("authorization", "register", {"license": LIC})) == "licenseExpired"
    sid = register(st)
    assert ok(st.handle("authorization", "getIsRegistered", {"sessionId": sid}))["value"] is True
    ok(st.handle("authorization", "deregister", {"sessionId": sid}))
    assert reason(st.handle("hostControl", "getState", {"sessionId": sid})) == "invalidSession"
    assert reason(st.handle("noSuchService", "x", {})) == "unknownService"


def test_one_client_in_control(st: ScannerState) -> None:
    a, b = register(st), register(st)
    ok(st.handle("hostControl", "requestControl", {"sessionId": a}))
    assert reason(st.handle("hostControl", "requestControl", {"sessionId": b})) == "clientInControl"
    s = ok(st.handle("hostControl", "getState", {"sessionId": b}))["value"]
    assert s == {"hasControl": False, "canRequestControl": False, "canReleaseControl": False,
                 "cannotRequestControlReason": "clientInControl"}
    rt = templates(st, b)[True]
    assert reason(st.handle("templateModification", "open", {"sessionId": b, "id": rt})) == "clientInControl"
    ok(st.handle("hostControl", "releaseControl", {"sessionId": a}))
    ok(st.handle("hostControl", "requestControl", {"sessionId": b}))


def test_parameters_need_an_open_template_or_an_interactive_scan(st: ScannerState) -> None:
    sid = register(st)
    ok(st.handle("hostControl", "requestControl", {"sessionId": sid}))
    ids = templates(st, sid)
    set_pos = {"sessionId": sid, "index": 0, "value": pcs([1, 2, 3])}
    assert reason(st.handle("parameter/standard", "setSlicePositionPcs", set_pos)) == "templateNotOpen"
    ok(st.handle("templateModification", "open", {"sessionId": sid, "id": ids[True]}))
    assert ok(st.handle("parameter/standard", "getNumberOfSliceGroups", {"sessionId": sid}))["value"] == 3
    assert ok(st.handle("parameter/standard", "setSlicePositionPcs", set_pos))["valueSet"] == pcs([1, 2, 3])
    assert reason(st.handle("parameter/standard", "setSlicePositionPcs", {**set_pos, "index": 3})) == "invalidIndex"
    assert reason(st.handle("templateExecution", "start", {"sessionId": sid, "id": ids[True]})) == "templateOpen"
    ok(st.handle("templateModification", "close", {"sessionId": sid, "saveChanges": True}))
    assert reason(st.handle("templateModification", "close", {"sessionId": sid})) == "templateNotOpen"
    # interactive template running: live changes allowed
    ok(st.handle("templateExecution", "start", {"sessionId": sid, "id": ids[True]}))
    ok(st.handle("parameter/standard", "setSlicePositionPcs", {**set_pos, "value": pcs([4, 5, 6])}))
    assert st.next_acquisition() is not None  # scanning
    ok(st.handle("templateExecution", "stop", {"sessionId": sid}))
    # non-interactive template running: refused
    ok(st.handle("templateExecution", "start", {"sessionId": sid, "id": ids[False]}))
    assert reason(st.handle("parameter/standard", "setSlicePositionPcs", set_pos)) == "notInteractive"


def test_stop_is_allowed_without_control(st: ScannerState) -> None:
    a, b = register(st), register(st)
    ok(st.handle("hostControl", "requestControl", {"sessionId": a}))
    ok(st.handle("templateExecution", "start", {"sessionId": a, "id": templates(st, a)[True]}))
    ok(st.handle("templateExecution", "stop", {"sessionId": b}))
    assert ok(st.handle("templateExecution", "getState", {"sessionId": a}))["value"]["executionState"] == "idle"


def test_close_without_saving_reverts(st: ScannerState) -> None:
    sid = register(st)
    ok(st.handle("hostControl", "requestControl", {"sessionId": sid}))
    rt = templates(st, sid)[True]
    ok(st.handle("templateModification", "open", {"sessionId": sid, "id": rt}))
    before = ok(st.handle("parameter/standard", "getSlicePositionPcs", {"sessionId": sid, "index": 1}))["value"]
    ok(st.handle("parameter/standard", "setSlicePositionPcs", {"sessionId": sid, "index": 1, "value": pcs([9, 9, 9])}))
    ok(st.handle("templateModification", "close", {"sessionId": sid, "saveChanges": False}))
    ok(st.handle("templateModification", "open", {"sessionId": sid, "id": rt}))
    after = ok(st.handle("parameter/standard", "getSlicePositionPcs", {"sessionId": sid, "index": 1}))["value"]
    assert after == before


def test_geometry_rules_and_nearest_conforming_geometry(st: ScannerState) -> None:
    sid = register(st)
    ok(st.handle("hostControl", "requestControl", {"sessionId": sid}))
    ok(st.handle("templateModification", "open", {"sessionId": sid, "id": templates(st, sid)[True]}))
    base = {"sessionId": sid, "index": 0}
    # largest component of the normal negative: breaks the sign rule
    bad = {**base, "normal": pcs([0, 0, -1]), "phase": pcs([0, 1, 0]), "read": pcs([1, 0, 0])}
    assert reason(st.handle("parameter/standard", "setSliceOrientationPcs", bad)) == "invalidGeometry"
    r = ok(st.handle("parameter/standard", "setSliceOrientationPcs", {**bad, "allowSideEffects": True}))
    n, p, rd = (np.array([r[k][c] for c in ("sag", "cor", "tra")]) for k in ("normalSet", "phaseSet", "readSet"))
    assert np.allclose(n, [0, 0, 1]) and np.allclose(np.cross(p, rd), n)
    assert all(v[np.argmax(np.abs(v))] > 0 for v in (n, p, rd))
    # not orthogonal: refused, or fixed with side effects (normal kept, read made perpendicular)
    skew = {**base, "normal": pcs([0, 0, 1]), "phase": pcs([1, 0, 0]), "read": pcs([0, 0.9, 0.436])}
    assert reason(st.handle("parameter/standard", "setSliceOrientationPcs", skew)) == "invalidGeometry"
    r = ok(st.handle("parameter/standard", "setSliceOrientationPcs", {**skew, "allowSideEffects": True}))
    assert r["normalSet"] == pcs([0, 0, 1]) and abs(r["readSet"]["tra"]) < 1e-9
    degenerate = {**base, "normal": pcs([0, 0, 0]), "phase": pcs([1, 0, 0]), "read": pcs([0, 1, 0]),
                  "allowSideEffects": True}
    assert reason(st.handle("parameter/standard", "setSliceOrientationPcs", degenerate)) == "invalidGeometry"
    far = {**base, "value": pcs([0, 0, 900])}
    assert reason(st.handle("parameter/standard", "setSlicePositionPcs", far)) == "invalidGeometry"
    r = ok(st.handle("parameter/standard", "setSlicePositionPcs", {**far, "allowSideEffects": True}))
    assert r["valueSet"]["tra"] == 400.0
    assert reason(st.handle("parameter/standard", "setSliceThickness", {**base, "value": 50})) == "valueOutOfRange"
    assert ok(st.handle("parameter/standard", "setSliceThickness", {**base, "value": 3}))["valueSet"] == 3


def test_dcs_is_the_device_frame_of_head_first_supine(st: ScannerState) -> None:
    sid = register(st)
    ok(st.handle("hostControl", "requestControl", {"sessionId": sid}))
    ok(st.handle("templateModification", "open", {"sessionId": sid, "id": templates(st, sid)[True]}))
    ok(st.handle("parameter/standard", "setSlicePositionPcs", {"sessionId": sid, "index": 0, "value": pcs([1, 2, 3])}))
    d = ok(st.handle("parameter/standard", "getSlicePositionDcs", {"sessionId": sid, "index": 0}))["value"]
    assert d == {"x": 1.0, "y": -2.0, "z": -3.0}


def test_faults_refuse_and_drop(st: ScannerState) -> None:
    sid = register(st)
    ok(st.handle("simulation", "injectFault", {"kind": "refuse", "service": "hostControl", "call": "requestControl",
                                               "reason": "clientInControl"}))
    assert reason(st.handle("hostControl", "requestControl", {"sessionId": sid})) == "clientInControl"
    ok(st.handle("hostControl", "requestControl", {"sessionId": sid}))  # count 1: used up
    ok(st.handle("simulation", "injectFault", {"kind": "dropFrames", "count": 2}))
    assert [st.take_drop() for _ in range(3)] == [True, True, False]
    assert reason(st.handle("simulation", "injectFault", {"kind": "explode"})) == "invalidValue"
