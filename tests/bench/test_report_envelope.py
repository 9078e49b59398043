"""The bench report's envelope: what ran it (enough to tell two machines apart), and a report without a summary
refused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from console.bench.report import machine_info, write_report


def test_machine_info_tells_the_cpu_generation_apart() -> None:
    info = machine_info()
    assert info["cpu_count"] >= 1 and info["python"].count(".") == 2
    with open("/proc/cpuinfo", encoding="utf-8") as f:
        first = f.read().split("\n\n")[0]
    if "cpu family" in first:  # x86: family/model of the first processor, as /proc/cpuinfo gives them
        fam = next(ln.split(":")[1].strip() for ln in first.splitlines() if ln.startswith("cpu family"))
        mod = next(ln.split(":")[1].strip() for ln in first.splitlines() if ln.split(":")[0].strip() == "model")
        assert info["cpu_family_model"] == f"{fam}/{mod}"


def test_report_is_written_with_the_envelope_and_a_summary_is_required(tmp_path: Path) -> None:
    p = write_report("demo", {"summary": {"x": 1}, "trials": []}, tmp_path / "r.json")
    d = json.loads(p.read_text())
    assert d["bench"] == "demo" and d["summary"] == {"x": 1} and d["machine"] == machine_info()
    with pytest.raises(ValueError, match="no 'summary'"):
        write_report("demo", {"trials": []}, tmp_path / "s.json")
