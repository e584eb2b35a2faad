"""Faults are told the truth (findings 5 and 7 of the security review), on the real app: real
loop process, real recorder and writer, a real SQLite store filled to its limit."""

from __future__ import annotations

import dataclasses
import os
import signal
import threading

import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.config import RecordingConfig, Settings

pytestmark = pytest.mark.integration
SUP, OP = "s" * 24, "o" * 24


def _app(tmp_path):
    st = Settings.build(env={"NEEDLE_CONSOLE_TOKEN": SUP, "NEEDLE_CONSOLE_OPERATOR_TOKEN": OP})
    st = dataclasses.replace(st, recording=RecordingConfig(data_dir=str(tmp_path / "data")))
    return TestClient(create_app(st), base_url="http://127.0.0.1")


def _h(token):
    return {"Authorization": "Bearer " + token}


def _until(predicate, timeout_s: float = 30.0):
    """Poll `predicate()` until it returns something truthy (returned) or the deadline passes."""
    wait = threading.Event()
    for _ in range(int(timeout_s / 0.05)):
        got = predicate()
        if got:
            return got
        wait.wait(0.05)
    return predicate()


def _alarm_latched(client, code):
    st = client.get("/api/state", headers=_h(SUP)).json()
    return st if st["safety"]["state"] == "safe" and st["safety"]["alarm"] == code else None


def _fill(store) -> None:
    """Use up the free space left inside the store's pages (rows of shrinking size until none fits)."""
    import sqlite3

    n = 0
    for size in (4000, 1000, 200, 40, 1):
        while True:
            n += 1
            try:
                with store._lock:
                    store._db.execute("INSERT INTO meta VALUES (?, ?)", (f"filler-{n}", "x" * size))
                    store._db.commit()
            except sqlite3.Error:
                store._db.rollback()
                break


def test_a_full_store_is_not_acknowledged_away(tmp_path):
    # Old code: POST /api/reset answered 503 yet the loop acknowledged (safety back to normal with
    # the disk still full) and /api/health said ok.
    with _app(tmp_path) as client:
        rec = client.app.state.runtime.recorder
        assert client.get("/api/health").json()["status"] == "ok"
        page_count = rec.store.execute("PRAGMA page_count")[0][0]
        rec.store.execute(f"PRAGMA max_page_count={page_count}")  # the disk is full from here
        for _ in range(200):
            if client.post("/api/press", headers=_h(OP)).status_code != 200:
                break
        _fill(rec.store)  # and no free byte is left in its pages either: every commit fails
        assert _until(lambda: _alarm_latched(client, "RECORDER_FAULT")), "no RECORDER_FAULT latched"
        health = client.get("/api/health")
        assert health.status_code == 503 and health.json()["status"] == "degraded"
        assert health.json()["recorder"] == "fault" and health.json()["reason"]
        refused = client.post("/api/reset", headers=_h(SUP))
        assert refused.status_code == 409 and "persists" in refused.json()["detail"], refused.text
        state = client.get("/api/state", headers=_h(SUP)).json()
        assert state["safety"]["state"] == "safe"  # nothing acknowledged: the needle stays stopped
        rec.store.execute("PRAGMA max_page_count=1073741823")  # space again
        ok = client.post("/api/reset", headers=_h(SUP))
        assert ok.status_code == 200, ok.text
        assert _until(lambda: client.get("/api/health").json()["status"] == "ok")
        assert client.post("/api/press", headers=_h(OP)).status_code == 200  # recorded again


def test_a_killed_writer_is_seen_restarted_and_never_silent(tmp_path):
    # Old code: after kill -9 of the writer the acknowledgement went through and the run went on
    # unrecorded; the writer stayed a zombie and /api/health said ok.
    with _app(tmp_path) as client:
        rec = client.app.state.runtime.recorder
        first = rec.health()
        pid = rec._proc.pid  # the writer process (a child of this process)
        os.kill(pid, signal.SIGKILL)
        assert _until(lambda: client.get("/api/health").json()["writer"] == "dead"), client.get("/api/health").json()
        health = client.get("/api/health").json()
        assert health["status"] == "degraded" and health["recorder"] == "fault"
        assert _until(lambda: _alarm_latched(client, "RECORDER_FAULT"))
        assert client.post("/api/reset", headers=_h(SUP)).status_code == 200  # recover restarts the writer
        health = _until(lambda: (h := client.get("/api/health").json())["status"] == "ok" and h)
        assert health and health["writer"] == "alive" and rec._proc.pid != pid
        assert first.writer == "alive"
        with pytest.raises(ChildProcessError):
            os.waitpid(pid, os.WNOHANG)  # reaped: no zombie left behind


def test_a_dead_loop_closes_every_stream_typed_and_state_says_503(tmp_path):
    # Old code: after kill -9 of the loop the stream stayed open with no message and /api/state
    # answered 200 with stale data.
    with _app(tmp_path) as client:
        rt = client.app.state.runtime
        with client.websocket_connect(f"ws://127.0.0.1/api/stream?token={OP}") as ws:
            assert ws.receive_json()["type"] == "hello"
            os.kill(rt.loop._proc.pid, signal.SIGKILL)
            code = None
            saw_lost = False
            for _ in range(2000):
                try:
                    msg = ws.receive_json()
                except Exception as exc:  # noqa: BLE001 - the typed close
                    code = getattr(exc, "code", None)
                    break
                saw_lost |= msg.get("type") == "link" and msg.get("loop") == "lost"
            assert saw_lost and code == 4001, (saw_lost, code)
        r = client.get("/api/state", headers=_h(OP))
        assert r.status_code == 503 and "backend lost" in r.json()["detail"]
        assert client.get("/api/health").json()["status"] == "down"
        with client.websocket_connect(f"ws://127.0.0.1/api/stream?token={OP}") as ws:  # a new stream is told at once
            with pytest.raises(Exception) as exc:
                ws.receive_json()
            assert getattr(exc.value, "code", None) == 4001
