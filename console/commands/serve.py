"""``needle-console serve``: the operator console in the browser.

With no flags it starts the simulated suite in a child process (`sim world` on free loopback ports) and connects the
real clients to it; with ``--scanner https://HOST:7787 --robot igtl://HOST:18944`` it drives real peers.
The procedure is the same ``BiopsyProcedure`` that ``run --headless`` uses; this module only adds the
browser. viser is imported lazily (``console.ui``) so that the CLI
itself never imports it.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to bind (default 127.0.0.1; anything else exposes the console to the network)")
    p.add_argument("--port", type=int, default=8080, help="HTTP/websocket port (0 = any free port; default 8080)")
    p.add_argument("--scanner", default="sim", help="sim (default) or https://HOST:7787")
    p.add_argument("--robot", default="sim", help="sim (default) or igtl://HOST:18944")
    p.add_argument("--scanner-ca", type=Path, default=None, help="PEM certificate to trust for the scanner's TLS")
    p.add_argument("--scanner-insecure", action="store_true", help="do not verify the scanner's TLS certificate")
    p.add_argument("--licence", type=Path, default=None, help="Access-i licence file")
    p.add_argument("--log", type=Path, default=None, help="append-only procedure log (JSON lines)")
    p.add_argument("--scenario", type=Path, default=None, help="scenario for the simulated suite (docs/scenarios.md)")
    p.add_argument("--segmenter", default=None, help="segmenter weights, or 'classical' (default: the shipped one)")


def _check(args: argparse.Namespace) -> str | None:
    try:
        ipaddress.ip_address(args.host)
    except ValueError:
        if args.host != "localhost":
            return f"--host: not an IP address: {args.host!r}"
    if not 0 <= args.port <= 65535:
        return f"--port: must be 0..65535, got {args.port}"
    if (args.scanner == "sim") != (args.robot == "sim"):
        return "--scanner and --robot must both be sim or both be real peers"
    if not (args.scanner == "sim" or args.scanner.startswith("https://")):
        return f"--scanner: expected 'sim' or https://HOST:PORT, got {args.scanner!r}"
    if not (args.robot == "sim" or args.robot.startswith("igtl://")):
        return f"--robot: expected 'sim' or igtl://HOST:PORT, got {args.robot!r}"
    for flag, path in (("--scanner-ca", args.scanner_ca), ("--licence", args.licence)):
        if path is not None and not path.is_file():
            return f"{flag}: no such file: {path}"
    if args.scanner_ca is not None and args.scanner_insecure:
        return "--scanner-ca and --scanner-insecure contradict each other"
    return None


def build_procedure(args: argparse.Namespace) -> tuple[Any, Callable[[], None]]:
    """The procedure for ``args`` and what to call to release what it started.

    Uses ``console.worker.procedure.procedure_from_args(args)`` when the procedure module offers it;
    otherwise builds ``BiopsyProcedure(ProcedureConfig(...))`` itself, on a freshly started simulated suite
    for ``--scanner sim --robot sim`` (free loopback ports, its own certificate trusted) or on the given
    peers. Raises ``ModuleNotFoundError`` when the procedure is not in the tree yet.
    """
    import console.worker.procedure as procedure_module  # type: ignore[import-not-found,unused-ignore]

    from_args = getattr(procedure_module, "procedure_from_args", None)
    if from_args is not None:
        return from_args(args), lambda: None
    BiopsyProcedure = procedure_module.BiopsyProcedure
    ProcedureConfig = procedure_module.ProcedureConfig
    if args.scanner == "sim":
        from console.sim_process import SimSuiteProcess
        from tracker_core.scanner import simulator_licence_path

        # The simulated suite runs in its own process, reached only over the wire, like hardware.
        suite = SimSuiteProcess(args.scenario).start()
        try:
            config = ProcedureConfig(scanner_url=suite.scanner_url, scanner_ws_url=suite.scanner_ws_url,
                                     scanner_ca_pem=suite.scanner_cert_pem,
                                     licence_file=args.licence or simulator_licence_path(),
                                     robot_host=suite.robot_host, robot_port=suite.robot_port,
                                     segmenter=args.segmenter)
            return BiopsyProcedure(config), suite.stop
        except Exception:
            suite.stop()
            raise
    parts = urlsplit(args.robot)
    if args.licence is None:
        raise ValueError("--licence FILE is required for a real scanner")
    config = ProcedureConfig(scanner_url=args.scanner, scanner_ca_file=args.scanner_ca,
                             scanner_insecure=args.scanner_insecure, licence_file=args.licence,
                             robot_host=parts.hostname or "127.0.0.1", robot_port=parts.port or 18944,
                             segmenter=args.segmenter)
    return BiopsyProcedure(config), lambda: None


def main(args: argparse.Namespace) -> int:
    err = _check(args)
    if err:
        print(f"needle-console serve: {err}", file=sys.stderr)
        return 2
    try:
        procedure, release = build_procedure(args)
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith(("console.worker.procedure", "console.sim_process", "console.scenario")):
            print(f"needle-console serve: {exc.name} is not built yet", file=sys.stderr)
            return 3
        raise
    except ValueError as exc:
        print(f"needle-console serve: {exc}", file=sys.stderr)
        return 2
    from console.ui import ConsoleApp
    from console.worker import ProcedureLog, ProcedureWorker

    worker = ProcedureWorker(procedure)
    plog = ProcedureLog(args.log) if args.log is not None else None
    if plog is not None:
        worker.subscribe(plog)
    worker.start()
    app = ConsoleApp(worker, host=args.host, port=args.port).start()
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("the console listens on %s: anyone who can reach it can watch (and take control)", args.host)
    print(f"needle-console: open {app.url}", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        done.wait()
    finally:
        app.stop()
        worker.stop()
        release()
        if plog is not None:
            plog.close()
    return 0
