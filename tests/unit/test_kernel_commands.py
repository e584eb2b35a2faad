"""Kernel commands applied between samples: the manual operator's velocity (re-sent within the deadman)."""

from __future__ import annotations

import dataclasses

import pytest

from backend.config import Settings
from backend.plant import make_plant
from backend.runtime.kernel import CMD_OPERATOR, Kernel
from backend.runtime.ring import Ring
from backend.types import EVENT_DTYPE, SAMPLE_DTYPE, EventKind, OperatorCode, RejectReason


def _kernel(policy: str, seconds: float = 3.0) -> Kernel:
    s = Settings.build(env={})
    s = s.replace(operator=dataclasses.replace(s.operator, policy=policy))
    n = int(seconds / s.loop.dt_s) + 10
    samples = Ring(memoryview(bytearray(Ring.nbytes(SAMPLE_DTYPE, n))), 0, SAMPLE_DTYPE, n)
    events = Ring(memoryview(bytearray(Ring.nbytes(EVENT_DTYPE, 256))), 0, EVENT_DTYPE, 256)
    return Kernel(s, make_plant("sim", s), samples, events)


def _last_event(k: Kernel):
    return k.events.rows[(k.events.head - 1) % k.events.capacity]


def test_manual_operator_moves_only_when_told():
    k = _kernel("manual")
    for _ in range(2500):
        k.step()
    still = k.reading.pos_m
    resend = int(round(0.1 / k.dt_s))  # the console re-sends a non-zero velocity every 0.1 s (deadman)
    for i in range(10):  # 1 s at 4 mm/s, in air
        k.apply(CMD_OPERATOR, 11 + i, 0.004)
        ev = _last_event(k)
        assert (ev["kind"], ev["code"], ev["cmd_id"], ev["value"]) == (
            EventKind.OPERATOR, OperatorCode.SET, 11 + i, pytest.approx(0.004))
        for _ in range(resend):
            k.step()
    moved = k.reading.pos_m - still
    assert 0.002 < moved < 0.005, moved
    k.apply(CMD_OPERATOR, 30, 0.0)
    for _ in range(2500):
        k.step()
    held = k.reading.pos_m
    for _ in range(2500):
        k.step()
    assert abs(k.reading.pos_m - held) < 2e-4


@pytest.mark.parametrize("vel", [0.02, float("nan"), float("inf")])
def test_bad_velocity_is_rejected(vel):
    k = _kernel("manual", 0.1)
    k.apply(CMD_OPERATOR, 5, vel)
    ev = _last_event(k)
    assert (ev["kind"], ev["code"]) == (EventKind.REJECTED, RejectReason.INVALID_VALUE)


def test_velocity_for_a_non_manual_operator_is_rejected():
    k = _kernel("cycle", 0.1)
    k.apply(CMD_OPERATOR, 6, 0.002)
    ev = _last_event(k)
    assert (ev["kind"], ev["code"]) == (EventKind.REJECTED, RejectReason.NOT_MANUAL)


def test_a_stop_disarms_the_deadman():
    k = _kernel("manual", 1.0)
    k.apply(CMD_OPERATOR, 1, 0.004)
    k.apply(CMD_OPERATOR, 2, 0.0)  # stopped by the person: nothing left for the deadman to do
    for _ in range(2 * k.deadman_steps):
        k.step()
    ops = [e for e in k.events.rows[: k.events.head] if e["kind"] == EventKind.OPERATOR]
    assert [(int(e["code"]), int(e["cmd_id"])) for e in ops] == [(OperatorCode.SET, 1), (OperatorCode.SET, 2)]
