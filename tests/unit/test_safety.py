"""Safety supervisor: faults reach the safe state, alarms latch, limits always hold."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.config import DeviceConfig, SafetyConfig
from backend.control.safety import SafetySupervisor, SafetyTransitionError
from backend.types import AlarmCode, Reading, SafetyState

DT = 2e-4


def _reading(seq: int, pos: float = 0.05, vel: float = 0.0, **forces) -> Reading:
    r = Reading()
    r.seq, r.pos_m, r.vel_mps = seq, pos, vel
    for k, v in forces.items():
        setattr(r, k, v)
    return r


def _sup() -> SafetySupervisor:
    return SafetySupervisor(SafetyConfig(), DeviceConfig(), DT)


def test_nan_reading_is_category_0():
    s = _sup()
    s.check(_reading(1), 0.0)
    assert s.check(_reading(2, tip_force_n=math.nan), 0.0) == AlarmCode.NONFINITE_READING
    assert s.state == SafetyState.SAFE
    assert s.limit(5.0, _reading(3)) == 0.0


def test_estop_is_category_1_brake_then_off_and_latched():
    s = _sup()
    s.check(_reading(1, vel=0.004), 0.0)
    s.estop()
    assert s.state == SafetyState.STOPPING
    r = _reading(2, vel=0.004)
    s.check(r, 0.0)
    assert s.limit(5.0, r) < 0.0  # brakes against the motion
    with pytest.raises(SafetyTransitionError, match="in progress"):
        s.acknowledge()
    r = _reading(3, vel=0.0)
    s.check(r, 0.0)
    assert s.limit(5.0, r) == 0.0
    assert s.state == SafetyState.SAFE
    s.check(_reading(4), 0.0)
    s.acknowledge()
    assert s.state == SafetyState.NORMAL
    with pytest.raises(SafetyTransitionError, match="nothing to acknowledge"):
        s.acknowledge()


def test_ack_refused_while_fault_persists():
    s = _sup()
    s.check(_reading(1), 0.0)
    s.check(_reading(2, shaft_force_n=math.inf), 0.0)
    s.check(_reading(3, shaft_force_n=math.inf), 0.0)
    with pytest.raises(SafetyTransitionError, match="fault still present"):
        s.acknowledge()


def test_stale_sequence_and_encoder_jump():
    s = _sup()
    s.check(_reading(1), 0.0)
    assert s.check(_reading(1), 0.0) == AlarmCode.STALE_READING
    s = _sup()
    s.check(_reading(1, pos=0.05), 0.0)
    assert s.check(_reading(2, pos=0.0501), 0.0) == AlarmCode.ENCODER_JUMP


def test_saturated_sensor():
    s = _sup()
    s.check(_reading(1), 0.0)
    assert s.check(_reading(2, tip_force_n=10.0), 0.0) == AlarmCode.SENSOR_SATURATED


def test_overrun_streak():
    s = _sup()
    lim = SafetyConfig().overrun_streak_limit
    codes = [s.check(_reading(i + 1), 0.01) for i in range(lim)]
    assert codes[-1] == AlarmCode.LOOP_OVERRUN and all(c == AlarmCode.NONE for c in codes[:-1])


def test_velocity_and_stroke_limits_brake():
    s = _sup()
    s.check(_reading(1), 0.0)
    assert s.limit(3.0, _reading(2, pos=0.05, vel=0.012)) < 0.0
    assert s.limit(3.0, _reading(3, pos=0.1268, vel=0.002)) < 0.0  # near the far end


reading_values = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-50, 50))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 5), reading_values, reading_values, reading_values, reading_values,
                          st.floats(-1, 1), st.floats(allow_nan=True), st.floats(0, 1)), min_size=1, max_size=60))
def test_any_reading_stream_gives_bounded_finite_commands(stream):
    s = _sup()
    seq = 0
    pos = 0.05
    for dseq, tip, shaft, hand, act, dpos, cmd, lag in stream:
        seq += dseq
        pos = pos + dpos * 1e-4
        r = _reading(seq, pos=pos, vel=dpos * 0.02, tip_force_n=tip, shaft_force_n=shaft,
                     hand_force_n=hand, actuator_force_n=act)
        code = s.check(r, lag * 0.01)
        out = s.limit(cmd, r)
        assert math.isfinite(out) and abs(out) <= 10.0
        if code != AlarmCode.NONE:
            assert s.state in (SafetyState.STOPPING, SafetyState.SAFE)


def test_controlled_stop_times_out_to_force_off_while_the_hand_keeps_pushing():
    s = _sup()
    steps = int(SafetyConfig().stop_timeout_s / DT)
    s.check(_reading(1, vel=0.003), 0.0)
    s.estop()
    for i in range(steps - 1):
        r = _reading(2 + i, vel=0.003)
        s.check(r, 0.0)
        assert s.limit(0.0, r) < 0.0
    r = _reading(1 + steps, vel=0.003)
    s.check(r, 0.0)
    assert s.limit(0.0, r) == 0.0 and s.state == SafetyState.SAFE
