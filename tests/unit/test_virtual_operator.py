"""Virtual study participant (backend/plant/virtual_operator.py): perception, press, stop, flat/wrapper agreement."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings as hsettings, strategies as st

from numba import njit  # uncached on purpose: numba's cache would miss edits to the callees
from backend.config import ConfigError, OperatorConfig
from backend.plant import virtual_operator as vo
from backend.plant.operator import make_operator

DT = 2e-4
START, TARGET = 0.015, 0.080
# A deterministic person: no pauses, fixed reaction time, no urgency drift, always presses late.
STEADY = vo.VirtualOperatorConfig(pause_s=0.0, reaction_sigma=0.0, speed_jitter=0.0, urgency_s=1e9,
                                  late_press_prob=1.0)


def profile(background_n: float, rise_n: float, *, t_rise0: float = 8.0, rise_s: float = 3.0,
            drop_frac: float = 0.4, total_s: float = 14.0) -> np.ndarray:
    """Felt force per step (N): air 0.1 N, tissue entry ramps to `background_n` at t = 1..3 s,
    an accelerating membrane rise of `rise_n` over `rise_s` from `t_rise0`, then a fall by
    `drop_frac` of the force within 50 ms (the puncture)."""
    t = np.arange(int(total_s / DT)) * DT
    f = np.full_like(t, 0.1)
    entry = (t >= 1.0) & (t < 3.0)
    f[entry] = 0.1 + (background_n - 0.1) * (t[entry] - 1.0) / 2.0
    f[t >= 3.0] = background_n
    m = (t >= t_rise0) & (t < t_rise0 + rise_s)
    f[m] = background_n + rise_n * ((t[m] - t_rise0) / rise_s) ** 2
    peak = background_n + rise_n
    after = t >= t_rise0 + rise_s
    fall = np.clip((t[after] - t_rise0 - rise_s) / 0.05, 0.0, 1.0)
    f[after] = peak * (1.0 - drop_frac * fall)
    return f


def drive(cfg: vo.VirtualOperatorConfig, felt: np.ndarray, seed: int = 3):
    op = vo.VirtualOperator(cfg, START, TARGET, seed)
    presses, modes, pos, vel = [], np.empty(len(felt), dtype=int), np.empty(len(felt)), np.empty(len(felt))
    for i, f in enumerate(felt):
        pos[i], vel[i] = op.update(DT, float(f), math.nan, 0.0)
        if op.pressed:
            presses.append(i * DT)
        modes[i] = op.mode
    return presses, modes, pos, vel


def test_config_validate_names_the_field():
    vo.VirtualOperatorConfig().validate()
    for field, bad in (("weber_fraction", 1.5), ("speed_mps", 0.02), ("reaction_median_s", 0.0),
                       ("late_press_prob", -0.1), ("abs_threshold_n", math.nan),
                       ("growth_criterion", 0.0)):
        with pytest.raises(ConfigError, match=rf"operator\.virtual\.{field}"):
            dataclasses.replace(vo.VirtualOperatorConfig(), **{field: bad}).validate()
    with pytest.raises(ConfigError, match=r"operator\.virtual\b"):
        OperatorConfig(policy="virtual", virtual="a person").validate()


def test_person_is_reproducible_and_varies():
    pop = vo.VirtualOperatorConfig()
    a, b = pop.person(1, 0), pop.person(1, 0)
    assert a == b
    people = [pop.person(1, i) for i in range(12)]
    assert len({p.speed_mps for p in people}) == 12
    assert all(0.04 <= p.weber_fraction <= 0.15 and p.speed_mps <= 0.008 for p in people)
    assert pop.person(2, 0) != a
    for p in people:
        p.validate()


def test_pack_draws_from_the_seed_only():
    cfg = vo.VirtualOperatorConfig()
    p1 = vo.pack_virtual_operator(cfg, START, TARGET, 7)
    assert p1.shape == (vo.N_VO_P,)
    np.testing.assert_array_equal(p1, vo.pack_virtual_operator(cfg, START, TARGET, 7))
    p2 = vo.pack_virtual_operator(cfg, START, TARGET, 8)
    rt = slice(vo.VP_RT0, vo.VP_RT0 + vo.VO_DRAWS)
    assert not np.array_equal(p1[rt], p2[rt])
    # Lognormal reaction times around the median.
    many = np.concatenate([vo.pack_virtual_operator(cfg, START, TARGET, s)[rt] for s in range(200)])
    assert abs(np.median(many) - cfg.reaction_median_s) < 0.02


def test_presses_on_the_membrane_rise_then_stops_and_withdraws_after_the_puncture():
    felt = profile(1.0, 1.5)
    presses, modes, pos, vel = drive(STEADY, felt)
    assert len(presses) == 1
    rt = STEADY.reaction_median_s
    assert 8.0 + rt < presses[0] < 11.0, presses  # during the rise, after the reaction time
    i_drop = int(11.0 / DT)
    assert np.all(modes[:i_drop] <= vo.VM_CONTINUE)
    i_hold = np.flatnonzero(modes == vo.VM_HOLD)[0]
    assert 11.0 + rt - 0.01 < i_hold * DT < 11.0 + rt + 0.06
    assert np.all(vel[i_hold:] <= 0.0)  # no more advancing after the felt puncture
    assert modes[-1] == vo.VM_DONE
    assert pos[-1] == pytest.approx(pos[i_hold] - STEADY.withdraw_m, abs=1e-9)


def test_weber_masking_the_same_rise_on_a_larger_background_is_missed():
    # 0.3 N accelerating rise: felt on a 1 N background, not on a 6 N one (8 % of 6 N = 0.48 N).
    hit, _, _, _ = drive(dataclasses.replace(STEADY, late_press_prob=0.0), profile(1.0, 0.3))
    masked, modes, _, _ = drive(dataclasses.replace(STEADY, late_press_prob=0.0), profile(6.0, 0.3, drop_frac=0.3))
    assert len(hit) == 1 and 8.0 < hit[0] < 11.5
    assert masked == []
    assert modes[-1] in (vo.VM_HOLD, vo.VM_WITHDRAW, vo.VM_DONE)  # the puncture itself is still felt


def test_a_conservative_person_presses_earlier_on_the_rise():
    late, _, _, _ = drive(dataclasses.replace(STEADY, strategy=1.5), profile(1.0, 1.5))
    early, _, _, _ = drive(dataclasses.replace(STEADY, strategy=0.5), profile(1.0, 1.5))
    assert early[0] < late[0]


def test_puncture_without_a_press_gives_a_late_press_if_the_person_does_so():
    felt = profile(6.0, 0.3, drop_frac=0.3)
    late, _, _, _ = drive(STEADY, felt)
    assert len(late) == 1 and late[0] > 11.0  # an overshoot press, after the felt puncture
    none, _, _, _ = drive(dataclasses.replace(STEADY, late_press_prob=0.0), felt)
    assert none == []


def test_entry_and_steady_resistance_are_not_taken_for_the_membrane():
    t_end = 8.0
    felt = profile(1.0, 0.0, t_rise0=20.0, total_s=t_end)
    presses, modes, pos, _ = drive(STEADY, felt)
    assert presses == []
    assert modes[-1] == vo.VM_SEARCH
    assert pos[-1] > START + 0.5 * STEADY.speed_mps * t_end


def test_pauses_follow_the_drawn_lengths_and_do_not_trigger_anything():
    cfg = dataclasses.replace(STEADY, pause_s=0.5, motion_spread=0.0, move_s=1.0)
    felt = np.full(int(6.0 / DT), 0.1)
    presses, modes, pos, vel = drive(cfg, felt)
    moving = vel > 0
    # 1 s moves, 0.5 s pauses: two-thirds of the time moving.
    assert np.mean(moving) == pytest.approx(2 / 3, abs=0.01)
    assert presses == []


def test_wrapper_and_flat_functions_agree_and_make_operator_builds_it():
    felt = profile(1.5, 1.0)
    op = make_operator(OperatorConfig(policy="virtual", virtual=STEADY, virtual_seed=5, start_pos_m=START,
                                      target_pos_m=TARGET))
    assert isinstance(op, vo.VirtualOperator)
    p = vo.pack_virtual_operator(STEADY, START, TARGET, 5)
    s = vo.new_virtual_operator_state()
    vo.virtual_operator_reset(p, s)
    for f in felt[::7]:
        x, v = op.update(7 * DT, float(f), 0.05, 0.0)
        k = vo.virtual_operator_step(p, s, float(f), 0.05, 0.0, 7 * DT)
        assert (x, v, bool(k)) == (s[vo.VS_POS], s[vo.VS_VEL], op.pressed)
    np.testing.assert_array_equal(op.s, s)
    op.reset()
    assert op.s[vo.VS_POS] == START and op.mode == vo.VM_APPROACH and not op.pressed


@njit
def _compiled_loop(p, s, felt, dt_s, out_pos):
    n = 0
    for i in range(felt.shape[0]):
        n += vo.virtual_operator_step(p, s, felt[i], np.nan, 0.0, dt_s)
        out_pos[i] = s[vo.VS_POS]
    return n


def test_runs_inside_a_compiled_loop_like_the_wrapper():
    felt = profile(1.0, 1.5)
    p = vo.pack_virtual_operator(STEADY, START, TARGET, 3)
    s = vo.new_virtual_operator_state()
    vo.virtual_operator_reset(p, s)
    out = np.empty(len(felt))
    n = _compiled_loop(p, s, felt, DT, out)
    presses, _, pos, _ = drive(STEADY, felt, seed=3)
    assert n == len(presses) == 1
    np.testing.assert_array_equal(out, pos)


@hsettings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-50.0, 50.0) | st.just(math.nan), min_size=1, max_size=300),
       st.floats(1e-5, 0.01), st.integers(0, 2**31))
def test_finite_inputs_never_give_nan(forces, dt_s, seed):
    cfg = dataclasses.replace(vo.VirtualOperatorConfig(), contact_n=0.01, arm_s=0.0)
    p = vo.pack_virtual_operator(cfg, START, TARGET, seed)
    s = vo.new_virtual_operator_state()
    vo.virtual_operator_reset(p, s)
    for f in forces:
        k = vo.virtual_operator_step(p, s, f, 0.03, 0.0, dt_s)
        assert k in (0, 1)
        assert math.isfinite(s[vo.VS_POS]) and math.isfinite(s[vo.VS_VEL])
        assert math.isfinite(s[vo.VS_REF]) and math.isfinite(s[vo.VS_F])
        assert abs(s[vo.VS_VEL]) <= 0.010


def ramp_profile(background_n: float, slope_n_per_s: float, *, t_ramp0: float = 5.0, total_s: float = 26.0) -> np.ndarray:
    """Felt force per step (N): the `profile` entry to `background_n`, then from `t_ramp0` a steady
    rise of `slope_n_per_s` (friction growing with depth under tip+shaft feedback), no membrane."""
    t = np.arange(int(total_s / DT)) * DT
    f = profile(background_n, 0.0, t_rise0=1e9, total_s=total_s)
    f[t >= t_ramp0] += slope_n_per_s * (t[t >= t_ramp0] - t_ramp0)
    return f


def test_a_resistance_that_keeps_growing_is_taken_for_a_membrane_once_grown_past_the_criterion():
    # 1 N tissue, friction growing 0.4 N/s: its course is adapted to (no press on the fast
    # comparison), but once the felt force exceeds the remembered 1 N by growth_criterion x 1 N
    # (+ the absolute threshold) the person presses: a false positive under tip+shaft feedback.
    slope = 0.4
    cfg = dataclasses.replace(STEADY, growth_criterion=3.0)
    felt = ramp_profile(1.0, slope)
    presses, _, _, _ = drive(cfg, felt)
    op = vo.VirtualOperator(cfg, START, TARGET, 3)
    for f in felt[: int(5.0 / DT)]:
        op.update(DT, float(f), math.nan, 0.0)
    f0 = op.s[vo.VS_F0]  # the resistance remembered when the search was armed
    assert op.mode == vo.VM_SEARCH and f0 == pytest.approx(1.0, abs=0.1)
    crossing = 5.0 + (f0 + cfg.growth_criterion * f0 + STEADY.abs_threshold_n - 1.0) / slope
    rt = STEADY.reaction_median_s
    assert len(presses) == 1
    assert crossing + rt - 0.05 < presses[0] < crossing + rt + 0.1, (presses, crossing)
    # A larger criterion: presses later; growth it cannot reach within the trial: no press at all.
    later, _, _, _ = drive(dataclasses.replace(cfg, growth_criterion=6.0), felt)
    assert len(later) == 1 and later[0] > presses[0] + 4.0
    never, _, _, _ = drive(dataclasses.replace(cfg, growth_criterion=20.0), felt)
    assert never == []


def test_a_steady_resistance_is_not_pressed_on_however_long_the_search():
    # A flat felt force (tip feedback in homogeneous tissue) gives no growth to take for a membrane.
    presses, modes, _, _ = drive(dataclasses.replace(STEADY, urgency_s=1e9), profile(1.0, 0.0, t_rise0=1e9, total_s=25.0))
    assert presses == [] and modes[-1] == vo.VM_SEARCH


def test_conservative_and_long_searching_persons_press_on_less_growth():
    felt = ramp_profile(1.0, 0.4)
    base, _, _, _ = drive(STEADY, felt)
    conservative, _, _, _ = drive(dataclasses.replace(STEADY, strategy=0.5), felt)
    urgent, _, _, _ = drive(dataclasses.replace(STEADY, urgency_s=10.0), felt)
    assert conservative[0] < base[0] and urgent[0] < base[0]


def test_the_depth_stop_ends_the_insertion_like_a_felt_puncture():
    """At the target (the study's depth stop) a person who felt nothing holds, withdraws and is done."""
    op = vo.VirtualOperator(STEADY, START, TARGET, 4)
    modes, pos = [], []
    for _ in range(int(60.0 / DT)):
        x, _ = op.update(DT, 0.1, math.nan, 0.0)  # air-like force: no contact, no puncture, no press
        modes.append(op.mode)
        pos.append(x)
        if op.mode == vo.VM_DONE:
            break
    assert op.mode == vo.VM_DONE and not op.pressed and math.isnan(op.press_t_s)
    i_hold = modes.index(vo.VM_HOLD)
    assert pos[i_hold] <= TARGET + 1e-9 and pos[i_hold - 1] < TARGET
    assert modes.index(vo.VM_WITHDRAW) - i_hold == pytest.approx(STEADY.hold_s / DT, abs=2)
    assert pos[-1] == pytest.approx(pos[i_hold] - STEADY.withdraw_m)
