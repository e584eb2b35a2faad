"""`needle-console run --replay FILE`: a recording made here, shown through the live loop at a speed, paused, to its end."""

from __future__ import annotations

import json
import subprocess
import time

import httpx
import pytest
from websockets.sync.client import connect

from tests.conftest import CLI, REPO, start_console, stop_console
from tests.recording_fixtures import live_run, settings, write_recording

pytestmark = pytest.mark.integration

N_SAMPLES = 50_000  # 10 s of recorded loop time at 5 kHz


def _replay(rc, body: dict | None = None) -> dict:
    if body is None:
        r = httpx.get(rc.api_url + "/api/replay", headers=rc.headers(), timeout=5.0)
    else:
        r = httpx.post(rc.api_url + "/api/replay", headers=rc.headers(), json=body, timeout=5.0)
    assert r.status_code == 200, r.text
    return r.json()


def _rate(rc, wall_s: float) -> float:
    """Loop seconds per wall second over `wall_s` (request midpoints, as test_run does)."""
    t0 = time.monotonic()
    a = _replay(rc)["loop_time_s"]
    t1 = time.monotonic()
    time.sleep(wall_s)
    t2 = time.monotonic()
    b = _replay(rc)["loop_time_s"]
    t3 = time.monotonic()
    return (b - a) / ((t2 + t3) / 2 - (t0 + t1) / 2)


def _loop_stats(rc) -> dict:
    return httpx.get(rc.api_url + "/api/state", headers=rc.headers(), timeout=5.0).json()["loop"]


@pytest.fixture(scope="module")
def replaying(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    st = settings()
    samples, events = live_run(st, N_SAMPLES, commands=())
    path = tmp / "trial.mcap"
    write_recording(path, samples, events, st, chunk_rows=1000)
    rc = start_console(tmp, "--replay", str(path))
    yield rc, path
    stop_console(rc)


def test_replay_speed_pause_and_end(replaying):
    rc, path = replaying
    assert "replaying" in rc.log() and "no actuator" in rc.log()
    with connect(rc.api_url.replace("http", "ws") + f"/api/stream?token={rc.operator_token}", open_timeout=5.0,
                 max_size=2**23) as ws:
        hello = json.loads(ws.recv(timeout=5.0))
    assert hello["type"] == "hello"
    assert hello["replay"]["file"] == str(path.resolve()) and hello["replay"]["status"] == "playing"

    for speed in (2.0, 0.5):
        st = _replay(rc, {"speed": speed})
        assert st["speed"] == speed and st["status"] == "playing"
        rate = _rate(rc, 1.5)
        assert 0.8 * speed <= rate <= 1.2 * speed, (speed, rate)

    st = _replay(rc, {"paused": True})
    assert st["status"] == "paused"
    time.sleep(0.3)  # let the statistics (published every 0.1 s) settle on the paused loop
    before, stats_before = _replay(rc)["loop_time_s"], _loop_stats(rc)
    time.sleep(1.0)
    after, stats_after = _replay(rc)["loop_time_s"], _loop_stats(rc)
    assert after == before
    # Paused is not late: no steps owed, none counted as overruns.
    assert stats_after["steps_due"] == stats_before["steps_due"] == stats_after["steps_run"]
    assert stats_after["overruns"] == stats_before["overruns"]
    assert stats_after["running"] and stats_after["heartbeat_age_s"] < 1.0

    st = _replay(rc, {"paused": False, "speed": 8.0})
    assert st["status"] == "playing" and st["speed"] == 8.0
    deadline = time.monotonic() + 60.0
    while st["status"] != "ended" and time.monotonic() < deadline:
        time.sleep(0.2)
        st = _replay(rc)
    assert st["status"] == "ended"
    # The loop holds the last sample, says so, and keeps serving.
    state = httpx.get(rc.api_url + "/api/state", headers=rc.headers(), timeout=5.0).json()
    assert state["seq"] == N_SAMPLES
    ended = httpx.get(rc.api_url + "/api/events", params={"kind": "replay"}, headers=rc.headers(), timeout=5.0).json()
    assert [e["label"] for e in ended][-1] == "ended" and ended[-1]["sample_seq"] == N_SAMPLES
    assert "holding the last sample" in ended[-1]["message"]
    assert httpx.get(rc.api_url + "/api/health", timeout=5.0).json()["status"] == "ok"
    assert _replay(rc, {"paused": False})["status"] == "ended"  # nothing left to play
    assert rc.proc.poll() is None
    assert "Traceback" not in rc.log()  # neither the backend nor the console (replay controls) failed


def test_replay_speed_out_of_range_is_refused(replaying):
    rc, _ = replaying
    r = httpx.post(rc.api_url + "/api/replay", headers=rc.headers(), json={"speed": 16}, timeout=5.0)
    assert r.status_code == 422
    r = httpx.post(rc.api_url + "/api/replay", json={"speed": 2}, timeout=5.0)
    assert r.status_code == 401


def test_live_run_is_not_a_replay(running):
    r = httpx.get(running.api_url + "/api/replay", headers=running.headers(), timeout=5.0)
    assert r.status_code == 409 and "not a replay" in r.json()["detail"]
    with connect(running.api_url.replace("http", "ws") + f"/api/stream?token={running.operator_token}",
                 open_timeout=5.0, max_size=2**23) as ws:
        assert json.loads(ws.recv(timeout=5.0))["replay"] is None


def test_corrupt_replay_file_is_one_clear_error(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    p = subprocess.run([str(CLI), "backend", "--replay", str(bad)], capture_output=True, text=True, cwd=REPO,
                       timeout=60)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    assert p.stderr.strip().count("\n") == 0 and "not an MCAP file" in p.stderr, p.stderr
