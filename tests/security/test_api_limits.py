"""Limits and secrets at the API (findings 9-12 of the security review): concurrent history
reads, gain bounds, what a replayed recording may configure, protocols, tokens."""

from __future__ import annotations

import json
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from backend.config import ConfigError, Settings
from backend.recording.mcap_io import EVENTS_TOPIC, SAMPLES_TOPIC, RecordingWriter
from backend.recording.store import settings_json
from backend.types import EVENT_DTYPE, SAMPLE_DTYPE
from tests.conftest import start_console, stop_console
from tests.recording_fixtures import settings


def test_concurrent_event_reads_never_fail_while_events_arrive(tmp_path):
    # Old code: a sync route iterated the hub's deque in a worker thread while the pump appended:
    # 3 of 99 concurrent requests answered 500 "deque mutated during iteration" (reproduced on
    # the old code over loopback: 3 of 300 with a full history, 0-3 in repeated runs). Here the
    # same app in-process (real loop and hub) with the interpreter switching threads every
    # microsecond, so a reader that can be interrupted mid-iteration is, every time.
    import dataclasses
    import sys

    from fastapi.testclient import TestClient

    from backend.api.app import create_app

    st = dataclasses.replace(settings(), recording=dataclasses.replace(settings().recording, enabled=False))
    op = {"Authorization": "Bearer " + st.api.operator_token}
    with TestClient(create_app(st), base_url="http://127.0.0.1") as client:
        assert client.post("/api/press", headers=op).status_code == 200
        hub = client.app.state.runtime.hub
        seed = hub.recent_events[-1]
        hub.recent_events.extend(seed.model_copy(update={"seq": -i}) for i in range(1000))  # a full history
        stop = threading.Event()

        def presses():
            while not stop.is_set():
                client.post("/api/press", headers=op)

        old = sys.getswitchinterval()
        sys.setswitchinterval(1e-6)
        presser = threading.Thread(target=presses, daemon=True)
        presser.start()
        try:
            with ThreadPoolExecutor(8) as pool:
                codes = list(pool.map(lambda _: client.get("/api/events", headers=op).status_code, range(200)))
        finally:
            sys.setswitchinterval(old)
            stop.set()
            presser.join(15)
    assert codes.count(200) == 200, {c: codes.count(c) for c in set(codes)}


@pytest.mark.parametrize("gains", [{"k_a_n_per_m": 1e308}, {"k_if_m_per_n_s": 1e300}, {"k_pf_m_per_n": -1.0},
                                   {"k_a_n_per_m": 0.0}])
def test_absurd_gains_are_422_by_schema_never_500(running, gains):
    # Old code: k_a_n_per_m = 1e308 -> 500 (LinAlgError in the stability guard); no schema bounds.
    r = httpx.post(running.api_url + "/api/control", headers=running.headers("supervisor"), timeout=10,
                   json={"mode": "tip", "alpha": 5.0, **gains})
    assert r.status_code == 422, r.text
    assert httpx.get(running.api_url + "/api/health").status_code == 200  # the loop lives on


def _hostile_recording(path: Path) -> None:
    conf = json.loads(settings_json(settings()))
    conf["loop"].update(trace_path="/root/.bashrc", ring_samples=2**33, cpu=0, start_latched=False)
    conf["recording"].update(data_dir="/etc", enabled=True)
    conf["api"].update(host="0.0.0.0", static_dir="/")
    w = RecordingWriter(path, {SAMPLES_TOPIC: SAMPLE_DTYPE, EVENTS_TOPIC: EVENT_DTYPE},
                        {"configuration": json.dumps(conf)})
    w.write(EVENTS_TOPIC, np.zeros(0, EVENT_DTYPE))
    rows = np.zeros(50, SAMPLE_DTYPE)
    rows["seq"] = np.arange(1, 51)
    rows["t_s"] = np.arange(50) * 2e-4
    w.write(SAMPLES_TOPIC, rows)
    w.close()


def test_a_replayed_recording_configures_only_physics(tmp_path):
    # Old code: `run --replay FILE` took the recording's loop section: trace_path=/root/.bashrc
    # and ring_samples=2**33 passed validation and reached the loop.
    from backend.recording.replay import live_settings

    path = tmp_path / "hostile.mcap"
    _hostile_recording(path)
    base = settings()
    live = live_settings(path, base)
    assert live.loop.trace_path == "" and live.loop.ring_samples == base.loop.ring_samples
    assert live.loop.cpu == base.loop.cpu and live.api == base.api
    assert live.recording.enabled is False and live.recording.data_dir == base.recording.data_dir


def test_protocols_are_read_only_from_the_protocol_folder(running, tmp_path):
    # Old code: the supervisor could make the backend open any *.toml path as a protocol.
    outside = tmp_path / "evil.toml"
    outside.write_text("this is not a protocol")
    sup = running.headers("supervisor")
    for name in (str(outside), "../../etc/passwd", "seed001/../x"):
        r = httpx.post(running.api_url + "/api/trials/sessions", headers=sup, timeout=10,
                       json={"participant": "P01", "operator": "OP1", "protocol": name})
        assert r.status_code == 422, (name, r.text)
    folder = running.data_dir / "protocols"
    folder.mkdir(parents=True, exist_ok=True)
    from backend.trials.protocol import SEED001_TOML

    (folder / "site-a.toml").write_text(SEED001_TOML)
    r = httpx.post(running.api_url + "/api/trials/sessions", headers=sup, timeout=10,
                   json={"participant": "P01", "operator": "OP1", "protocol": "site-a"})
    assert r.status_code == 201, r.text
    assert httpx.post(running.api_url + "/api/trials/sessions/close", headers=sup, timeout=10).status_code == 200


def test_roles_need_distinct_tokens():
    # Old code: nothing checked that the operator and supervisor tokens differ.
    with pytest.raises(ConfigError, match="differ"):
        Settings.build(env={"NEEDLE_CONSOLE_TOKEN": "x" * 20, "NEEDLE_CONSOLE_OPERATOR_TOKEN": "x" * 20})


def _descendants(pid: int) -> list[int]:
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d))
    out, todo = [], [pid]
    while todo:
        for k in kids.get(todo.pop(), []):
            out.append(k)
            todo.append(k)
    return out


def test_tokens_stay_out_of_logs_argv_and_children(tmp_path):
    # Old code: the console inherited the supervisor token in its environment, `console --token`
    # put a token on argv, and `run` printed both tokens to stdout (into container logs).
    rc = start_console(tmp_path)
    try:
        secrets = {rc.supervisor_token: "supervisor", rc.operator_token: "operator", rc.observer_token: "observer"}
        log = rc.log()
        assert not [role for tok, role in secrets.items() if tok in log], "a token reached stdout"
        assert "tokens.json" in log
        tokens_file = rc.data_dir / "tokens.json"
        assert json.loads(tokens_file.read_text())["supervisor_token"] == rc.supervisor_token
        assert tokens_file.stat().st_mode & 0o077 == 0  # this user only
        procs = _descendants(rc.proc.pid)
        assert len(procs) >= 4  # backend, console, loop, writer (and the resource tracker)
        for pid in procs:
            try:
                argv = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
                env = Path(f"/proc/{pid}/environ").read_bytes().decode(errors="replace")
            except OSError:
                continue  # exited meanwhile
            assert not [r for t, r in secrets.items() if t in argv], argv
            held = {r for t, r in secrets.items() if t in env}
            if " -m console" in argv:
                assert held == {"operator"}, held  # the one it presses with
            elif "backend.cli backend" in argv:
                assert held == {"supervisor", "operator", "observer"}  # it serves them; a restart keeps them
            else:  # the loop, the writer, the resource tracker: none
                assert held == set(), (argv, held)
    finally:
        stop_console(rc)


def test_every_command_is_audited_with_role_token_id_and_outcome(running):
    # Old code: the audit held the role but not which token, and trial commands (and refusals
    # before the loop) left no row at all.
    from backend.api.auth import Role, token_id
    from backend.recording.store import STORE_FILE, Store

    assert httpx.post(running.api_url + "/api/press", headers=running.headers(), timeout=10).status_code == 200
    refused = httpx.post(running.api_url + "/api/trials/start", headers=running.headers(), timeout=10)
    assert refused.status_code == 403
    store = Store(running.data_dir / STORE_FILE)
    try:
        rows = store.execute("SELECT role, command, result, detail FROM audit ORDER BY seq DESC LIMIT 20")
    finally:
        store.close()
    op_id = token_id(Role.OPERATOR, running.operator_token)
    assert ("operator", "trials/start", f"token {op_id}") in {(r[0], r[1], r[3]) for r in rows}, rows
    assert any(r[1] == "trials/start" and r[2].startswith("refused 403") for r in rows), rows
    assert any(r[1] == "press" and r[3] == f"token {op_id}" for r in rows), rows
    assert not any(running.operator_token in " ".join(map(str, r)) for r in rows)
