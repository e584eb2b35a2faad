"""SQLite study store: WAL + synchronous=FULL, schema, idempotent events, commit-or-raise, dtype-driven columns."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest

from backend.config import Settings
from backend.recording.store import Store, StoreError, settings_from_json, settings_json
from backend.types import EVENT_DTYPE, AlarmCode, EventKind


def _event(seq: int, kind: int, code: int = 0, value: float = 0.0, cmd_id: int = 0) -> np.ndarray:
    row = np.zeros(1, EVENT_DTYPE)
    row["seq"], row["kind"], row["code"], row["value"], row["cmd_id"] = seq, kind, code, value, cmd_id
    row["t_s"], row["sample_seq"], row["pos_m"], row["tip_depth_m"] = seq * 0.1, seq * 500, 0.05, 0.03
    return row


@pytest.fixture
def store(tmp_path):
    s = Store(tmp_path / "s.sqlite3")
    yield s
    s.close()


def test_pragmas_and_tables(store):
    assert store.execute("PRAGMA journal_mode")[0][0] == "wal"
    assert store.execute("PRAGMA synchronous")[0][0] == 2  # FULL
    tables = {r[0] for r in store.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    for t in ("runs", "sessions", "trials", "conditions", "scores", "recordings", "events", "presses",
              "alarms", "audit"):
        assert t in tables, t
    assert store.integrity_check() == "ok"


def test_event_columns_follow_the_dtype(tmp_path):
    cols = lambda s: [r[1] for r in s.execute("PRAGMA table_info(events)")]  # noqa: E731
    s = Store(tmp_path / "a.sqlite3")
    assert cols(s) == ["run_id", *EVENT_DTYPE.names]
    s.close()
    wider = np.dtype(EVENT_DTYPE.descr + [("confidence", "<f8")])
    s = Store(tmp_path / "a.sqlite3", event_dtype=wider)  # an older file gains the new column
    assert cols(s)[-1] == "confidence"
    s.close()


def test_events_presses_alarms_and_repeats(store):
    run = store.begin_run(1.0, "v", "{}")
    rows = np.concatenate([_event(1, EventKind.LOOP_STARTED), _event(2, EventKind.PRESS, value=1, cmd_id=7),
                           _event(3, EventKind.ALARM, AlarmCode.RECORDER_FAULT, 3, cmd_id=8),
                           _event(4, EventKind.PHASE, 2)])
    store.add_events(run, rows)
    store.add_events(run, rows[1:3])  # the same rows again (store thread and command path overlap)
    got = store.events(run)
    assert got.tobytes() == rows.tobytes()
    assert store.execute("SELECT event_seq, press_id, cmd_id FROM presses") == [(2, 1, 7)]
    assert store.execute("SELECT event_seq, name, priority FROM alarms") == [(3, "RECORDER_FAULT", 3)]


def test_commit_command_writes_audit_with_sequence(store):
    run = store.begin_run(1.0, "v", "{}")
    a = store.commit_command(run, 2.0, "operator", "press", 5, "press", _event(9, EventKind.PRESS, value=1, cmd_id=5)[0])
    b = store.commit_command(run, 3.0, "supervisor", "ack", 6, "timeout", None)
    assert b == a + 1
    rows = store.audit(run)
    assert [(r.role, r.command, r.cmd_id, r.result, r.event_seq) for r in rows] == [
        ("operator", "press", 5, "press", 9), ("supervisor", "ack", 6, "timeout", None)]
    assert store.execute("SELECT COUNT(*) FROM presses WHERE event_seq=9")[0][0] == 1


def test_disk_full_raises_and_commits_nothing(store):
    """A real SQLITE_FULL (page budget exhausted): StoreError, the transaction rolled back, old rows kept."""
    run = store.begin_run(1.0, "v", "{}")
    store.add_events(run, _event(1, EventKind.PRESS, value=1))
    pages = store.execute("PRAGMA page_count")[0][0]
    store.execute(f"PRAGMA max_page_count={pages}")
    big = np.concatenate([_event(i, EventKind.PHASE, 1) for i in range(2, 3000)])
    with pytest.raises(StoreError, match="full"):
        store.add_events(run, big)
    assert len(store.events(run)) == 1
    assert store.integrity_check() == "ok"


def test_failing_connection_is_reported(tmp_path):
    class Broken(sqlite3.Connection):
        fail = False

        def execute(self, sql, *a):
            if Broken.fail and sql == "COMMIT":
                raise sqlite3.OperationalError("disk I/O error")
            return super().execute(sql, *a)

    s = Store(tmp_path / "b.sqlite3", connect=lambda p: sqlite3.connect(
        p, factory=Broken, check_same_thread=False, isolation_level=None))
    run = s.begin_run(1.0, "v", "{}")
    Broken.fail = True
    with pytest.raises(StoreError, match="I/O"):
        s.commit_command(run, 1.0, "operator", "press", 1, "press", None)
    Broken.fail = False
    assert s.audit(run) == []
    s.close()


def test_configuration_json_has_no_tokens_and_round_trips():
    st = Settings.build(env={"NEEDLE_CONSOLE_TOKEN": "secret-supervisor-token", "NEEDLE_CONSOLE_OPERATOR_TOKEN":
                             "secret-operator-token"})
    text = settings_json(st)
    assert "secret" not in text
    back = settings_from_json(text)
    assert json.loads(settings_json(back))["tissue"] == json.loads(text)["tissue"]
    assert back.tissue == st.tissue and back.controller == st.controller and back.loop == st.loop


def test_public_transaction_commits_on_success_and_rolls_back_on_error(store, tmp_path):
    with store.transaction() as cur:
        cur.execute("INSERT INTO sessions (id, participant) VALUES ('s1', 'P01')")
    other = Store(tmp_path / "s.sqlite3")  # committed: another connection sees it
    try:
        assert other.execute("SELECT participant FROM sessions WHERE id='s1'") == [("P01",)]
    finally:
        other.close()
    with pytest.raises(KeyError):  # a non-SQL error propagates unchanged, after the rollback
        with store.transaction() as cur:
            cur.execute("INSERT INTO sessions (id) VALUES ('s2')")
            raise KeyError("caller gave up")
    with pytest.raises(StoreError, match="write failed"):  # an SQL error comes out as StoreError
        with store.transaction() as cur:
            cur.execute("INSERT INTO sessions (id) VALUES ('s3')")
            cur.execute("INSERT INTO sessions (id) VALUES ('s1')")  # primary key taken
    assert store.execute("SELECT id FROM sessions ORDER BY id") == [("s1",)]
    with store.transaction() as cur:  # the lock was released each time
        cur.execute("INSERT INTO sessions (id) VALUES ('s4')")
    assert store.execute("SELECT COUNT(*) FROM sessions") == [(2,)]
