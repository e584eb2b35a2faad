"""The recorder: the loop's rings to MCAP (in a writer process of its own) and to SQLite (API-side), never from the loop's hot path.

- Samples and events reach MCAP files through the writer process (backend/recording/writer.py:
  own interpreter, SCHED_FIFO 5 / nice -5, 5 ms flushes of small chunks), so the API's load
  (uvicorn, the GIL) cannot delay them. One file per backend run for the samples outside
  trials, and one per trial (`open_trial` / `close_trial`, called through
  backend/trials/persist.py when a trial starts and ends).
- Event rows (events, presses, alarms) are committed to SQLite by a thread here that reads
  the event ring itself; commands answered by the API are committed by `commit_command` (audit
  row + the answering event, one transaction) before the API replies.
- A backlog above `behind_fraction` of the sample ring, or rows lost, raises RECORDER_BEHIND;
  an I/O error, a full disk or a dead writer process raises RECORDER_FAULT (the loop goes to its
  safe state) and refuses new recordings. The loop is never blocked: alarms travel as commands
  on the loop's queue, and the writer process only reads the rings.
- At start, files without summary are finished: those a crash left open (row status 'open',
  writer's flock free; they become 'recovered') and those abandoned at a fault (they stay
  'faulted', with the reason).
"""

from __future__ import annotations

import fcntl
import multiprocessing as mp
import os
import queue
import threading
from pathlib import Path
from typing import IO, Callable

import numpy as np

from backend import __version__
from backend.clock import MonotonicClock, wall_time_s
from backend.config import Settings
from backend.recording.mcap_io import RecordingFormatError, recover
from backend.recording.store import STORE_FILE, Store, StoreError, settings_json
from backend.recording.writer import (
    C_BEHIND, C_CURSOR, C_LOST, F_REC_ID, F_SAMPLES, N_COUNTERS, RUN, TRIAL, Target, counter_index, slot_counters,
    writer_main,
)
from backend.runtime.ring import Telemetry
from backend.types import AlarmCode

RECORDINGS_DIR = "recordings"
_EVENTS_PERIOD_S = 0.02  # how often new event rows are committed
_STATUS_PERIOD_S = 1.0  # how often the recording rows' counters are committed
_START_TIMEOUT_S = 60.0  # spawning imports numpy and mcap; a loaded machine is slow
_REQUEST_TIMEOUT_S = 10.0  # opening/finishing a file (a finish fsyncs)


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
    """Records one backend run from its Telemetry. `raise_alarm(code)` must not block.

    `opener(path)` replaces `open(path, "xb")` for the MCAP files (tests inject faults; it is
    pickled into the writer process). `connect` builds the SQLite connection (tests).
    """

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
        self.recovered: list[dict] = []
        self.fault = ""
        self.behind = False
        self.writer_priority = ""
        self._paths = {RUN: "", TRIAL: ""}
        self._trial: tuple[str, int] | None = None
        self._store_failed = False
        self._lock = threading.RLock()  # the open trial (held across a request to the writer)
        # Only the first-fault check: the monitor thread sets faults and must never wait for
        # `_lock`, or a request holding it would never get the reply the monitor passes on.
        self._fault_lock = threading.Lock()
        self._req_lock = threading.Lock()  # one request to the writer process at a time
        self._req_n = 0  # number of the last request; the writer echoes it in its reply
        self._replies: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._stopping = False
        self._threads: list[threading.Thread] = []
        self._event_cursor = 0
        self._n_files = 0
        self._proc = None
        self._conn = None
        self._counters = None

    # -- lifecycle ----------------------------------------------------------------------
    def start(self) -> None:
        """Open the store, recover files a crash left open, begin the run, start the writer process."""
        (self.data_dir / RECORDINGS_DIR).mkdir(parents=True, exist_ok=True)
        try:
            self.store = Store(self.data_dir / STORE_FILE, connect=self._connect,
                               event_dtype=self.telemetry.events.dtype)
            self.recovered = self.recover_open()
            self.run_id = self.store.begin_run(wall_time_s(), __version__, settings_json(self.settings),
                                               self.telemetry.name, self._pid)
            run_target = self._register(None, None)
        except StoreError as exc:
            raise RecorderFault(f"recording store unusable: {exc}") from exc
        samples, events = self.telemetry.samples, self.telemetry.events
        self._event_cursor = max(0, events.head - events.capacity)
        ctx = mp.get_context("spawn")
        self._counters = ctx.RawArray("q", N_COUNTERS)
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(
            target=writer_main, name="needle-console-recorder", daemon=True,
            args=(self.settings, self.telemetry.name, (samples.capacity, events.capacity), child, self._counters,
                  run_target, max(0, samples.head - samples.capacity), self._event_cursor, self._opener))
        self._proc.start()
        child.close()
        try:
            reply = self._conn.recv() if self._conn.poll(_START_TIMEOUT_S) else (
                "error", 0, f"the recorder's writer process did not start within {_START_TIMEOUT_S:.0f} s")
        except (EOFError, OSError):
            reply = ("error", 0,
                     f"the recorder's writer process exited at start (exit code {self._proc.exitcode})")
        if reply[0] != "ok":
            self._kill_writer()
            self._set_fault(reply[2])
            raise RecorderFault(f"recording refused: {reply[2]}")
        self.writer_priority = reply[2]
        self._threads = [
            threading.Thread(target=self._monitor_thread, name="recorder-monitor", daemon=True),
            threading.Thread(target=self._events_thread, name="recorder-events", daemon=True),
        ]
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        """Finish the MCAP files (summary), commit the remaining events and counters, close the store."""
        self._stopping = True
        self._stop.set()
        for t in self._threads:
            if t.name == "recorder-events":
                t.join(5.0)
        if self._proc is not None and self._proc.is_alive():
            try:
                closed = self._request(("stop",))
            except RecorderFault:
                closed = {}
            for slot, (status, counters) in closed.items():
                self._finish_row(slot, status, counters)
        self._kill_writer()
        for t in self._threads:
            t.join(5.0)
        self._threads = []
        if self.store is not None:
            try:
                self._commit_new_events()
                self.store.end_run(self.run_id, wall_time_s())
            except StoreError:
                pass
            self.store.close()
            self.store = None

    def _kill_writer(self) -> None:
        if self._proc is not None:
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(1.0)
        if self._conn is not None:
            self._conn.close()

    def recover_open(self) -> list[dict]:
        """Finish what a crash or a fault left without summary; returns the rows it handled.

        Rows still 'open' (a crash) whose writer's flock is free become 'recovered' (or
        'unrecoverable' if nothing readable is left); 'faulted' rows (abandoned at an I/O error)
        are finished too and keep their status and reason. A rewrite that fails with an OSError
        (the disk may still be full) leaves the row as it was, to be tried at the next start.
        """
        assert self.store is not None
        done = []
        for rec in self.store.recordings("open") + self.store.recordings("faulted"):
            path = Path(rec["path"])
            crashed = rec["status"] == "open"
            if is_locked(path):
                continue  # another backend is writing it right now
            try:
                data = recover(path, self.cfg.compression)
            except RecordingFormatError as exc:
                if crashed:
                    self.store.update_recording(rec["id"], status="unrecoverable", detail=str(exc))
                    done.append(rec)
                continue
            except OSError as exc:
                self.store.update_recording(rec["id"], detail=f"{rec['detail']}; recovery failed: {exc}".lstrip("; "))
                continue
            # This call's rewrite, not the file's "recovered" flag: that one stays in the file,
            # and a faulted row already finished at an earlier start must not be handled again.
            rewritten = data.rewritten
            if not crashed and not rewritten:
                continue
            s = data.samples
            self.store.update_recording(
                rec["id"], status="recovered" if crashed else None, samples=len(s),
                first_sample_seq=int(s["seq"][0]) if len(s) else None,
                last_sample_seq=int(s["seq"][-1]) if len(s) else None, events=len(data.events),
                detail=(data.tail_error or ("summary missing" if rewritten else
                                            "finished by its writer process after the API stopped"))
                if crashed else f"{rec['detail']}; finished at the next start")
            done.append(rec)
        return done

    # -- files ----------------------------------------------------------------------------
    def _register(self, session_id: str | None, trial_index: int | None) -> Target:
        """A recordings row and the file it names (raises StoreError)."""
        assert self.store is not None
        self._n_files += 1
        stem = f"run{self.run_id:06d}-{self._n_files:03d}"
        if session_id is not None:
            stem += f"-{_safe(session_id)}-trial{trial_index + 1:03d}"
        path = self.data_dir / RECORDINGS_DIR / f"{stem}.mcap"
        rec_id = self.store.open_recording(self.run_id, str(path), wall_time_s(), session_id, trial_index)
        meta = {
            "configuration": settings_json(self.settings), "run_id": str(self.run_id),
            "recording_id": str(rec_id), "dt_s": repr(self.settings.loop.dt_s),
            "started_wall_s": repr(wall_time_s()), "session_id": session_id or "",
            "trial_index": "" if trial_index is None else str(trial_index),
        }
        self._paths[TRIAL if session_id is not None else RUN] = str(path)
        return Target(rec_id, str(path), meta)

    @property
    def trial(self) -> tuple[str, int] | None:
        """(session_id, trial_index) of the open trial recording, None between trials."""
        return self._trial

    @property
    def recording_id(self) -> int:
        """The recording the samples go to now: the trial's while one is open, else the run's."""
        c = self._counters
        if c is None:
            return 0
        return int(c[counter_index(TRIAL if self._trial is not None else RUN, F_REC_ID)])

    def open_trial(self, session_id: str, trial_index: int, from_t_s: float | None = None) -> int:
        """Start the trial's own MCAP file from the current ring position, plus the rows already
        recorded from loop time `from_t_s` (the trial's start) on; returns its recording id.

        Raises RecorderFault once recording has failed (no trial may start unrecorded) or if a
        trial recording is already open.
        """
        with self._lock:
            if self.fault:
                raise RecorderFault(f"recording refused: {self.fault}")
            if self._trial is not None:
                raise RecorderFault(f"recording refused: trial {self._trial[1] + 1} of {self._trial[0]} "
                                    "is still being recorded")
            try:
                target = self._register(session_id, trial_index)
            except StoreError as exc:
                self._store_failed = True
                self._set_fault(f"cannot register a recording: {exc}")
                raise RecorderFault(f"recording refused: {self.fault}") from exc
            self._request(("open_trial", target, from_t_s))
            self._trial = (session_id, trial_index)
            return target.rec_id

    def close_trial(self) -> None:
        """Finish the open trial's file; samples go to the run's file again. No-op between trials.

        A failure is a recorder fault (alarm; the row says faulted), not an exception: what the
        trial acknowledged is already committed."""
        with self._lock:
            if self._trial is None:
                return
            self._trial = None
            try:
                status, counters = self._request(("close_trial",))
            except RecorderFault:
                return
            self._finish_row(TRIAL, status, counters)

    def _finish_row(self, slot: int, status: str, counters: dict) -> None:
        rec_id = int(self._counters[counter_index(slot, F_REC_ID)]) if self._counters is not None else 0
        if not rec_id or self.store is None or self._store_failed:
            return
        try:
            self.store.update_recording(rec_id, status=status, wall_s=wall_time_s(), detail=self.fault, **counters)
        except StoreError:
            self._store_failed = True

    def _request(self, msg: tuple):
        """Send one request `(kind, *args)` to the writer process and wait for its answer; RecorderFault on error.

        The request goes out numbered, `(kind, n, *args)`, and the reply `(ok|error, n, value)`
        echoes n: a late reply to an earlier request that timed out is dropped, never taken as
        this one's answer."""
        with self._req_lock:
            self._req_n += 1
            n = self._req_n
            clock = MonotonicClock()
            deadline_s = clock.now_s() + _REQUEST_TIMEOUT_S
            try:
                self._conn.send((msg[0], n, *msg[1:]))
                while True:
                    kind, reply_n, value = self._replies.get(timeout=max(0.0, deadline_s - clock.now_s()))
                    if reply_n == n:
                        break
            except (OSError, ValueError, queue.Empty):
                kind, value = "error", "the recorder's writer process does not answer"
        if kind != "ok":
            self._set_fault(value)
            raise RecorderFault(f"recording refused: {value}")
        return value

    def status(self) -> dict:
        c = self._counters
        if c is None:
            return {"run_id": self.run_id, "recording_id": 0, "path": "", "samples": 0, "samples_lost": 0,
                    "behind": self.behind, "fault": self.fault, "backlog": 0, "trial": None}
        slot = TRIAL if self._trial is not None else RUN
        return {
            "run_id": self.run_id, "recording_id": self.recording_id, "path": self._paths[slot],
            "samples": int(c[counter_index(slot, F_SAMPLES)]), "samples_lost": int(c[C_LOST]),
            "behind": bool(c[C_BEHIND]) or self.behind, "fault": self.fault,
            "backlog": self.telemetry.samples.head - int(c[C_CURSOR]), "trial": self._trial,
            "writer_priority": self.writer_priority,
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
        with self._fault_lock:
            first = not self.fault
            if first:
                self.fault = reason
        if not first:
            return
        self._alarm(AlarmCode.RECORDER_FAULT)
        if self.store is None or self._store_failed or self._counters is None:
            return
        for slot in ((RUN, TRIAL) if self._trial is not None else (RUN,)):
            rec_id = int(self._counters[counter_index(slot, F_REC_ID)])
            if rec_id:
                try:
                    self.store.update_recording(rec_id, status="faulted", detail=reason)
                except StoreError:
                    self._store_failed = True

    def _alarm(self, code: AlarmCode) -> None:
        try:
            self._raise_alarm(code)
        except Exception:  # noqa: BLE001 - the alarm path must never take the recorder down
            pass

    def _note_behind(self, behind: bool) -> None:
        if behind and not self.behind:
            self._alarm(AlarmCode.RECORDER_BEHIND)
        self.behind = behind

    # -- threads ------------------------------------------------------------------------
    def _monitor_thread(self) -> None:
        """The only reader of the writer's pipe: answers go to `_request`, reports are acted on."""
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                if not self._stopping:
                    self._set_fault("the recorder's writer process exited")
                return
            if msg[0] in ("ok", "error"):
                self._replies.put(msg)
            elif msg[0] == "fault":
                self._set_fault(msg[1])
            elif msg[0] == "behind":
                self._note_behind(bool(msg[1]))

    def _commit_new_events(self) -> None:
        if self.store is None:
            return
        rows, self._event_cursor, lost = self.telemetry.events.read(self._event_cursor)
        if lost:
            self._note_behind(True)
        if len(rows):
            self.store.add_events(self.run_id, rows)

    def _commit_status(self) -> None:
        c = self._counters
        if c is None or self._store_failed or self.store is None or self.fault:
            return
        for slot in ((RUN, TRIAL) if self._trial is not None else (RUN,)):
            rec_id = int(c[counter_index(slot, F_REC_ID)])
            if rec_id:
                self.store.update_recording(rec_id, **slot_counters(c, slot))

    def _events_thread(self) -> None:
        clock = MonotonicClock()
        next_status = clock.now_s() + _STATUS_PERIOD_S
        while not self._stop.wait(_EVENTS_PERIOD_S):
            try:
                self._commit_new_events()
                if clock.now_s() >= next_status:
                    next_status = clock.now_s() + _STATUS_PERIOD_S
                    self._commit_status()
            except StoreError as exc:
                self._store_failed = True
                self._set_fault(str(exc))


def _safe(text: str) -> str:
    """A session id as a file-name part."""
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in text)[:40]
