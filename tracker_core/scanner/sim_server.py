"""The simulated scanner as real servers: HTTPS REST (default 127.0.0.1:7787) and a secure websocket
image stream (7788, path ``/SRC?sessionId=ID``), per shared/access-i.md.

A fresh self-signed certificate (SAN 127.0.0.1 and localhost) is made at start-up; hand
``scanner.cert_path`` (or ``scanner.certificate.cert_pem``) to the client. Both servers, and the
acquisition loop, run in one asyncio loop on a background thread; rendering runs in a worker thread so
the servers stay responsive. Port 0 picks free ports (see ``.port`` / ``.ws_port`` after ``start``).

The acquisition loop acquires one slice per ``slice_period_s`` (default 289 ms), cycling through the
running template's slice groups, rendering each at the geometry in force when its acquisition starts,
and stamping the frame with the acquisition's end on the scanner clock (UTC). The 3D template sends the
renderer's volume slice by slice over ``volume_duration_s`` and then returns to idle by itself.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import datetime as dt
import json
import logging
import socket
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl

import numpy as np

from tracker_core.geometry import FloatArray, SlicePose, transform_points
from tracker_core.volume import Volume

from .envelope import envelope
from .frames import Quantisation, encode_frame
from .sim_render import SliceRenderer, VolumeResliceRenderer, WorldSource, jsonable
from .sim_state import Acquisition, ScannerState, SliceGroup
from .tls import SelfSignedCertificate, generate_self_signed

log = logging.getLogger(__name__)

CORRUPTION_MODES = ("malformedJson", "wrongSize", "brokenGeometry")


@dataclass
class SimScannerConfig:
    """Servers and timing of the simulated scanner."""

    host: str = "127.0.0.1"
    port: int = 7787
    """REST port (0: a free port)."""
    ws_port: int = 7788
    """Image websocket port (0: a free port)."""
    slice_period_s: float = 0.289
    """One 2D slice per period (the paper's measured rate)."""
    volume_duration_s: float = 4.0
    """How long the whole 3D volume takes (the paper's took 92 s)."""
    prepare_s: float = 0.05
    field_strength_T: float = 1.5
    T_device_patient: FloatArray | None = None
    cert_dir: str | None = None
    """Where to write the certificate and key (default: a private temporary directory)."""


@dataclass(eq=False)
class _Conn:
    ws: Any
    session_id: str
    queue: asyncio.Queue[str] = field(default_factory=lambda: asyncio.Queue(maxsize=32))


@dataclass
class FrameRecord:
    """What the server did for one acquisition (for benchmarks and tests; not part of the wire)."""

    instance_number: int
    group_index: int
    render_s: float
    acquisition_end_s: float
    """Epoch seconds of the acquisition's end (the frame's time stamp)."""
    sent: bool


class SimulatedScanner:
    """The simulated MR scanner. Use as a context manager, or ``start()`` / ``stop()``."""

    def __init__(self, renderer: SliceRenderer | None = None, world: WorldSource | None = None,
                 config: SimScannerConfig | None = None) -> None:
        self.config = config or SimScannerConfig()
        self.world = world
        self.renderer: SliceRenderer = renderer if renderer is not None else VolumeResliceRenderer(world=world)
        self.state = ScannerState(prepare_s=self.config.prepare_s, field_strength_T=self.config.field_strength_T,
                                  T_device_patient=self.config.T_device_patient)
        self.state.truth_provider = self._world_truth
        self.certificate: SelfSignedCertificate = generate_self_signed()
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        cert_dir = Path(self.config.cert_dir) if self.config.cert_dir else None
        if cert_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="simscanner-")
            cert_dir = Path(self._tmp.name)
        cert_dir.mkdir(parents=True, exist_ok=True)
        self.cert_path = cert_dir / "scanner-cert.pem"
        self.key_path = cert_dir / "scanner-key.pem"
        self.certificate.write(self.cert_path, self.key_path)
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._started = threading.Event()
        self._start_error: BaseException | None = None
        self._stopping = False
        self._conns: set[_Conn] = set()
        self._ws_refuse_until = 0.0
        self._corrupt: list[str] = []
        self._render_pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="simscanner-render")
        self._volume: Volume | None = None
        self._volume_quant: Quantisation | None = None
        self.records: list[FrameRecord] = []
        self._servers: list[Any] = []
        self._wake: asyncio.Event | None = None
        self._socks: list[socket.socket] = []
        self.port = 0
        self.ws_port = 0

    # ------------------------------------------------------------------------------ lifecycle
    def start(self, timeout_s: float = 20.0) -> SimulatedScanner:
        if self._thread is not None:
            return self
        if self._stopping:
            raise RuntimeError("a stopped SimulatedScanner cannot be restarted; make a new one")
        self._socks = [self._bind(self.config.port), self._bind(self.config.ws_port)]
        self.port = self._socks[0].getsockname()[1]
        self.ws_port = self._socks[1].getsockname()[1]
        self._thread = threading.Thread(target=self._run, name="simscanner", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout_s) or self._start_error is not None:
            self.stop()
            raise RuntimeError(f"simulated scanner did not start: {self._start_error!r}")
        log.info("simulated scanner: REST %s, images %s", self.base_url, self.ws_url)
        return self

    def stop(self) -> None:
        self._stopping = True
        loop = self._loop
        if loop is not None and self._thread is not None and self._thread.is_alive():
            with contextlib.suppress(RuntimeError):
                asyncio.run_coroutine_threadsafe(self._close_all(1001), loop).result(timeout=2.0)
            for s in self._servers:
                s.should_exit = True
                s.force_exit = True  # a simulator: do not wait for idle keep-alive clients
            self._thread.join(timeout=10.0)
        self._thread = None
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.close()
        self._render_pool.shutdown(wait=False, cancel_futures=True)
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> SimulatedScanner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def base_url(self) -> str:
        return f"https://{self.config.host}:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"wss://{self.config.host}:{self.ws_port}/SRC"

    def _bind(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # accepted sockets inherit it (Linux)
        s.bind((self.config.host, port))
        s.listen(64)
        s.setblocking(False)
        return s

    def _run(self) -> None:
        try:
            asyncio.run(self._amain())
        except BaseException as exc:  # reported to start(); the thread must not die silently
            self._start_error = exc
            log.exception("simulated scanner stopped with an error")
            self._started.set()

    async def _amain(self) -> None:
        import uvicorn
        from starlette.applications import Starlette
        from starlette.routing import Route, WebSocketRoute

        self._loop = asyncio.get_running_loop()
        rest = Starlette(routes=[Route("/{path:path}", self._rest, methods=["GET", "POST", "PUT"])])
        wsapp = Starlette(routes=[WebSocketRoute("/{path:path}", self._ws)])
        common: dict[str, Any] = {"ssl_certfile": str(self.cert_path), "ssl_keyfile": str(self.key_path),
                                  "log_level": "warning", "access_log": False, "lifespan": "off",
                                  "timeout_graceful_shutdown": 0.5, "timeout_keep_alive": 75}
        http = uvicorn.Server(uvicorn.Config(rest, **common))
        wss = uvicorn.Server(uvicorn.Config(wsapp, ws_ping_interval=None, **common))
        self._servers = [http, wss]
        tasks = [asyncio.create_task(http.serve(sockets=[self._socks[0]])),
                 asyncio.create_task(wss.serve(sockets=[self._socks[1]])),
                 asyncio.create_task(self._acquisition_loop())]
        while not (http.started and wss.started):
            if any(t.done() for t in tasks[:2]):
                break
            await asyncio.sleep(0.01)
        self._started.set()
        await asyncio.gather(*tasks[:2], return_exceptions=True)
        self._stopping = True
        await asyncio.gather(tasks[2], return_exceptions=True)

    # ------------------------------------------------------------------------------ REST
    async def _rest(self, request: Any) -> Any:
        from starlette.responses import JSONResponse

        segs = [s for s in request.url.path.split("/") if s]
        low = [s.lower() for s in segs]
        if len(low) >= 4 and low[:3] == ["src", "v2", "product"]:
            service, call = "/".join(low[3:-1]), segs[-1]
        elif len(low) == 4 and low[:3] == ["src", "product", "remote"]:
            service, call = "remote", segs[-1]
        else:
            return JSONResponse(envelope(success=False, reason="unknownService"), status_code=404)
        params: dict[str, Any] = {k: _query_value(v) for k, v in parse_qsl(request.url.query)}
        body = await request.body()
        if body.strip():
            try:
                data = json.loads(body)
            except (json.JSONDecodeError, UnicodeDecodeError):
                return JSONResponse(envelope(success=False, reason="badRequest", message="body is not JSON"),
                                    status_code=400)
            params.update(data if isinstance(data, dict) else {"value": data})
        delay = self.state.reply_delay_s(service, call)
        if delay > 0:
            await asyncio.sleep(delay)
        reply = self.state.handle(service, call, params)
        if self._wake is not None:
            self._wake.set()  # the acquisition loop reacts to start/stop at once instead of polling
        if service == "simulation" and call.lower() == "injectfault" and reply["result"]["success"] \
                and params.get("kind") == "disconnect":
            await self.disconnect_websockets(float(params.get("refuse_s", 0.0)))
        return JSONResponse(reply)

    # ------------------------------------------------------------------------------ websocket
    async def _ws(self, ws: Any) -> None:
        from starlette.websockets import WebSocketDisconnect

        path_ok = ws.url.path.strip("/").lower() == "src"
        sid = ws.query_params.get("sessionId", "")
        if (self._stopping or not path_ok or time.monotonic() < self._ws_refuse_until
                or self.state.session_for_websocket(sid) is None):
            await ws.close(code=1008)
            return
        await ws.accept()
        conn = _Conn(ws, sid)
        self._conns.add(conn)

        async def sender() -> None:
            while True:
                msg = await conn.queue.get()
                await ws.send_text(msg)

        task = asyncio.create_task(sender())
        try:
            while True:
                recv = asyncio.create_task(ws.receive_text())
                done, _ = await asyncio.wait({recv, task}, return_when=asyncio.FIRST_COMPLETED)
                if task in done:
                    recv.cancel()
                    break
                recv.result()  # client messages are ignored; raises on disconnect
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass
        except Exception:
            log.debug("websocket connection ended", exc_info=True)
        finally:
            task.cancel()
            self._conns.discard(conn)

    async def _close_all(self, code: int) -> None:
        for c in list(self._conns):
            with contextlib.suppress(Exception):
                await c.ws.close(code=code)
            self._conns.discard(c)

    async def disconnect_websockets(self, refuse_s: float = 0.0) -> None:
        """Drop every image websocket (fault ``disconnect``); refuse new ones for ``refuse_s`` seconds."""
        self._ws_refuse_until = time.monotonic() + max(0.0, refuse_s)
        await self._close_all(1012)

    def corrupt_next_frames(self, mode: str, count: int = 1) -> None:
        """In-process fault hook (not on the wire): the next ``count`` frames are sent broken —
        ``malformedJson``, ``wrongSize`` (rows says one more than the data holds) or ``brokenGeometry``."""
        if mode not in CORRUPTION_MODES:
            raise ValueError(f"corruption mode {mode!r} is not one of {CORRUPTION_MODES}")
        self._corrupt.extend([mode] * int(count))

    def reset(self) -> None:
        """In-process (tests, benchmarks): stop the template, close any open template, forget every
        session and fault, drop the websockets — a scanner as if just started (same ports, same certificate)."""
        st = self.state
        with st.lock:
            st.stop_running()
            st.sessions.clear()
            st.control_owner = None
            st.open_template = None
            st.faults = type(st.faults)()
        self._corrupt.clear()
        self._ws_refuse_until = 0.0
        if self._loop is not None:
            asyncio.run_coroutine_threadsafe(self._close_all(1001), self._loop).result(timeout=2.0)

    @property
    def last_volume(self) -> Volume | None:
        """The volume the last 3D template delivered (what a client should have assembled)."""
        return self._volume

    def connected_websockets(self) -> int:
        return len(self._conns)

    # ------------------------------------------------------------------------------ acquisition
    async def _acquisition_loop(self) -> None:
        loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        while not self._stopping:
            try:
                t = self.state.running_template()
                if t is None:
                    self._wake.clear()
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(self._wake.wait(), 0.05)
                    continue
                if t.dimension == "3D" and not self.state.volume_ready.is_set():
                    await self._prepare_volume(loop)
                    continue
                acq = self.state.next_acquisition()
                if acq is None:
                    self.state.finish_3d_if_done()
                    await asyncio.sleep(0.002)
                    continue
                await self._acquire(loop, acq)
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("simulated scanner acquisition failed; stopping the template")
                self.state.stop_running()

    async def _prepare_volume(self, loop: asyncio.AbstractEventLoop) -> None:
        vol = await loop.run_in_executor(self._render_pool, self.renderer.render_volume)
        a = np.asarray(vol.array, dtype=np.float64)
        self._volume = vol
        self._volume_quant = Quantisation.for_range(float(a.min()), float(a.max()))
        nk, nj, ni = vol.array.shape
        sp = vol.spacing
        centre = transform_points(vol.T_patient_voxel, [(ni - 1) / 2, (nj - 1) / 2, (nk - 1) / 2])
        with self.state.lock:
            t = self.state.templates.get(self.state.running or "")
            if t is None or t.dimension != "3D":
                return
            t.groups[0] = SliceGroup(_volume_slice_pose(vol, centre), thickness_mm=float(sp[2]),
                                     fov_read_mm=float(sp[0] * ni), base_resolution=ni)
            self.state.number_of_slices = nk
            self.state.volume_ready.set()

    async def _acquire(self, loop: asyncio.AbstractEventLoop, acq: Acquisition) -> None:
        t0 = time.monotonic()
        if acq.dimension == "3D":
            assert self._volume is not None and self._volume_quant is not None
            vol = self._volume
            k = acq.slice_index
            nk, nj, ni = vol.array.shape
            centre = transform_points(vol.T_patient_voxel, [(ni - 1) / 2, (nj - 1) / 2, k])
            pose = _volume_slice_pose(vol, centre)
            sp = vol.spacing
            spacing = (float(sp[1]), float(sp[0]))
            thickness = float(sp[2])
            quant = self._volume_quant
            stored = quant.quantise(vol.array[k])
            truth: dict[str, Any] = {"renderer": "volume", "slice_index": k}
            period = self.config.volume_duration_s / max(nk, 1)
        else:
            g = acq.group
            pose, spacing, thickness = g.pose, g.spacing_mm, g.thickness_mm
            image, truth = await loop.run_in_executor(self._render_pool, self.renderer.render_slice, pose, g.shape,
                                                      spacing, thickness)
            a = np.asarray(image, dtype=np.float64)
            quant = Quantisation.for_range(float(a.min()), float(a.max()))
            stored = quant.quantise(a)
            period = self.config.slice_period_s
        render_s = time.monotonic() - t0
        wait = t0 + period - time.monotonic()
        if wait > 0:
            await asyncio.sleep(wait)
        acq_end = dt.datetime.now(dt.UTC)
        with self.state.lock:
            still = self.state.running == acq.template_id and self.state.series_uuid == acq.series_uuid
            self.state.last_truth[acq.group_index] = jsonable(truth)
        if not still:
            return  # stopped during the acquisition: nothing is delivered
        if self.state.take_drop():
            self.records.append(FrameRecord(acq.instance_number, acq.group_index, render_s, acq_end.timestamp(), False))
            return
        messages: dict[str, str] = {}
        targets = self.state.image_sessions()
        for fmt in set(targets.values()):
            messages[fmt] = encode_frame(
                stored=stored, quant=quant, pose=pose, spacing_mm=spacing, thickness_mm=thickness,
                acquisition_time=acq_end, instance_number=acq.instance_number, slice_index=acq.slice_index,
                slice_group_index=acq.group_index, acquisition_parameters=acq.acquisition_parameters, fmt=fmt,
                series_uuid=acq.series_uuid, protocol_name=acq.protocol_name, sequence_name=acq.sequence_name,
                frame_of_reference="needle-console-sim-FoR", field_strength_T=self.config.field_strength_T,
                number_of_slices=acq.number_of_slices, T_device_patient=self.config.T_device_patient)
        if self._corrupt and messages:
            mode = self._corrupt.pop(0)
            messages = {f: _corrupt(m, mode) for f, m in messages.items()}
        conns = [(c, targets[c.session_id]) for c in list(self._conns) if c.session_id in targets]
        self.records.append(FrameRecord(acq.instance_number, acq.group_index, render_s, acq_end.timestamp(),
                                        bool(conns)))
        if len(self.records) > 10000:
            del self.records[:5000]
        for c, fmt_c in conns:
            if c.queue.full():
                with contextlib.suppress(asyncio.QueueEmpty):
                    c.queue.get_nowait()  # a slow client loses its oldest frame, not the newest
            c.queue.put_nowait(messages[fmt_c])
        if conns:  # let the sender tasks write this frame before the next slice's rendering competes for the CPU
            for _ in range(3):
                await asyncio.sleep(0)

    def _world_truth(self) -> dict[str, Any]:
        if self.world is None:
            return {"needle": None, "fiducials_patient_mm": None}
        n = self.world.needle()
        f = self.world.fiducials_patient()
        return {"needle": None if n is None else n.to_json(),
                "fiducials_patient_mm": None if f is None else np.asarray(f).tolist()}


def _volume_slice_pose(vol: Volume, centre: FloatArray) -> SlicePose:
    """Slice k of a volume as a SlicePose: columns along i (phase), rows along j (read)."""
    d = vol.directions
    return SlicePose(centre, np.cross(d[:, 0], d[:, 1]), d[:, 0], d[:, 1])


def _query_value(v: str) -> Any:
    low = v.lower()
    if low in ("true", "false"):
        return low == "true"
    return v


def _corrupt(message: str, mode: str) -> str:
    if mode == "malformedJson":
        return message[: len(message) // 2]
    m = json.loads(message)
    img = m["response"]["value"]["image"]
    if mode == "wrongSize":
        img["dimensions"]["rows"] = int(img["dimensions"]["rows"]) + 1
    elif mode == "brokenGeometry":
        img["coordinates"]["dicomPcs"]["row"] = {"sag": 1.0, "cor": 1.0, "tra": 0.0}
    return json.dumps(m)
