"""``needle-console sim world``: the simulated MRI suite as servers, until Ctrl-C.

Serves the simulated scanner (Access-i over HTTPS on --scanner-port, images over wss on --ws-port) and
the simulated robot controller (OpenIGTLink on --robot-port) sharing one world, writes the scanner's
self-signed certificate to --cert-out so that any client can verify TLS, and prints the endpoints.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from console.scenario import ScenarioError, load_scenario
from console.sim_suite import SimSuite, SimSuiteConfig, config_for_scenario


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback only)")
    p.add_argument("--scanner-port", type=int, default=7787, help="Access-i REST port (0: free port)")
    p.add_argument("--ws-port", type=int, default=7788, help="image websocket port (0: free port)")
    p.add_argument("--robot-port", type=int, default=18944, help="OpenIGTLink robot controller port (0: free port)")
    p.add_argument("--no-robot", action="store_true", help="serve the scanner only")
    p.add_argument("--cert-out", type=Path, help="write the scanner's self-signed certificate (PEM) here")
    p.add_argument("--scenario", type=Path, help="scenario file (docs/scenarios.md): phantom, lesion, steppers, timing")
    p.add_argument("--renderer", choices=("mrsim", "reslice"), default=None,
                   help="mrsim (physics, default) or reslice (static volume)")
    p.add_argument("--slice-period", type=float, default=None, help="seconds per 2D slice (default 0.289)")
    p.add_argument("--run-for", type=float, default=None, help=argparse.SUPPRESS)  # tests: stop after N s
    p.add_argument("--parent-pid", type=int, default=None,
                   help="exit when this process (the console that started the suite) is gone")


def main(args: argparse.Namespace) -> int:
    ports = (args.scanner_port, args.ws_port, args.robot_port)
    cfg = SimSuiteConfig(host=args.host, scanner_port=ports[0], ws_port=ports[1], robot_port=ports[2],
                         with_robot=not args.no_robot, cert_out=args.cert_out)
    if args.scenario is not None:
        try:
            cfg = config_for_scenario(load_scenario(args.scenario), host=args.host, ports=ports,
                                      with_robot=not args.no_robot, cert_out=args.cert_out)
        except ScenarioError as exc:
            print(f"needle-console sim world: {exc}", file=sys.stderr)
            return 2
    if args.renderer is not None:
        cfg.renderer = args.renderer
    if args.slice_period is not None:
        if not args.slice_period > 0:
            print("needle-console sim world: --slice-period must be positive", file=sys.stderr)
            return 2
        cfg.slice_period_s = args.slice_period
    try:
        suite = SimSuite(cfg).start()
    except OSError as exc:
        print(f"needle-console sim world: cannot listen ({exc})", file=sys.stderr)
        return 1
    try:
        ep = suite.endpoints()
        print(f"scanner (Access-i REST): {ep['scanner']}/SRC/v2/product/", flush=True)
        print(f"scanner images (wss):    {ep['scanner_images']}?sessionId=ID", flush=True)
        print(f"scanner certificate:     {ep['scanner_certificate']}", flush=True)
        print(f"robot (OpenIGTLink):     {ep['robot'] or 'not running'}", flush=True)
        print("licence for the simulator: static/licence/simulator-licence.json (a FAKE licence)", flush=True)
        print("Ctrl-C to stop", flush=True)
        deadline = None if args.run_for is None else time.monotonic() + args.run_for
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.2)
            if args.parent_pid is not None and os.getppid() != args.parent_pid:
                break  # the console that started us is gone (we were re-parented): do not linger on its ports
    except KeyboardInterrupt:
        pass
    finally:
        suite.stop()
    return 0
