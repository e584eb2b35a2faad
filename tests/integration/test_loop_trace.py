"""The live loop process with its wake trace on: every due step run, the trace accounts for every wake,
and the process reports what the OS granted it (FIFO, pinned CPU, spin). No timing is asserted."""

from __future__ import annotations

import dataclasses
import json
import time

import pytest

from backend.config import Settings
from backend.runtime.loop import LoopProcess
from backend.runtime.pacing import WORK_PARTS

pytestmark = pytest.mark.integration


def test_loop_writes_a_trace_that_accounts_for_every_wake(tmp_path):
    path = tmp_path / "trace.json"
    s = Settings.build(env={"NEEDLE_CONSOLE_LOOP_TRACE": str(path)})
    s = s.replace(recording=dataclasses.replace(s.recording, enabled=False))
    proc = LoopProcess(s)
    proc.start()
    try:
        time.sleep(1.5)
        stats = proc.stats()
    finally:
        proc.stop()
    doc = json.loads(path.read_text())  # rewritten at stop
    assert doc["wakes"] > 0
    assert sum(doc["wake_gap_ms_hist"].values()) == doc["wakes"] == sum(doc["wake_late_ms_hist"].values())
    for part in WORK_PARTS:
        # One work record per wake; the last wake (the stop command) returns before its work.
        assert doc["wakes"] - 1 <= sum(doc["work_ms_hist"][part].values()) <= doc["wakes"]
    # Catch-up: after every wake all due steps have run, so the stop finds none owed.
    assert doc["steps_run"] == doc["steps_due"] > 0
    assert stats.steps_run > 0 and stats.steps_run <= doc["steps_run"]
    assert doc["spin"] == (doc["fifo"] and s.loop.spin_s > 0)
    assert doc["fifo"] or any("SCHED_FIFO" in w for w in doc["warnings"])
    assert all(set(st) >= {"at_s", "part", "ms"} for st in doc["stalls"])
