"""The loop's real-time placement and waits (backend/runtime/loop.py): pinning, SCHED_FIFO with a clean
fallback, sleep-then-spin, the in-loop percentiles. The OS calls are replaced: the test process itself
is never re-prioritised."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from backend.config import ConfigError, LoopConfig
from backend.runtime import loop


class FakeOS:
    """Records what the loop asks of the OS; refuses what it is told to."""

    def __init__(self, monkeypatch, *, fifo=True, nice=True, pin=True, cpus=(0, 1)):
        self.calls = []
        self.cpus = set(cpus)

        def sched_setaffinity(pid, cpus):
            if not pin:
                raise PermissionError("affinity refused")
            self.calls.append(("affinity", set(cpus)))

        def sched_setscheduler(pid, policy, param):
            if not fifo:
                raise PermissionError("Operation not permitted")
            self.calls.append(("fifo", param.sched_priority))

        def setpriority(which, who, prio):
            if not nice:
                raise PermissionError("Permission denied")
            self.calls.append(("nice", prio))

        monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(self.cpus))
        monkeypatch.setattr(os, "sched_setaffinity", sched_setaffinity)
        monkeypatch.setattr(os, "sched_setscheduler", sched_setscheduler)
        monkeypatch.setattr(os, "setpriority", setpriority)


def test_permitted_loop_is_pinned_to_the_last_cpu_at_fifo_and_spins_only_when_configured(monkeypatch, capsys):
    fake = FakeOS(monkeypatch, cpus=(0, 1, 3))
    rt = loop._real_time(LoopConfig())  # the default sleeps only
    assert rt == loop.RealTime(fifo=True, cpu=3, spin=False, warnings=())
    assert fake.calls == [("affinity", {3}), ("fifo", loop.LOOP_FIFO_PRIORITY)]
    assert loop._real_time(LoopConfig(wake_period_s=0.0004, spin_s=0.0001)).spin
    assert capsys.readouterr().err == ""


def test_without_fifo_the_loop_falls_back_to_nice_then_normal_with_a_warning_and_no_spin(monkeypatch, capsys):
    FakeOS(monkeypatch, fifo=False)
    rt = loop._real_time(LoopConfig())
    assert (rt.fifo, rt.spin, rt.cpu) == (False, False, 1)
    assert "nice -10 (SCHED_FIFO not permitted)" in capsys.readouterr().err
    FakeOS(monkeypatch, fifo=False, nice=False, pin=False)
    rt = loop._real_time(LoopConfig())
    assert (rt.fifo, rt.spin, rt.cpu) == (False, False, None)
    err = capsys.readouterr().err
    assert "priority: normal" in err and "not pinned" in err and err.count("warning:") == 2


def test_pinning_follows_loop_cpu_and_can_be_turned_off(monkeypatch, capsys):
    fake = FakeOS(monkeypatch, cpus=(2, 5))
    assert loop._real_time(LoopConfig(cpu=0)).cpu == 2
    assert loop._real_time(LoopConfig(cpu=None)).cpu is None
    assert [c for c in fake.calls if c[0] == "affinity"] == [("affinity", {2})]
    rt = loop._real_time(LoopConfig(cpu=7))
    assert rt.cpu is None and "loop.cpu=7" in rt.warnings[0]
    assert loop._real_time(LoopConfig(spin_s=0.0)).spin is False  # spin off by configuration


def test_loop_config_refuses_a_spin_as_long_as_the_wake_period():
    with pytest.raises(ConfigError, match="loop.spin_s"):
        LoopConfig(spin_s=0.001).validate()
    with pytest.raises(ConfigError, match="loop.wake_period_s"):
        LoopConfig(wake_period_s=0.0).validate()


class FakeClock:
    """Each now_s() advances 1 us (a spin iteration); sleep_s advances by its duration plus `oversleep`."""

    def __init__(self, t: float, oversleep: float = 0.0):
        self.t = t
        self.oversleep = oversleep
        self.slept = []
        self.reads = 0

    def now_s(self) -> float:
        self.reads += 1
        self.t += 1e-6
        return self.t

    def sleep_s(self, d: float) -> None:
        self.slept.append(d)
        self.t += d + self.oversleep


def test_sleep_then_spin_sleeps_short_of_the_deadline_and_spins_up_to_it():
    c = FakeClock(10.0, oversleep=30e-6)
    loop.sleep_until(c, 10.001, spin_s=100e-6)
    assert c.slept == [pytest.approx(0.001 - 100e-6 - 1e-6)]
    assert 10.001 <= c.t < 10.001 + 2e-6  # left the spin at the deadline, not at the OS's wake
    assert c.reads > 50  # it did spin the remaining ~70 us


def test_sleep_only_and_a_passed_deadline():
    c = FakeClock(10.0)
    loop.sleep_until(c, 10.001, spin_s=0.0)
    assert c.slept == [pytest.approx(0.001 - 1e-6)] and c.reads == 1
    c = FakeClock(10.0)
    loop.sleep_until(c, 9.0, spin_s=100e-6)
    assert c.slept == [] and c.reads == 2


def test_a_loop_behind_still_sleeps_its_minimum_instead_of_spinning():
    """Behind (the deadline is within the spin window or passed), a SCHED_FIFO loop must still yield its CPU."""
    c = FakeClock(10.0)
    loop.sleep_until(c, 10.00005, spin_s=100e-6, min_sleep_s=loop.MIN_SLEEP_S)
    assert c.slept == [loop.MIN_SLEEP_S]
    c = FakeClock(10.0)
    loop.sleep_until(c, 10.001, spin_s=100e-6, min_sleep_s=loop.MIN_SLEEP_S)
    assert c.slept == [pytest.approx(0.001 - 100e-6 - 1e-6)]  # far from the deadline: unchanged


@settings(max_examples=100, deadline=None)
@given(arrays(np.float64, st.integers(1, 3000), elements=st.floats(-1.0, 1.0)))
def test_in_loop_percentiles_are_nearest_rank_order_statistics(values):
    scratch = np.zeros(3000)
    before = values.copy()
    p50, p99 = loop._percentiles(values, scratch)
    ranked = np.sort(values)
    n = len(values)
    assert p50 == ranked[(n - 1) // 2] and p99 == ranked[int(round(0.99 * (n - 1)))]
    assert np.array_equal(values, before)  # the window itself is not reordered
