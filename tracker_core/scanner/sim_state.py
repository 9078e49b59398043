"""The simulated scanner's state machine (shared/access-i.md), apart from any networking.

``ScannerState.handle(service, call, params)`` returns the reply envelope of one REST call. The
acquisition loop (sim_server) asks ``next_acquisition()`` for what to acquire next and reads the
geometry in force at that moment. Thread-safe: one lock around all state.

Refusal reasons: ``notRegistered`` (no sessionId), ``invalidSession`` (unknown or deregistered id),
``clientInControl`` (another client has control), ``notInControl`` (ours: nobody has given you control),
``templateNotOpen``, ``notInteractive`` (geometry change while a non-interactive template runs),
``invalidGeometry``, and (ours) ``invalidLicense``, ``licenseExpired``, ``licenseNotYetValid``,
``unknownTemplate``, ``templateOpen``, ``templateRunning``, ``templateAlreadyOpen``, ``invalidIndex``,
``valueOutOfRange``, ``parameterNotEditable``, ``invalidValue``, ``unknownService``, ``badRequest``.
"""

from __future__ import annotations

import copy
import datetime as dt
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from tracker_core.geometry import (
    FloatArray,
    GeometryError,
    SlicePose,
    invert_transform,
    transform_points,
    transform_vectors,
)

from .envelope import dcs, envelope, from_dcs, from_pcs, pcs
from .errors import ScannerProtocolError
from .frames import IMAGE_FORMATS
from .licence import LicenceError, check_licence_block, licence_valid_on

IDLE_TEMPLATE_ID = "00000000-0000-0000-0000-000000000000"
#: Geometry tolerance for "unit length / orthogonal / phase × read" on setters.
GEOMETRY_TOL = 1e-4
POSITION_LIMIT_MM = 400.0
THICKNESS_RANGE_MM = (0.5, 20.0)
FOV_READ_RANGE_MM = (50.0, 500.0)
BASE_RESOLUTION_RANGE = (32, 512)


class Refusal(Exception):  # noqa: N818 (internal control flow: a refusal reply)
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass
class SliceGroup:
    """One slice group's parameters: a square matrix of ``base_resolution`` over ``fov_read_mm``."""

    pose: SlicePose
    thickness_mm: float = 5.0
    fov_read_mm: float = 288.0
    base_resolution: int = 192

    @property
    def shape(self) -> tuple[int, int]:
        return (self.base_resolution, self.base_resolution)

    @property
    def spacing_mm(self) -> tuple[float, float]:
        s = self.fov_read_mm / self.base_resolution
        return (s, s)


@dataclass
class Template:
    id: str
    label: str
    is_interactive: bool
    dimension: str
    """``"2D"`` (slice groups acquired in turn) or ``"3D"`` (the pre-op volume, slice by slice)."""
    groups: list[SliceGroup]
    acquisition_parameters: dict[str, Any]
    sequence_name: str

    def summary(self) -> dict[str, Any]:
        return {"id": self.id, "label": self.label, "isInteractive": self.is_interactive}


@dataclass
class Session:
    id: str
    name: str
    privilege_level: str
    image_connected: bool = False
    image_format: str = "raw16bit"


@dataclass
class Acquisition:
    """What the loop acquires next: everything frozen at the acquisition's start."""

    template_id: str
    dimension: str
    group_index: int
    group: SliceGroup
    instance_number: int
    slice_index: int
    number_of_slices: int | None
    series_uuid: str
    protocol_name: str
    sequence_name: str
    acquisition_parameters: dict[str, Any]


@dataclass
class Faults:
    drop_frames: int = 0
    delays: list[dict[str, Any]] = field(default_factory=list)
    refusals: list[dict[str, Any]] = field(default_factory=list)
    dropped_total: int = 0


def template_uuid(label: str) -> str:
    return str(uuid.uuid5(uuid.NAMESPACE_URL, "needle-console/sim-template/" + label))


def default_realtime_poses() -> list[SlicePose]:
    """Three axial slices near the centre of the breast phantom (entry, tip, refined) until set."""
    ax = [SlicePose.from_vectors([0.0, 0.0, z], [0, 0, 1], [1, 0, 0], [0, 1, 0]) for z in (20.0, 0.0)]
    sag = SlicePose.from_vectors([0.0, 0.0, 10.0], [1, 0, 0], [0, 1, 0], [0, 0, 1])
    return [*ax, sag]


class ScannerState:
    """Sessions, host control, templates, open template, execution state, parameters and faults."""

    def __init__(self, *, prepare_s: float = 0.05,
                 field_strength_T: float = 1.5, today: Callable[[], dt.date] | None = None,
                 T_device_patient: FloatArray | None = None) -> None:
        self.lock = threading.RLock()
        self.sessions: dict[str, Session] = {}
        self.control_owner: str | None = None
        self.field_strength_T = float(field_strength_T)
        self.prepare_s = float(prepare_s)
        self.today = today or (lambda: dt.datetime.now(dt.UTC).date())
        self.T_device_patient = np.diag([1.0, -1.0, -1.0, 1.0]) if T_device_patient is None else T_device_patient
        rt = Template(template_uuid("realtime-bssfp"), "Real-time bSSFP (3 slice groups, interactive)", True, "2D",
                      [SliceGroup(p) for p in default_realtime_poses()],
                      {"TE": 2.0, "TR": 4.0, "flipAngle": 40.0, "dimension": "2D"}, "*trufi2d1")
        # The 3D group describes the renderer's volume; sim_server updates it when the volume is rendered.
        vpose = SlicePose.from_vectors([0, 0, 0], [0, 0, 1], [1, 0, 0], [0, 1, 0])
        vol = Template(template_uuid("truefisp-3d"), "3D TrueFISP pre-op volume", False, "3D",
                       [SliceGroup(vpose, thickness_mm=1.5, fov_read_mm=288.0, base_resolution=192)],
                       {"TE": 2.2, "TR": 4.4, "flipAngle": 50.0, "dimension": "3D"}, "*tfi3d1")
        self.templates: dict[str, Template] = {t.id: t for t in (rt, vol)}
        self.open_template: str | None = None
        self._open_backup: list[SliceGroup] | None = None
        self.running: str | None = None
        self.execution_state = "idle"
        self.preparing_until = 0.0
        self.series_uuid = ""
        self.instance_number = 0
        self.cycle = 0
        self.number_of_slices: int | None = None
        self.faults = Faults()
        self.volume_ready = threading.Event()
        self.last_truth: dict[int, dict[str, Any]] = {}
        self.truth_provider: Callable[[], dict[str, Any]] | None = None
        self.changes = 0  # bumped on every state change the loop cares about
        self._dispatch: dict[tuple[str, str], Callable[[dict[str, Any]], dict[str, Any]]] | None = None

    # ------------------------------------------------------------------------------- dispatch
    def handle(self, service: str, call: str, params: dict[str, Any]) -> dict[str, Any]:
        """One REST call → reply envelope. ``service`` like ``parameter/standard``; case-insensitive."""
        s, c = service.strip("/").lower(), call.lower()
        if self._dispatch is None:
            self._dispatch = self._table()
        fn = self._dispatch.get((s, c))
        with self.lock:
            try:
                if fn is None:
                    raise Refusal("unknownService")
                if s != "simulation":
                    refusal = self._take_fault(self.faults.refusals, s, c)
                    if refusal is not None:
                        raise Refusal(str(refusal.get("reason") or "simulatedRefusal"))
                return fn(params)
            except Refusal as r:
                return envelope(success=False, reason=r.reason)
            except (ScannerProtocolError, GeometryError, TypeError, ValueError, KeyError) as exc:
                return envelope(success=False, reason="badRequest", message=str(exc))

    def reply_delay_s(self, service: str, call: str) -> float:
        """Seconds the server should hold this reply (``delay`` fault), consuming the fault."""
        with self.lock:
            d = self._take_fault(self.faults.delays, service.strip("/").lower(), call.lower())
            return 0.0 if d is None else float(d.get("ms", 0.0)) / 1000.0

    @staticmethod
    def _take_fault(faults: list[dict[str, Any]], s: str, c: str) -> dict[str, Any] | None:
        for f in faults:
            fs, fc = str(f.get("service") or "").lower().strip("/"), str(f.get("call") or "").lower()
            if (not fs or fs == s) and (not fc or fc == c):
                f["count"] = int(f.get("count", 1)) - 1
                if f["count"] <= 0:
                    faults.remove(f)
                return f
        return None

    def _table(self) -> dict[tuple[str, str], Callable[[dict[str, Any]], dict[str, Any]]]:
        return {
            ("remote", "getisactive"): lambda p: envelope(True, isProductionSystem=False),
            ("remote", "getversion"): lambda p: envelope("2.0"),
            ("authorization", "register"): self._register,
            ("authorization", "getisregistered"): self._is_registered,
            ("authorization", "deregister"): self._deregister,
            ("hostcontrol", "getstate"): self._control_state,
            ("hostcontrol", "requestcontrol"): self._request_control,
            ("hostcontrol", "releasecontrol"): self._release_control,
            ("systeminformation", "getsysteminfo"): self._system_info,
            ("templateexecution", "gettemplates"): self._templates,
            ("templateexecution", "getstate"): self._execution_state,
            ("templateexecution", "start"): self._start,
            ("templateexecution", "stop"): self._stop,
            ("templatemodification", "open"): self._open,
            ("templatemodification", "close"): self._close,
            ("templatemodification", "getstate"): self._modification_state,
            ("parameter/standard", "getnumberofslicegroups"): self._n_groups,
            ("parameter/standard", "getnumberofslices"): self._n_slices,
            ("parameter/standard", "setslicepositionpcs"): lambda p: self._set_position(p, "pcs"),
            ("parameter/standard", "setslicepositiondcs"): lambda p: self._set_position(p, "dcs"),
            ("parameter/standard", "getslicepositionpcs"): lambda p: self._get_position(p, "pcs"),
            ("parameter/standard", "getslicepositiondcs"): lambda p: self._get_position(p, "dcs"),
            ("parameter/standard", "setsliceorientationpcs"): lambda p: self._set_orientation(p, "pcs"),
            ("parameter/standard", "setsliceorientationdcs"): lambda p: self._set_orientation(p, "dcs"),
            ("parameter/standard", "getsliceorientationpcs"): lambda p: self._get_orientation(p, "pcs"),
            ("parameter/standard", "getsliceorientationdcs"): lambda p: self._get_orientation(p, "dcs"),
            ("parameter/standard", "getslicethickness"): lambda p: self._get_scalar(p, "thickness_mm"),
            ("parameter/standard", "setslicethickness"): lambda p: self._set_scalar(p, "thickness_mm"),
            ("parameter/standard", "getfieldofviewread"): lambda p: self._get_scalar(p, "fov_read_mm"),
            ("parameter/standard", "setfieldofviewread"): lambda p: self._set_scalar(p, "fov_read_mm"),
            ("parameter/standard", "getbaseresolution"): lambda p: self._get_scalar(p, "base_resolution"),
            ("parameter/standard", "setbaseresolution"): lambda p: self._set_scalar(p, "base_resolution"),
            ("image", "connectservicetodefaultwebsocket"): self._connect_image,
            ("image", "setimageformat"): self._set_image_format,
            ("image", "getimageformat"): lambda p: envelope(self._session(p).image_format),
            ("simulation", "gettruth"): self._truth,
            ("simulation", "injectfault"): self._inject_fault,
        }

    # ------------------------------------------------------------------------------- sessions
    def _session(self, p: dict[str, Any]) -> Session:
        sid = p.get("sessionId")
        if sid in (None, ""):
            raise Refusal("notRegistered")
        s = self.sessions.get(str(sid))
        if s is None:
            raise Refusal("invalidSession")
        return s

    def session_for_websocket(self, session_id: str) -> Session | None:
        with self.lock:
            return self.sessions.get(session_id)

    def _register(self, p: dict[str, Any]) -> dict[str, Any]:
        block = p.get("license", p.get("licence"))
        try:
            lic = check_licence_block(block, "register.license")
        except LicenceError:
            raise Refusal("invalidLicense") from None
        why = licence_valid_on(lic, self.today())
        if why:
            raise Refusal(why)
        sid = str(uuid.uuid4())
        self.sessions[sid] = Session(sid, str(p.get("name") or "client"), lic.privilege_level())
        return envelope(sessionId=sid, privilegeLevel=lic.privilege_level())

    def _is_registered(self, p: dict[str, Any]) -> dict[str, Any]:
        s = self.sessions.get(str(p.get("sessionId")))
        return envelope(s is not None, privilegeLevel=s.privilege_level if s else "none")

    def _deregister(self, p: dict[str, Any]) -> dict[str, Any]:
        s = self._session(p)
        if self.control_owner == s.id:
            self.control_owner = None
        del self.sessions[s.id]
        self.changes += 1
        return envelope()

    # ------------------------------------------------------------------------------- host control
    def _need_control(self, s: Session) -> None:
        if self.control_owner == s.id:
            return
        raise Refusal("clientInControl" if self.control_owner is not None else "notInControl")

    def _control_state(self, p: dict[str, Any]) -> dict[str, Any]:
        s = self._session(p)
        has = self.control_owner == s.id
        other = self.control_owner is not None and not has
        return envelope({"hasControl": has, "canRequestControl": not has and not other,
                         "canReleaseControl": has, "cannotRequestControlReason": "clientInControl" if other else ""})

    def _request_control(self, p: dict[str, Any]) -> dict[str, Any]:
        s = self._session(p)
        if self.control_owner not in (None, s.id):
            raise Refusal("clientInControl")
        self.control_owner = s.id
        return envelope()

    def _release_control(self, p: dict[str, Any]) -> dict[str, Any]:
        s = self._session(p)
        self._need_control(s)
        self.control_owner = None
        return envelope()

    def _system_info(self, p: dict[str, Any]) -> dict[str, Any]:
        self._session(p)
        return envelope({"systemModel": "needle-console simulated scanner", "fieldStrength": f"{self.field_strength_T}",
                         "gradientType": "simulated", "numberOfRxChannels": 16, "softwareVersion": "SIM_1.0",
                         "serialNumber": "SIM-0000"})

    # ------------------------------------------------------------------------------- templates
    def _template(self, p: dict[str, Any]) -> Template:
        t = self.templates.get(str(p.get("id")))
        if t is None:
            raise Refusal("unknownTemplate")
        return t

    def _templates(self, p: dict[str, Any]) -> dict[str, Any]:
        self._session(p)
        return envelope([t.summary() for t in self.templates.values()])

    def _execution_state(self, p: dict[str, Any]) -> dict[str, Any]:
        s = self._session(p)
        self._advance_preparing()
        t = self.templates.get(self.running or "")
        running = ({"isApplicable": True, "isTemplate": True, **t.summary()} if t else
                   {"isApplicable": False, "isTemplate": False, "isInteractive": False, "id": IDLE_TEMPLATE_ID,
                    "label": ""})
        can_start = self.control_owner == s.id and self.running is None and self.open_template is None
        return envelope({"runningTemplate": running, "canStart": can_start, "canStop": self.running is not None,
                         "canPause": False, "canContinue": False, "executionState": self.execution_state})

    def _start(self, p: dict[str, Any]) -> dict[str, Any]:
        s = self._session(p)
        self._need_control(s)
        t = self._template(p)
        if self.running is not None:
            raise Refusal("templateRunning")
        if self.open_template is not None:
            raise Refusal("templateOpen")
        self.running = t.id
        self.execution_state = "preparing"
        self.preparing_until = time.monotonic() + self.prepare_s
        self.series_uuid = str(uuid.uuid4())
        self.instance_number = 0
        self.cycle = 0
        self.number_of_slices = None
        self.volume_ready.clear()
        self.changes += 1
        return envelope()

    def _stop(self, p: dict[str, Any]) -> dict[str, Any]:
        self._session(p)  # always allowed, even without control
        self.stop_running()
        return envelope()

    def stop_running(self) -> None:
        with self.lock:
            self.running = None
            self.execution_state = "idle"
            self.number_of_slices = None
            self.changes += 1

    def _advance_preparing(self) -> None:
        if self.execution_state != "preparing" or self.running is None:
            return
        t = self.templates[self.running]
        ready = self.volume_ready.is_set() if t.dimension == "3D" else True
        if ready and time.monotonic() >= self.preparing_until:
            self.execution_state = "scanning"

    def _open(self, p: dict[str, Any]) -> dict[str, Any]:
        s = self._session(p)
        self._need_control(s)
        t = self._template(p)
        if self.open_template is not None:
            raise Refusal("templateAlreadyOpen")
        if self.running is not None:
            raise Refusal("templateRunning")
        self.open_template = t.id
        self._open_backup = copy.deepcopy(t.groups)
        return envelope()

    def _close(self, p: dict[str, Any]) -> dict[str, Any]:
        s = self._session(p)
        self._need_control(s)
        if self.open_template is None:
            raise Refusal("templateNotOpen")
        if not bool(p.get("saveChanges", True)) and self._open_backup is not None:
            self.templates[self.open_template].groups = self._open_backup
        self.open_template = None
        self._open_backup = None
        return envelope()

    def _modification_state(self, p: dict[str, Any]) -> dict[str, Any]:
        s = self._session(p)
        t = self.templates.get(self.open_template or "")
        ctl = self.control_owner == s.id
        return envelope({"openTemplate": t.summary() if t else None,
                         "canOpen": ctl and t is None and self.running is None, "canClose": ctl and t is not None})

    # ------------------------------------------------------------------------------- parameters
    def _param_template(self, p: dict[str, Any], write: bool) -> Template:
        s = self._session(p)
        if write:
            self._need_control(s)
        if self.open_template is not None:
            return self.templates[self.open_template]
        if self.running is not None:
            t = self.templates[self.running]
            if write and not t.is_interactive:
                raise Refusal("notInteractive")
            return t
        raise Refusal("templateNotOpen")

    def _group(self, p: dict[str, Any], write: bool) -> tuple[Template, SliceGroup]:
        t = self._param_template(p, write)
        try:
            idx = int(p.get("index", 0))
        except (TypeError, ValueError):
            raise Refusal("invalidIndex") from None
        if not 0 <= idx < len(t.groups):
            raise Refusal("invalidIndex")
        if write and t.dimension == "3D":
            raise Refusal("parameterNotEditable")
        return t, t.groups[idx]

    def _n_groups(self, p: dict[str, Any]) -> dict[str, Any]:
        return envelope(len(self._param_template(p, False).groups))

    def _n_slices(self, p: dict[str, Any]) -> dict[str, Any]:
        t = self._param_template(p, False)
        return envelope(self.number_of_slices or 1 if t.dimension == "3D" else 1)

    def _to_patient_vec(self, v: FloatArray, frame: str, point: bool) -> FloatArray:
        if frame == "pcs":
            return v
        T = invert_transform(self.T_device_patient)
        return transform_points(T, v) if point else transform_vectors(T, v)

    def _out(self, v: FloatArray, frame: str, point: bool) -> dict[str, float]:
        if frame == "pcs":
            return pcs(v)
        return dcs(transform_points(self.T_device_patient, v) if point else transform_vectors(self.T_device_patient, v))

    def _vec(self, obj: Any, frame: str, where: str) -> FloatArray:
        try:
            return from_pcs(obj, where) if frame == "pcs" else from_dcs(obj, where)
        except ScannerProtocolError:
            raise Refusal("invalidGeometry") from None

    def _set_position(self, p: dict[str, Any], frame: str) -> dict[str, Any]:
        _, g = self._group(p, True)
        pos = self._to_patient_vec(self._vec(p.get("value"), frame, "value"), frame, True)
        if np.any(np.abs(pos) > POSITION_LIMIT_MM):
            if not p.get("allowSideEffects", False):
                raise Refusal("invalidGeometry")
            pos = np.clip(pos, -POSITION_LIMIT_MM, POSITION_LIMIT_MM)
        g.pose = SlicePose(pos, g.pose.normal, g.pose.phase, g.pose.read)
        self.changes += 1
        return envelope(valueSet=self._out(pos, frame, True))

    def _get_position(self, p: dict[str, Any], frame: str) -> dict[str, Any]:
        _, g = self._group(p, False)
        return envelope(self._out(g.pose.position, frame, True))

    def _set_orientation(self, p: dict[str, Any], frame: str) -> dict[str, Any]:
        _, g = self._group(p, True)
        n, ph, rd = (self._to_patient_vec(self._vec(p.get(k), frame, k), frame, False)
                     for k in ("normal", "phase", "read"))
        pose = conforming_orientation(g.pose.position, n, ph, rd, bool(p.get("allowSideEffects", False)))
        g.pose = pose
        self.changes += 1
        return envelope(normalSet=self._out(pose.normal, frame, False), phaseSet=self._out(pose.phase, frame, False),
                        readSet=self._out(pose.read, frame, False))

    def _get_orientation(self, p: dict[str, Any], frame: str) -> dict[str, Any]:
        _, g = self._group(p, False)
        return envelope(normal=self._out(g.pose.normal, frame, False), phase=self._out(g.pose.phase, frame, False),
                        read=self._out(g.pose.read, frame, False))

    _SCALARS: ClassVar[dict[str, tuple[float, float]]] = {
        "thickness_mm": THICKNESS_RANGE_MM, "fov_read_mm": FOV_READ_RANGE_MM, "base_resolution": BASE_RESOLUTION_RANGE}

    def _get_scalar(self, p: dict[str, Any], attr: str) -> dict[str, Any]:
        _, g = self._group(p, False)
        return envelope(getattr(g, attr))

    def _set_scalar(self, p: dict[str, Any], attr: str) -> dict[str, Any]:
        _, g = self._group(p, True)
        try:
            v = float(p.get("value"))  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise Refusal("invalidValue") from None
        if not np.isfinite(v):
            raise Refusal("invalidValue")
        lo, hi = self._SCALARS[attr]
        if attr == "base_resolution" and v != int(v):
            raise Refusal("invalidValue")
        if not lo <= v <= hi:
            if not p.get("allowSideEffects", False):
                raise Refusal("valueOutOfRange")
            v = min(max(v, lo), hi)
        setattr(g, attr, int(v) if attr == "base_resolution" else v)
        self.changes += 1
        return envelope(valueSet=getattr(g, attr))

    # ------------------------------------------------------------------------------- image service
    def _connect_image(self, p: dict[str, Any]) -> dict[str, Any]:
        self._session(p).image_connected = True
        return envelope()

    def _set_image_format(self, p: dict[str, Any]) -> dict[str, Any]:
        s = self._session(p)
        v = str(p.get("value", "")).lower()
        if v not in IMAGE_FORMATS:
            raise Refusal("invalidValue")
        s.image_format = v
        return envelope(valueSet=v)

    def image_sessions(self) -> dict[str, str]:
        """session id → image format, for sessions whose image service is connected."""
        with self.lock:
            return {s.id: s.image_format for s in self.sessions.values() if s.image_connected}

    # ------------------------------------------------------------------------------- simulation/
    def _truth(self, p: dict[str, Any]) -> dict[str, Any]:
        world = self.truth_provider() if self.truth_provider else {}
        return envelope({**world, "lastFrameTruth": {str(k): v for k, v in self.last_truth.items()},
                         "executionState": self.execution_state})

    def _inject_fault(self, p: dict[str, Any]) -> dict[str, Any]:
        kind = str(p.get("kind", ""))
        count = int(p.get("count", 1))
        if count < 1:
            raise Refusal("invalidValue")
        if kind == "dropFrames":
            self.faults.drop_frames += count
        elif kind == "delay":
            ms = float(p.get("ms", 0.0))
            if not 0 <= ms <= 60_000:
                raise Refusal("invalidValue")
            self.faults.delays.append({"ms": ms, "count": count, "service": p.get("service"), "call": p.get("call")})
        elif kind == "refuse":
            self.faults.refusals.append({"reason": p.get("reason") or "simulatedRefusal", "count": count,
                                         "service": p.get("service"), "call": p.get("call")})
        elif kind == "disconnect":
            pass  # the server closes the websockets (it owns them)
        else:
            raise Refusal("invalidValue")
        return envelope()

    def take_drop(self) -> bool:
        with self.lock:
            if self.faults.drop_frames > 0:
                self.faults.drop_frames -= 1
                self.faults.dropped_total += 1
                return True
            return False

    # ------------------------------------------------------------------------------- acquisition
    def running_template(self) -> Template | None:
        with self.lock:
            self._advance_preparing()
            return self.templates.get(self.running or "")

    def next_acquisition(self) -> Acquisition | None:
        """The next slice to acquire (geometry frozen now), or None when not scanning."""
        with self.lock:
            self._advance_preparing()
            if self.execution_state != "scanning" or self.running is None:
                return None
            t = self.templates[self.running]
            if t.dimension == "3D":
                n = self.number_of_slices or 1
                if self.cycle >= n:
                    return None
                gi, slice_index = 0, self.cycle
            else:
                n = None
                gi = self.cycle % len(t.groups)
                slice_index = 0
            self.cycle += 1
            self.instance_number += 1
            return Acquisition(t.id, t.dimension, gi, copy.deepcopy(t.groups[gi]), self.instance_number,
                               slice_index, n, self.series_uuid, t.label, t.sequence_name,
                               dict(t.acquisition_parameters))

    def finish_3d_if_done(self) -> None:
        with self.lock:
            t = self.templates.get(self.running or "")
            if t is not None and t.dimension == "3D" and self.number_of_slices is not None \
                    and self.cycle >= self.number_of_slices:
                self.running = None
                self.execution_state = "idle"
                self.changes += 1


def conforming_orientation(position: FloatArray, normal: FloatArray, phase: FloatArray, read: FloatArray,
                           allow_side_effects: bool) -> SlicePose:
    """The geometry rules of the contract: unit, orthogonal, normal = phase × read, each largest component
    positive. Conforming input is applied as is; otherwise ``invalidGeometry`` unless side effects are
    allowed, in which case the nearest conforming geometry (normal kept, read made perpendicular, phase =
    read × normal, then the Access-i sign normalisation) is applied."""
    ok = True
    for v in (normal, phase, read):
        if abs(float(np.linalg.norm(v)) - 1.0) > GEOMETRY_TOL:
            ok = False
    dots = (float(normal @ phase), float(normal @ read), float(phase @ read))
    if ok and (max(abs(d) for d in dots) > GEOMETRY_TOL
               or float(np.linalg.norm(np.cross(phase, read) - normal)) > GEOMETRY_TOL):
        ok = False
    if ok:
        pose = SlicePose(position, normal, phase, read)
        if pose.is_access_i_conforming(tol=GEOMETRY_TOL):
            return pose
    if not allow_side_effects:
        raise Refusal("invalidGeometry")
    try:
        pose = SlicePose.from_normal(position, normal, read_hint=read)
        return pose.normalized_for_access_i()
    except GeometryError:
        raise Refusal("invalidGeometry") from None
