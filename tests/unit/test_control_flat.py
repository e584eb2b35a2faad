"""Flat (compiled) safety + admittance functions: same results from a compiled loop as through the
wrapper classes, bounded outputs for any input, and wrappers that read the shared arrays."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit as numba_njit  # uncached on purpose: numba's cache would miss edits to the callees

from backend.config import ControllerConfig, DeviceConfig, SafetyConfig
from backend.control.admittance import (
    CS_ALPHA, CS_K_A, CS_MODE, CS_X_D, AdmittanceController, ctrl_reset, ctrl_set_params, ctrl_update,
    new_controller_state, pack_controller,
)
from backend.control.safety import (
    ACK_DONE, ACK_FAULT, ACK_NOTHING, ACK_STOPPING, SS_FAULT_NOW, SS_LATCHED, SS_LIMIT_ALARM, SS_LONGEST_STREAK, SS_STATE,
    SafetySupervisor, new_safety_state, pack_safety, safety_acknowledge, safety_check, safety_limit, safety_trip,
)
from backend.types import (
    N_RD, RD_ACT, RD_HAND, RD_LINK_OK, RD_POS, RD_SEQ, RD_SHAFT, RD_T, RD_TIP, RD_TOTAL, RD_VEL, AlarmCode,
    FeedbackMode, Reading, RejectReason, SafetyState, rd_to_reading,
)

DT = 2e-4
CFG = SafetyConfig(overrun_streak_limit=5, limit_alarm_hold_s=20 * DT)


@numba_njit
def _control_loop(sp, ss, cp, cs, rds, lags, cmd_override, out):
    """The kernel's per-sample order (check -> update or reset -> limit) over a stream, compiled.

    out[i] = (new alarm, controller force, command sent, limit alarm, safety state)."""
    for i in range(rds.shape[0]):
        rd = rds[i]
        code = safety_check(sp, ss, rd, lags[i])
        pos = rd[RD_POS]
        if ss[SS_STATE] == 0.0:
            f = ctrl_update(cp, cs, rd[RD_HAND], rd[RD_TIP], rd[RD_SHAFT], pos, DT)
        else:
            f = 0.0
            if pos - pos == 0.0:
                ctrl_reset(cp, cs, pos)
        c = cmd_override[i]
        sent = safety_limit(sp, ss, f if c != c else c, rd)
        out[i, 0] = code
        out[i, 1] = f
        out[i, 2] = sent
        out[i, 3] = ss[SS_LIMIT_ALARM]
        out[i, 4] = ss[SS_STATE]


def _stream(seed: int, n: int, coaxial: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plausible readings with occasional faults of every kind; lags with late runs; some raw commands."""
    g = np.random.default_rng(seed)
    rds = np.zeros((n, N_RD))
    seq = np.cumsum(np.where(g.random(n) < 0.01, g.choice([0, 2], n), 1))
    rds[:, RD_SEQ] = seq
    rds[:, RD_T] = np.cumsum(np.where(g.random(n) < 0.005, g.choice([0.0, 0.05], n), DT))
    rds[:, RD_POS] = np.clip(0.065 + np.cumsum(g.uniform(-3e-6, 3.1e-6, n)) + np.where(g.random(n) < 0.003, 1e-3, 0.0),
                             -0.01, 0.14)
    rds[:, RD_VEL] = g.uniform(-0.015, 0.015, n)
    for k in (RD_TIP, RD_SHAFT, RD_HAND, RD_ACT):
        rds[:, k] = g.uniform(-3.0, 3.0, n)
    rds[:, RD_TOTAL] = rds[:, RD_TIP] + rds[:, RD_SHAFT]
    rds[g.random(n) < 0.002, RD_HAND] = 50.0  # saturated (other full scale 40 N)
    if not coaxial:
        rds[:, RD_TIP] = rds[:, RD_SHAFT] = math.nan
    bad = g.random(n) < 0.003
    rds[bad, g.choice([RD_T, RD_POS, RD_VEL, RD_HAND, RD_TOTAL], int(bad.sum()))] = math.nan
    rds[:, RD_LINK_OK] = (g.random(n) > 0.002).astype(float)
    lags = np.where(g.random(n) < 0.2, 0.01, 0.0)
    lags[g.random(n) < 0.002] = math.nan
    cmds = np.where(g.random(n) < 0.1, g.uniform(-30.0, 30.0, n), math.nan)  # NaN: use the controller's force
    return rds, lags, cmds


@pytest.mark.parametrize("needle, mode", [("coaxial", "tip"), ("coaxial", "stage"), ("conventional", "tip+shaft")])
def test_compiled_loop_matches_the_wrapper_classes_bit_for_bit(needle, mode):
    dev = dataclasses.replace(DeviceConfig(), needle=needle)
    ccfg = ControllerConfig(mode=mode, alpha=9.0)
    rds, lags, cmds = _stream(7, 6000, needle == "coaxial")
    # Acknowledge now and then so the stream leaves SAFE and the controller runs again.
    acks = set(range(300, 6000, 300))

    sup, ctrl = SafetySupervisor(CFG, dev, DT), AdmittanceController(ccfg, CFG)
    ctrl.reset(float(rds[0, RD_POS]))
    ref = np.zeros((len(rds), 5))
    r = Reading()
    for i in range(len(rds)):
        if i in acks and sup.state == SafetyState.SAFE and sup.fault_now == AlarmCode.NONE:
            sup.acknowledge()
        rd_to_reading(rds[i], r)
        code = sup.check(r, float(lags[i]))
        if sup.state == SafetyState.NORMAL:
            f = ctrl.update(r.hand_force_n, r.tip_force_n, r.shaft_force_n, r.pos_m, DT)
        else:
            f = 0.0
            if math.isfinite(r.pos_m):
                ctrl.reset(r.pos_m)
        c = cmds[i]
        ref[i] = (code, f, sup.limit(f if c != c else float(c), r), sup.limit_alarm, sup.state)

    sp, ss = pack_safety(CFG, dev, DT), new_safety_state()
    cp, cs = pack_controller(ccfg, CFG), new_controller_state()
    ctrl_reset(cp, cs, rds[0, RD_POS])
    got = np.zeros_like(ref)
    start = 0
    for stop in sorted(acks) + [len(rds)]:  # compiled chunks between the same acknowledge points
        _control_loop(sp, ss, cp, cs, rds[start:stop], lags[start:stop], cmds[start:stop], got[start:stop])
        if stop < len(rds) and ss[SS_STATE] == SafetyState.SAFE and ss[SS_FAULT_NOW] == 0.0:
            assert safety_acknowledge(ss) == ACK_DONE
        start = stop
    np.testing.assert_array_equal(got, ref)  # NaN-aware, exact
    np.testing.assert_array_equal(ss, sup.s)
    np.testing.assert_array_equal(cs, ctrl.s)
    # The stream exercised what it is meant to: alarms of several kinds, limit warnings, all states.
    codes = {int(c) for c in ref[:, 0]} - {0}
    assert len(codes) >= 4, codes
    assert set(ref[:, 4]) == {0.0, 1.0, 2.0} and np.any(ref[:, 3] != 0.0)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-1e3, 1e3)] * 3, st.floats(-0.05, 0.2), st.sampled_from(list(FeedbackMode)),
                          st.floats(1.0, 40.0)), min_size=1, max_size=60))
def test_compiled_controller_is_finite_and_bounded_for_any_finite_input(steps):
    lim = SafetyConfig()
    cp, cs = pack_controller(ControllerConfig(), lim), new_controller_state()
    ctrl_reset(cp, cs, 0.05)
    for fh, ft, fs, x, mode, alpha in steps:
        ctrl_set_params(cp, cs, int(mode), alpha, fh, ft, fs)
        f = ctrl_update(cp, cs, fh, ft, fs, x, DT)
        assert math.isfinite(f) and abs(f) <= lim.max_force_n
        assert lim.stroke_min_m <= cs[CS_X_D] <= lim.stroke_max_m


@settings(max_examples=300, deadline=None)
@given(st.floats(allow_nan=True, allow_infinity=True), st.floats(-0.1, 0.3), st.floats(-1.0, 1.0),
       st.sampled_from([SafetyState.NORMAL, SafetyState.STOPPING, SafetyState.SAFE]))
def test_compiled_limit_is_finite_and_bounded_for_any_command(force_n, pos_m, vel_mps, state):
    sp, ss = pack_safety(SafetyConfig(), DeviceConfig(), DT), new_safety_state()
    ss[SS_STATE] = state
    rd = np.zeros(N_RD)
    rd[RD_POS], rd[RD_VEL] = pos_m, vel_mps
    out = safety_limit(sp, ss, force_n, rd)
    assert math.isfinite(out) and abs(out) <= SafetyConfig().max_force_n


def test_wrappers_read_the_shared_arrays():
    sup = SafetySupervisor(SafetyConfig(), DeviceConfig(), DT)
    assert safety_trip(sup.p, sup.s, int(AlarmCode.ESTOP)) == AlarmCode.ESTOP
    assert sup.state == SafetyState.STOPPING and sup.alarm == AlarmCode.ESTOP == sup.s[SS_LATCHED]
    assert safety_trip(sup.p, sup.s, int(AlarmCode.SENSOR_SATURATED)) == 0  # already stopping: not a new alarm
    assert sup.estop() == AlarmCode.NONE
    sup.s[SS_LONGEST_STREAK] = 42.0
    assert sup.longest_streak == 42
    c = AdmittanceController(ControllerConfig(mode="tip", alpha=6.0), SafetyConfig())
    ctrl_set_params(c.p, c.s, int(FeedbackMode.TRANSPARENT), 9.0, 0.0, 0.0, 0.0)
    assert c.mode == FeedbackMode.TRANSPARENT and c.alpha == 1.0 == c.s[CS_ALPHA]
    c.set_gains(0.01, 0.0, 1500.0, 0.0, 0.0, 0.0, 0.0)
    assert c.s[CS_K_A] == 1500.0 == c.k_a


def test_a_fresh_controller_state_takes_the_configured_mode_and_gains_on_first_reset_only():
    cfg = ControllerConfig(mode="transparent", alpha=6.0, k_a_n_per_m=1800.0)
    cp, cs = pack_controller(cfg, SafetyConfig()), new_controller_state()
    ctrl_reset(cp, cs, 0.2)  # beyond the stroke: clamped
    assert (cs[CS_MODE], cs[CS_ALPHA], cs[CS_K_A], cs[CS_X_D]) == (FeedbackMode.TRANSPARENT, 1.0, 1800.0, 0.130)
    ctrl_set_params(cp, cs, int(FeedbackMode.TIP), 3.0, 0.0, 0.0, 0.0)
    ctrl_reset(cp, cs, 0.05)
    assert (cs[CS_MODE], cs[CS_ALPHA], cs[CS_X_D]) == (FeedbackMode.TIP, 3.0, 0.05)  # a restart keeps the command's mode
    c = AdmittanceController(cfg, SafetyConfig())
    np.testing.assert_array_equal(c.p, cp)


def test_acknowledge_answers_are_the_loops_reject_reasons():
    assert (ACK_NOTHING, ACK_STOPPING, ACK_FAULT) == (RejectReason.NOTHING_TO_ACK, RejectReason.STOP_IN_PROGRESS,
                                                     RejectReason.FAULT_PRESENT)
    sp, ss = pack_safety(SafetyConfig(), DeviceConfig(), DT), new_safety_state()
    assert safety_acknowledge(ss) == ACK_NOTHING
    safety_trip(sp, ss, int(AlarmCode.ESTOP))
    assert safety_acknowledge(ss) == ACK_STOPPING
    rd = np.zeros(N_RD)
    rd[RD_SEQ], rd[RD_T], rd[RD_LINK_OK] = 1.0, DT, 1.0
    rd[RD_HAND] = math.nan
    assert safety_check(sp, ss, rd, 0.0) == AlarmCode.NONFINITE_READING  # cat 0 overrides the controlled stop
    assert ss[SS_STATE] == SafetyState.SAFE and safety_acknowledge(ss) == ACK_FAULT
    rd[RD_SEQ], rd[RD_T], rd[RD_HAND] = 2.0, 2 * DT, 0.0
    safety_check(sp, ss, rd, 0.0)
    assert safety_acknowledge(ss) == ACK_DONE and ss[SS_STATE] == SafetyState.NORMAL and ss[SS_LATCHED] == 0.0
