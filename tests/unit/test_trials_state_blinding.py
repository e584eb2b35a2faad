"""GET /api/state under blinding (backend/api/routes/system.py): the operator gets no needle,
force, phase or controller values while a trial session is active; the supervisor always does."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from backend.api.auth import TokenTable
from backend.api.deps import Runtime
from backend.api.routes import system
from backend.api.stream import BLINDED_STATE_FIELDS
from backend.config import Settings
from backend.types import SAMPLE_DTYPE, FeedbackMode, LoopStats, Phase

OP, SUP = "op-token-1234", "sup-token-5678"


class FakeHub:
    def __init__(self) -> None:
        row = np.zeros(1, SAMPLE_DTYPE)[0]
        row["seq"], row["t_s"], row["pos_m"], row["tip_depth_m"] = 77, 1.5, 0.085, 0.036
        row["tip_force_n"], row["shaft_force_n"], row["hand_force_n"] = 0.21, 0.4, 2.5
        row["phase"], row["mode"], row["alpha"] = Phase.MEMBRANE_CONTACT, FeedbackMode.TIP, 9.0
        self.row = row
        self.presses = 3
        self.active_alarm = None
        self.active_warnings: set = set()
        self.blinded = False

    def latest_row(self):
        return self.row

    def blind_operator(self) -> bool:
        return self.blinded


class FakeLoop:
    def stats(self) -> LoopStats:
        return LoopStats(True, 1.5, 7500, 7500, 0.1, 0.2, 0.3, 0, 0, 5.0, 9.0, 0.01)

    def status(self) -> tuple[bool, str, float]:
        return True, "", 0.01


@pytest.fixture()
def client_and_hub():
    app = FastAPI()
    app.include_router(system.router)
    hub = FakeHub()
    app.state.runtime = Runtime(settings=Settings.build(env={}), loop=FakeLoop(), hub=hub,
                                tokens=TokenTable(operator_token=OP, supervisor_token=SUP))
    return TestClient(app), hub


def _get(client, token):
    r = client.get("/api/state", headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 200, r.text
    return r.json()


def test_operator_state_blinded_only_while_a_session_is_active(client_and_hub):
    client, hub = client_and_hub
    open_ = _get(client, OP)
    assert open_["blinded"] is False
    assert open_["mode"] == "tip" and open_["alpha"] == 9.0 and open_["phase"] == "membrane-contact"
    assert open_["tip_depth_m"] == pytest.approx(0.036)

    hub.blinded = True
    blind = _get(client, OP)
    assert blind["blinded"] is True
    for f in BLINDED_STATE_FIELDS:
        assert blind[f] is None, f
    # What the operator may still know: loop time, its presses, safety and loop health.
    assert blind["loop_time_s"] == 1.5 and blind["presses"] == 3 and blind["safety"]["state"] == "normal"
    assert blind["loop"]["steps_run"] == 7500


def test_supervisor_state_never_blinded(client_and_hub):
    client, hub = client_and_hub
    hub.blinded = True
    sup = _get(client, SUP)
    assert sup["blinded"] is False
    assert sup["mode"] == "tip" and sup["alpha"] == 9.0 and sup["hand_force_n"] == pytest.approx(2.5)
    assert set(BLINDED_STATE_FIELDS) >= {"mode", "alpha", "phase", "tip_force_n", "shaft_force_n", "hand_force_n"}
