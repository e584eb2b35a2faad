"""Kernel commands applied between samples: the manual operator's velocity."""

from __future__ import annotations

import dataclasses

import pytest

from backend.config import Settings
from backend.plant import make_plant
from backend.runtime.kernel import CMD_OPERATOR, Kernel
from backend.runtime.ring import Ring
from backend.types import EVENT_DTYPE, SAMPLE_DTYPE, EventKind, RejectReason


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
    k.apply(CMD_OPERATOR, 11, 0.004)
    ev = _last_event(k)
    assert (ev["kind"], ev["cmd_id"], ev["value"]) == (EventKind.OPERATOR, 11, pytest.approx(0.004))
    for _ in range(5000):  # 1 s at 4 mm/s, in air
        k.step()
    moved = k.reading.pos_m - still
    assert 0.002 < moved < 0.005, moved
    k.apply(CMD_OPERATOR, 12, 0.0)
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
