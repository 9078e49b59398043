"""``needle-console run --headless``: a whole procedure without a browser, written to a JSON report.

On the simulated suite by default; with ``--scanner https://HOST:7787 --robot igtl://HOST:18944`` (and
``--scanner-ca``, ``--licence``) against any scanner and robot controller that speak the contracts.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from urllib.parse import urlsplit

from console.scenario import ScenarioError, load_scenario

log = logging.getLogger(__name__)


def add_peer_arguments(p: argparse.ArgumentParser) -> None:
    """The options that choose the scanner and the robot (shared with ``serve``)."""
    p.add_argument("--scanner", default="sim", help="sim (default) or https://HOST:7787")
    p.add_argument("--robot", default="sim", help="sim (default) or igtl://HOST:18944")
    p.add_argument("--scanner-ca", type=Path, help="certificate (PEM) to trust for the scanner's TLS")
    p.add_argument("--scanner-insecure", action="store_true", help="do not verify the scanner's TLS (logged)")
    p.add_argument("--licence", type=Path, help="the site's Access-i licence block (JSON)")
    p.add_argument("--segmenter", default=None, help="segmenter weights, or 'classical' (default: shipped model)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--headless", action="store_true", required=True, help="run without a browser (required)")
    p.add_argument("--scenario", type=Path, help="scenario file (docs/scenarios.md); default: built-in defaults")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--report", type=Path, required=True, help="where to write the JSON report")
    p.add_argument("--log", type=Path, help="procedure log (JSON lines); default: next to the report")
    add_peer_arguments(p)


def parse_robot_url(url: str) -> tuple[str, int]:
    parts = urlsplit(url)
    if parts.scheme != "igtl" or not parts.hostname:
        raise ValueError(f"--robot {url!r} must look like igtl://HOST:18944")
    return parts.hostname, parts.port or 18944


def main(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from console.headless import run_procedure
    from console.worker.procedure import ProcedureConfig

    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"needle-console run: {exc}", file=sys.stderr)
        return 2
    if args.seed is not None:
        scenario = replace(scenario, seed=args.seed)
    sim_scanner, sim_robot = args.scanner == "sim", args.robot == "sim"
    if sim_scanner != sim_robot:
        print("needle-console run: --scanner and --robot must both be sim or both be real peers "
              "(the simulated scanner draws the simulated robot's needle)", file=sys.stderr)
        return 2
    log_path = args.log or args.report.with_suffix(".log.jsonl")
    suite = None
    try:
        if sim_scanner:
            from console.sim_suite import suite_for_scenario
            from tracker_core.scanner import simulator_licence_path

            suite = suite_for_scenario(scenario).start()
            config = ProcedureConfig(scanner_url=suite.scanner_url, scanner_ws_url=suite.scanner_ws_url,
                                     scanner_ca_pem=suite.scanner_cert_pem,
                                     licence_file=args.licence or simulator_licence_path(),
                                     robot_port=suite.robot.port)
        else:
            host, port = parse_robot_url(args.robot)
            if args.licence is None:
                print("needle-console run: --licence FILE is required for a real scanner", file=sys.stderr)
                return 2
            config = ProcedureConfig(scanner_url=args.scanner, scanner_ca_file=args.scanner_ca,
                                     scanner_insecure=args.scanner_insecure, licence_file=args.licence,
                                     robot_host=host, robot_port=port)
        config = replace(config, segmenter=args.segmenter, closed_loop=scenario.closed_loop,
                         insert_step_mm=scenario.insert_step_mm, target_tolerance_mm=scenario.target_tolerance_mm,
                         acquisition_s=scenario.slice_period_s)
        result = run_procedure(config, scenario, sim=suite, log_path=log_path)
    except ValueError as exc:
        print(f"needle-console run: {exc}", file=sys.stderr)
        return 2
    finally:
        if suite is not None:
            suite.stop()
    report = {**result.report, "procedure_log": str(log_path)}
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.report.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(f"{report['outcome']}; tip-to-target {report['final_tip_to_target_mm']} mm; report {args.report}")
    return 0 if report["reached_target"] else 1
