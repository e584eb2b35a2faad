"""backend/trials/stats.py against direct numpy/scipy computations on known study data."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as ss

from backend.trials.protocol import load_protocol, make_schedule
from backend.trials.stats import chi2_p, percentiles, summarize, wilcoxon_p

P_SUCCESS = {("tip", 15.0): 0.8, ("tip", 35.0): 0.8, ("tip", 55.0): 0.6,
             ("tip+shaft", 15.0): 0.7, ("tip+shaft", 35.0): 0.4, ("tip+shaft", 55.0): 0.1}


def study_rows(n_participants: int = 11, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    proto = load_protocol("seed001")
    rows = []
    for p in range(n_participants):
        for t in make_schedule(proto, 100 + p):
            c = t.condition
            u = rng.random()
            ps = P_SUCCESS[(c.feedback, c.membrane_depth_mm)]
            outcome = ("success" if u < ps else "false_positive" if u < ps + (1 - ps) * 0.6
                       else "overshoot" if u < ps + (1 - ps) * 0.9 else "miss")
            rows.append(dict(participant=f"P{p:02d}", practice=False, state="done", **c.as_dict(),
                             outcome=outcome, source="simulation-truth",
                             time_to_membrane_s=c.membrane_depth_mm / 2.0 * (1.3 if c.feedback == "tip+shaft" else 1.0)
                             + rng.normal(0, 1.0),
                             pressing_velocity_mps=(0.0015 if outcome == "success" else 0.0025) + rng.normal(0, 5e-4)))
    return rows


@pytest.fixture(scope="module")
def rows():
    return study_rows()


@pytest.fixture(scope="module")
def summary(rows):
    return summarize(rows)


def _rates(rows, fb, depth, outcome="success", alpha=None):
    out = []
    for p in sorted({r["participant"] for r in rows}):
        cell = [r for r in rows if r["participant"] == p and r["feedback"] == fb and r["membrane_depth_mm"] == depth
                and (alpha is None or r["alpha"] == alpha)]
        out.append(100.0 * sum(r["outcome"] == outcome for r in cell) / len(cell))
    return np.array(out)


@pytest.mark.parametrize("depth", [15.0, 35.0, 55.0])
def test_success_rate_percentiles_and_wilcoxon_match_scipy(rows, summary, depth):
    d = f"{depth:g}"
    tip, ts = _rates(rows, "tip", depth), _rates(rows, "tip+shaft", depth)
    assert summary["success_rate"]["tip"][d] == pytest.approx(list(np.percentile(tip, [50, 25, 75])))
    assert summary["success_rate_median"]["tip+shaft"][d] == pytest.approx(np.median(ts))
    expected = ss.wilcoxon(tip, ts).pvalue if np.any(tip != ts) else 1.0
    assert summary["wilcoxon_p"][d] == pytest.approx(expected)


@pytest.mark.parametrize("depth", [15.0, 55.0])
def test_false_positive_and_overshoot_tables(rows, summary, depth):
    d = f"{depth:g}"
    fp = _rates(rows, "tip+shaft", depth, "false_positive")
    assert summary["false_positive"]["tip+shaft"][d] == pytest.approx(list(np.percentile(fp, [50, 5, 95])))
    ov = _rates(rows, "tip", depth, "overshoot")
    assert summary["overshoot"]["tip"][d] == pytest.approx(list(np.percentile(ov, [50, 5, 95])))


def test_alpha_chi_square_matches_scipy(rows, summary):
    for depth in (15.0, 35.0, 55.0):
        for alpha in (3.0, 6.0, 9.0):
            table = []
            for fb in ("tip", "tip+shaft"):
                cell = [r for r in rows if r["feedback"] == fb and r["membrane_depth_mm"] == depth and r["alpha"] == alpha]
                k = sum(r["outcome"] == "success" for r in cell)
                table.append([k, len(cell) - k])
            assert summary["alpha_chi2_p"][f"{depth:g}"][f"{alpha:g}"] == pytest.approx(
                ss.chi2_contingency(np.array(table)).pvalue)
            # Fig. 12 cells: 2 trials per participant (two thicknesses)
            med = np.median(_rates(rows, "tip", depth, alpha=alpha))
            assert summary["success_rate_by_alpha"]["tip"][f"{depth:g}"][f"{alpha:g}"][0] == pytest.approx(med)


def test_velocity_t_test_matches_scipy(rows, summary):
    for fb in ("tip", "tip+shaft"):
        for depth in (15.0, 35.0, 55.0):
            cell = [r for r in rows if r["feedback"] == fb and r["membrane_depth_mm"] == depth]
            s = [r["pressing_velocity_mps"] for r in cell if r["outcome"] == "success"]
            u = [r["pressing_velocity_mps"] for r in cell if r["outcome"] != "success"]
            got = summary["pressing_velocity"][fb][f"{depth:g}"]
            assert got["success"]["mean_mps"] == pytest.approx(np.mean(s))
            assert got["unsuccessful"]["std_mps"] == pytest.approx(np.std(u, ddof=1))
            assert summary["velocity_t_test_p"][fb][f"{depth:g}"] == pytest.approx(ss.ttest_ind(s, u).pvalue)
    # the synthetic data were built with slower successful presses: the test must see it at 15 mm tip
    assert summary["velocity_t_test_p"]["tip"]["15"] < 0.05


def test_time_to_membrane_and_thickness(rows, summary):
    for depth in (15.0, 35.0, 55.0):
        d = f"{depth:g}"
        per = {}
        for fb in ("tip", "tip+shaft"):
            cell = [r for r in rows if r["feedback"] == fb and r["membrane_depth_mm"] == depth]
            vals = [r["time_to_membrane_s"] for r in cell]
            assert summary["time_to_membrane_s"][fb][d] == pytest.approx(list(np.percentile(vals, [50, 25, 75])))
            per[fb] = [np.median([r["time_to_membrane_s"] for r in cell if r["participant"] == p])
                       for p in sorted({r["participant"] for r in rows})]
        assert summary["time_to_membrane_wilcoxon_p"][d] == pytest.approx(ss.wilcoxon(per["tip"], per["tip+shaft"]).pvalue)
    # grows with depth (built so)
    tt = summary["time_to_membrane_s"]["tip"]
    assert tt["15"][0] < tt["35"][0] < tt["55"][0]
    a = [100.0 * sum(r["outcome"] == "success" for r in rows if r["participant"] == p and r["membrane_thickness_mm"] == th) / 18
         for th in (0.4, 0.8) for p in sorted({r["participant"] for r in rows})]
    assert summary["thickness_wilcoxon_p"] == pytest.approx(ss.wilcoxon(a[:11], a[11:]).pvalue)


def test_practice_aborted_and_unscored_rows_are_excluded():
    rows = study_rows(3, seed=1)
    extra = [dict(rows[0], practice=True, outcome="miss"), dict(rows[1], state="aborted", outcome="miss")]
    s = summarize(rows + extra)
    assert s["n_trials_scored"] == len(rows) and s["n_trials_aborted"] == 1
    assert s["success_rate"] == summarize(rows)["success_rate"]


def test_hand_computed_small_case():
    # two participants, one cell each: P0 2/3 success, P1 1/3 -> median 50 %
    rows = []
    for p, outs in (("P0", ["success", "success", "miss"]), ("P1", ["success", "overshoot", "false_positive"])):
        for o in outs:
            rows.append(dict(participant=p, practice=False, state="done", feedback="tip", membrane_thickness_mm=0.8,
                             membrane_depth_mm=35.0, alpha=6.0, outcome=o, time_to_membrane_s=math.nan,
                             pressing_velocity_mps=math.nan))
    s = summarize(rows)
    assert s["success_rate_median"]["tip"]["35"] == pytest.approx(50.0)
    assert s["false_positive"]["tip"]["35"][0] == pytest.approx(100 / 6)
    assert math.isnan(s["wilcoxon_p"]["35"])  # no tip+shaft pairs


def test_helpers_edge_cases():
    assert wilcoxon_p([1.0, 2.0], [1.0, 2.0]) == 1.0
    assert math.isnan(wilcoxon_p([1.0], [2.0]))
    assert math.isnan(chi2_p([[0, 0], [3, 4]]))
    assert all(math.isnan(x) for x in percentiles([math.nan, None]))
