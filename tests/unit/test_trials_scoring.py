"""backend/trials/scoring.py on synthetic traces with known events, outcomes and eq. 22 velocity."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backend.trials.scoring import (
    SOURCE_TIP_FORCE, SOURCE_TRUTH, ScoringError, outcome_of, score_trial,
)
from backend.types import SAMPLE_DTYPE, Phase

DT = 0.001
SPEED = 0.002  # m/s
T_MOVE = 0.5  # s: motion starts
DEPTH0 = -0.005  # tip 5 mm above the surface
MEM_DEPTH = 0.035
TENT = 0.0014  # tenting travel until rupture (0.35 N / 250 N/m)
STOP_DEPTH = 0.040
# Known event times of the synthetic insertion
T_B = T_MOVE + (0.0 - DEPTH0) / SPEED  # 3.0 s
T_C = T_MOVE + (MEM_DEPTH - DEPTH0) / SPEED  # 20.5 s
T_E = T_MOVE + (MEM_DEPTH + TENT - DEPTH0) / SPEED  # 21.2 s
T_STOP = T_MOVE + (STOP_DEPTH - DEPTH0) / SPEED  # 23.0 s


def trace(*, truth: bool = True, phases: bool = True, lag_c_s: float = 0.1) -> np.ndarray:
    t = np.arange(0.0, 25.0, DT)
    depth = np.clip(DEPTH0 + SPEED * np.clip(t - T_MOVE, 0.0, None), None, STOP_DEPTH)
    s = np.zeros(t.shape[0], dtype=SAMPLE_DTYPE)
    s["t_s"] = t
    s["seq"] = np.arange(t.shape[0]) + 1
    s["tip_depth_m"] = depth
    s["pos_m"] = depth + 0.020
    s["vel_mps"] = np.where((t >= T_MOVE) & (t < T_STOP), SPEED, 0.0)
    tent = (depth > MEM_DEPTH) & (t < T_E)
    s["tip_force_n"] = np.where(depth > 0, 0.16, 0.0) + np.where(tent, 250.0 * (depth - MEM_DEPTH), 0.0)
    s["hand_force_n"] = -0.5 - 6.0 * s["tip_force_n"]
    if truth:
        s["true_layer"] = np.where(depth <= 0, -1, 0)
        s["true_membrane_state"] = np.where(t >= T_E, 2, np.where(depth > MEM_DEPTH, 1, 0))
    else:
        s["true_layer"] = -1
        s["true_membrane_state"] = 0
    if phases:
        ph = np.full(t.shape[0], Phase.AIR)
        ph[depth > 0] = Phase.II
        ph[(t >= T_C + lag_c_s) & (t < T_E + 0.02)] = Phase.MEMBRANE_CONTACT
        ph[t >= T_E + 0.02] = Phase.POST_PUNCTURE
        s["phase"] = ph
    return s


def test_events_and_measures_from_simulation_truth():
    sc = score_trial(trace(), [21.0])
    assert sc.source == SOURCE_TRUTH
    assert sc.t_a_s == pytest.approx(T_MOVE, abs=1.5 * DT)
    assert sc.t_b_s == pytest.approx(T_B, abs=1.5 * DT) and sc.depth_b_m == pytest.approx(0.0, abs=1.5 * SPEED * DT)
    assert sc.t_c_s == pytest.approx(T_C, abs=1.5 * DT) and sc.depth_c_m == pytest.approx(MEM_DEPTH, abs=1.5 * SPEED * DT)
    assert sc.t_e_s == pytest.approx(T_E, abs=1.5 * DT)
    assert sc.time_to_membrane_s == pytest.approx(T_C - T_B, abs=2.5 * DT)
    assert sc.pressing_velocity_mps == pytest.approx(SPEED, rel=1e-6)  # eq. 22 on constant speed
    assert sc.overshoot_depth_m == pytest.approx(STOP_DEPTH - (MEM_DEPTH + TENT), abs=1.5 * SPEED * DT)
    assert sc.peak_tip_force_n == pytest.approx(0.16 + 0.35, abs=250.0 * SPEED * DT + 1e-9)
    assert sc.peak_hand_force_n == pytest.approx(0.5 + 6.0 * sc.peak_tip_force_n, rel=1e-9)
    assert sc.outcome == "success"
    assert sc.press_depth_m[0] == pytest.approx(DEPTH0 + SPEED * (21.0 - T_MOVE), abs=1.5 * SPEED * DT)


@pytest.mark.parametrize("presses, outcome", [
    ([], "miss"),
    ([10.0], "false_positive"),
    ([T_C - 0.01], "false_positive"),
    ([T_C + 0.002], "success"),
    ([T_E - 0.002], "success"),
    ([T_E + 0.002], "overshoot"),
    ([24.0], "overshoot"),
    ([21.0, 10.0], "false_positive"),  # the first press counts, whatever the order given
    ([21.0, 24.0], "success"),
])
def test_outcome_from_first_press(presses, outcome):
    assert score_trial(trace(), presses).outcome == outcome


def test_tip_force_events_source_when_no_truth():
    sc = score_trial(trace(truth=False), [T_C + 0.05])
    assert sc.source == SOURCE_TIP_FORCE
    assert sc.t_c_s == pytest.approx(T_C + 0.1, abs=1.5 * DT)  # the tracker's detection lag
    assert sc.t_e_s == pytest.approx(T_E + 0.02, abs=1.5 * DT)
    # the same press is early by the detector's account: which source was used matters
    assert sc.outcome == "false_positive"
    assert score_trial(trace(), [T_C + 0.05]).outcome == "success"


def test_forced_source_and_missing_columns():
    assert score_trial(trace(), [], source=SOURCE_TIP_FORCE).source == SOURCE_TIP_FORCE
    s = trace()
    no_phase = np.zeros(s.shape[0], dtype=[(n, s.dtype[n]) for n in s.dtype.names if n != "phase"])
    for n in no_phase.dtype.names:
        no_phase[n] = s[n]
    with pytest.raises(ScoringError, match="phase column"):
        score_trial(no_phase, [], source=SOURCE_TIP_FORCE)
    with pytest.raises(ScoringError, match="source"):
        score_trial(s, [], source="guess")
    with pytest.raises(ScoringError, match="empty"):
        score_trial(s[:0], [])
    bad = np.zeros(3, dtype=[("t_s", "f8")])
    with pytest.raises(ScoringError, match="samples.pos_m"):
        score_trial(bad, [])


def test_never_reaches_membrane():
    s = trace()
    short = s[s["t_s"] < T_C - 1.0]
    sc = score_trial(short, [T_C - 2.0])
    assert math.isnan(sc.t_c_s) and math.isnan(sc.t_e_s)
    assert math.isnan(sc.time_to_membrane_s) and math.isnan(sc.pressing_velocity_mps)
    assert math.isnan(sc.overshoot_depth_m)
    assert sc.outcome == "false_positive"
    assert score_trial(short, []).outcome == "miss"


def test_contact_without_puncture_press_after_contact_is_success():
    assert outcome_of(5.0, 4.0, math.nan) == "success"
    assert outcome_of(math.nan, 4.0, 5.0) == "miss"


def test_score_is_json_ready():
    d = score_trial(trace(), [21.0]).as_dict()
    assert d["outcome"] == "success" and d["press_t_s"] == [21.0]
