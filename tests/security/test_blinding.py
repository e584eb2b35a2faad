"""Blinding on a real server (findings 3 and 4 of the security review, and the property test):
what the operator and observer roles can reach never carries position, depth or condition for
anything that happened while a trial session was active -- during the session or after it."""

from __future__ import annotations

import json
import threading
import time

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from websockets.sync.client import connect

from backend.api.stream import OPERATOR_BLINDED_KINDS
from tests.conftest import start_console, stop_console

pytestmark = pytest.mark.integration
VIEWERS = ("operator", "observer")
COMMANDS = ("/api/press", "/api/estop", "/api/operator", "/api/reset", "/api/control", "/api/replay",
            "/api/trials/next", "/api/trials/start", "/api/trials/finish", "/api/trials/abort", "/api/trials/sessions",
            "/api/trials/sessions/close", "/api/trials/confirm-phantom")
CONDITION_FIELDS = ("condition", "phantom", "abort_reason", "score_source")


@pytest.fixture(scope="module")
def rc(tmp_path_factory):
    rc = start_console(tmp_path_factory.mktemp("blind"), "--operator", "manual")
    yield rc
    stop_console(rc)


class Listener:
    """A stream of one role, collected in a thread for the whole test."""

    def __init__(self, rc, role: str) -> None:
        self.msgs: list[dict] = []
        self._stop = threading.Event()
        url = rc.api_url.replace("http", "ws") + f"/api/stream?token={rc.token(role)}"
        self._ws = connect(url, open_timeout=5.0, max_size=2**23)
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.msgs.append(json.loads(self._ws.recv(timeout=0.2)))
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - closed
                return

    def close(self) -> None:
        self._stop.set()
        self._t.join(2.0)
        self._ws.close()


def _sup_seq(rc) -> int:
    return rc.get("/api/state").json()["seq"]


def _open_session(rc) -> tuple[str, int]:
    """A new session (any active one closed first); returns (id, a sample seq taken after the
    blinding began)."""
    if rc.get("/api/trials/current").json()["active"]:
        rc.post("/api/trials/abort", json={"reason": "test cleanup"})
        assert rc.post("/api/trials/sessions/close").status_code == 200
    r = rc.post("/api/trials/sessions", json={"participant": "P09", "operator": "OP1"})
    assert r.status_code == 201, r.text
    return r.json()["session_id"], _sup_seq(rc)


def _close_session(rc) -> int:
    """Close the active session; returns a sample seq taken before the blinding ended."""
    before = _sup_seq(rc)
    rc.post("/api/trials/abort", json={"reason": "test done"})
    assert rc.post("/api/trials/sessions/close").status_code == 200
    return before


def _running_trial(rc) -> None:
    nxt = rc.post("/api/trials/next")
    assert nxt.status_code == 200, nxt.text
    assert rc.post("/api/trials/start").json()["state"] == "running"


def _leaks(msg: dict, blind_seqs: tuple[int, int] | None, supervisor_kinds: dict[int, str]) -> list[str]:
    """What in `msg` (as an operator/observer got it) reveals position, depth or condition."""
    found = []
    kind = msg.get("type")
    if kind == "score":
        found.append("a score")
    if kind == "trial":
        found += [f"trial.{f}" for f in CONDITION_FIELDS if msg.get(f) is not None]
    if kind == "event":
        blinded = msg.get("blinded") or supervisor_kinds.get(msg["seq"]) == "blinded"
        if blinded:
            if msg["pos_m"] is not None or msg["tip_depth_m"] is not None:
                found.append(f"event {msg['kind']} with position/depth")
            if msg["kind"] not in OPERATOR_BLINDED_KINDS:
                found.append(f"event {msg['kind']} from the session")
            if " mm" in msg["message"] and msg["kind"] != "operator":
                found.append(f"event message {msg['message']!r}")
    if kind == "frame" and blind_seqs is not None:
        lo, hi = blind_seqs
        if msg["seq_first"] <= hi and msg["seq_last"] >= lo:
            found.append(f"frame with samples {msg['seq_first']}..{msg['seq_last']} from the session")
    if "blinded" in msg and kind is None and msg["blinded"]:  # State
        found += [f"state.{f}" for f in ("pos_m", "tip_depth_m", "phase", "mode", "alpha") if msg.get(f) is not None]
    return found


def test_command_answers_carry_no_depth_during_a_trial(rc):
    # Old code: POST /api/operator and /api/estop answered the raw event, tip_depth_m included
    # (a live depth readout for the blinded operator in manual mode).
    _open_session(rc)
    try:
        _running_trial(rc)
        assert rc.post("/api/operator", "operator", json={"velocity_mps": 0.002}).status_code == 200
        time.sleep(0.5)
        op = rc.post("/api/operator", "operator", json={"velocity_mps": 0.002})
        assert op.status_code == 200, op.text
        ev = op.json()["event"]
        assert ev is None or (ev["tip_depth_m"] is None and ev["pos_m"] is None), ev
        stop = rc.post("/api/estop", "operator")
        assert stop.status_code == 200, stop.text
        ev = stop.json()["event"]
        assert ev["kind"] == "estop" and ev["tip_depth_m"] is None and ev["pos_m"] is None
        sup = [e for e in rc.get("/api/events").json() if e["seq"] == ev["seq"]]
        assert sup and sup[0]["pos_m"] is not None  # the supervisor's copy has it
        assert rc.post("/api/reset").status_code == 200
    finally:
        rc.post("/api/operator", "supervisor", json={"velocity_mps": -0.005})
        _close_session(rc)


def test_history_stays_blinded_after_the_session(rc):
    # Old code: events were filtered by the *current* flag, so once the session ended the
    # operator's GET /api/events and the stream backfill showed the phantom depth and the presses'.
    _, first = _open_session(rc)
    _running_trial(rc)
    time.sleep(0.3)
    assert rc.post("/api/press", "operator").status_code == 200
    rc.post("/api/trials/finish")
    _close_session(rc)
    time.sleep(0.3)
    sup = rc.get("/api/events").json()
    during = {e["seq"]: e for e in sup if e["blinded"]}
    assert any(e["kind"] == "phantom" for e in during.values()) and any(e["kind"] == "press" for e in during.values())
    for role in VIEWERS:
        for e in rc.get("/api/events", role).json():
            if e["seq"] in during:
                assert e["kind"] in OPERATOR_BLINDED_KINDS and e["pos_m"] is None and e["tip_depth_m"] is None, e
        url = rc.api_url.replace("http", "ws") + f"/api/stream?token={rc.token(role)}"
        with connect(url, open_timeout=5.0, max_size=2**23) as ws:
            backfill = []
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                try:
                    backfill.append(json.loads(ws.recv(timeout=0.3)))
                except TimeoutError:
                    pass
        for m in backfill:
            if m.get("type") == "event" and m["seq"] in during:
                assert m["kind"] in OPERATOR_BLINDED_KINDS and m["tip_depth_m"] is None, m


def test_the_observer_commands_nothing(rc):
    for path in COMMANDS:
        assert rc.post(path, "observer", json={}).status_code == 403, path
    assert rc.get("/api/state", "observer").status_code == 200
    assert rc.get("/api/trials/sessions", "observer").status_code == 403  # condition-bearing: supervisor only


ACTIONS = st.lists(st.sampled_from(["press", "estop-reset", "move", "next-start", "finish", "abort", "state"]),
                   min_size=1, max_size=5)


@settings(max_examples=6, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(actions=ACTIONS)
def test_no_viewer_message_reveals_the_session(rc, actions):
    """For every route and stream message the operator and observer reach, before, during and
    after a session (any sequence of trial actions): nothing emitted while the session ran
    carries position, depth or condition, and no frame holds a sample from it."""
    listeners = {role: Listener(rc, role) for role in VIEWERS}
    answers: dict[str, list[dict]] = {r: [] for r in VIEWERS}
    try:
        before = [rc.get("/api/events", r).json() for r in VIEWERS]  # before: unblinded, allowed
        _, lo = _open_session(rc)
        for a in actions:
            if a == "press":
                answers["operator"].append(rc.post("/api/press", "operator").json())
            elif a == "estop-reset":
                answers["operator"].append(rc.post("/api/estop", "operator").json())
                rc.post("/api/reset")
            elif a == "move":
                answers["operator"].append(rc.post("/api/operator", "operator", json={"velocity_mps": 0.004}).json())
            elif a == "next-start":
                rc.post("/api/operator", "supervisor", json={"velocity_mps": -0.01})
                time.sleep(0.3)
                rc.post("/api/trials/next")
                rc.post("/api/trials/start")
            elif a == "finish":
                rc.post("/api/trials/finish")
            elif a == "abort":
                rc.post("/api/trials/abort", json={"reason": "property test"})
            for r in VIEWERS:
                for path in ("/api/state", "/api/events", "/api/trials/current"):
                    body = rc.get(path, r).json()
                    answers[r] += body if isinstance(body, list) else [body]
        hi = _close_session(rc)
        time.sleep(0.5)
        for r in VIEWERS:  # after the session
            answers[r] += rc.get("/api/events", r).json()
            answers[r].append(rc.get("/api/trials/current", r).json())
        time.sleep(0.3)
    finally:
        for lst in listeners.values():
            lst.close()
    stamped = {e["seq"]: "blinded" for e in rc.get("/api/events").json() if e["blinded"]}
    for r in VIEWERS:
        seen = listeners[r].msgs + [m for m in answers[r] if isinstance(m, dict)]
        for m in seen:
            inner = m.get("event") if "ok" in m else m
            if isinstance(inner, dict):
                assert not _leaks(inner, (lo, hi), stamped), (r, actions, _leaks(inner, (lo, hi), stamped), inner)
        assert not any("press_id" in m and m.get("tip_depth_m") is not None for m in answers[r] if isinstance(m, dict))
    assert before  # reached
