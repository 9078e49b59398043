"""``needle-console train-refiners [--kind tip|centre|both]``: simulate slices, train the learned tip refiner and the
cross-section centre refiner, compare each with what it replaces (the offset table; the mask's centroid) on
held-out phantoms, and write the weights with a model card each (see
:mod:`tracker_core.tracking.refiner_training`). Not part of CI; a tiny run of it is tested."""

from __future__ import annotations

import argparse

from tracker_core.tracking.refiner_training import add_arguments as _add_arguments
from tracker_core.tracking.refiner_training import run


def add_arguments(p: argparse.ArgumentParser) -> None:
    _add_arguments(p)


def main(args: argparse.Namespace) -> int:
    run(args, log=lambda m: print(m, flush=True))
    return 0
