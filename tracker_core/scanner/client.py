"""``AccessIClient``: the Access-i REST client (shared/access-i.md), on httpx.

Every call has a timeout (2 s; 8 s for templateExecution start/stop), checks the envelope and raises
the typed errors of :mod:`tracker_core.scanner.errors`. A connection that cannot be made is retried
with exponential back-off (the request was never sent, so this is safe for every call); a call that
times out is not retried. TLS is verified against a configured certificate file; the insecure flag
turns verification off (logged).

Geometry is always given and returned in the patient frame (``SlicePose``, LPS mm). The ``...Dcs``
variants convert to and from the device frame with ``T_device_patient`` (head-first supine by default).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import socket
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np
from numpy.typing import ArrayLike

from tracker_core.geometry import (
    FloatArray,
    SlicePose,
    T_device_patient,
    invert_transform,
    transform_points,
    transform_vectors,
)
from tracker_core.volume import Volume

from .envelope import Reply, dcs, from_dcs, from_pcs, get_field, parse_reply, pcs
from .errors import ScannerDisconnected, ScannerError, ScannerProtocolError, ScannerRefused, ScannerTimeout
from .frames import IMAGE_FORMATS
from .licence import Licence, load_licence
from .series import VolumeAssembler
from .stream import ImageStream
from .tls import client_ssl_context

log = logging.getLogger(__name__)

DEFAULT_TIMEOUT_S = 2.0
START_STOP_TIMEOUT_S = 8.0


@dataclass(frozen=True)
class HostControlState:
    has_control: bool
    can_request_control: bool
    can_release_control: bool
    cannot_request_control_reason: str


@dataclass(frozen=True)
class TemplateInfo:
    id: str
    label: str
    is_interactive: bool


@dataclass(frozen=True)
class ExecutionState:
    execution_state: str
    """``idle`` / ``preparing`` / ``scanning`` / ``pausing`` (any other string the scanner sends is kept)."""
    running_template_id: str | None
    running_is_interactive: bool
    can_start: bool
    can_stop: bool


class AccessIClient:
    """One client session with a scanner. Not thread-safe: use it from one thread (the worker)."""

    def __init__(self, base_url: str = "https://127.0.0.1:7787", *, ws_url: str | None = None,
                 ca_file: str | Path | None = None, ca_pem: bytes | None = None, insecure: bool = False,
                 timeout_s: float = DEFAULT_TIMEOUT_S, start_stop_timeout_s: float = START_STOP_TIMEOUT_S,
                 client_name: str = "needle-console", connect_retries: int = 3, backoff_initial_s: float = 0.05,
                 T_device_patient_matrix: ArrayLike | None = None, scanner_tz: dt.tzinfo = dt.UTC,
                 api_version: str = "v2", get_params_in: str = "body") -> None:
        parts = urlsplit(base_url)
        if parts.scheme not in ("https", "http") or not parts.hostname:
            raise ValueError(f"scanner URL {base_url!r} must look like https://HOST:7787")
        self.base_url = base_url.rstrip("/")
        scheme = "wss" if parts.scheme == "https" else "ws"
        self.ws_url = ws_url or f"{scheme}://{parts.hostname}:7788/SRC"
        self.ssl_context = client_ssl_context(ca_file, insecure=insecure, ca_pem=ca_pem) \
            if parts.scheme == "https" else None
        self.timeout_s = float(timeout_s)
        self.start_stop_timeout_s = float(start_stop_timeout_s)
        self.client_name = client_name
        self.connect_retries = int(connect_retries)
        self.backoff_initial_s = float(backoff_initial_s)
        self.T_device_patient = np.asarray(T_device_patient_matrix, dtype=np.float64) \
            if T_device_patient_matrix is not None else T_device_patient("HFS")
        self.scanner_tz = scanner_tz
        self.api_version = api_version
        if get_params_in not in ("body", "query"):
            raise ValueError(f"get_params_in must be 'body' or 'query', got {get_params_in!r}")
        self.get_params_in = get_params_in
        """Where GET parameters go: a JSON body (client A's way) or the query string (B's way)."""
        self.session_id: str | None = None
        self.privilege_level: str | None = None
        self.rtt_s: deque[float] = deque(maxlen=1000)
        """Round-trip times of recent successful calls, seconds."""
        # TCP_NODELAY: headers and body go out as separate TLS records; with Nagle's algorithm the second
        # would wait for the server's delayed ACK (~40 ms per call).
        transport = httpx.HTTPTransport(verify=self.ssl_context if self.ssl_context is not None else False,
                                        socket_options=[(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)])
        self._http = httpx.Client(transport=transport, timeout=httpx.Timeout(self.timeout_s),
                                  headers={"Content-Type": "application/json"})
        self._streams: list[ImageStream] = []

    # ------------------------------------------------------------------------------ plumbing
    def close(self) -> None:
        for s in self._streams:
            s.stop()
        self._streams.clear()
        self._http.close()

    def __enter__(self) -> AccessIClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _url(self, service: str, call: str, versioned: bool = True) -> str:
        if versioned:
            return f"{self.base_url}/SRC/{self.api_version}/product/{service}/{call}"
        return f"{self.base_url}/SRC/product/{service}/{call}"

    def call(self, method: str, service: str, call: str, params: dict[str, Any] | None = None, *,
             session: bool = True, timeout_s: float | None = None, versioned: bool = True) -> Reply:
        """One REST call; the session id is added when ``session``. Returns the parsed ``Reply``."""
        name = f"{service}/{call}"
        body: dict[str, Any] = {}
        if session:
            if self.session_id is None:
                raise ScannerRefused("notRegistered", name, "register first")
            body["sessionId"] = self.session_id
        body.update(params or {})
        timeout = self.timeout_s if timeout_s is None else timeout_s
        url = self._url(service, call, versioned)
        query: dict[str, Any] | None = None
        content: str | None = json.dumps(body) if body or method == "POST" else None
        if method == "GET" and self.get_params_in == "query" and body:
            query = {k: (json.dumps(v) if isinstance(v, (dict, list)) else
                         str(v).lower() if isinstance(v, bool) else v) for k, v in body.items()}
            content = None
        backoff = self.backoff_initial_s
        stale_retry = method == "GET"  # a keep-alive connection the server closed: resend an idempotent GET once
        attempt = 0
        while True:
            t0 = time.perf_counter()
            try:
                resp = self._http.request(method, url, content=content, params=query, timeout=timeout)
                break
            except httpx.ConnectError as exc:
                if attempt >= self.connect_retries:
                    raise ScannerDisconnected(f"{name}: cannot reach the scanner at {self.base_url} ({exc})") from exc
                attempt += 1
                log.warning("%s: connection failed (%s); retry %d in %.2f s", name, exc, attempt, backoff)
                time.sleep(backoff)
                backoff *= 2.0
            except httpx.TimeoutException as exc:
                raise ScannerTimeout(f"{name}: no reply within {timeout:.1f} s") from exc
            except (httpx.RemoteProtocolError, httpx.ReadError) as exc:
                if not stale_retry:
                    raise ScannerDisconnected(f"{name}: connection to the scanner lost ({exc})") from exc
                stale_retry = False
                log.info("%s: connection dropped before the reply (%s); resending once", name, exc)
            except httpx.TransportError as exc:
                raise ScannerDisconnected(f"{name}: connection to the scanner lost ({exc})") from exc
        rtt = time.perf_counter() - t0
        try:
            data = resp.json()
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ScannerProtocolError(f"{name}: HTTP {resp.status_code}, reply is not JSON "
                                       f"({resp.text[:80]!r})") from exc
        if resp.status_code >= 400:
            reason = ""
            if isinstance(data, dict) and isinstance(data.get("result"), dict):
                reason = str(data["result"].get("reason", ""))
            raise ScannerProtocolError(f"{name}: HTTP {resp.status_code} ({reason or 'no reason'})")
        reply = parse_reply(data, name)
        self.rtt_s.append(rtt)
        return reply

    def _get(self, service: str, call: str, params: dict[str, Any] | None = None, **kw: Any) -> Reply:
        return self.call("GET", service, call, params, **kw)

    def _post(self, service: str, call: str, params: dict[str, Any] | None = None, **kw: Any) -> Reply:
        return self.call("POST", service, call, params, **kw)

    # ------------------------------------------------------------------------------ remote
    def is_active(self, versioned: bool = True) -> bool:
        """``remote/getIsActive`` (no session); ``versioned=False`` uses the ``/SRC/product/remote`` alias."""
        return bool(self._get("remote", "getIsActive", session=False, versioned=versioned).value)

    def version(self, versioned: bool = True) -> str:
        return str(self._get("remote", "getVersion", session=False, versioned=versioned).value)

    # ------------------------------------------------------------------------------ authorization
    def register(self, licence: Licence | str | Path) -> str:
        """Register with a licence (a ``Licence`` or the path of a licence file); returns the session id."""
        lic = licence if isinstance(licence, Licence) else load_licence(licence)
        r = self._post("authorization", "register", {"license": lic.block, "name": self.client_name}, session=False)
        sid = r.get("sessionId")
        if sid is None and isinstance(r.value, dict):  # tolerate the id inside "value"
            sid = r.value.get("sessionId")
        if not sid:
            raise ScannerProtocolError("authorization/register: reply has no sessionId")
        self.session_id = str(sid)
        self.privilege_level = str(r.get("privilegeLevel", ""))
        log.info("registered with the scanner as %r (privilege %s)", self.client_name, self.privilege_level)
        return self.session_id

    def is_registered(self) -> bool:
        return bool(self._get("authorization", "getIsRegistered").value)

    def deregister(self) -> None:
        self._post("authorization", "deregister")
        self.session_id = None

    # ------------------------------------------------------------------------------ host control
    def host_control_state(self) -> HostControlState:
        v = self._get("hostControl", "getState").value
        if not isinstance(v, dict):
            raise ScannerProtocolError(f"hostControl/getState: value is {v!r:.60}, expected an object")
        return HostControlState(bool(v.get("hasControl")), bool(v.get("canRequestControl")),
                                bool(v.get("canReleaseControl")), str(v.get("cannotRequestControlReason") or ""))

    def request_control(self) -> None:
        self._post("hostControl", "requestControl")

    def release_control(self) -> None:
        self._post("hostControl", "releaseControl")

    def system_info(self) -> dict[str, Any]:
        v = self._get("systemInformation", "getSystemInfo").value
        if not isinstance(v, dict):
            raise ScannerProtocolError("systemInformation/getSystemInfo: value is not an object")
        return v

    # ------------------------------------------------------------------------------ templates
    def templates(self) -> list[TemplateInfo]:
        v = self._get("templateExecution", "getTemplates").value
        if not isinstance(v, list):
            raise ScannerProtocolError("templateExecution/getTemplates: value is not a list")
        out = []
        for i, t in enumerate(v):
            if not isinstance(t, dict) or "id" not in t:
                raise ScannerProtocolError(f"templateExecution/getTemplates: entry {i} has no id")
            out.append(TemplateInfo(str(t["id"]), str(t.get("label", "")), bool(t.get("isInteractive", False))))
        return out

    def find_template(self, *, interactive: bool | None = None, label_contains: str = "") -> TemplateInfo:
        """The first template matching; ``ScannerProtocolError`` naming the templates if none does."""
        ts = self.templates()
        for t in ts:
            if interactive is not None and t.is_interactive != interactive:
                continue
            if label_contains.lower() not in t.label.lower():
                continue
            return t
        raise ScannerProtocolError(f"no template with interactive={interactive} and label containing "
                                   f"{label_contains!r} among {[t.label for t in ts]}")

    def execution_state(self) -> ExecutionState:
        v = self._get("templateExecution", "getState").value
        if not isinstance(v, dict):
            raise ScannerProtocolError("templateExecution/getState: value is not an object")
        rt = v.get("runningTemplate") or {}
        rid = str(rt.get("id", "")) if isinstance(rt, dict) else ""
        running = rid if rid and rid.strip("0-") and rt.get("isApplicable", True) else None
        return ExecutionState(str(v.get("executionState", "")), running,
                              bool(rt.get("isInteractive", False)) if isinstance(rt, dict) else False,
                              bool(v.get("canStart", False)), bool(v.get("canStop", False)))

    def start(self, template_id: str) -> None:
        self._post("templateExecution", "start", {"id": template_id}, timeout_s=self.start_stop_timeout_s)

    def stop(self) -> None:
        self._post("templateExecution", "stop", timeout_s=self.start_stop_timeout_s)

    def wait_for_execution_state(self, states: tuple[str, ...], timeout_s: float = 10.0,
                                 poll_s: float = 0.02) -> ExecutionState:
        deadline = time.monotonic() + timeout_s
        while True:
            st = self.execution_state()
            if st.execution_state in states:
                return st
            if time.monotonic() >= deadline:
                raise ScannerTimeout(f"execution state {st.execution_state!r} did not become one of {states} "
                                     f"within {timeout_s:.1f} s")
            time.sleep(poll_s)

    def open_template(self, template_id: str) -> None:
        self._post("templateModification", "open", {"id": template_id})

    def close_template(self, save_changes: bool = True) -> None:
        self._post("templateModification", "close", {"saveChanges": bool(save_changes)})

    def modification_state(self) -> dict[str, Any]:
        v = self._get("templateModification", "getState").value
        if not isinstance(v, dict):
            raise ScannerProtocolError("templateModification/getState: value is not an object")
        return v

    # ------------------------------------------------------------------------------ parameters
    def number_of_slice_groups(self) -> int:
        return int(self._get("parameter/standard", "getNumberOfSliceGroups").value)

    def set_slice_position_pcs(self, index: int, position_patient: ArrayLike, allow_side_effects: bool = True
                               ) -> FloatArray:
        """Set a slice group's centre (patient LPS mm); returns what the scanner applied."""
        r = self._post("parameter/standard", "setSlicePositionPcs",
                       {"index": int(index), "value": pcs(position_patient), "allowSideEffects": allow_side_effects})
        return from_pcs(get_field(r.body, "valueSet", "setSlicePositionPcs"), "setSlicePositionPcs.valueSet")

    def get_slice_position_pcs(self, index: int) -> FloatArray:
        return from_pcs(self._get("parameter/standard", "getSlicePositionPcs", {"index": int(index)}).value,
                        "getSlicePositionPcs.value")

    def set_slice_orientation_pcs(self, index: int, pose: SlicePose, allow_side_effects: bool = True
                                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Set a slice group's orientation from ``pose`` (normalised for Access-i first); returns the
        applied (normal, phase, read) from the echo."""
        p = pose.normalized_for_access_i()
        r = self._post("parameter/standard", "setSliceOrientationPcs",
                       {"index": int(index), "normal": pcs(p.normal), "phase": pcs(p.phase), "read": pcs(p.read),
                        "allowSideEffects": allow_side_effects})
        return tuple(from_pcs(get_field(r.body, k, "setSliceOrientationPcs"), k)  # type: ignore[return-value]
                     for k in ("normalSet", "phaseSet", "readSet"))

    def get_slice_orientation_pcs(self, index: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        r = self._get("parameter/standard", "getSliceOrientationPcs", {"index": int(index)})
        src = r.value if isinstance(r.value, dict) and "normal" in r.value else r.body
        return tuple(from_pcs(get_field(src, k, "getSliceOrientationPcs"), k)  # type: ignore[return-value]
                     for k in ("normal", "phase", "read"))

    def set_slice_position_dcs(self, index: int, position_patient: ArrayLike, allow_side_effects: bool = True
                               ) -> FloatArray:
        """As ``set_slice_position_pcs`` but over the device-frame service; patient mm in and out."""
        pd = transform_points(self.T_device_patient, np.asarray(position_patient, dtype=np.float64))
        r = self._post("parameter/standard", "setSlicePositionDcs",
                       {"index": int(index), "value": dcs(pd), "allowSideEffects": allow_side_effects})
        got = from_dcs(get_field(r.body, "valueSet", "setSlicePositionDcs"), "setSlicePositionDcs.valueSet")
        return transform_points(invert_transform(self.T_device_patient), got)

    def get_slice_position_dcs(self, index: int) -> FloatArray:
        got = from_dcs(self._get("parameter/standard", "getSlicePositionDcs", {"index": int(index)}).value,
                       "getSlicePositionDcs.value")
        return transform_points(invert_transform(self.T_device_patient), got)

    def set_slice_orientation_dcs(self, index: int, pose: SlicePose, allow_side_effects: bool = True
                                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
        p = pose.normalized_for_access_i()
        Td = self.T_device_patient
        r = self._post("parameter/standard", "setSliceOrientationDcs",
                       {"index": int(index), "normal": dcs(transform_vectors(Td, p.normal)),
                        "phase": dcs(transform_vectors(Td, p.phase)), "read": dcs(transform_vectors(Td, p.read)),
                        "allowSideEffects": allow_side_effects})
        Tp = invert_transform(Td)
        return tuple(transform_vectors(Tp, from_dcs(get_field(r.body, k, "setSliceOrientationDcs"), k))  # type: ignore[return-value]
                     for k in ("normalSet", "phaseSet", "readSet"))

    def get_slice_orientation_dcs(self, index: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        r = self._get("parameter/standard", "getSliceOrientationDcs", {"index": int(index)})
        src = r.value if isinstance(r.value, dict) and "normal" in r.value else r.body
        Tp = invert_transform(self.T_device_patient)
        return tuple(transform_vectors(Tp, from_dcs(get_field(src, k, "getSliceOrientationDcs"), k))  # type: ignore[return-value]
                     for k in ("normal", "phase", "read"))

    def set_slice_pose(self, index: int, pose: SlicePose, allow_side_effects: bool = True) -> SlicePose:
        """Orientation then position of a slice group (PCS); returns the pose the scanner echoed."""
        n, ph, rd = self.set_slice_orientation_pcs(index, pose, allow_side_effects)
        pos = self.set_slice_position_pcs(index, pose.position, allow_side_effects)
        return SlicePose(pos, n, ph, rd)

    def get_slice_pose(self, index: int) -> SlicePose:
        n, ph, rd = self.get_slice_orientation_pcs(index)
        return SlicePose(self.get_slice_position_pcs(index), n, ph, rd)

    def _scalar(self, call: str, index: int, value: float | None = None, allow_side_effects: bool = True) -> Any:
        if value is None:
            return self._get("parameter/standard", "get" + call, {"index": int(index)}).value
        r = self._post("parameter/standard", "set" + call,
                       {"index": int(index), "value": value, "allowSideEffects": allow_side_effects})
        return get_field(r.body, "valueSet", "set" + call)

    def get_slice_thickness(self, index: int) -> float:
        return float(self._scalar("SliceThickness", index))

    def set_slice_thickness(self, index: int, mm: float, allow_side_effects: bool = True) -> float:
        return float(self._scalar("SliceThickness", index, float(mm), allow_side_effects))

    def get_field_of_view_read(self, index: int) -> float:
        return float(self._scalar("FieldOfViewRead", index))

    def set_field_of_view_read(self, index: int, mm: float, allow_side_effects: bool = True) -> float:
        return float(self._scalar("FieldOfViewRead", index, float(mm), allow_side_effects))

    def get_base_resolution(self, index: int) -> int:
        return int(self._scalar("BaseResolution", index))

    def set_base_resolution(self, index: int, n: int, allow_side_effects: bool = True) -> int:
        return int(self._scalar("BaseResolution", index, int(n), allow_side_effects))

    # ------------------------------------------------------------------------------ images
    def connect_image_service(self) -> None:
        self._post("image", "connectServiceToDefaultWebSocket")

    def set_image_format(self, fmt: str) -> None:
        if fmt not in IMAGE_FORMATS:
            raise ValueError(f"image format {fmt!r} is not one of {IMAGE_FORMATS}")
        self._post("image", "setImageFormat", {"value": fmt})

    def open_image_stream(self, fmt: str = "raw16bit", *, wait_connected_s: float = 3.0, **stream_kw: Any
                          ) -> ImageStream:
        """Call order: open the websocket, ``image/connectServiceToDefaultWebSocket``, ``setImageFormat``.
        After a reconnection the stream repeats both calls (a scanner may bind the service per socket)."""
        if self.session_id is None:
            raise ScannerRefused("notRegistered", "image stream", "register first")
        resubscribe_client = self

        def on_connect(reconnected: bool) -> None:
            if reconnected:
                resubscribe_client._resubscribe(fmt)

        stream = ImageStream(self.ws_url, self.session_id, self.ssl_context, on_connect=on_connect,
                             tz=self.scanner_tz, **stream_kw)
        stream.start(wait_connected_s=wait_connected_s)
        self._streams.append(stream)
        try:
            self.connect_image_service()
            self.set_image_format(fmt)
        except ScannerError:
            stream.stop()
            self._streams.remove(stream)
            raise
        return stream

    def _resubscribe(self, fmt: str) -> None:
        # Runs in the stream thread; a separate short-lived HTTP client keeps this one single-threaded.
        with httpx.Client(verify=self.ssl_context if self.ssl_context is not None else False,
                          timeout=httpx.Timeout(self.timeout_s)) as http:
            for call, extra in (("connectServiceToDefaultWebSocket", {}), ("setImageFormat", {"value": fmt})):
                resp = http.post(self._url("image", call), json={"sessionId": self.session_id, **extra})
                parse_reply(resp.json(), f"image/{call}")

    # ------------------------------------------------------------------------------ workflows
    def configure_template(self, template_id: str, poses: dict[int, SlicePose], *,
                           allow_side_effects: bool = True) -> dict[int, SlicePose]:
        """open → set each slice group's pose → close(save); returns the applied poses (echoes)."""
        self.open_template(template_id)
        try:
            applied = {i: self.set_slice_pose(i, p, allow_side_effects) for i, p in poses.items()}
        except ScannerError:
            self.close_template(save_changes=False)
            raise
        self.close_template(save_changes=True)
        return applied

    def move_slices(self, template_id: str, poses: dict[int, SlicePose], *, allow_side_effects: bool = True,
                    restart: bool = True) -> dict[int, SlicePose]:
        """Put slice groups at ``poses`` the way the contract allows: live while an interactive template
        runs; otherwise stop → wait until idle → open → set → close → start again (``restart``).
        Returns the echoed poses; confirm from the frames with ``ImageStream.wait_for_geometry``."""
        st = self.execution_state()
        if st.running_template_id is not None and st.running_is_interactive:
            return {i: self.set_slice_pose(i, p, allow_side_effects) for i, p in poses.items()}
        was_running = st.running_template_id is not None
        if was_running:
            self.stop()
            self.wait_for_execution_state(("idle",), self.start_stop_timeout_s)
        applied = self.configure_template(template_id, poses, allow_side_effects=allow_side_effects)
        if was_running and restart:
            self.start(template_id)
        return applied

    def acquire_volume(self, template_id: str, stream: ImageStream, timeout_s: float = 120.0) -> Volume:
        """Run a 3D template and assemble its slices into a ``Volume`` (stray 2D frames are skipped)."""
        assembler = VolumeAssembler()
        stream.drain()
        self.start(template_id)
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ScannerTimeout(f"3D series incomplete after {timeout_s:.0f} s (received {assembler.pending()})")
            frame = stream.get(timeout_s=remaining)
            vol = assembler.add(frame)
            if vol is not None:
                return vol
