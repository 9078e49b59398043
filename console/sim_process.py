"""The simulated suite in a child process (``needle-console sim world``), as a console would meet hardware.

The console's own process then only does the console's work: the simulator's numpy rendering no longer competes
for the interpreter lock with the browser's websocket, and the console talks to its peers only over the wire.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class SimSuiteProcess:
    """Starts ``needle-console sim world`` on free loopback ports and reads its endpoints."""

    def __init__(self, scenario: Path | None = None, *, start_timeout_s: float = 60.0,
                 cpus: frozenset[int] | None = None) -> None:
        """``cpus``: the CPUs the child may run on (Linux ``sched_setaffinity``, inherited by all its threads),
        e.g. to keep the simulated scanner off the console's core the way a real scanner is another computer;
        ``None`` leaves it to the OS."""
        if cpus is not None:
            if not hasattr(os, "sched_setaffinity"):
                raise RuntimeError("SimSuiteProcess: cpus= needs os.sched_setaffinity (Linux)")
            allowed = os.sched_getaffinity(0)
            if not cpus or not set(cpus) <= allowed:
                raise ValueError(f"SimSuiteProcess: cpus {sorted(cpus)} not a non-empty subset of this "
                                 f"process's CPUs {sorted(allowed)}")
        self.cpus = cpus
        self.scenario = scenario
        self.start_timeout_s = start_timeout_s
        self._dir = tempfile.TemporaryDirectory(prefix="needle-sim-")
        self.cert_path = Path(self._dir.name) / "scanner-cert.pem"
        self.proc: subprocess.Popen[str] | None = None
        self.scanner_url = ""
        self.scanner_ws_url = ""
        self.robot_host = "127.0.0.1"
        self.robot_port = 0

    def start(self) -> SimSuiteProcess:
        ports = [_free_port() for _ in range(3)]
        cmd = [sys.executable, "-m", "console.cli", "sim", "world", "--scanner-port", str(ports[0]),
               "--ws-port", str(ports[1]), "--robot-port", str(ports[2]), "--cert-out", str(self.cert_path),
               "--parent-pid", str(os.getpid())]
        if self.scenario is not None:
            cmd += ["--scenario", str(self.scenario)]
        cpus = self.cpus
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"},
                                     preexec_fn=None if cpus is None else lambda: os.sched_setaffinity(0, cpus))
        deadline = time.monotonic() + self.start_timeout_s
        lines: list[str] = []
        assert self.proc.stdout is not None
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                if self.proc.poll() is not None:
                    break
                continue
            lines.append(line.rstrip())
            if line.startswith("Ctrl-C"):
                break
        text = "\n".join(lines)
        m_rest = re.search(r"scanner \(Access-i REST\):\s+(\S+?)/SRC", text)
        m_ws = re.search(r"scanner images \(wss\):\s+(\S+?)\?", text)
        m_rb = re.search(r"robot \(OpenIGTLink\):\s+igtl://([^:\s]+):(\d+)", text)
        if not (m_rest and m_ws and m_rb and self.cert_path.is_file()):
            self.stop()
            raise RuntimeError(f"simulated suite did not start (its output: {text[-800:]!r})")
        self.scanner_url, self.scanner_ws_url = m_rest.group(1), m_ws.group(1)
        self.robot_host, self.robot_port = m_rb.group(1), int(m_rb.group(2))
        return self

    @property
    def scanner_cert_pem(self) -> bytes:
        return self.cert_path.read_bytes()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.proc = None
        self._dir.cleanup()
