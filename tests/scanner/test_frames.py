"""Frame decoding, envelopes, licences and series assembly, without a network."""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pytest

from tracker_core.geometry import SlicePose
from tracker_core.scanner import FrameError, LicenceError, ScannerProtocolError, ScannerRefused, decode_frame
from tracker_core.scanner.envelope import envelope, parse_acquisition_time, parse_reply
from tracker_core.scanner.frames import Quantisation, encode_frame
from tracker_core.scanner.licence import check_licence_block, load_licence, simulator_licence_path
from tracker_core.scanner.series import assemble_volume

T_ACQ = dt.datetime(2026, 12, 14, 10, 15, 30, 123456, tzinfo=dt.UTC)


def _pose() -> SlicePose:
    return SlicePose.from_normal([12.0, -7.5, 30.0], [0.2, 0.3, 0.93], read_hint=[0, 1, 0]).normalized_for_access_i()


def _message(fmt: str = "raw16bit", shape: tuple[int, int] = (40, 60), spacing: tuple[float, float] = (1.5, 1.2),
             pose: SlicePose | None = None, **kw: object) -> tuple[str, np.ndarray, SlicePose]:
    rng = np.random.default_rng(1)
    img = rng.uniform(0.0, 2.0, size=shape)
    q = Quantisation.for_range(0.0, 2.0)
    p = pose or _pose()
    msg = encode_frame(stored=q.quantise(img), quant=q, pose=p, spacing_mm=spacing, thickness_mm=5.0,
                       acquisition_time=T_ACQ, instance_number=7, slice_index=0, slice_group_index=2,
                       acquisition_parameters={"TE": 2.0, "TR": 4.0, "flipAngle": 40.0, "dimension": "2D"},
                       fmt=fmt, series_uuid="s-1", protocol_name="rt", sequence_name="*trufi2d1",
                       frame_of_reference="for", field_strength_T=1.5, **kw)  # type: ignore[arg-type]
    return msg, img, p


@pytest.mark.parametrize("fmt", ["raw16bit", "dicom"])
def test_round_trip_gives_image_geometry_and_metadata(fmt: str) -> None:
    msg, img, pose = _message(fmt)
    f = decode_frame(msg)
    assert f.format == fmt
    assert f.image.shape == (40, 60) and f.raw.dtype == np.uint16
    assert np.allclose(f.image, img, atol=2.0 / 4095)
    assert np.allclose(f.T_patient_pixel, pose.T_patient_pixel((40, 60), (1.5, 1.2)), atol=1e-6)
    assert f.pose.allclose(pose, atol=1e-6)
    assert f.spacing_mm == (1.5, 1.2) and f.thickness_mm == 5.0
    assert f.acquisition_time == T_ACQ
    assert (f.slice_group_index, f.instance_number, f.dimension) == (2, 7, "2D")
    assert f.sequence["flipAngle"] == 40.0 and f.series_uuid == "s-1"


def test_pixel_to_patient_mapping_follows_dicom_pcs_not_an_assumed_layout() -> None:
    """A scanner whose image rows run along phase: the client must follow dicomPcs."""
    msg, _, pose = _message()
    m = json.loads(msg)
    c = m["response"]["value"]["image"]["coordinates"]["dicomPcs"]
    rows, cols, (row_sp, col_sp) = 40, 60, (1.5, 1.2)
    # Re-describe the same pixels transposed: rows along phase, columns along read.
    m["response"]["value"]["image"]["dimensions"].update(rows=cols, columns=rows,
                                                         voxelSize={"row": row_sp, "column": col_sp, "slice": 5})
    c["row"], c["column"] = c["column"], c["row"]
    c["normal"] = {k: -v for k, v in c["normal"].items()}
    f = decode_frame(json.dumps(m))
    corner = pose.T_patient_pixel((rows, cols), (row_sp, col_sp))[:3, 3]
    assert np.allclose(f.T_patient_pixel[:3, 3], corner)
    assert np.allclose(f.T_patient_pixel[:3, 0], pose.read * row_sp)  # u now runs along read
    assert np.allclose(f.T_patient_pixel[:3, 1], pose.phase * col_sp)


def _mutated(path: list[str], value: object) -> str:
    msg, _, _ = _message()
    m = json.loads(msg)
    d = m
    for k in path[:-1]:
        d = d[k]
    d[path[-1]] = value
    return json.dumps(m)


IMG = ["response", "value", "image"]


@pytest.mark.parametrize(("message", "reason"), [
    ("{not json", "malformedJson"),
    ("[1, 2]", "malformedJson"),
    (_mutated([*IMG, "dimensions", "rows"], 41), "wrongSize"),
    (_mutated([*IMG, "data"], "AAAA"), "wrongSize"),
    (_mutated([*IMG, "data"], "not base64 !!"), "badBase64"),
    (_mutated([*IMG, "coordinates", "dicomPcs", "row"], {"sag": 1, "cor": 1, "tra": 0}), "brokenGeometry"),
    (_mutated([*IMG, "coordinates", "mrSlicePcs", "phase"], {"sag": 0, "cor": 0, "tra": 1}), "brokenGeometry"),
    (_mutated([*IMG, "coordinates", "mrSlicePcs", "position"], {"sag": 50, "cor": 0, "tra": 0}), "geometryMismatch"),
    (_mutated([*IMG, "format"], "jpeg"), "unknownFormat"),
    (_mutated([*IMG, "dimensions", "voxelSize", "row"], -1), "badField"),
    (json.dumps({"service": "product/tracking", "request": "trackingStream", "response": {"value": {}}}), "notImage"),
])
def test_unusable_frames_are_rejected_with_a_reason(message: str, reason: str) -> None:
    with pytest.raises(FrameError) as ei:
        decode_frame(message)
    assert ei.value.reason == reason


def test_dicom_frame_whose_header_disagrees_with_the_json_is_rejected() -> None:
    msg, _, _ = _message("dicom")
    m = json.loads(msg)
    m["response"]["value"]["image"]["dimensions"]["voxelSize"]["row"] = 2.0
    with pytest.raises(FrameError) as ei:
        decode_frame(json.dumps(m))
    assert ei.value.reason in ("geometryMismatch",)


def test_envelope_refusal_and_protocol_errors() -> None:
    assert parse_reply(envelope(3), "x").value == 3
    with pytest.raises(ScannerRefused) as ei:
        parse_reply(envelope(success=False, reason="clientInControl"), "hostControl/requestControl")
    assert ei.value.reason == "clientInControl" and "hostControl/requestControl" in str(ei.value)
    with pytest.raises(ScannerProtocolError, match="no 'result'"):
        parse_reply({"value": 1}, "x")
    with pytest.raises(ScannerProtocolError, match="success"):
        parse_reply({"result": {"success": "yes"}}, "x")
    # tolerant of key case
    assert parse_reply({"Result": {"Success": True, "Reason": "ok"}, "value": 1}, "x").value == 1


def test_acquisition_time_parsing() -> None:
    assert parse_acquisition_time("20261214", "101530.123456") == T_ACQ
    assert parse_acquisition_time("20261214", "101530") == T_ACQ.replace(microsecond=0)
    with pytest.raises(ScannerProtocolError):
        parse_acquisition_time("2026-12-14", "101530")


def test_licence_file_and_its_errors(tmp_path: object) -> None:
    lic = load_licence(simulator_licence_path())
    assert "FAKE" in lic.block["Hash"] and lic.privilege_level() == "advanced"
    block = dict(lic.block)
    del block["SystemId"]
    with pytest.raises(LicenceError, match="SystemId"):
        check_licence_block(block, "site.json")
    with pytest.raises(LicenceError, match="ExpireDate"):
        check_licence_block({**lic.block, "ExpireDate": "2036-12-31"}, "site.json")
    with pytest.raises(LicenceError, match="StartDate <= WarnDate"):
        check_licence_block({**lic.block, "WarnDate": "20200101"}, "site.json")
    p = tmp_path / "bad.json"  # type: ignore[operator]
    p.write_text("{oops")
    with pytest.raises(LicenceError, match="not valid JSON"):
        load_licence(p)


def test_series_assembles_in_spatial_order_regardless_of_arrival() -> None:
    base = SlicePose.from_vectors([0, 0, 0], [0, 0, 1], [1, 0, 0], [0, 1, 0])
    frames = []
    for k in (3, 0, 2, 1):
        pose = SlicePose(base.position + np.array([0.0, 0.0, 2.5 * k]), base.normal, base.phase, base.read)
        msg, _, _ = _message(pose=pose, number_of_slices=4)
        frames.append(decode_frame(msg))
    vol = assemble_volume(frames)
    assert vol.array.shape == (4, 40, 60)
    assert np.allclose(vol.spacing, [1.2, 1.5, 2.5])
    assert np.allclose(vol.T_patient_voxel[:3, 3], frames[1].T_patient_pixel[:3, 3])
