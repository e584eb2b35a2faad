"""The recorder: copies the loop's rings to MCAP and SQLite from API-side threads, never from the loop's hot path.

Two threads, so a slow SQLite fsync never delays the samples:
- the ring thread reads the sample and event rings every `flush_period_s`, appends the rows
  to the open MCAP file and ends the chunk (`flush`), so a kill -9 loses at most about one
  period plus the time to write it; it fsyncs every `fsync_period_s`;
- the store thread commits the event rows (events, presses, alarms) to SQLite.

Commands answered by the API are committed by `commit_command` (audit row + the answering
event, one transaction) before the API replies. A recorder that falls behind (backlog above
`behind_fraction` of the sample ring, or rows lost) raises RECORDER_BEHIND; an I/O error or
a full disk raises RECORDER_FAULT (the loop goes to its safe state) and refuses new
recordings. The loop is never blocked: alarms travel as commands on the loop's queue.

Until trials exist there is one recording (MCAP file) per backend run; `open_recording`
takes the session/trial it belongs to so trials can open one each.
"""

from __future__ import annotations

import fcntl
import os
import queue
import threading
from pathlib import Path
from typing import IO, Callable

import numpy as np

from backend import __version__
from backend.clock import MonotonicClock, wall_time_s
from backend.config import Settings
from backend.recording.mcap_io import EVENTS_TOPIC, SAMPLES_TOPIC, RecordingFormatError, RecordingWriter, recover
from backend.recording.store import STORE_FILE, Store, StoreError, settings_json
from backend.runtime.ring import Telemetry
from backend.types import AlarmCode

RECORDINGS_DIR = "recordings"
_BATCH_ROWS = 2500  # rows per MCAP chunk when catching up (0.5 s of samples)
_STATUS_PERIOD_S = 1.0  # how often the recording row's counters are committed


class RecorderFault(RuntimeError):
    """Recording failed (disk full, I/O error) or was refused; the message says why."""


def is_locked(path: Path) -> bool:
    """True while some live process holds the writer's lock on `path` (flock dies with its holder)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # closing drops our lock too
    return False


class Recorder:
    """Records one backend run from its Telemetry. `raise_alarm(code)` must not block."""

    def __init__(self, settings: Settings, telemetry: Telemetry, raise_alarm: Callable[[AlarmCode], None], *,
                 connect=None, opener: Callable[[Path], IO[bytes]] | None = None, pid: int = 0) -> None:
        self.settings = settings
        self.cfg = settings.recording
        self.telemetry = telemetry
        self._raise_alarm = raise_alarm
        self._connect = connect
        self._opener = opener
        self._pid = pid
        self.data_dir = self.cfg.data_path
        self.store: Store | None = None
        self.run_id = 0
        self.recording_id = 0
        self.recovered: list[dict] = []
        self.fault = ""
        self.behind = False
        self.samples_lost = 0
        self._writer: RecordingWriter | None = None
        self._first_seq: int | None = None
        self._last_seq: int | None = None
        self._events_written = 0
        self._mcap_failed = False
        self._store_failed = False
        self._lock = threading.RLock()  # guards the writer and the fault state
        self._events_q: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._sample_cursor = 0
        self._event_cursor = 0
        self._n_files = 0

    # -- lifecycle ----------------------------------------------------------------------
    def start(self) -> None:
        """Open the store, recover files a crash left open, begin the run and its recording."""
        (self.data_dir / RECORDINGS_DIR).mkdir(parents=True, exist_ok=True)
        try:
            self.store = Store(self.data_dir / STORE_FILE, connect=self._connect,
                               event_dtype=self.telemetry.events.dtype)
            self.recovered = self.recover_open()
            self.run_id = self.store.begin_run(wall_time_s(), __version__, settings_json(self.settings),
                                               self.telemetry.name, self._pid)
        except StoreError as exc:
            raise RecorderFault(f"recording store unusable: {exc}") from exc
        self._sample_cursor = max(0, self.telemetry.samples.head - self.telemetry.samples.capacity)
        self._event_cursor = max(0, self.telemetry.events.head - self.telemetry.events.capacity)
        self.open_recording()
        self._threads = [
            threading.Thread(target=self._ring_thread, name="recorder-rings", daemon=True),
            threading.Thread(target=self._store_thread, name="recorder-store", daemon=True),
        ]
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        """Drain the rings, finish the MCAP file (summary), commit the counters, close the store."""
        self._stop.set()
        for t in self._threads:
            t.join(5.0)
        self._threads = []
        with self._lock:
            self._close_writer("closed")
        if self.store is not None:
            try:
                self._commit_events(self._drain_queue())
                self.store.end_run(self.run_id, wall_time_s())
            except StoreError:
                pass
            self.store.close()
            self.store = None

    def recover_open(self) -> list[dict]:
        """Finish every recording a crash left open (its writer's lock is free); returns their rows."""
        assert self.store is not None
        done = []
        for rec in self.store.recordings("open"):
            path = Path(rec["path"])
            if is_locked(path):
                continue  # another backend is writing it right now
            try:
                data = recover(path, self.cfg.compression)
                s = data.samples
                self.store.update_recording(
                    rec["id"], status="recovered", samples=len(s),
                    first_sample_seq=int(s["seq"][0]) if len(s) else None,
                    last_sample_seq=int(s["seq"][-1]) if len(s) else None, events=len(data.events),
                    detail=data.tail_error or "summary missing")
            except (RecordingFormatError, OSError) as exc:
                self.store.update_recording(rec["id"], status="unrecoverable", detail=str(exc))
            done.append(rec)
        return done

    def open_recording(self, session_id: str | None = None, trial_index: int | None = None) -> int:
        """Start a new MCAP file from the current ring position (closing the previous one).

        Raises RecorderFault once recording has failed: no new trial may start unrecorded.
        """
        with self._lock:
            if self.fault:
                raise RecorderFault(f"recording refused: {self.fault}")
            assert self.store is not None
            self._close_writer("closed")
            self._n_files += 1
            path = self.data_dir / RECORDINGS_DIR / f"run{self.run_id:06d}-{self._n_files:03d}.mcap"
            try:
                rec_id = self.store.open_recording(self.run_id, str(path), wall_time_s(), session_id, trial_index)
            except StoreError as exc:
                self._set_fault(f"cannot register a recording: {exc}")
                raise RecorderFault(f"recording refused: {self.fault}") from exc
            meta = {
                "configuration": settings_json(self.settings), "run_id": str(self.run_id),
                "recording_id": str(rec_id), "dt_s": repr(self.settings.loop.dt_s),
                "started_wall_s": repr(wall_time_s()), "session_id": session_id or "",
                "trial_index": "" if trial_index is None else str(trial_index),
            }
            try:
                w = RecordingWriter(path, {SAMPLES_TOPIC: self.telemetry.samples.dtype,
                                           EVENTS_TOPIC: self.telemetry.events.dtype},
                                    meta, compression=self.cfg.compression, opener=self._opener)
                w.lock()
            except OSError as exc:
                self._mcap_failed = True
                self._set_fault(f"cannot create {path.name}: {exc}")
                raise RecorderFault(f"recording refused: {self.fault}") from exc
            self._writer = w
            self.recording_id = rec_id
            self._first_seq = self._last_seq = None
            self._events_written = 0
            return rec_id

    def close_recording(self) -> None:
        with self._lock:
            self._pump()
            self._close_writer("closed")

    def status(self) -> dict:
        with self._lock:
            w = self._writer
            return {
                "run_id": self.run_id, "recording_id": self.recording_id,
                "path": str(w.path) if w else "", "samples": w.rows_written[SAMPLES_TOPIC] if w else 0,
                "samples_lost": self.samples_lost, "behind": self.behind, "fault": self.fault,
                "backlog": self.telemetry.samples.head - self._sample_cursor,
            }

    # -- commands -----------------------------------------------------------------------
    def commit_command(self, role: str, command: str, cmd_id: int, event_seq: int | None, result: str,
                       detail: str = "") -> int:
        """Commit the audit row and the answering event; returns the audit seq. Raises RecorderFault."""
        assert self.store is not None
        event = self._event_row(event_seq) if event_seq is not None else None
        if event_seq is not None and event is None:
            detail = (detail + "; " if detail else "") + f"event {event_seq} already left the ring"
        try:
            return self.store.commit_command(self.run_id, wall_time_s(), role, command, cmd_id, result, event, detail)
        except StoreError as exc:
            self._store_failed = True
            self._set_fault(str(exc))
            raise RecorderFault(f"not recorded: {exc}") from exc

    def _event_row(self, seq: int) -> np.void | None:
        ring = self.telemetry.events
        rows, _, _ = ring.read(max(seq - 1, 0), 1)  # event seq n normally sits at row n-1
        if len(rows) and int(rows[0]["seq"]) == seq:
            return rows[0]
        rows, _, _ = ring.read(max(0, ring.head - ring.capacity))
        hit = np.flatnonzero(rows["seq"] == seq)
        return rows[hit[0]] if len(hit) else None

    # -- faults -------------------------------------------------------------------------
    def _set_fault(self, reason: str) -> None:
        with self._lock:
            first = not self.fault
            if first:
                self.fault = reason
        if first:
            self._alarm(AlarmCode.RECORDER_FAULT)
            if self.store is not None and self.recording_id and not self._store_failed:
                try:
                    self.store.update_recording(self.recording_id, status="faulted", detail=reason)
                except StoreError:
                    self._store_failed = True

    def _alarm(self, code: AlarmCode) -> None:
        try:
            self._raise_alarm(code)
        except Exception:  # noqa: BLE001 - the alarm path must never take the recorder down
            pass

    # -- ring thread --------------------------------------------------------------------
    def _ring_thread(self) -> None:
        clock = MonotonicClock()
        next_fsync = clock.now_s() + self.cfg.fsync_period_s
        while True:
            stopping = self._stop.is_set()
            with self._lock:
                self._pump()
                now = clock.now_s()
                if now >= next_fsync:
                    next_fsync = now + self.cfg.fsync_period_s
                    self._guard(lambda w: w.fsync())
            if stopping:
                return
            self._stop.wait(self.cfg.flush_period_s)

    def _guard(self, fn) -> None:
        w = self._writer
        if w is None or self._mcap_failed:
            return
        try:
            fn(w)
        except OSError as exc:
            self._mcap_failed = True
            w.abandon()
            self._set_fault(f"writing {w.path.name} failed: {exc}")

    def _pump(self) -> None:
        """Move everything the rings hold past our cursors into the MCAP file and the store queue."""
        tele = self.telemetry
        ring = tele.samples
        backlog = ring.head - self._sample_cursor
        if backlog > self.cfg.behind_fraction * ring.capacity:
            self._note_behind(True)
        ev, self._event_cursor, ev_lost = tele.events.read(self._event_cursor)
        if len(ev):
            self._events_q.put(ev)
            self._guard(lambda w: w.write(EVENTS_TOPIC, ev))
            self._events_written += len(ev)
        lost_total = ev_lost
        while True:
            rows, self._sample_cursor, lost = ring.read(self._sample_cursor, _BATCH_ROWS)
            lost_total += lost
            if lost:
                self.samples_lost += lost
            if len(rows) == 0:
                break
            if self._first_seq is None:
                self._first_seq = int(rows["seq"][0])
            self._last_seq = int(rows["seq"][-1])
            self._guard(lambda w: (w.write(SAMPLES_TOPIC, rows), w.flush()))
            if len(rows) < _BATCH_ROWS:
                break
        if len(ev):
            self._guard(lambda w: w.flush())
        if lost_total:
            self._note_behind(True)
        elif self.behind and ring.head - self._sample_cursor < 0.1 * ring.capacity:
            self._note_behind(False)

    def _note_behind(self, behind: bool) -> None:
        if behind and not self.behind:
            self._alarm(AlarmCode.RECORDER_BEHIND)
        self.behind = behind

    def _close_writer(self, status: str) -> None:
        w = self._writer
        if w is None:
            return
        self._writer = None
        if self._mcap_failed:
            w.abandon()
            status = "faulted"
        else:
            try:
                w.close()
            except OSError as exc:
                self._mcap_failed = True
                self._set_fault(f"finishing {w.path.name} failed: {exc}")
                status = "faulted"
        if self.store is not None and not self._store_failed:
            try:
                self.store.update_recording(
                    self.recording_id, status=status, wall_s=wall_time_s(), samples=w.rows_written[SAMPLES_TOPIC],
                    first_sample_seq=self._first_seq, last_sample_seq=self._last_seq,
                    samples_lost=self.samples_lost, events=w.rows_written[EVENTS_TOPIC],
                    detail=self.fault)
            except StoreError:
                self._store_failed = True

    def _commit_status(self) -> None:
        with self._lock:
            w = self._writer
            if w is None or self._store_failed or self.store is None:
                return
            args = dict(samples=w.rows_written[SAMPLES_TOPIC], first_sample_seq=self._first_seq,
                        last_sample_seq=self._last_seq, samples_lost=self.samples_lost,
                        events=w.rows_written[EVENTS_TOPIC])
            rec_id = self.recording_id
        try:
            self.store.update_recording(rec_id, **args)
        except StoreError as exc:
            self._store_failed = True
            self._set_fault(str(exc))

    # -- store thread -------------------------------------------------------------------
    def _drain_queue(self) -> list[np.ndarray]:
        out = []
        while True:
            try:
                out.append(self._events_q.get_nowait())
            except queue.Empty:
                return out

    def _commit_events(self, batches: list[np.ndarray]) -> None:
        if not batches or self.store is None:
            return
        rows = batches[0] if len(batches) == 1 else np.concatenate(batches)
        self.store.add_events(self.run_id, rows)

    def _store_thread(self) -> None:
        clock = MonotonicClock()
        next_status = clock.now_s() + _STATUS_PERIOD_S
        while not self._stop.is_set():
            if clock.now_s() >= next_status:
                next_status = clock.now_s() + _STATUS_PERIOD_S
                self._commit_status()
            try:
                first = self._events_q.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                self._commit_events([first, *self._drain_queue()])
            except StoreError as exc:
                self._store_failed = True
                self._set_fault(str(exc))
