"""The study store: one SQLite file (WAL, synchronous=FULL) for runs, sessions, trials, events, presses, alarms, scores, recordings and the audit log.

Every write is one transaction that is committed (and so on disk) before the method
returns; callers acknowledge nothing before that. One connection, guarded by a lock, is
shared by the recorder's threads and the API's worker threads. The `events` columns follow
EVENT_DTYPE (new dtype fields become new columns on the next open).

Tables (issue 7 fills sessions/conditions/trials/scores; the recorder fills the rest):
- runs: one row per backend start (configuration JSON without tokens, version).
- recordings: one MCAP file each: the run's (samples outside trials) and one per trial
  (session_id, trial_index set; trials.recording_id points to it), with status
  open/closed/recovered/faulted/unrecoverable and sample counts.
- events, presses, alarms: everything the loop emitted, keyed by (run_id, event seq).
- audit: who did what: role, command, cmd_id, result, with its own sequence number.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from backend.types import ALARM_PRIORITY, EVENT_DTYPE, AlarmCode, EventKind

STORE_FILE = "needle-console.sqlite3"
SCHEMA_VERSION = 1

_SQL_TYPE = {"i": "INTEGER", "u": "INTEGER", "b": "INTEGER", "f": "REAL"}

_TABLES = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    started_wall_s REAL NOT NULL,
    ended_wall_s REAL,
    version TEXT NOT NULL,
    configuration TEXT NOT NULL,
    shm_name TEXT NOT NULL DEFAULT '',
    pid INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY,
    protocol TEXT NOT NULL DEFAULT '',
    participant TEXT NOT NULL DEFAULT '',
    started_wall_s REAL,
    ended_wall_s REAL,
    state TEXT NOT NULL DEFAULT '',
    detail TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE IF NOT EXISTS conditions (
    session_id TEXT NOT NULL REFERENCES sessions(id),
    trial_index INTEGER NOT NULL,
    factor TEXT NOT NULL,
    value TEXT NOT NULL,
    PRIMARY KEY (session_id, trial_index, factor)
);
CREATE TABLE IF NOT EXISTS trials (
    session_id TEXT NOT NULL REFERENCES sessions(id),
    trial_index INTEGER NOT NULL,
    run_id INTEGER REFERENCES runs(id),
    state TEXT NOT NULL DEFAULT 'pending',
    started_t_s REAL,
    ended_t_s REAL,
    first_sample_seq INTEGER,
    last_sample_seq INTEGER,
    recording_id INTEGER REFERENCES recordings(id),
    detail TEXT NOT NULL DEFAULT '{}',
    PRIMARY KEY (session_id, trial_index)
);
CREATE TABLE IF NOT EXISTS scores (
    session_id TEXT NOT NULL,
    trial_index INTEGER NOT NULL,
    name TEXT NOT NULL,
    value REAL,
    unit TEXT NOT NULL DEFAULT '',
    detail TEXT NOT NULL DEFAULT '{}',
    PRIMARY KEY (session_id, trial_index, name)
);
CREATE TABLE IF NOT EXISTS recordings (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL REFERENCES runs(id),
    session_id TEXT,
    trial_index INTEGER,
    path TEXT NOT NULL,
    status TEXT NOT NULL,
    started_wall_s REAL NOT NULL,
    closed_wall_s REAL,
    samples INTEGER NOT NULL DEFAULT 0,
    first_sample_seq INTEGER,
    last_sample_seq INTEGER,
    samples_lost INTEGER NOT NULL DEFAULT 0,
    events INTEGER NOT NULL DEFAULT 0,
    detail TEXT NOT NULL DEFAULT ''
);
CREATE TABLE IF NOT EXISTS presses (
    run_id INTEGER NOT NULL,
    event_seq INTEGER NOT NULL,
    press_id INTEGER NOT NULL,
    t_s REAL NOT NULL,
    sample_seq INTEGER NOT NULL,
    pos_m REAL NOT NULL,
    tip_depth_m REAL NOT NULL,
    cmd_id INTEGER NOT NULL,
    PRIMARY KEY (run_id, event_seq)
);
CREATE TABLE IF NOT EXISTS alarms (
    run_id INTEGER NOT NULL,
    event_seq INTEGER NOT NULL,
    code INTEGER NOT NULL,
    name TEXT NOT NULL,
    priority INTEGER NOT NULL,
    t_s REAL NOT NULL,
    sample_seq INTEGER NOT NULL,
    cmd_id INTEGER NOT NULL,
    PRIMARY KEY (run_id, event_seq)
);
CREATE TABLE IF NOT EXISTS audit (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL,
    wall_s REAL NOT NULL,
    role TEXT NOT NULL,
    command TEXT NOT NULL,
    cmd_id INTEGER NOT NULL,
    result TEXT NOT NULL,
    event_seq INTEGER,
    detail TEXT NOT NULL DEFAULT ''
);
"""


class StoreError(RuntimeError):
    """A write to the store failed (disk full, I/O error); nothing of it was committed."""


def settings_json(settings: Any) -> str:
    """The frozen Settings as JSON, tokens removed (they grant control of the device)."""
    import dataclasses

    d = dataclasses.asdict(settings)
    api = d.get("api", {})
    for key in list(api):
        if key.endswith(("token", "secret")):
            del api[key]  # they grant control: not even their names' values belong in a recording
    return json.dumps(d, sort_keys=True)


def settings_from_json(text: str, tokens: str = "replay-token-not-for-control",
                       keep: tuple[str, ...] | None = None) -> Any:
    """Rebuild Settings from `settings_json` output (fields unknown here are ignored, missing
    ones take their defaults); the removed tokens are replaced by `tokens`. `keep` names the
    only sections (`tissue`) or fields (`loop.rate_hz`) taken from `text`; None = all."""
    import dataclasses
    import typing

    from backend.config import Settings

    def build(cls, d: dict):
        hints = typing.get_type_hints(cls)
        kw = {}
        for f in dataclasses.fields(cls):
            if f.name not in d:
                continue
            v, t = d[f.name], hints[f.name]
            if dataclasses.is_dataclass(t) and isinstance(v, dict):
                v = build(t, v)
            elif typing.get_origin(t) is tuple:
                args = typing.get_args(t)
                if args and dataclasses.is_dataclass(args[0]):
                    v = tuple(build(args[0], x) for x in v)
                else:
                    v = tuple(v)
            kw[f.name] = v
        return cls(**kw)

    raw = json.loads(text)
    if keep is not None:
        kept: dict = {}
        for name in keep:
            section, _, fld = name.partition(".")
            if section in raw and fld and isinstance(raw[section], dict) and fld in raw[section]:
                kept.setdefault(section, {})[fld] = raw[section][fld]
            elif section in raw and not fld:
                kept[section] = raw[section]
        raw = kept
    # The recorded API section is that host's (ports, names, TLS files): never taken; the
    # placeholders only satisfy validation and grant nothing (no server runs on them).
    raw["api"] = {f"{role}_token": f"{tokens}-{role}" for role in ("supervisor", "operator", "observer")}
    raw["api"]["console_secret"] = f"{tokens}-console"
    return build(Settings, raw).validate()


@dataclass(frozen=True, slots=True)
class AuditRow:
    seq: int
    run_id: int
    wall_s: float
    role: str
    command: str
    cmd_id: int
    result: str
    event_seq: int | None
    detail: str


def _event_columns(dtype: np.dtype) -> list[tuple[str, str]]:
    cols = []
    for name in dtype.names:
        ft = dtype.fields[name][0]
        if ft.subdtype is not None or ft.kind not in _SQL_TYPE:
            raise ValueError(f"events: field {name!r} of type {ft.str} has no SQL column type")
        cols.append((name, _SQL_TYPE[ft.kind]))
    return cols


class Store:
    """The SQLite store of one data directory. Thread-safe; every method commits before returning.

    `connect` builds the sqlite3 connection (tests pass one that injects faults).
    """

    def __init__(self, path: str | Path, *, connect: Callable[[str], sqlite3.Connection] | None = None,
                 event_dtype: np.dtype = EVENT_DTYPE) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        conn = (connect or (lambda p: sqlite3.connect(p, check_same_thread=False, isolation_level=None)))(
            str(self.path))
        self._db = conn
        self._event_dtype = event_dtype
        self._event_cols = _event_columns(event_dtype)
        self._event_names = [n for n, _ in self._event_cols]
        mode = self._db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise StoreError(f"{self.path}: cannot use WAL journal (got {mode})")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.execute("PRAGMA busy_timeout=5000")
        # executescript commits on its own, so it runs outside a transaction of ours.
        self._db.executescript(_TABLES)
        self._ensure_events_table()
        with self.transaction() as cur:
            cur.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        self._event_sql = (f"INSERT OR IGNORE INTO events (run_id, {', '.join(self._event_names)}) "
                           f"VALUES (?{', ?' * len(self._event_names)})")

    # -- plumbing -----------------------------------------------------------------------
    def _ensure_events_table(self) -> None:
        cols = ", ".join(f"{n} {t} NOT NULL" for n, t in self._event_cols)
        self._db.execute(f"CREATE TABLE IF NOT EXISTS events (run_id INTEGER NOT NULL, {cols}, "
                         "PRIMARY KEY (run_id, seq))")
        have = {r[1] for r in self._db.execute("PRAGMA table_info(events)")}
        for n, t in self._event_cols:
            if n not in have:  # a column added to EVENT_DTYPE since this file was made
                self._db.execute(f"ALTER TABLE events ADD COLUMN {n} {t} NOT NULL DEFAULT 0")

    class Transaction:
        """`with store.transaction() as cur:` — one write transaction (see `Store.transaction`)."""

        def __init__(self, store: "Store") -> None:
            self.store = store

        def __enter__(self) -> sqlite3.Cursor:
            self.store._lock.acquire()
            try:
                self.store._db.execute("BEGIN IMMEDIATE")
            except sqlite3.Error as exc:
                self.store._lock.release()
                raise StoreError(f"store: cannot begin a transaction: {exc}") from exc
            return self.store._db.cursor()

        def __exit__(self, et, ev, tb) -> bool:
            db = self.store._db
            try:
                if et is None:
                    try:
                        db.execute("COMMIT")
                        return False
                    except sqlite3.Error as exc:
                        _rollback(db)
                        raise StoreError(f"store: commit failed: {exc}") from exc
                _rollback(db)
                if isinstance(ev, sqlite3.Error):
                    raise StoreError(f"store: write failed: {ev}") from ev
                return False
            finally:
                self.store._lock.release()

    def transaction(self) -> "Store.Transaction":
        """A write transaction for callers that fill tables themselves (backend/trials/persist.py).

        `with store.transaction() as cur: cur.execute(...)` takes the store's lock (the one
        connection is shared between threads) and `BEGIN IMMEDIATE`; leaving the block normally
        COMMITs (WAL, synchronous=FULL: on disk when the block ends), an exception ROLLs BACK.
        Any sqlite3 error, from a statement or from the commit, comes out as StoreError and
        nothing of the block is kept; other exceptions propagate unchanged after the rollback.
        Not re-entrant: do not call store methods inside the block (they take the same lock).
        """
        return Store.Transaction(self)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def execute(self, sql: str, params: Iterable = ()) -> list[tuple]:
        """Read-only query (for export, tests and the kill harness)."""
        with self._lock:
            return self._db.execute(sql, tuple(params)).fetchall()

    def integrity_check(self) -> str:
        return str(self.execute("PRAGMA integrity_check")[0][0])

    # -- runs and recordings ------------------------------------------------------------
    def begin_run(self, wall_s: float, version: str, configuration: str, shm_name: str = "", pid: int = 0) -> int:
        with self.transaction() as cur:
            cur.execute("INSERT INTO runs (started_wall_s, version, configuration, shm_name, pid) VALUES (?,?,?,?,?)",
                        (wall_s, version, configuration, shm_name, pid))
            return int(cur.lastrowid)

    def end_run(self, run_id: int, wall_s: float) -> None:
        with self.transaction() as cur:
            cur.execute("UPDATE runs SET ended_wall_s=? WHERE id=?", (wall_s, run_id))

    def open_recording(self, run_id: int, path: str, wall_s: float, session_id: str | None = None,
                       trial_index: int | None = None) -> int:
        with self.transaction() as cur:
            cur.execute("INSERT INTO recordings (run_id, session_id, trial_index, path, status, started_wall_s) "
                        "VALUES (?,?,?,?,'open',?)", (run_id, session_id, trial_index, path, wall_s))
            return int(cur.lastrowid)

    def update_recording(self, rec_id: int, *, status: str | None = None, wall_s: float | None = None,
                         samples: int | None = None, first_sample_seq: int | None = None,
                         last_sample_seq: int | None = None, samples_lost: int | None = None,
                         events: int | None = None, detail: str | None = None) -> None:
        sets, vals = [], []
        for col, v in (("status", status), ("closed_wall_s", wall_s), ("samples", samples),
                       ("first_sample_seq", first_sample_seq), ("last_sample_seq", last_sample_seq),
                       ("samples_lost", samples_lost), ("events", events), ("detail", detail)):
            if v is not None:
                sets.append(f"{col}=?")
                vals.append(v)
        if not sets:
            return
        with self.transaction() as cur:
            cur.execute(f"UPDATE recordings SET {', '.join(sets)} WHERE id=?", (*vals, rec_id))

    def recordings(self, status: str | None = None) -> list[dict]:
        sql = "SELECT * FROM recordings" + (" WHERE status=?" if status else "") + " ORDER BY id"
        with self._lock:
            cur = self._db.execute(sql, (status,) if status else ())
            names = [d[0] for d in cur.description]
            return [dict(zip(names, r)) for r in cur.fetchall()]

    # -- events, presses, alarms, audit -------------------------------------------------
    def _insert_event(self, cur: sqlite3.Cursor, run_id: int, row: np.void) -> None:
        vals = [run_id] + [row[n].item() for n in self._event_names]
        cur.execute(self._event_sql, vals)
        kind = int(row["kind"])
        seq = int(row["seq"])
        if kind == EventKind.PRESS:
            cur.execute("INSERT OR IGNORE INTO presses VALUES (?,?,?,?,?,?,?,?)",
                        (run_id, seq, int(row["value"]), float(row["t_s"]), int(row["sample_seq"]),
                         float(row["pos_m"]), float(row["tip_depth_m"]), int(row["cmd_id"])))
        elif kind in (EventKind.ALARM, EventKind.ESTOP):
            code = int(row["code"])
            try:
                name = AlarmCode(code).name
                prio = ALARM_PRIORITY.get(AlarmCode(code), 3)
            except ValueError:
                name, prio = f"code-{code}", 3
            cur.execute("INSERT OR IGNORE INTO alarms VALUES (?,?,?,?,?,?,?,?)",
                        (run_id, seq, code, name, prio, float(row["t_s"]), int(row["sample_seq"]),
                         int(row["cmd_id"])))

    def add_events(self, run_id: int, rows: np.ndarray) -> None:
        """Commit event rows (EVENT_DTYPE) and their press/alarm rows; repeats are ignored."""
        if len(rows) == 0:
            return
        with self.transaction() as cur:
            for row in rows:
                self._insert_event(cur, run_id, row)

    def commit_command(self, run_id: int, wall_s: float, role: str, command: str, cmd_id: int, result: str,
                       event: np.void | None = None, detail: str = "") -> int:
        """One audit row plus the event that answered the command, in one transaction.

        Returns the audit sequence number. Raises StoreError if nothing could be committed.
        """
        with self.transaction() as cur:
            if event is not None:
                self._insert_event(cur, run_id, event)
            cur.execute("INSERT INTO audit (run_id, wall_s, role, command, cmd_id, result, event_seq, detail) "
                        "VALUES (?,?,?,?,?,?,?,?)",
                        (run_id, wall_s, role, command, cmd_id, result,
                         int(event["seq"]) if event is not None else None, detail))
            return int(cur.lastrowid)

    def audit(self, run_id: int | None = None) -> list[AuditRow]:
        sql = "SELECT * FROM audit" + (" WHERE run_id=?" if run_id is not None else "") + " ORDER BY seq"
        return [AuditRow(*r) for r in self.execute(sql, (run_id,) if run_id is not None else ())]

    def events(self, run_id: int) -> np.ndarray:
        rows = self.execute(f"SELECT {', '.join(self._event_names)} FROM events WHERE run_id=? ORDER BY seq",
                            (run_id,))
        dt = self._event_dtype
        return np.array([tuple(r) for r in rows], dtype=dt) if rows else np.zeros(0, dt)


def _rollback(db: sqlite3.Connection) -> None:
    try:
        db.execute("ROLLBACK")
    except sqlite3.Error:
        pass
