"""`needle-console run` as a subprocess on free loopback ports: state, stream, press, auth, sockets."""

from __future__ import annotations

import json
import re
import time

import httpx
import psutil
import pytest
from websockets.sync.client import connect

from tests.conftest import start_console, stop_console

pytestmark = pytest.mark.integration


def _state(rc) -> dict:
    r = httpx.get(rc.api_url + "/api/state", headers=rc.headers(), timeout=3.0)
    r.raise_for_status()
    return r.json()


def test_health_ok(running):
    body = httpx.get(running.api_url + "/api/health", timeout=3.0).json()
    assert body["status"] == "ok"
    assert body["loop_running"] is True


def test_state_fields_and_loop_time_follows_wall_time(running):
    t0 = time.monotonic()
    a = _state(running)
    t1 = time.monotonic()
    time.sleep(2.0)
    t2 = time.monotonic()
    b = _state(running)
    t3 = time.monotonic()
    for key in ("loop_time_s", "seq", "pos_m", "tip_force_n", "shaft_force_n", "hand_force_n", "phase"):
        assert key in a, key
    wall = (t2 + t3) / 2 - (t0 + t1) / 2
    loop = b["loop_time_s"] - a["loop_time_s"]
    assert 0.8 * wall <= loop <= 1.2 * wall, (loop, wall)
    assert b["seq"] > a["seq"]
    assert b["loop"]["steps_run"] >= b["loop"]["steps_due"] - 50  # catch-up keeps every step


def _ws(rc):
    return connect(rc.api_url.replace("http", "ws") + f"/api/stream?token={rc.operator_token}",
                   open_timeout=5.0, max_size=2**23)


def test_stream_has_no_gaps_and_press_comes_back_as_event(running):
    with _ws(running) as ws:
        hello = json.loads(ws.recv(timeout=5.0))
        assert hello["type"] == "hello" and hello["role"] == "operator"
        frames = []
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            msg = json.loads(ws.recv(timeout=2.0))
            if msg["type"] == "frame":
                frames.append(msg)
        span_s = frames[-1]["last"]["t_s"] - frames[0]["bucket_t_s"][0]
        assert span_s >= 1.0, span_s
        for prev, cur in zip(frames, frames[1:]):
            assert cur["seq_first"] == prev["seq_last"] + 1, (prev["seq_last"], cur["seq_first"])
            assert cur["lost"] == 0 and cur["dropped_frames"] == 0
        # Each frame's buckets cover its whole sample range with min <= max.
        for f in frames:
            tip = f["channels"]["tip_force_n"]
            assert len(tip["min"]) == len(f["bucket_t_s"]) == len(tip["max"])
            assert all(lo <= hi for lo, hi in zip(tip["min"], tip["max"]))

        ack = httpx.post(running.api_url + "/api/press", headers=running.headers(), timeout=3.0)
        assert ack.status_code == 200, ack.text
        ack = ack.json()
        deadline = time.monotonic() + 5.0
        found = None
        while time.monotonic() < deadline and found is None:
            msg = json.loads(ws.recv(timeout=2.0))
            if msg["type"] == "event" and msg["kind"] == "press" and msg["seq"] == ack["event_seq"]:
                found = msg
        assert found is not None, "press never appeared on the stream"
        assert found["sample_seq"] == ack["seq"]
        assert found["tip_depth_m"] == pytest.approx(ack["tip_depth_m"])
        assert found["t_s"] == pytest.approx(ack["loop_time_s"])


def test_press_without_token_is_401_and_changes_nothing(running):
    before = _state(running)["presses"]
    events_before = httpx.get(running.api_url + "/api/events", params={"kind": "press"},
                              headers=running.headers(), timeout=3.0).json()
    r = httpx.post(running.api_url + "/api/press", timeout=3.0)
    assert r.status_code == 401
    r = httpx.post(running.api_url + "/api/press", headers={"Authorization": "Bearer nope"}, timeout=3.0)
    assert r.status_code == 401
    time.sleep(0.3)
    assert _state(running)["presses"] == before
    events_after = httpx.get(running.api_url + "/api/events", params={"kind": "press"},
                             headers=running.headers(), timeout=3.0).json()
    assert events_after == events_before


def test_stream_rejects_missing_token(running):
    from websockets.exceptions import InvalidStatus

    base = running.api_url.replace("http", "ws") + "/api/stream"
    for url in (base, base + "?token=wrong"):
        with pytest.raises(InvalidStatus) as err:  # closed before accept: the handshake is refused
            with connect(url, open_timeout=5.0) as ws:
                ws.recv(timeout=3.0)
        assert err.value.response.status_code == 403
    log = running.log()
    assert "UnboundLocalError" not in log and "Traceback" not in log, log[-2000:]


def test_control_validation_and_roles(running):
    url = running.api_url + "/api/control"
    sup = running.headers("supervisor")
    for body in ({"mode": "tip", "alpha": 0}, {"mode": "tip", "alpha": 41}, {"mode": "tip", "alpha": "six"},
                 {"mode": "sideways", "alpha": 6}, {"mode": "tip"}):
        r = httpx.post(url, json=body, headers=sup, timeout=3.0)
        assert r.status_code == 422, (body, r.text)
    r = httpx.post(url, content=b'{"mode": "tip", "alpha": NaN}', headers={**sup, "Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert _state(running)["alpha"] == 6.0  # nothing changed
    r = httpx.post(url, json={"mode": "tip", "alpha": 9}, headers=running.headers("operator"), timeout=3.0)
    assert r.status_code == 403
    r = httpx.post(url, json={"mode": "tip+shaft", "alpha": 3}, headers=sup, timeout=3.0)
    assert r.status_code == 200, r.text
    st = _state(running)
    assert (st["mode"], st["alpha"]) == ("tip+shaft", 3.0)
    r = httpx.post(url, json={"mode": "tip", "alpha": 6}, headers=sup, timeout=3.0)
    assert r.status_code == 200


def _events(rc) -> list:
    return httpx.get(rc.api_url + "/api/events", headers=rc.headers("supervisor"), timeout=3.0).json()


def _clear_earlier_alarm(rc) -> None:
    """Precondition: no alarm latched by an earlier test on the shared server; acknowledge until it
    stays normal. (A host stall no longer latches anything on the simulated plant: it only warns
    BEHIND_REAL_TIME, tests/integration/test_behind_real_time.py.)"""
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline:
        st = _state(rc)["safety"]["state"]
        if st == "safe":
            r = httpx.post(rc.api_url + "/api/reset", headers=rc.headers("supervisor"), timeout=3.0)
            assert r.status_code in (200, 409), r.text
        elif st == "normal":
            time.sleep(0.3)
            if _state(rc)["safety"]["state"] == "normal":
                return
        time.sleep(0.1)
    st = _state(rc)
    recent = _events(rc)[-12:]
    assert st["safety"]["state"] == "normal", (st["safety"], [(e["kind"], e["label"], e["t_s"]) for e in recent])


def test_estop_latches_until_acknowledged(running):
    sup = running.headers("supervisor")
    _clear_earlier_alarm(running)
    r = httpx.post(running.api_url + "/api/estop", headers=running.headers(), timeout=3.0)
    assert r.status_code == 200
    deadline = time.monotonic() + 5.0
    while _state(running)["safety"]["state"] != "safe" and time.monotonic() < deadline:
        time.sleep(0.1)
    st = _state(running)
    assert st["safety"]["state"] == "safe"
    assert st["safety"]["alarm"] == "ESTOP"
    time.sleep(0.5)
    assert _state(running)["safety"]["state"] == "safe"  # latched
    assert httpx.post(running.api_url + "/api/reset", headers=running.headers(), timeout=3.0).status_code == 403
    r = httpx.post(running.api_url + "/api/reset", headers=sup, timeout=3.0)
    assert r.status_code == 200, r.text
    st = _state(running)["safety"]
    assert st["state"] == "normal", st  # a fixed-dt plant latches no loop overrun, however busy the host
    r = httpx.post(running.api_url + "/api/reset", headers=sup, timeout=3.0)
    assert r.status_code == 409
    assert "nothing to acknowledge" in r.json()["detail"]


def _listening(pid: int) -> list:
    out = []
    procs = [psutil.Process(pid)] + psutil.Process(pid).children(recursive=True)
    for p in procs:
        try:
            out += [c for c in p.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN]
        except psutil.NoSuchProcess:
            pass
    return out


def test_default_run_listens_only_on_loopback(tmp_path):
    rc = start_console(tmp_path)  # no --host: the default
    try:
        socks = _listening(rc.proc.pid)
        assert socks, "expected listening sockets"
        assert {c.laddr.ip for c in socks} == {"127.0.0.1"}, socks
        ports = {c.laddr.port for c in socks}
        assert int(rc.api_url.rsplit(":", 1)[1]) in ports
        console_port = int(re.search(r"console: viser on http://127\.0\.0\.1:(\d+)/", rc.log()).group(1))
        assert console_port in ports
    finally:
        stop_console(rc)


def test_ctrl_c_stops_every_process(tmp_path):
    rc = start_console(tmp_path)
    children = psutil.Process(rc.proc.pid).children(recursive=True)
    assert len(children) >= 2  # console + loop process
    # By itself (not SIGKILLed); how fast is the host's business: seconds under a CPU hog.
    assert stop_console(rc, timeout_s=30.0), "needle-console did not exit by itself within 30 s of Ctrl-C"
    assert rc.proc.returncode == 0
    gone, alive = psutil.wait_procs(children, timeout=0.5)
    alive = [p for p in alive if p.status() != psutil.STATUS_ZOMBIE]
    assert not alive, alive


def test_non_loopback_bind_requires_explicit_token(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path
    env = {k: v for k, v in os.environ.items() if not k.startswith("NEEDLE_CONSOLE")}
    cli = Path(sys.executable).parent / "needle-console"
    out = subprocess.run([str(cli), "backend", "--host", "0.0.0.0", "--api-port", "1"], env=env,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2
    assert "NEEDLE_CONSOLE_TOKEN" in out.stderr


def test_full_rate_range_matches_the_decimated_frames(running):
    sup = running.headers("supervisor")
    with _ws(running) as ws:
        frame = None
        while frame is None:
            msg = json.loads(ws.recv(timeout=5.0))
            if msg["type"] == "frame":
                frame = msg
    r = httpx.get(running.api_url + "/api/samples", headers=sup, timeout=5.0,
                  params={"from_seq": frame["seq_first"], "to_seq": frame["seq_last"]})
    assert r.status_code == 200, r.text
    full = r.json()
    assert full["seq"] == list(range(frame["seq_first"], frame["seq_last"] + 1))
    for name, buckets in frame["channels"].items():
        col = full["channels"][name]
        assert min(col) == min(buckets["min"]) and max(col) == max(buckets["max"]), name
    assert httpx.get(running.api_url + "/api/samples", headers=running.headers(), timeout=5.0,
                     params={"from_seq": 1, "to_seq": 2}).status_code == 403
    bad = httpx.get(running.api_url + "/api/samples", headers=sup, timeout=5.0,
                    params={"from_seq": 10, "to_seq": 5})
    assert bad.status_code == 422
    gone = httpx.get(running.api_url + "/api/samples", headers=sup, timeout=5.0, params={"from_seq": 1, "to_seq": 2})
    assert gone.status_code in (200, 404)  # 404 once the ring has wrapped (after ~13 s)
