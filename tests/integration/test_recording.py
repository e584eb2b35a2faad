"""Recording end to end: 5 SIGKILLs while recording (0 acknowledged events lost, store sound, <= 20 ms of samples
lost), a full store through the API (503 with the reason, recorder alarm, safe state, nothing acknowledged lost),
and trials through the API each in an MCAP file of their own, exported per trial."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np

import pytest
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.config import RecordingConfig, Settings
from backend.recording.export import export_session
from backend.recording.mcap_io import read_recording
from backend.recording.store import STORE_FILE, Store
from backend.types import EventKind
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
    with TestClient(create_app(st), base_url="http://127.0.0.1") as client:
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
        # Wait for both: the state reads the newest ring row, the events arrive by the hub's pump
        # a moment later (seen: the state already stopping, the alarm event not yet polled).
        wait = threading.Event()
        for _ in range(300):
            state = client.get("/api/state", headers=op).json()
            alarms = client.get("/api/events", params={"kind": "alarm"}, headers=op).json()
            if state["safety"]["state"] != "normal" and "RECORDER_FAULT" in {a["label"] for a in alarms}:
                break
            wait.wait(0.02)
        assert state["safety"]["state"] in ("stopping", "safe")
        # The recorder's alarm was raised (on a loaded machine a loop-overrun alarm may have
        # latched first; the supervisor reports the first alarm, the stream has every one).
        assert "RECORDER_FAULT" in {a["label"] for a in alarms}, alarms
        with pytest.raises(Exception, match="refused"):
            rec.open_trial("session-x", 0)
        n_ok = statuses.count(200) + 1
        assert rec.store.execute("SELECT COUNT(*) FROM presses WHERE run_id=?", (run,))[0][0] >= n_ok
        assert rec.store.integrity_check() == "ok"


def test_each_trial_is_recorded_in_its_own_file_and_exports_per_trial(tmp_path):
    st = Settings.build(env={"NEEDLE_CONSOLE_TOKEN": "s" * 24, "NEEDLE_CONSOLE_OPERATOR_TOKEN": "o" * 24})
    st = dataclasses.replace(st, recording=RecordingConfig(data_dir=str(tmp_path / "data")))
    sup, op = {"Authorization": "Bearer " + "s" * 24}, {"Authorization": "Bearer " + "o" * 24}
    pause = threading.Event()
    with TestClient(create_app(st), base_url="http://127.0.0.1") as client:
        rec = client.app.state.runtime.recorder
        run_rec = rec.recording_id
        r = client.post("/api/trials/sessions", headers=sup, json={"participant": "P01", "operator": "OP1", "seed": 5})
        assert r.status_code == 201, r.text
        sid = r.json()["session_id"]
        for path in ("/api/trials/next", "/api/trials/confirm-phantom", "/api/trials/start"):
            assert client.post(path, headers=sup).status_code == 200, path
        assert rec.trial == (sid, 0) and rec.recording_id != run_rec
        press = client.post("/api/press", headers=op)
        assert press.status_code == 200, press.text
        pause.wait(0.3)
        assert client.post("/api/trials/finish", headers=sup).status_code == 200
        assert rec.trial is None and rec.recording_id == run_rec
        for path in ("/api/trials/next", "/api/trials/confirm-phantom", "/api/trials/start"):
            assert client.post(path, headers=sup).status_code == 200, path
        pause.wait(0.1)
        assert client.post("/api/trials/abort", headers=sup, json={"reason": "phantom slipped"}).status_code == 200
        assert rec.trial is None
    store = Store(tmp_path / "data" / STORE_FILE)
    try:
        rows = store.execute("SELECT t.trial_index, t.state, r.session_id, r.trial_index, r.status, r.path, "
                             "r.samples, t.first_sample_seq, t.last_sample_seq FROM trials t "
                             "JOIN recordings r ON r.id = t.recording_id WHERE t.session_id=? ORDER BY t.trial_index",
                             (sid,))
        assert [(r[0], r[1], r[2], r[3], r[4]) for r in rows] == [(0, "done", sid, 0, "closed"),
                                                                 (1, "aborted", sid, 1, "closed")]
        done = read_recording(rows[0][5])
        assert not done.truncated and len(done.samples) == rows[0][6] > 0
        # The trial's file holds every sample the trial was scored on, and the press.
        seqs = done.samples["seq"]
        assert seqs[0] <= rows[0][7] and seqs[-1] >= rows[0][8] and (seqs[1:] - seqs[:-1] == 1).all()
        assert press.json()["event_seq"] in done.events["seq"][done.events["kind"] == EventKind.PRESS]
        run_file = read_recording(store.execute("SELECT path FROM recordings WHERE id=?", (run_rec,))[0][0])
        # The run file overlaps the trial's only by the few ms between the start stamp and the file opening.
        overlap = np.intersect1d(run_file.samples["seq"], seqs)
        assert len(overlap) < 5000 and (overlap == seqs[:len(overlap)]).all()
        out = export_session(store, sid, tmp_path / "export")
    finally:
        store.close()
    assert [t["csv"] for t in out["trials"][:3]] == ["trial001.csv", "trial002.csv", None]
    assert out["trials"][0]["samples"] == len(done.samples)
    head = (tmp_path / "export" / "trial001.csv").read_text().splitlines()[0].split(",")
    assert "tip_force_n [N]" in head and "t_s [s]" in head
    summary = (tmp_path / "export" / "summary.csv").read_text().splitlines()
    assert len(summary) == 1 + 36 and summary[1].startswith("1,done,")
