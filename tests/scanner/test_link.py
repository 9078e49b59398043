"""The real client against the real simulated scanner on loopback (HTTPS + wss, verified TLS)."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from tracker_core.geometry import SlicePose
from tracker_core.scanner import AccessIClient, ScannerDisconnected, ScannerRefused, simulator_licence_path
from tracker_core.scanner.sim_render import NeedleState, StaticWorld
from tracker_core.scanner.sim_server import SimulatedScanner
from tracker_core.scanner.tls import client_ssl_context, generate_self_signed

from .conftest import SMALL_FOV_MM, SMALL_MATRIX, make_client

pytestmark = pytest.mark.timeout(60)

SP = SMALL_FOV_MM / SMALL_MATRIX


def test_full_call_order_of_the_contract(sim: SimulatedScanner) -> None:
    c = make_client(sim)
    try:
        assert c.is_active() is True
        assert c.version() == "2.0"
        c.register(simulator_licence_path())
        assert c.is_registered()
        stream = c.open_image_stream("raw16bit")          # websocket, connectService..., setImageFormat
        assert c.host_control_state().can_request_control
        c.request_control()
        assert c.host_control_state().has_control
        assert c.system_info()["fieldStrength"] == "1.5"
        rt = c.find_template(interactive=True)
        c.open_template(rt.id)
        assert c.number_of_slice_groups() == 3
        pose = SlicePose.from_normal([10.0, -20.0, 5.0], [0.1, 0.2, 1.0], read_hint=[0, 1, 0])
        applied = c.set_slice_pose(0, pose)
        assert applied.allclose(pose.normalized_for_access_i(), atol=1e-9)
        assert c.get_slice_pose(0).allclose(applied, atol=1e-9)
        assert c.set_slice_thickness(0, 4.0) == 4.0 and c.get_slice_thickness(0) == 4.0
        assert c.get_field_of_view_read(0) == SMALL_FOV_MM and c.get_base_resolution(0) == SMALL_MATRIX
        c.close_template()
        c.start(rt.id)
        st = c.wait_for_execution_state(("scanning",), 5.0)
        assert st.running_template_id == rt.id and st.running_is_interactive
        groups = {stream.get(5.0).slice_group_index for _ in range(6)}
        assert groups == {0, 1, 2}  # cycles through the slice groups
        c.stop()
        assert c.execution_state().execution_state == "idle"
        c.release_control()
        assert not c.host_control_state().has_control
        c.deregister()
        assert c.session_id is None
        assert stream.stats.rejected_total == 0
    finally:
        c.close()


def _start_realtime(c: AccessIClient, poses: dict[int, SlicePose] | None = None, fmt: str = "raw16bit"):
    c.register(simulator_licence_path())
    stream = c.open_image_stream(fmt)
    c.request_control()
    rt = c.find_template(interactive=True)
    applied = c.configure_template(rt.id, poses or {})
    c.start(rt.id)
    return stream, rt, applied


def test_frame_geometry_matches_the_requested_slice_pose(client: AccessIClient) -> None:
    pose = SlicePose.from_normal([-12.0, 8.0, 15.0], [0.3, -0.2, 0.9], read_hint=[0.1, 1, 0])
    stream, _, _ = _start_realtime(client, {2: pose})
    f = stream.wait_for_geometry(2, pose.normalized_for_access_i(), timeout_s=5.0)
    want = pose.normalized_for_access_i()
    assert f.pose.allclose(want, atol=1e-5)
    assert np.allclose(f.T_patient_pixel, want.T_patient_pixel((SMALL_MATRIX, SMALL_MATRIX), (SP, SP)), atol=1e-4)
    # the centre pixel maps to the requested centre
    centre = f.T_patient_pixel @ np.array([(SMALL_MATRIX - 1) / 2, (SMALL_MATRIX - 1) / 2, 0, 1])
    assert np.allclose(centre[:3], pose.position, atol=1e-4)
    assert f.image.shape == (SMALL_MATRIX, SMALL_MATRIX) and float(f.image.max()) > 0
    assert f.sequence["dimension"] == "2D" and f.thickness_mm == 5.0


def test_live_geometry_changes_are_confirmed_from_the_frames(client: AccessIClient) -> None:
    stream, _, _ = _start_realtime(client)
    for z in (-10.0, 12.5, 30.0):
        target = SlicePose.from_normal([5.0, -3.0, z], [0.0, 0.3, 1.0]).normalized_for_access_i()
        client.set_slice_pose(1, target)  # while scanning (interactive template)
        f = stream.wait_for_geometry(1, target, timeout_s=5.0)
        assert np.allclose(f.pose.position, target.position, atol=1e-6)
        assert f.acquisition_time.timestamp() <= f.receive_time_s + 0.5
    # a geometry the stream never shows is reported, not assumed
    never = SlicePose.from_normal([99.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    with pytest.raises(Exception, match="not seen in the frames"):
        stream.wait_for_geometry(1, never, timeout_s=0.3)


def test_setting_geometry_while_a_non_interactive_template_runs_is_refused(client: AccessIClient) -> None:
    client.register(simulator_licence_path())
    client.request_control()
    vol = client.find_template(interactive=False)
    client.start(vol.id)
    with pytest.raises(ScannerRefused) as ei:
        client.set_slice_position_pcs(0, [0, 0, 0])
    assert ei.value.reason == "notInteractive"
    client.stop()


def test_dcs_variants_round_trip_in_patient_terms(client: AccessIClient) -> None:
    client.register(simulator_licence_path())
    client.request_control()
    rt = client.find_template(interactive=True)
    client.open_template(rt.id)
    pose = SlicePose.from_normal([3.0, 4.0, -5.0], [0.2, 1.0, 0.1]).normalized_for_access_i()
    n, p, r = client.set_slice_orientation_dcs(0, pose)
    assert np.allclose(p, pose.phase)
    pos = client.set_slice_position_dcs(0, pose.position)
    assert np.allclose(pos, pose.position) and np.allclose(n, pose.normal) and np.allclose(r, pose.read)
    assert client.get_slice_pose(0).allclose(pose, atol=1e-9)  # the PCS view of the same geometry
    assert np.allclose(client.get_slice_position_dcs(0), pose.position)
    client.close_template()


@pytest.mark.parametrize("fmt", ["raw16bit", "dicom"])
def test_3d_series_arrives_as_the_simulators_volume(client: AccessIClient, sim: SimulatedScanner, fmt: str) -> None:
    client.register(simulator_licence_path())
    stream = client.open_image_stream(fmt)
    client.request_control()
    vol_t = client.find_template(interactive=False)
    vol = client.acquire_volume(vol_t.id, stream, timeout_s=30.0)
    ref = sim.last_volume
    assert ref is not None and vol.array.shape == ref.array.shape
    assert np.allclose(vol.T_patient_voxel, ref.T_patient_voxel, atol=1e-5)
    step = float(np.ptp(ref.array)) / 4095
    assert float(np.max(np.abs(vol.array - ref.array))) <= step  # equal up to 12-bit quantisation
    assert client.wait_for_execution_state(("idle",), 5.0).running_template_id is None  # ends by itself


def test_images_show_the_worlds_real_needle(client: AccessIClient, sim: SimulatedScanner, world: StaticWorld) -> None:
    stream, _, _ = _start_realtime(client)
    target = SlicePose.from_vectors([0.0, -10.0, 0.0], [0, 0, 1], [1, 0, 0], [0, 1, 0])
    client.set_slice_pose(0, target)
    empty = stream.wait_for_geometry(0, target, timeout_s=5.0).image
    world.set_needle(NeedleState(tip_patient=np.array([0.0, -10.0, 0.0]),
                                direction_patient=np.array([0.0, 1.0, 0.05]), gauge=14))
    stream.drain()
    with_needle = None
    seen = 0
    for _ in range(20):
        f = stream.get(5.0)
        if f.slice_group_index == 0:
            seen += 1
            if seen == 2:  # the first may have started rendering before the needle moved
                with_needle = f.image
                break
    assert with_needle is not None
    # the needle shaft lies in the slice along -y from the tip: its pixels lose signal
    rows = slice(SMALL_MATRIX // 2 - 12, SMALL_MATRIX // 2 - 2)
    cols = slice(SMALL_MATRIX // 2 - 2, SMALL_MATRIX // 2 + 3)
    assert float(with_needle[rows, cols].mean()) < 0.7 * float(empty[rows, cols].mean())
    truth = httpx.post(f"{sim.base_url}/SRC/v2/product/simulation/getTruth", json={},
                       verify=client_ssl_context(sim.cert_path)).json()["value"]
    assert np.allclose(truth["needle"]["tip_patient_mm"], [0.0, -10.0, 0.0])


def test_server_accepts_query_strings_any_case_and_the_unversioned_alias(sim: SimulatedScanner) -> None:
    ctx = client_ssl_context(sim.cert_path)
    with httpx.Client(verify=ctx) as h:
        assert h.get(f"{sim.base_url}/SRC/product/remote/getIsActive").json()["value"] is True
        lic = json.loads(simulator_licence_path().read_text())
        sid = h.post(f"{sim.base_url}/SRC/v2/product/Authorization/register", json=lic).json()["sessionId"]
        r = h.get(f"{sim.base_url}/SRC/v2/product/HOSTCONTROL/getState?sessionId={sid}").json()
        assert r["result"]["success"] and r["value"]["canRequestControl"] is True
        r = h.post(f"{sim.base_url}/SRC/v2/product/Image/setImageFormat", json={"sessionId": sid, "value": "dicom"})
        assert r.status_code == 200 and r.json()["valueSet"] == "dicom"
        r = h.post(f"{sim.base_url}/SRC/v2/product/image/setImageFormat", json={"sessionId": sid, "value": "png"})
        assert r.status_code == 200 and r.json()["result"] == {**r.json()["result"], "success": False,
                                                               "reason": "invalidValue"}
        r = h.post(f"{sim.base_url}/SRC/v2/product/remote/getVersion", content=b"{broken")
        assert r.status_code == 400


def test_tls_is_verified_against_the_configured_certificate(sim: SimulatedScanner, tmp_path) -> None:
    other = tmp_path / "other.pem"
    generate_self_signed().write(other)
    c = AccessIClient(sim.base_url, ws_url=sim.ws_url, ca_file=other, connect_retries=0)
    with pytest.raises(ScannerDisconnected):
        c.is_active()  # a certificate we were not told to trust
    c.close()
    with pytest.raises(ValueError, match="insecure"):
        AccessIClient(sim.base_url)  # neither a certificate nor the explicit insecure flag
    c = AccessIClient(sim.base_url, ws_url=sim.ws_url, insecure=True)
    assert c.is_active()
    c.close()
    c = AccessIClient(sim.base_url, ws_url=sim.ws_url, ca_pem=sim.certificate.cert_pem)
    assert c.is_active()
    c.close()


def test_client_can_send_get_parameters_as_a_query_string(sim: SimulatedScanner) -> None:
    c = make_client(sim, get_params_in="query")
    try:
        c.register(simulator_licence_path())
        c.request_control()
        rt = c.find_template(interactive=True)
        c.open_template(rt.id)
        c.set_slice_position_pcs(2, [1.0, 2.0, 3.0])
        assert np.allclose(c.get_slice_position_pcs(2), [1.0, 2.0, 3.0])  # index travels in the query string
        assert c.number_of_slice_groups() == 3
        c.close_template()
    finally:
        c.close()


def test_move_slices_live_when_interactive_and_by_stop_set_start_otherwise(client: AccessIClient,
                                                                           sim: SimulatedScanner) -> None:
    stream, rt, _ = _start_realtime(client)
    live = SlicePose.from_normal([0.0, 5.0, -8.0], [0.0, 0.0, 1.0]).normalized_for_access_i()
    client.wait_for_execution_state(("scanning",), 5.0)
    client.move_slices(rt.id, {0: live})
    assert client.execution_state().execution_state == "scanning"  # never stopped
    stream.wait_for_geometry(0, live, timeout_s=5.0)
    client.stop()
    # a non-interactive template: make the real-time one non-interactive for this test (in-process)
    with sim.state.lock:
        sim.state.templates[rt.id].is_interactive = False
    client.start(rt.id)
    client.wait_for_execution_state(("scanning",), 5.0)
    moved = SlicePose.from_normal([0.0, -5.0, 14.0], [0.0, 0.2, 1.0]).normalized_for_access_i()
    client.move_slices(rt.id, {1: moved})
    st = client.wait_for_execution_state(("scanning",), 5.0)
    assert st.running_template_id == rt.id
    stream.wait_for_geometry(1, moved, timeout_s=5.0)
