"""Pacing arithmetic of the loop (backend/runtime/pacing.py): steps due at a speed, pause, slip; no clock."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.runtime.pacing import Pacer, PacingError

DT = 1.0 / 5000


def test_speed_one_is_the_live_catch_up_schedule():
    p = Pacer(DT, 10.0)
    assert p.due(10.0, 0) == 0
    assert p.due(10.0 + 1.0, 0) == 5000  # int(1.0 / dt) steps due after one wall second
    assert p.lag_s(1, 10.0 + DT) == pytest.approx(0.0, abs=1e-12)
    assert p.lag_s(3, 10.0 + 5 * DT) == pytest.approx(2 * DT, abs=1e-12)
    assert p.wait_s(0, 10.0) == pytest.approx(DT, abs=1e-12)


@pytest.mark.parametrize("speed", [0.25, 0.5, 2.0, 4.0, 8.0])
def test_loop_time_advances_at_speed_times_wall_time(speed):
    p = Pacer(DT, 0.0)
    p.set_speed(speed, 0.0)
    steps = 0
    for k in range(1, 1001):  # 1 s of wall time in 1 ms wakes
        steps = p.due(k * 1e-3, steps)
    assert steps * DT == pytest.approx(speed * 1.0, abs=DT)
    # The step just run was due no later than now, the next one is not yet due.
    assert p.lag_s(steps, 1.0) >= -1e-12
    assert p.lag_s(steps + 1, 1.0) < 1e-12
    assert p.wait_s(steps, 1.0) == pytest.approx(DT / speed - (1.0 * speed - steps * DT) / speed, abs=1e-9)


def test_speed_change_keeps_loop_time_continuous():
    p = Pacer(DT, 0.0)
    steps = p.due(1.0, 0)  # 1 s at x1
    p.set_speed(4.0, 1.0)
    assert p.loop_time_s(1.0) == pytest.approx(1.0)
    steps = p.due(1.5, steps)  # + 0.5 s wall at x4 = 2 s loop
    assert steps * DT == pytest.approx(3.0, abs=DT)


def test_pause_stops_stepping_and_owes_nothing_after_resume():
    p = Pacer(DT, 0.0)
    steps = p.due(0.1, 0)
    p.pause(0.1, steps)
    for k in range(1, 100):
        assert p.due(0.1 + k, steps) == steps  # 99 s paused: nothing due
    assert math.isinf(p.wait_s(steps, 50.0))
    p.resume(100.0)
    # Just after resuming the next step is due within one dt: no burst, no lag from the pause.
    assert p.due(100.0, steps) == steps
    assert 0.0 < p.wait_s(steps, 100.0) <= DT + 1e-12
    assert p.lag_s(steps + 1, 100.0 + DT) == pytest.approx(0.0, abs=1e-9)
    assert p.due(100.0 + 0.1, steps) - steps == pytest.approx(0.1 / DT, abs=1)


def test_pause_drops_a_backlog_the_loop_had_not_run():
    p = Pacer(DT, 0.0)
    p.pause(1.0, 10)  # 5000 steps were due but only 10 had run
    p.resume(1.0)
    assert p.due(1.0, 10) == 10
    assert p.loop_time_s(1.0) == pytest.approx(10 * DT)


def test_backlog_cap_drops_loop_time_instead_of_owing_it():
    p = Pacer(DT, 0.0, speed=8.0, max_backlog_s=0.05)
    cap = int(0.05 * 8.0 / DT)
    assert p.due(10.0, 0) == cap  # 80 s of loop time were due; only the cap is owed
    assert p.slipped_s == pytest.approx(80.0 - cap * DT)
    assert p.lag_s(cap, 10.0) == pytest.approx(0.0, abs=1e-9)
    # Uncapped (live loop): every missed step is owed and its lateness counted.
    live = Pacer(DT, 0.0)
    assert live.due(10.0, 0) == 50000
    assert live.lag_s(1, 10.0) == pytest.approx(10.0 - DT)


@pytest.mark.parametrize("bad", [0.0, 0.2, 8.5, math.nan, math.inf, -1.0])
def test_speed_outside_range_is_refused(bad):
    p = Pacer(DT, 0.0)
    with pytest.raises(PacingError, match="speed"):
        p.set_speed(bad, 0.0)
    assert p.speed == 1.0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(1e-4, 0.2), st.sampled_from([0.25, 0.5, 1.0, 2.0, 4.0, 8.0]),
                          st.booleans()), min_size=1, max_size=30))
def test_loop_time_is_the_integral_of_speed_over_unpaused_wall_time(segments):
    """Invariant: steps run = floor(sum of speed x unpaused wall time / dt), within a step per pause."""
    p = Pacer(DT, 0.0)
    t = 0.0
    steps = 0
    expected = 0.0
    pauses = 0
    for wall, speed, paused in segments:
        p.set_speed(speed, t)
        if paused:
            p.pause(t, steps)
            pauses += 1
        else:
            p.resume(t)
        t += wall
        steps = p.due(t, steps)
        if not paused:
            expected += speed * wall
    assert steps >= 0
    # A pause drops at most the partial step in progress.
    assert expected / DT - pauses - 1 <= steps <= expected / DT + 1
