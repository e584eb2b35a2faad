"""Recorder: rings -> MCAP + SQLite off the loop, commit-before-answer, behind/fault alarms, crash recovery."""

from __future__ import annotations

import dataclasses
import errno
import threading

import numpy as np
import pytest

from backend.config import RecordingConfig, Settings
from backend.recording.mcap_io import read_recording
from backend.recording.recorder import Recorder, RecorderFault
from backend.runtime.ring import Telemetry
from backend.types import SAMPLE_DTYPE, AlarmCode, EventKind
from tests import faultfs

CAP = 8192


def _settings(tmp_path) -> Settings:
    st = Settings.build(env={"NEEDLE_CONSOLE_TOKEN": "t" * 20, "NEEDLE_CONSOLE_OPERATOR_TOKEN": "o" * 20})
    return dataclasses.replace(st, recording=RecordingConfig(data_dir=str(tmp_path / "data")))


def push_samples(ring, n: int) -> np.ndarray:
    """Write n rows into a ring as the loop does (row, then head)."""
    start = ring.head
    rows = np.zeros(n, SAMPLE_DTYPE)
    rows["seq"] = np.arange(start + 1, start + n + 1)
    rows["t_s"] = rows["seq"] / 5000.0
    rows["tip_force_n"] = np.sin(rows["seq"] / 100.0)
    for r in rows:
        ring.write(r.item())
    return rows


def push_event(ring, kind: int, code: int = 0, value: float = 0.0, cmd_id: int = 0) -> int:
    seq = ring.head + 1
    ring.write((seq, kind, code, seq * 0.01, seq * 10, 0.05, 0.03, value, cmd_id))
    return seq


class Harness:
    def __init__(self, tmp_path, **kw) -> None:
        self.tele = Telemetry.create(CAP, 256)
        self.alarms: list[AlarmCode] = []
        self.settings = _settings(tmp_path)
        self.rec = Recorder(self.settings, self.tele, self.alarms.append, **kw)

    def wait(self, cond, what: str) -> None:
        ev = threading.Event()
        for _ in range(2000):  # up to ~20 s on a loaded machine; no timing is asserted
            if cond():
                return
            ev.wait(0.01)
        raise AssertionError(f"timed out waiting for {what}")

    def close(self) -> None:
        if self.rec.store is not None:
            self.rec.stop()
        self.tele.close()


@pytest.fixture
def h(tmp_path):
    hh = Harness(tmp_path)
    yield hh
    hh.close()


def test_records_every_sample_and_event(h):
    h.rec.start()
    parts = []
    for _ in range(3):
        parts.append(push_samples(h.tele.samples, 3000))
        h.wait(lambda: h.rec.status()["backlog"] == 0, "recorder to catch up")
    rows = np.concatenate(parts)
    seqs = [push_event(h.tele.events, EventKind.LOOP_STARTED), push_event(h.tele.events, EventKind.PHASE, 1)]
    h.wait(lambda: h.rec.status()["samples"] == len(rows), "samples recorded")
    h.wait(lambda: len(h.rec.store.events(h.rec.run_id)) == 2, "events committed")
    path, run = h.rec.status()["path"], h.rec.run_id
    store_path = h.rec.store.path
    h.rec.stop()
    data = read_recording(path)
    assert not data.truncated
    assert data.samples.tobytes() == rows.tobytes()
    assert list(data.events["seq"]) == seqs
    assert data.configuration["loop"]["rate_hz"] == 5000.0
    from backend.recording.store import Store

    s = Store(store_path)
    rec = s.recordings()[-1]
    assert (rec["status"], rec["samples"], rec["first_sample_seq"], rec["last_sample_seq"], rec["events"]) == (
        "closed", 9000, 1, 9000, 2)
    config = s.execute("SELECT configuration FROM runs WHERE id=?", (run,))[0][0]
    assert "o" * 20 not in config and "t" * 20 not in config  # tokens never reach the store
    s.close()
    assert h.alarms == []


def test_command_is_committed_when_commit_command_returns(h):
    h.rec.start()
    h.rec._stop.set()  # freeze the background threads: only the command path may write
    for t in h.rec._threads:
        t.join()
    seq = push_event(h.tele.events, EventKind.PRESS, 0, 1.0, cmd_id=42)
    audit_seq = h.rec.commit_command("operator", "press", 42, seq, "press")
    run = h.rec.run_id
    assert h.rec.store.execute("SELECT press_id, cmd_id FROM presses WHERE run_id=? AND event_seq=?",
                               (run, seq)) == [(1, 42)]
    assert [(a.seq, a.role, a.command, a.result) for a in h.rec.store.audit(run)] == [
        (audit_seq, "operator", "press", "press")]


def test_falling_behind_raises_the_alarm_and_counts_losses(h):
    h.rec.start()
    h.rec._stop.set()  # freeze the ring thread: we drive the pump ourselves
    for t in h.rec._threads:
        t.join()
    push_samples(h.tele.samples, CAP // 2 + 10)  # backlog above behind_fraction = 0.5, nothing lost yet
    h.rec._pump()
    assert h.alarms == [AlarmCode.RECORDER_BEHIND] and h.rec.status()["samples_lost"] == 0
    push_samples(h.tele.samples, CAP + 500)  # the ring overwrote 500 rows the recorder never saw
    h.rec._pump()
    assert h.rec.status()["samples_lost"] == 500
    assert h.rec.status()["samples"] == CAP // 2 + 10 + CAP


def test_disk_full_on_mcap_raises_fault_refuses_new_recordings_and_keeps_acknowledged(tmp_path):
    made: list = []
    hh = Harness(tmp_path, opener=faultfs.opener(200_000, errno.ENOSPC, made))
    try:
        hh.rec.start()
        seq = push_event(hh.tele.events, EventKind.PRESS, 0, 1.0, cmd_id=1)
        hh.rec.commit_command("operator", "press", 1, seq, "press")
        for _ in range(20):
            push_samples(hh.tele.samples, 2000)
            if hh.rec.fault:
                break
            hh.wait(lambda: hh.rec.status()["backlog"] == 0 or hh.rec.fault, "recorder to catch up")
        hh.wait(lambda: bool(hh.rec.fault), "the fault")
        assert "No space left" in hh.rec.fault
        assert hh.alarms.count(AlarmCode.RECORDER_FAULT) == 1
        with pytest.raises(RecorderFault, match="refused"):
            hh.rec.open_recording("s1", 0)
        assert made[0].faults >= 1
        # The press acknowledged before the fault is still there; SQLite still takes new commands.
        run = hh.rec.run_id
        assert hh.rec.store.execute("SELECT COUNT(*) FROM presses WHERE run_id=?", (run,))[0][0] == 1
        seq2 = push_event(hh.tele.events, EventKind.PRESS, 0, 2.0, cmd_id=2)
        hh.rec.commit_command("operator", "press", 2, seq2, "press")
        assert hh.rec.store.recordings()[-1]["status"] == "faulted"
        # What reached the file before the fault reads back as a prefix of the data.
        data = read_recording(hh.rec.store.recordings()[-1]["path"])
        assert data.truncated and len(data.samples) > 0
        assert list(data.samples["seq"]) == list(range(1, len(data.samples) + 1))
    finally:
        hh.close()


def test_store_full_makes_commit_command_fail_and_alarm(h):
    h.rec.start()
    seq = push_event(h.tele.events, EventKind.PRESS, 0, 1.0, cmd_id=1)
    h.rec.commit_command("operator", "press", 1, seq, "press")
    st = h.rec.store
    st.execute(f"PRAGMA max_page_count={st.execute('PRAGMA page_count')[0][0]}")
    big = "x" * 200_000
    with pytest.raises(RecorderFault, match="full"):
        h.rec.commit_command("operator", "press", 2, None, "press", detail=big)
    assert AlarmCode.RECORDER_FAULT in h.alarms
    assert st.execute("SELECT COUNT(*) FROM presses")[0][0] == 1
    assert st.integrity_check() == "ok"
    with pytest.raises(RecorderFault):
        h.rec.open_recording()


def test_crashed_recording_is_recovered_on_next_start(tmp_path):
    a = Harness(tmp_path)
    a.rec.start()
    rows = push_samples(a.tele.samples, 4000)
    a.wait(lambda: a.rec.status()["samples"] == 4000, "samples recorded")
    # A second recorder while the first is alive must not touch its open file.
    b = Harness(tmp_path)
    b.rec.start()
    assert b.rec.recovered == []
    b.close()
    # "kill -9": threads stop, the file is left without summary, its lock dies with the handle.
    a.rec._stop.set()
    for t in a.rec._threads:
        t.join()
    path = a.rec.status()["path"]
    a.rec._writer.abandon()
    a.rec.store.close()
    a.rec.store = None
    a.tele.close()
    assert read_recording(path).truncated
    c = Harness(tmp_path)
    try:
        c.rec.start()
        assert [r["path"] for r in c.rec.recovered] == [path]
        rec = [r for r in c.rec.store.recordings() if r["path"] == path][0]
        assert rec["status"] == "recovered" and rec["samples"] == 4000
        data = read_recording(path)
        assert not data.truncated and data.samples.tobytes() == rows.tobytes()
    finally:
        c.close()
