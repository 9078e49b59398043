"""Benchmarks (``needle-console bench NAME``). Each module has ``run(args) -> report dict``.

Reports follow DESIGN.md: ``{"bench", "machine", "trials", "summary"}`` with units in key names.
Results are recorded in docs/benchmarks.md. Tests never assert wall-clock times; these do measure them.
"""

from __future__ import annotations

import importlib
from types import ModuleType

#: bench name → module
BENCHES: dict[str, str] = {
    "mrsim": "console.bench.mrsim",
    "scanner": "console.bench.scanner",
    "segmentation": "console.bench.segmentation",
    "tip-accuracy": "console.bench.tip_accuracy",
    "hit-rate": "console.bench.hit_rate",
    "axis-insertion": "console.bench.axis_insertion",
    "timing": "console.bench.timing",
    "fluoro": "console.bench.fluoro",
    "robot-link": "robot_link.link_bench",
    "ui-response": "console.ui.response_bench",
}


def load_bench(name: str) -> ModuleType | None:
    module_name = BENCHES[name]
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            return None
        raise
