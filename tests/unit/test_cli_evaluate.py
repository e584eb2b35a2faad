"""Detector scoring: truth events from the simulation's membrane state, windows, greedy one-to-one matching."""

from __future__ import annotations

import numpy as np

from backend.estimation.cli_evaluate import detector_scores, match, random_settings, truth_events
from backend.types import SAMPLE_DTYPE


def _rows(states):
    rows = np.zeros(len(states), SAMPLE_DTYPE)
    rows["seq"] = np.arange(1, len(states) + 1)
    rows["true_membrane_state"] = states
    return rows


def test_truth_contact_is_the_first_tenting_sample_and_puncture_the_rupture_sample():
    # intact x3, tenting x3, backed off x2, tenting again x2, ruptured x2
    rows = _rows([0, 0, 0, 1, 1, 1, 0, 0, 1, 1, 2, 2])
    t = truth_events(rows, grace_samples=1)
    contact, contact_end = t["membrane_contact"]
    assert contact.tolist() == [4, 9]  # seq of each tenting episode's first sample
    assert contact_end.tolist() == [7 + 1, 11 + 1]  # the episode's end (backing off / rupture) + grace
    assert t["puncture"][0].tolist() == [11]


def test_match_is_one_to_one_within_the_window():
    tp, fp, lat = match(np.array([100, 200]), np.array([150, 260]), np.array([90, 101, 102, 230, 300]))
    assert (tp, fp, lat) == (2, 3, [1, 30])  # 90 before, 102 a duplicate, 300 after the window: false positives
    assert match(np.array([100]), np.array([110]), np.array([], dtype=np.int64)) == (0, 0, [])


def test_scores_pool_runs():
    runs = [{"puncture": (1, 1, 0, [1.0]), "membrane_contact": (1, 1, 1, [500.0])},
            {"puncture": (1, 0, 1, []), "membrane_contact": (0, 0, 0, [])}]
    s = detector_scores(runs)
    assert s["puncture"] == {"recall": 0.5, "precision": 0.5, "latency_ms_p50": 1.0, "latency_ms_p95": 1.0,
                             "events": 2}
    assert s["membrane_contact"]["precision"] == 0.5 and s["membrane_contact"]["recall"] == 1.0
    assert set(s) == {"puncture", "membrane_contact"}


def test_random_settings_are_per_run_and_validate():
    a, b = random_settings(1, 3), random_settings(1, 3)
    assert a.tissue.membranes[0].depth_m == b.tissue.membranes[0].depth_m
    assert a.tissue.membranes[0].depth_m != random_settings(1, 4).tissue.membranes[0].depth_m
    a.tissue.validate()
    a.operator.validate()
    assert a.operator.start_pos_m < a.tissue.surface_pos_m  # each run starts just above the surface
