"""Recorder faults are not acknowledged away: a killed writer process or a full disk stays a fault
(health says so, commands are refused) until `Recorder.recover()` has made recording real again,
which restarts the writer into a new run file; a later fault raises a new RECORDER_FAULT.

Real Recorder, real writer process (spawned), real files; the full disk is an injected file layer
(`SwitchableDisk`, pickled into the writer process) that fails with ENOSPC while a flag file exists.
Every wait polls a condition with a generous deadline; no timing is asserted.

On the code before this change every test here fails: `Recorder` had no `health()`, `recover()`
or `faulted`; a killed writer stayed a zombie and was never restarted; nothing refused a command
while faulted; and since nothing could clear the fault, the first fault was the only alarm.
"""

from __future__ import annotations

import errno
import os
import signal
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from backend.recording import recorder as recorder_mod
from backend.recording.mcap_io import read_recording
from backend.recording.recorder import RecorderFault
from backend.types import AlarmCode, EventKind
from tests import faultfs
from tests.unit.test_recorder import Harness, push_event, push_samples, wait

FAULT = AlarmCode.RECORDER_FAULT


class _SwitchFile(faultfs.FaultyFile):
    """A real file whose writes fail with ENOSPC while `flag` exists (the disk is full)."""

    def __init__(self, path: Path, flag: str) -> None:
        super().__init__(path, budget_bytes=1 << 62)
        self.flag = flag

    def write(self, data) -> int:
        if os.path.exists(self.flag):
            self.faults += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return super().write(data)


class SwitchableDisk:
    """An `opener` (picklable: it goes to the writer process) for a disk that is full while `flag` exists."""

    def __init__(self, flag: Path) -> None:
        self.flag = str(flag)

    def __call__(self, path: Path) -> _SwitchFile:
        return _SwitchFile(path, self.flag)


class _FullStoreConnection:
    """A sqlite3 connection whose COMMITs fail like a full disk while `flag` exists."""

    def __init__(self, path: str, flag: Path) -> None:
        self._db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
        self._flag = flag

    def execute(self, sql: str, *args):
        if sql == "COMMIT" and self._flag.exists():
            raise sqlite3.OperationalError("database or disk is full")
        return self._db.execute(sql, *args)

    def __getattr__(self, name):
        return getattr(self._db, name)


def _is_zombie(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] == "Z"


def _row(h: Harness, rec_id: int) -> dict:
    return [r for r in h.rec.store.recordings() if r["id"] == rec_id][0]


def _fill_until_fault(h: Harness) -> None:
    for _ in range(50):
        push_samples(h.tele.samples, 500)
        if h.rec.fault:
            return
        wait(lambda: h.caught_up() or bool(h.rec.fault), "recorder to catch up")
    wait(lambda: bool(h.rec.fault), "the fault")


def test_killed_writer_is_dead_at_once_and_recover_restarts_it_into_a_new_file(tmp_path):
    # Old code: no health() (the API said ok), the killed writer stayed a zombie, and nothing
    # could start a new one: the loop was acknowledged back to normal and ran unrecorded.
    h = Harness(tmp_path)
    try:
        h.rec.start()
        hh = h.rec.health()
        assert (hh.recorder, hh.writer, hh.reason, hh.restarts) == ("ok", "alive", "", 0) and not h.rec.faulted
        h.rec.recover()  # nothing to recover: a no-op
        before = push_samples(h.tele.samples, 3000)
        wait(lambda: h.rec.status()["samples"] == 3000, "samples recorded")
        old_rec, old_pid = h.rec.recording_id, h.rec._proc.pid
        old_path = _row(h, old_rec)["path"]
        trial_rec = h.rec.open_trial("s1", 0)
        trial_path = _row(h, trial_rec)["path"]
        in_trial = push_samples(h.tele.samples, 700)
        wait(lambda: h.rec.status()["samples"] == 700, "trial samples recorded")

        os.kill(old_pid, signal.SIGKILL)
        # Dead and faulted as soon as the process has exited (health polls it; the monitor thread
        # records the fault and raises the alarm a moment later).
        wait(lambda: h.rec.health().writer == "dead" and h.rec.health().recorder == "fault", "writer dead")
        hh = h.rec.health()
        assert "exited" in hh.reason and hh.writer_exit == "killed by signal 9" and h.rec.faulted
        wait(lambda: bool(h.rec.fault), "the monitor's fault")
        assert h.rec.health().unrecorded_since_wall_s is not None
        wait(lambda: not _is_zombie(old_pid), "the dead writer to be reaped")
        wait(lambda: FAULT in h.alarms, "the alarm")
        # While nothing reaches the disk, commands are refused; e-stop and acknowledgement are not.
        with pytest.raises(RecorderFault, match="recording is faulted: .*exited"):
            h.rec.check_command("press")
        with pytest.raises(RecorderFault, match="refused"):
            h.rec.open_trial("s1", 1)
        h.rec.check_command("estop")
        h.rec.check_command("ack")

        dead_time = push_samples(h.tele.samples, 1000)  # while no writer runs: still in the ring
        h.rec.recover()
        hh = h.rec.health()
        assert (hh.recorder, hh.writer, hh.reason, hh.restarts, hh.recover_error) == ("ok", "alive", "", 1, "")
        assert hh.writer_pid not in (0, old_pid) and not h.rec.faulted
        h.rec.check_command("press")
        new_rec = h.rec.recording_id
        assert new_rec not in (old_rec, trial_rec) and h.rec.trial is None  # the trial is no longer recorded
        new = _row(h, new_rec)
        assert new["status"] == "open" and new["session_id"] is None and new["path"] != old_path
        assert "resumed after a fault" in new["detail"]
        for rec_id, samples in ((old_rec, 3000), (trial_rec, 700)):  # the old files stay faulted, with the reason
            row = _row(h, rec_id)
            assert (row["status"], row["samples"]) == ("faulted", samples) and "exited" in row["detail"]
        # The new writer takes the rows the dead one never wrote, then the new ones; its counter grows,
        # in the store too (the events thread commits it every second).
        after = push_samples(h.tele.samples, 1500)
        wait(lambda: h.rec.status()["samples"] == 2500, "the new file's samples")
        wait(lambda: _row(h, new_rec)["samples"] == 2500, "the new row's sample counter")
        assert h.rec.status()["samples_lost"] == 0
        assert h.alarms.count(FAULT) == 1 and AlarmCode.RECORDER_BEHIND not in h.alarms
        # Trials can be recorded again.
        h.rec.open_trial("s1", 1)
        h.rec.close_trial()
        new_path = new["path"]
        h.rec.stop()
        data = read_recording(new_path)
        assert not data.truncated and data.samples.tobytes() == np.concatenate([dead_time, after]).tobytes()
        assert data.metadata["resumed_after"].startswith("the recorder's writer process exited")
        assert data.metadata["previous_recording_id"] in (str(old_rec), str(trial_rec))
        old = read_recording(old_path)
        assert old.truncated and old.samples.tobytes() == before.tobytes()  # finished at the next start
        trial = read_recording(trial_path)
        assert trial.truncated and trial.samples.tobytes() == in_trial.tobytes()
    finally:
        h.close()


def test_full_disk_recover_refuses_until_the_disk_is_freed(tmp_path):
    # Old code: no recover(); the acknowledgement cleared the loop's alarm with the disk still full.
    flag = tmp_path / "disk-is-full"
    h = Harness(tmp_path, opener=SwitchableDisk(flag))
    try:
        h.rec.start()
        push_samples(h.tele.samples, 2000)
        wait(lambda: h.rec.status()["samples"] == 2000, "samples recorded")
        old_rec = h.rec.recording_id
        flag.touch()  # the disk fills up
        _fill_until_fault(h)
        assert "No space left" in h.rec.fault and h.alarms.count(FAULT) == 1
        hh = h.rec.health()
        assert (hh.recorder, hh.writer) == ("fault", "alive")  # the writer runs on, its files abandoned
        n_rows = len(h.rec.store.recordings())
        for _ in range(2):  # the disk is still full: refused, every time, and the fault stays
            with pytest.raises(RecorderFault, match="still faulted: .*No space left"):
                h.rec.recover()
            hh = h.rec.health()
            assert hh.recorder == "fault" and "No space left" in hh.reason and "No space left" in hh.recover_error
            assert h.rec.faulted and h.alarms.count(FAULT) == 1
            with pytest.raises(RecorderFault, match="recording is faulted"):
                h.rec.check_command("control")
        assert len(h.rec.store.recordings()) == n_rows  # a refused recovery registers no file
        assert not list((h.rec.data_dir / "recordings").glob(".probe*"))  # the probe file is removed

        flag.unlink()  # the disk is freed
        h.rec.recover()
        hh = h.rec.health()
        assert (hh.recorder, hh.writer, hh.restarts, hh.recover_error) == ("ok", "alive", 1, "")
        new_rec = h.rec.recording_id
        assert new_rec != old_rec
        old = _row(h, old_rec)
        assert old["status"] == "faulted" and "No space left" in old["detail"]
        push_samples(h.tele.samples, 1000)
        wait(lambda: h.rec.status()["samples"] >= 1000, "the new file's samples")
        wait(lambda: (_row(h, new_rec)["samples"] or 0) >= 1000, "the new row's sample counter")
        assert h.alarms.count(FAULT) == 1
    finally:
        h.close()


def test_after_a_recovery_the_next_fault_raises_a_new_alarm(tmp_path):
    # Old code: the first fault stayed set forever, so no later fault ever raised an alarm again
    # (and there was no recover() to clear it).
    flag = tmp_path / "disk-is-full"
    h = Harness(tmp_path, opener=SwitchableDisk(flag))
    try:
        h.rec.start()
        os.kill(h.rec._proc.pid, signal.SIGKILL)
        wait(lambda: h.alarms.count(FAULT) == 1, "the first alarm")
        h.rec.recover()
        assert h.rec.health().ok
        assert not h.rec.raise_alarm_if_faulted() and h.alarms.count(FAULT) == 1
        # Second fault: the disk fills up under the restarted writer.
        flag.touch()
        _fill_until_fault(h)
        wait(lambda: h.alarms.count(FAULT) == 2, "the second alarm")
        assert "No space left" in h.rec.health().reason
        assert h.rec.raise_alarm_if_faulted() and h.alarms.count(FAULT) == 3  # (after an ack that raced it)
        flag.unlink()
        h.rec.recover()
        # Third: the restarted writer is killed again.
        os.kill(h.rec._proc.pid, signal.SIGKILL)
        wait(lambda: h.alarms.count(FAULT) == 4, "the third fault's alarm")
        h.rec.recover()
        hh = h.rec.health()
        assert (hh.recorder, hh.writer, hh.restarts) == ("ok", "alive", 3)
        statuses = [r["status"] for r in h.rec.store.recordings()]
        assert statuses == ["faulted", "faulted", "faulted", "open"]
        push_samples(h.tele.samples, 500)
        wait(lambda: h.rec.status()["samples"] >= 500, "samples after the third recovery")
    finally:
        h.close()


def test_a_store_fault_keeps_the_writer_loses_no_event_and_recovers_once_the_store_commits(tmp_path):
    # The audit store, not the writer, failed: the writer keeps recording into the same file; the
    # events the store could not take stay pending (old code dropped them: its cursor moved on).
    flag = tmp_path / "store-is-full"
    h = Harness(tmp_path, connect=lambda p: _FullStoreConnection(p, flag))
    try:
        h.rec.start()
        pid, rec_id = h.rec._proc.pid, h.rec.recording_id
        flag.touch()
        with pytest.raises(RecorderFault, match="not recorded: .*full"):
            h.rec.commit_command("operator", "press", 1, None, "press")
        assert FAULT in h.alarms
        hh = h.rec.health()
        assert (hh.recorder, hh.writer) == ("fault", "alive") and "full" in hh.reason
        seq = push_event(h.tele.events, EventKind.PHASE, 1)  # the store cannot take it now
        with pytest.raises(RecorderFault, match="store cannot take a commit"):
            h.rec.recover()
        assert h.rec.faulted
        flag.unlink()
        h.rec.recover()
        hh = h.rec.health()
        assert (hh.recorder, hh.writer, hh.restarts, hh.writer_pid) == ("ok", "alive", 0, pid)
        assert h.rec.recording_id == rec_id
        assert seq in list(h.rec.store.events(h.rec.run_id)["seq"])
        h.rec.commit_command("operator", "press", 2, None, "press")
        push_samples(h.tele.samples, 800)
        wait(lambda: h.rec.status()["samples"] == 800, "samples in the same file")
        assert h.alarms.count(FAULT) == 1
    finally:
        h.close()


def _writer_that_dies_at_start(*args) -> None:
    """Stands in for writer_main in the spawned process: exits before it opens anything."""
    os._exit(3)


def test_a_writer_that_cannot_start_keeps_the_fault_and_the_next_recover_retries(tmp_path, monkeypatch):
    # Old code: no recover(). Here the replacement writer dies at start: the fault must stay.
    h = Harness(tmp_path)
    try:
        h.rec.start()
        push_samples(h.tele.samples, 1000)
        wait(lambda: h.rec.status()["samples"] == 1000, "samples recorded")
        os.kill(h.rec._proc.pid, signal.SIGKILL)
        wait(lambda: h.rec.faulted and FAULT in h.alarms, "the fault")
        monkeypatch.setattr(recorder_mod, "writer_main", _writer_that_dies_at_start)
        with pytest.raises(RecorderFault, match="did not start: .*exit code 3"):
            h.rec.recover()
        hh = h.rec.health()
        assert (hh.recorder, hh.writer, hh.writer_exit, hh.restarts) == ("fault", "dead", "exit code 3", 0)
        assert "exited" in hh.reason and "exit code 3" in hh.recover_error
        failed = h.rec.store.recordings()[-1]
        assert failed["status"] == "unrecoverable" and "did not start" in failed["detail"]  # no file was made
        monkeypatch.undo()
        h.rec.recover()
        hh = h.rec.health()
        assert (hh.recorder, hh.writer, hh.restarts) == ("ok", "alive", 1)
        assert [r["status"] for r in h.rec.store.recordings()] == ["faulted", "unrecoverable", "open"]
        more = push_samples(h.tele.samples, 600)
        wait(lambda: h.rec.status()["samples"] == 600, "samples after the retry")
        path = h.rec.status()["path"]
        h.rec.stop()
        assert read_recording(path).samples.tobytes() == more.tobytes()
        assert h.alarms.count(FAULT) == 1
    finally:
        h.close()
