"""``needle-console serve``: the operator console in the browser.

With no flags it runs on the simulated suite (scanner and robot on loopback). The procedure itself is
built by ``console.worker.procedure.procedure_from_args(args)`` (shared with ``run --headless``, so both
take the same ``--scanner`` / ``--robot`` / ``--scanner-ca`` / ``--scanner-insecure`` / ``--licence``
flags); this module only adds the browser. viser is imported lazily (``console.ui``) so that the CLI
itself never imports it.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import signal
import sys
import threading
from pathlib import Path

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


def _check(args: argparse.Namespace) -> str | None:
    try:
        ipaddress.ip_address(args.host)
    except ValueError:
        if args.host != "localhost":
            return f"--host: not an IP address: {args.host!r}"
    if not 0 <= args.port <= 65535:
        return f"--port: must be 0..65535, got {args.port}"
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


def main(args: argparse.Namespace) -> int:
    err = _check(args)
    if err:
        print(f"needle-console serve: {err}", file=sys.stderr)
        return 2
    try:
        from console.worker.procedure import procedure_from_args  # type: ignore[import-not-found,unused-ignore]
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("console.worker.procedure"):
            print("needle-console serve: the procedure (console.worker.procedure) is not built yet", file=sys.stderr)
            return 3
        raise
    except ImportError:
        print("needle-console serve: console.worker.procedure has no procedure_from_args(args) yet", file=sys.stderr)
        return 3
    from console.ui import ConsoleApp
    from console.worker import ProcedureLog, ProcedureWorker

    procedure = procedure_from_args(args)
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
        if plog is not None:
            plog.close()
    return 0
