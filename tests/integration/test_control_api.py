"""POST /api/control against the real server: bad alpha/gains and guard-refused sets -> 422 with the reason, loop unchanged."""

from __future__ import annotations

import httpx
import pytest

pytestmark = pytest.mark.integration

DEFAULTS = {"k_if_m_per_n_s": 0.02, "k_pf_m_per_n": 1.0e-4, "k_a_n_per_m": 2000.0}  # ControllerConfig defaults


def _state(rc) -> dict:
    r = httpx.get(rc.api_url + "/api/state", headers=rc.headers("supervisor"), timeout=3.0)
    r.raise_for_status()
    return r.json()


def _last_event_seq(rc) -> int:
    ev = httpx.get(rc.api_url + "/api/events", headers=rc.headers("supervisor"), timeout=3.0).json()
    return max((e["seq"] for e in ev), default=0)


def _control_events_since(rc, seq: int) -> list[dict]:
    ev = httpx.get(rc.api_url + "/api/events", params={"since": seq}, headers=rc.headers("supervisor"),
                   timeout=3.0).json()
    return [e for e in ev if e["kind"] in ("control", "rejected")]


def _post(rc, body=None, content: bytes | None = None) -> httpx.Response:
    url = rc.api_url + "/api/control"
    hdr = rc.headers("supervisor")
    if content is not None:
        return httpx.post(url, content=content, headers={**hdr, "Content-Type": "application/json"}, timeout=5.0)
    return httpx.post(url, json=body, headers=hdr, timeout=5.0)


def _loop_view(st: dict) -> tuple:
    return st["mode"], st["alpha"]


def _no_command_changed_safety(rc, seq: int) -> None:
    """A refused request must not touch safety. An alarm the loop raises by itself meanwhile
    (e.g. a loop overrun on a loaded machine) carries no command id and is not the request's."""
    ev = httpx.get(rc.api_url + "/api/events", params={"since": seq}, headers=rc.headers("supervisor"),
                   timeout=3.0).json()
    caused = [e for e in ev if e["cmd_id"] and e["kind"] in ("alarm", "estop", "alarm_ack")]
    assert caused == [], caused


BAD_BODIES = [
    ({"mode": "tip", "alpha": 0}, "greater than or equal to 1"),
    ({"mode": "tip", "alpha": 41}, "less than or equal to 40"),
    ({"mode": "tip", "alpha": "six"}, "valid number"),
    ({"mode": "tip", "alpha": 6, "k_a_n_per_m": -5.0}, "greater than 0"),
    ({"mode": "tip", "alpha": 6, "k_if_m_per_n_s": 0.0}, "greater than 0"),
    ({"mode": "tip", "alpha": 6, "k_pf_m_per_n": "x"}, "valid number"),
]
BAD_RAW = [b'{"mode": "tip", "alpha": NaN}', b'{"mode": "tip", "alpha": Infinity}',
           b'{"mode": "tip", "alpha": 6, "k_a_n_per_m": NaN}']


def test_invalid_alpha_and_gains_are_422_with_the_reason_and_change_nothing(running):
    before, seq0 = _state(running), _last_event_seq(running)
    for body, reason in BAD_BODIES:
        r = _post(running, body)
        assert r.status_code == 422, (body, r.text)
        assert reason in r.text, (body, r.text)
    for raw in BAD_RAW:
        r = _post(running, content=raw)
        assert r.status_code == 422, (raw, r.text)
        assert "finite" in r.text or "valid number" in r.text, (raw, r.text)
    assert _loop_view(_state(running)) == _loop_view(before)
    _no_command_changed_safety(running, seq0)
    assert _control_events_since(running, seq0) == []  # nothing reached the loop


def test_guard_refused_alpha_and_gains_are_422_with_the_limit_and_change_nothing(running):
    before, seq0 = _state(running), _last_event_seq(running)
    # tip mode: stable up to alpha ~17 with the stiffest tissue front ahead (backend/control/stability.py).
    r = _post(running, {"mode": "tip", "alpha": 30})
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert "above the stability limit" in detail and "alpha <= 17." in detail, detail
    # k_a = 20000 N/m: unstable at every alpha.
    r = _post(running, {"mode": "tip", "alpha": 6, "k_a_n_per_m": 20000.0})
    assert r.status_code == 422, r.text
    assert "unstable in mode tip at any alpha" in r.json()["detail"] and "k_a=20000" in r.json()["detail"]
    assert _loop_view(_state(running)) == _loop_view(before)
    _no_command_changed_safety(running, seq0)
    assert _control_events_since(running, seq0) == []


def test_accepted_gains_change_what_the_guard_allows(running):
    seq0 = _last_event_seq(running)
    try:
        r = _post(running, {"mode": "tip", "alpha": 6, "k_if_m_per_n_s": 0.015, "k_a_n_per_m": 1500.0})
        assert r.status_code == 200, r.text
        # With these gains tip mode is stable to alpha ~20.7; with the defaults only to ~17.0.
        r = _post(running, {"mode": "tip", "alpha": 20})
        assert r.status_code == 200, r.text
        assert _state(running)["alpha"] == 20.0
    finally:
        r = _post(running, {"mode": "tip", "alpha": 6, **DEFAULTS})
        assert r.status_code == 200, r.text
    assert _post(running, {"mode": "tip", "alpha": 20}).status_code == 422  # defaults back: refused again
    st = _state(running)
    assert (st["mode"], st["alpha"]) == ("tip", 6.0)
    assert [e["kind"] for e in _control_events_since(running, seq0)] == ["control"] * 3
