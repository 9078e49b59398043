"""``needle-console`` command line: a thin dispatcher.

Each subcommand lives in its own module under :mod:`console.commands` exposing
``add_arguments(parser)`` and ``main(args) -> int``. A subcommand whose module is not there yet
says so and exits non-zero (never a fake success).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from types import ModuleType

#: subcommand → (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("console.commands.serve", "the operator console in the browser (simulated suite by default)"),
    "run": ("console.commands.run", "a whole procedure without a browser: run --headless"),
    "bench": ("console.commands.bench", "benchmarks: bench NAME --report OUT.json"),
    "sim": ("console.commands.sim", "simulators: sim world | sim montage"),
    "train-segmenter": ("console.commands.train_segmenter", "regenerate data, train and ship the segmenter"),
    "train-refiners": ("console.commands.train_refiners",
                       "simulate slices, train and ship the learned tip and cross-section centre refiners"),
}

NOT_BUILT_EXIT = 3


def _load(module_name: str) -> ModuleType | None:
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            return None
        raise


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, ModuleType | None]]:
    parser = argparse.ArgumentParser(prog="needle-console", description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules: dict[str, ModuleType | None] = {}
    for name, (module_name, help_text) in COMMANDS.items():
        mod = _load(module_name)
        modules[name] = mod
        p = sub.add_parser(name, help=help_text + ("" if mod else " [not built yet]"), description=help_text)
        if mod is not None:
            mod.add_arguments(p)
        else:
            p.add_argument("rest", nargs=argparse.REMAINDER)
    return parser, modules


def main(argv: Sequence[str] | None = None) -> int:
    parser, modules = build_parser()
    args, unknown = parser.parse_known_args(argv)
    # Benchmark options are KEY=VALUE words; argparse cannot take them after --report, so collect them here.
    if unknown and args.command == "bench" and all("=" in u and not u.startswith("-") for u in unknown):
        args.extra = [*getattr(args, "extra", []), *unknown]
    elif unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not args.command:
        parser.print_help()
        return 2
    mod = modules[args.command]
    if mod is None:
        print(f"needle-console {args.command}: not built yet", file=sys.stderr)
        return NOT_BUILT_EXIT
    rc: int = mod.main(args)
    return rc


if __name__ == "__main__":
    sys.exit(main())
