"""Benchmark report envelope: machine facts and JSON writing."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any


def machine_info() -> dict[str, Any]:
    """What ran the benchmark: enough to tell two machines' numbers apart."""
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
    }
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    info["cpu_model"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
    except Exception:  # torch is optional for some benches
        pass
    return info


def write_report(name: str, report: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Write ``report`` (which must carry ``summary`` and ``trials``) with the standard envelope."""
    if "summary" not in report:
        raise ValueError(f"bench {name}: report has no 'summary'")
    out = {"bench": name, "machine": machine_info(),
           "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **report}
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=2, default=_default) + "\n", encoding="utf-8")
    return p


def _default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
