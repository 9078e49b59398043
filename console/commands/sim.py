"""``needle-console sim world|montage``: the simulators, one module each under console.commands."""

from __future__ import annotations

import argparse
import importlib
import sys
from types import ModuleType

SIM_COMMANDS = {
    "world": ("console.commands.sim_world", "the simulated scanner and robot controller as servers"),
    "montage": ("console.commands.sim_montage", "PNG montage of simulated needle slices for a person to judge"),
}


def _load(name: str) -> ModuleType | None:
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name == name:
            return None
        raise


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="sim_command", metavar="SIM", required=True)
    for name, (module_name, help_text) in SIM_COMMANDS.items():
        mod = _load(module_name)
        sp = sub.add_parser(name, help=help_text + ("" if mod else " [not built yet]"))
        sp.set_defaults(_sim_module=mod)
        if mod is not None:
            mod.add_arguments(sp)
        else:
            sp.add_argument("rest", nargs=argparse.REMAINDER)


def main(args: argparse.Namespace) -> int:
    mod = args._sim_module
    if mod is None:
        print(f"needle-console sim {args.sim_command}: not built yet", file=sys.stderr)
        return 3
    rc: int = mod.main(args)
    return rc
