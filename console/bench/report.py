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
            fields = dict(line.split(":", 1) for line in f.read().split("\n\n")[0].splitlines() if ":" in line)
        fields = {k.strip(): v.strip() for k, v in fields.items()}
        if "model name" in fields:
            info["cpu_model"] = fields["model name"]
        if "cpu family" in fields and "model" in fields:
            # two VMs that both say "AMD EPYC" can be different generations (family 25 model 1: Zen 3)
            info["cpu_family_model"] = f"{fields['cpu family']}/{fields['model']}"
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
