"""The procedure log is append-only, one JSON object per line, and survives a torn last line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from console.worker.events import FrameReceived, StateChanged
from console.worker.procedure_log import ProcedureLog, read_log


def test_events_are_appended_and_flushed_per_event(tmp_path):
    path = tmp_path / "proc.jsonl"
    log = ProcedureLog(path)
    log(StateChanged(seq=1, old="idle", new="connected", reason="links up"))
    # Readable before close: flushed per event.
    records = read_log(path)
    assert [r["event"] for r in records] == ["StateChanged"]
    assert records[0]["new"] == "connected"
    log(FrameReceived(seq=2, group=1, acquired_at_s=1.0, received_at_s=1.01,
                      T_patient_pixel=np.eye(4).tolist(), image=np.zeros((4, 4))))
    log.close()
    records = read_log(path)
    assert [r["seq"] for r in records] == [1, 2]
    assert "image" not in records[1], "images are not written to the log"


def test_reopening_appends_and_never_truncates(tmp_path):
    path = tmp_path / "proc.jsonl"
    a = ProcedureLog(path)
    a(StateChanged(seq=1, old="idle", new="connected"))
    a.close()
    b = ProcedureLog(path)
    b(StateChanged(seq=2, old="connected", new="aborted", reason="scanner lost"))
    b.close()
    assert [r["seq"] for r in read_log(path)] == [1, 2]


def test_torn_last_line_is_skipped_but_corruption_inside_is_an_error(tmp_path):
    path = tmp_path / "proc.jsonl"
    path.write_text(json.dumps({"event": "StateChanged", "seq": 1}) + "\n" + '{"event": "Sta', encoding="utf-8")
    assert [r["seq"] for r in read_log(path)] == [1]
    path.write_text('{"seq": 1}\nnot json\n{"seq": 3}\n', encoding="utf-8")
    with pytest.raises(ValueError, match="line 2"):
        read_log(path)
