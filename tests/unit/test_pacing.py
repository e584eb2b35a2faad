"""Pacing arithmetic of the loop (backend/runtime/pacing.py): steps due at a speed, pause, slip, the wake
grid and the wake trace; no clock."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.runtime.pacing import TRACE_EDGES_MS, BehindTracker, Pacer, PacingError, WakeTrace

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


# --- wakes on a grid of due times (Pacer.next_wake_s) ---------------------------------------------

def test_wakes_sit_on_the_due_time_of_every_fifth_step():
    p = Pacer(DT, 10.0)
    assert p.next_wake_s(0, 10.0, 5, 1.0) == pytest.approx(10.0 + 5 * DT, abs=1e-12)
    assert p.next_wake_s(5, 10.0 + 5 * DT, 5, 1.0) == pytest.approx(10.0 + 10 * DT, abs=1e-12)
    # Mid-grid (a wake ran 7 steps after being late): the next wake is still on the grid.
    assert p.next_wake_s(7, 10.0 + 7 * DT, 5, 1.0) == pytest.approx(10.0 + 10 * DT, abs=1e-12)
    # Never later than max_wait after now; in the past when behind (the loop then runs at once).
    assert p.next_wake_s(0, 10.0, 5, 1e-4) == pytest.approx(10.0 + 1e-4)
    assert p.next_wake_s(0, 11.0, 5, 1.0) < 11.0


def test_wake_grid_scales_with_speed_and_pauses_wait_the_maximum():
    p = Pacer(DT, 0.0)
    p.set_speed(2.0, 0.0)
    assert p.next_wake_s(0, 0.0, 5, 1.0) == pytest.approx(10 * DT / 2.0, abs=1e-12)  # 10 steps = 1 ms wall
    p.set_speed(0.25, 0.0)
    assert p.next_wake_s(0, 0.0, 5, 1.0) == pytest.approx(1 * DT / 0.25, abs=1e-12)  # at least one step
    p.pause(0.0, 0)
    assert p.next_wake_s(0, 3.0, 5, 0.001) == pytest.approx(3.001)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(0.0, 0.03), min_size=1, max_size=300))
def test_catch_up_runs_every_due_step_once_whatever_the_wake_lateness(lateness):
    """Simulated loop: sleep to the planned wake, wake `late` later, run every due step. Every
    step runs exactly once, in order, never before it is due; a punctual wake runs 5 steps
    with lags 4, 3, 2, 1, 0 dt."""
    p = Pacer(DT, 0.0)
    steps = 0
    planned = 0.0
    ran = []
    for late in lateness:
        now = planned + late
        due = p.due(now, steps)
        lags = [p.lag_s(k, now) for k in range(steps + 1, due + 1)]
        assert all(lag >= -1e-12 for lag in lags)
        if late == 0.0 and steps % 5 == 0 and due - steps == 5:
            assert lags == pytest.approx([4 * DT, 3 * DT, 2 * DT, DT, 0.0], abs=1e-9)
        ran.extend(range(steps + 1, due + 1))
        steps = due
        assert p.lag_s(steps + 1, now) < 1e-12  # nothing due is left behind
        planned = p.next_wake_s(steps, now, 5, 0.001)
    assert ran == list(range(1, steps + 1))


# --- the wake trace (WakeTrace) -------------------------------------------------------------------

def test_wake_trace_histograms_count_every_wake_in_its_bin():
    t = WakeTrace(0.0, stall_s=0.002)
    wakes = [(0.001, 0.001), (0.002, 0.002), (0.0035, 0.003), (0.0135, 0.004)]  # (woke, planned)
    for woke, planned in wakes:
        t.wake(woke, planned)
    s = t.summary()
    assert s["wakes"] == 4 == sum(s["wake_gap_ms_hist"].values()) == sum(s["wake_late_ms_hist"].values())
    assert s["wake_gap_ms_hist"]["0.9-1.1"] == 2 and s["wake_gap_ms_hist"]["1.5-2"] == 1
    assert s["wake_gap_ms_hist"]["10-20"] == 1
    assert s["wake_late_ms_hist"]["0-0.05"] == 2 and s["wake_late_ms_hist"]["0.5-0.9"] == 1
    assert s["wake_gap_ms_max"] == pytest.approx(10.0) and s["wake_late_ms_max"] == pytest.approx(9.5)
    assert len(TRACE_EDGES_MS) + 1 == len(s["wake_gap_ms_hist"])
    # Only the 9.5 ms late wake is a stall, with its gap.
    assert [(x["part"], x["ms"], x["gap_ms"]) for x in s["stalls"]] == [("wake", 9.5, 10.0)]


def test_wake_trace_attributes_stalls_to_the_part_of_the_loop_that_took_the_time():
    t = WakeTrace(100.0, stall_s=0.002)
    t.wake(100.001, 100.001)
    t.work(100.001, commands_s=0.011, steps_s=0.0001, stats_s=0.0003, n_steps=5, n_commands=1,
           last_command="control")
    t.wake(100.013, 100.002, minor_faults=0, runqueue_wait_ms=0.01)
    s = t.summary()
    assert [(x["part"], x["at_s"]) for x in s["stalls"]] == [("commands", 0.001), ("wake", 0.013)]
    assert s["stalls"][0]["last_command"] == "control" and s["stalls"][0]["commands"] == 1
    assert s["stalls"][1]["runqueue_wait_ms"] == 0.01
    assert s["work_ms_max"]["commands"] == pytest.approx(11.0)
    assert sum(s["work_ms_hist"]["steps"].values()) == 1
    json.dumps(s)  # written as the loop's debug JSON


def test_wake_trace_keeps_the_worst_stalls_only():
    t = WakeTrace(0.0, stall_s=0.001, keep=3)
    for i, late_ms in enumerate([5, 2, 9, 3, 7, 1.5]):
        t.wake(i + late_ms * 1e-3, float(i))
    assert sorted(x["ms"] for x in t.summary()["stalls"]) == [5, 7, 9]
    assert [x["at_s"] for x in t.summary()["stalls"]] == sorted(x["at_s"] for x in t.summary()["stalls"])


# -- BehindTracker: the fixed-dt loop's warning instead of a safety stop ---------------------------

def _feed(tr, lags):
    return [tr.step(x) for x in lags]


def test_behind_is_raised_after_the_streak_and_cleared_after_the_on_time_run():
    tr = BehindTracker(late_s=0.002, streak_limit=3, clear_steps=4)
    out = _feed(tr, [0.0, 0.005, 0.004])
    assert out == [0, 0, 0] and not tr.behind
    assert tr.step(0.003) == BehindTracker.RAISED and tr.behind
    assert _feed(tr, [0.010, 0.0, 0.0, 0.0]) == [0, 0, 0, 0]  # the late step restarts the on-time count
    assert tr.worst_s == pytest.approx(0.010)
    assert tr.step(0.0) == BehindTracker.CLEARED and not tr.behind and tr.idle


def test_a_streak_shorter_than_the_limit_is_forgotten():
    tr = BehindTracker(late_s=0.002, streak_limit=3, clear_steps=1)
    assert _feed(tr, [0.009, 0.009, 0.0, 0.009, 0.009, 0.0]) == [0] * 6
    assert not tr.behind and tr.idle and tr.worst_s == 0.0


def test_nan_lag_counts_as_late():
    tr = BehindTracker(late_s=0.002, streak_limit=2, clear_steps=1)
    assert _feed(tr, [math.nan, math.nan]) == [0, BehindTracker.RAISED]
    assert tr.worst_s == math.inf


@given(st.lists(st.floats(min_value=0.0, max_value=0.05), max_size=300))
def test_raised_and_cleared_alternate(lags):
    tr = BehindTracker(late_s=0.002, streak_limit=5, clear_steps=7)
    changes = [c for c in _feed(tr, lags) if c]
    assert all(a != b for a, b in zip(changes, changes[1:]))
    assert not changes or changes[0] == BehindTracker.RAISED
    assert tr.behind == (bool(changes) and changes[-1] == BehindTracker.RAISED)


def test_behind_tracker_rejects_bad_bounds():
    with pytest.raises(PacingError):
        BehindTracker(late_s=0.0, streak_limit=1, clear_steps=1)
