"""Recording end to end: 5 SIGKILLs while recording (0 acknowledged events lost, store sound, <= 20 ms of samples
lost), and a full store through the API (503 with the reason, recorder alarm, safe state, nothing acknowledged lost)."""

from __future__ import annotations

import dataclasses
import threading

import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.config import RecordingConfig, Settings
from benchmarks.kill_recording import run as kill_run

pytestmark = pytest.mark.integration


def test_five_kills_lose_no_acknowledged_event(tmp_path):
    res = kill_run(5, seed=8, data_dir=tmp_path / "data")
    assert res["kills"] == 5
    assert res["events_acknowledged"] > 0
    assert res["events_lost"] == 0
    assert res["integrity_failures"] == 0
    assert res["unmeasured_rounds"] == 0 and res["mcap_errors"] == []
    assert res["samples_lost_ms_max"] <= 20.0, res["samples_lost_ms_all"]
    # Every crashed recording was finished by the next start.
    assert res["recording_statuses_after"].get("recovered", 0) >= 5


def test_full_store_answers_503_raises_alarm_and_keeps_what_was_acknowledged(tmp_path):
    st = Settings.build(env={"NEEDLE_CONSOLE_TOKEN": "s" * 24, "NEEDLE_CONSOLE_OPERATOR_TOKEN": "o" * 24})
    st = dataclasses.replace(st, recording=RecordingConfig(data_dir=str(tmp_path / "data")))
    op = {"Authorization": "Bearer " + "o" * 24}
    with TestClient(create_app(st)) as client:
        ok = client.post("/api/press", headers=op)
        assert ok.status_code == 200, ok.text
        seq = ok.json()["event_seq"]
        rec = client.app.state.runtime.recorder
        run = rec.run_id
        assert rec.store.execute("SELECT COUNT(*) FROM presses WHERE run_id=? AND event_seq=?", (run, seq))[0][0] == 1
        # Disk full for real: SQLite may not grow beyond the pages it has.
        rec.store.execute(f"PRAGMA max_page_count={rec.store.execute('PRAGMA page_count')[0][0]}")
        statuses = []
        for _ in range(200):  # until a commit needs a new page (a few presses at most)
            r = client.post("/api/press", headers=op)
            statuses.append(r.status_code)
            if r.status_code != 200:
                break
        assert statuses[-1] == 503, statuses
        assert "full" in r.json()["detail"]
        wait = threading.Event()
        for _ in range(300):
            state = client.get("/api/state", headers=op).json()
            if state["safety"]["state"] != "normal":
                break
            wait.wait(0.02)
        assert state["safety"]["state"] in ("stopping", "safe")
        # The recorder's alarm was raised (on a loaded machine a loop-overrun alarm may have
        # latched first; the supervisor reports the first alarm, the stream has every one).
        alarms = client.get("/api/events", params={"kind": "alarm"}, headers=op).json()
        assert "RECORDER_FAULT" in {a["label"] for a in alarms}, alarms
        with pytest.raises(Exception, match="refused"):
            rec.open_recording("session-x", 0)
        n_ok = statuses.count(200) + 1
        assert rec.store.execute("SELECT COUNT(*) FROM presses WHERE run_id=?", (run,))[0][0] >= n_ok
        assert rec.store.integrity_check() == "ok"
