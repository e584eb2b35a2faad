"""A person drives the simulated insertion: `run --operator manual` + POST /api/operator."""

from __future__ import annotations

import time

import httpx
import pytest

from tests.conftest import start_console, stop_console

pytestmark = pytest.mark.integration


def _pos(rc) -> float:
    return httpx.get(rc.api_url + "/api/state", headers=rc.headers(), timeout=5.0).json()["pos_m"]


def test_manual_operator_through_the_api(tmp_path):
    rc = start_console(tmp_path, "--operator", "manual")
    url = rc.api_url + "/api/operator"
    try:
        p0 = _pos(rc)
        time.sleep(0.5)
        assert abs(_pos(rc) - p0) < 3e-4  # nobody pushes: the needle stays
        assert httpx.post(url, json={"velocity_mps": 0.004}, timeout=5.0).status_code == 401
        for bad in ({"velocity_mps": 0.02}, {"velocity_mps": "fast"}, {}):
            assert httpx.post(url, json=bad, headers=rc.headers(), timeout=5.0).status_code == 422, bad
        r = httpx.post(url, json={"velocity_mps": 0.004}, headers=rc.headers(), timeout=5.0)
        assert r.status_code == 200, r.text
        assert r.json()["event"]["kind"] == "operator"
        for _ in range(10):  # the console re-sends a non-zero velocity every 0.1 s (the loop's 0.25 s deadman)
            time.sleep(0.1)
            r = httpx.post(url, json={"velocity_mps": 0.004}, headers=rc.headers(), timeout=5.0)
            assert r.status_code == 200, r.text
        p1 = _pos(rc)
        assert p1 - p0 > 0.002, (p0, p1)  # about 4 mm in 1 s of loop time, in air
        r = httpx.post(url, json={"velocity_mps": 0.0}, headers=rc.headers(), timeout=5.0)
        assert r.status_code == 200
        time.sleep(0.5)
        p2 = _pos(rc)
        time.sleep(0.5)
        assert abs(_pos(rc) - p2) < 3e-4
    finally:
        stop_console(rc)


def test_operator_velocity_is_refused_when_the_policy_is_not_manual(running):
    r = httpx.post(running.api_url + "/api/operator", json={"velocity_mps": 0.001},
                   headers=running.headers(), timeout=5.0)
    assert r.status_code == 409
    assert "not manual" in r.json()["detail"]
