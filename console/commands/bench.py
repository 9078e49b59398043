"""``needle-console bench NAME --report OUT.json``: dispatch to :mod:`console.bench`."""

from __future__ import annotations

import argparse
import sys

from console.bench import BENCHES, load_bench
from console.bench.report import write_report


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", choices=sorted(BENCHES), help="which benchmark")
    p.add_argument("--report", required=True, help="where to write the JSON report")
    p.add_argument("--quick", action="store_true", help="fewer trials (a smoke run, not the reported numbers)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("extra", nargs="*", help="benchmark-specific KEY=VALUE options")


def main(args: argparse.Namespace) -> int:
    mod = load_bench(args.name)
    if mod is None:
        print(f"needle-console bench {args.name}: not built yet", file=sys.stderr)
        return 3
    report = mod.run(args)
    path = write_report(args.name, report, args.report)
    summary = report.get("summary", {})
    for k, v in summary.items():
        print(f"{k}: {v}")
    print(f"report written to {path}")
    return 0
