"""Study statistics of seed 001 §III-B from per-trial rows: rates, percentiles and scipy tests.

Input: rows (dicts) with at least participant, practice, state, feedback, membrane_depth_mm,
membrane_thickness_mm, alpha, outcome, time_to_membrane_s, pressing_velocity_mps. Only
scored (`state == "done"`), non-practice trials count. Per-participant ratios are computed
per cell, then summarised across participants (the paper's medians and percentiles, Fig. 11
and Tables I-II). Tests: Wilcoxon signed-rank paired per participant (tip vs tip+shaft),
chi-square on pooled success counts per alpha level (Fig. 12), Student's t-test (equal
variances) on pressing velocities, successful vs unsuccessful (Fig. 14, as in the paper).
"""

from __future__ import annotations

import math
import warnings
from collections import defaultdict

import numpy as np
from scipy import stats as ss

FEEDBACKS = ("tip", "tip+shaft")

# Seed 001 §III-B, Fig. 11-14 and Tables I-II (for printing beside ours).
PAPER = {
    "success_rate_median": {"tip": {"15": 83.3, "35": 83.3, "55": 50.0},
                            "tip+shaft": {"15": 66.6, "35": 50.0, "55": 0.0}},
    "wilcoxon_p": {"15": 0.71, "35": 0.0031, "55": 0.0014},
    "alpha_chi2_p": {"15": {"3": 0.13, "6": 0.12, "9": 0.033}, "35": {"3": 0.0054, "6": 0.0021, "9": 0.0054},
                     "55": {"3": 0.0095, "6": 0.0024, "9": 0.0054}},
    "false_positive": {"tip": {"15": (0, 0, 16), "35": (0, 0, 0), "55": (0, 0, 33)},
                       "tip+shaft": {"15": (0, 0, 17), "35": (33, 0, 99), "55": (83, 0, 100)}},
    "overshoot": {"tip": {"15": (0, 0, 67), "35": (0, 0, 49), "55": (0, 0, 50)},
                  "tip+shaft": {"15": (17, 0, 50), "35": (0, 0, 33), "55": (0, 0, 0)}},
    "time_to_membrane_wilcoxon_p": {"15": 0.17, "35": 2.02e-6, "55": 5.95e-6},
    "velocity_t_test_p": {"tip": {"15": 0.0092, "35": 0.0004, "55": 0.3300},
                          "tip+shaft": {"15": 0.0395, "35": 0.1544, "55": 0.6742}},
    "thickness_wilcoxon_p": 0.1343,
}


def key(x: float) -> str:
    """Level as a JSON key: 15.0 -> "15", 0.4 -> "0.4"."""
    return f"{float(x):g}"


def scored(rows: list[dict]) -> list[dict]:
    return [r for r in rows if r.get("state") == "done" and not r.get("practice")]


def percentiles(values, qs=(50.0, 25.0, 75.0)) -> list[float]:
    """numpy percentiles (linear interpolation) of finite values; NaNs when there are none."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return [math.nan] * len(qs)
    return [float(x) for x in np.percentile(v, qs)]


def participant_rates(rows: list[dict], outcome: str, by: tuple[str, ...]) -> dict[tuple, dict[str, float]]:
    """{cell: {participant: % of the participant's trials in the cell with `outcome`}}."""
    counts: dict[tuple, dict[str, list[int]]] = defaultdict(lambda: defaultdict(lambda: [0, 0]))
    for r in scored(rows):
        c = counts[tuple(r[f] for f in by)][r["participant"]]
        c[0] += r["outcome"] == outcome
        c[1] += 1
    return {cell: {p: 100.0 * k / n for p, (k, n) in per.items()} for cell, per in counts.items()}


def _paired(a: dict[str, float], b: dict[str, float]) -> tuple[list[float], list[float]]:
    ps = sorted(set(a) & set(b))
    return [a[p] for p in ps], [b[p] for p in ps]


def wilcoxon_p(x: list[float], y: list[float]) -> float:
    """Two-sided Wilcoxon signed-rank p (scipy defaults); NaN with < 2 pairs; 1.0 when all equal."""
    if len(x) < 2:
        return math.nan
    d = np.asarray(x, float) - np.asarray(y, float)
    if not np.any(d != 0):
        return 1.0  # no difference at all (scipy would warn and divide 0 by 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(ss.wilcoxon(x, y).pvalue)


def chi2_p(table: list[list[int]]) -> float:
    """scipy chi2_contingency p (Yates-corrected for 2x2); NaN if a row or column is empty."""
    t = np.asarray(table, dtype=float)
    if t.shape != (2, 2) or np.any(t.sum(axis=0) == 0) or np.any(t.sum(axis=1) == 0):
        return math.nan
    return float(ss.chi2_contingency(t).pvalue)


def t_test_p(x: list[float], y: list[float]) -> float:
    if len(x) < 2 or len(y) < 2:
        return math.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # identical samples: scipy warns, p is NaN/1
        return float(ss.ttest_ind(x, y).pvalue)


def _by_fd(rates: dict[tuple, dict[str, float]], qs) -> dict[str, dict[str, list[float]]]:
    out: dict[str, dict[str, list[float]]] = {}
    for (fb, depth), per in sorted(rates.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        out.setdefault(fb, {})[key(depth)] = percentiles(per.values(), qs)
    return out


def summarize(rows: list[dict]) -> dict:
    """Every statistic of the report, JSON-ready (percent for ratios, s, m/s)."""
    rows_s = scored(rows)
    depths = sorted({r["membrane_depth_mm"] for r in rows_s})
    alphas = sorted({r["alpha"] for r in rows_s})
    fd = ("feedback", "membrane_depth_mm")
    succ = participant_rates(rows, "success", fd)
    fp = participant_rates(rows, "false_positive", fd)
    ov = participant_rates(rows, "overshoot", fd)
    out: dict = {
        "n_participants": len({r["participant"] for r in rows_s}),
        "n_trials_scored": len(rows_s),
        "n_trials_aborted": sum(r.get("state") == "aborted" for r in rows),
        "score_sources": sorted({r.get("source") for r in rows_s if r.get("source")}),
        # Fig. 11: [median, p25, p75] of per-participant success rate (%)
        "success_rate": _by_fd(succ, (50.0, 25.0, 75.0)),
        # Tables I-II: [median, p5, p95] (%)
        "false_positive": _by_fd(fp, (50.0, 5.0, 95.0)),
        "overshoot": _by_fd(ov, (50.0, 5.0, 95.0)),
    }
    out["success_rate_median"] = {fb: {d: v[0] for d, v in per.items()} for fb, per in out["success_rate"].items()}
    out["false_positive_median"] = {fb: {d: v[0] for d, v in per.items()} for fb, per in out["false_positive"].items()}
    out["overshoot_median"] = {fb: {d: v[0] for d, v in per.items()} for fb, per in out["overshoot"].items()}
    out["wilcoxon_p"] = {key(d): wilcoxon_p(*_paired(succ.get(("tip", d), {}), succ.get(("tip+shaft", d), {})))
                         for d in depths}
    out["false_positive_wilcoxon_p"] = {
        key(d): wilcoxon_p(*_paired(fp.get(("tip", d), {}), fp.get(("tip+shaft", d), {}))) for d in depths}
    out["overshoot_wilcoxon_p"] = {
        key(d): wilcoxon_p(*_paired(ov.get(("tip", d), {}), ov.get(("tip+shaft", d), {}))) for d in depths}

    # Fig. 12: per depth x alpha, per-participant rates and a chi-square on pooled counts.
    succ_a = participant_rates(rows, "success", ("feedback", "membrane_depth_mm", "alpha"))
    fig12: dict = {}
    chi: dict = {}
    for d in depths:
        for a in alphas:
            for fb in FEEDBACKS:
                per = succ_a.get((fb, d, a))
                if per:
                    fig12.setdefault(fb, {}).setdefault(key(d), {})[key(a)] = percentiles(per.values())
            table = []
            for fb in FEEDBACKS:
                cell = [r for r in rows_s if r["feedback"] == fb and r["membrane_depth_mm"] == d and r["alpha"] == a]
                k = sum(r["outcome"] == "success" for r in cell)
                table.append([k, len(cell) - k])
            chi.setdefault(key(d), {})[key(a)] = chi2_p(table)
    out["success_rate_by_alpha"] = fig12
    out["alpha_chi2_p"] = chi

    # Thickness: paired per participant, all feedbacks and depths pooled (the paper's p = 0.1343).
    th = participant_rates(rows, "success", ("membrane_thickness_mm",))
    ths = sorted(k[0] for k in th)
    out["thickness_wilcoxon_p"] = wilcoxon_p(*_paired(th[(ths[0],)], th[(ths[-1],)])) if len(ths) == 2 else math.nan

    # Fig. 13: time to reach the membrane (C - B), per-participant medians, paired test.
    ttm: dict = defaultdict(lambda: defaultdict(list))
    for r in rows_s:
        v = r.get("time_to_membrane_s")
        if v is not None and math.isfinite(v):
            ttm[(r["feedback"], r["membrane_depth_mm"])][r["participant"]].append(v)
    ttm_pp = {cell: {p: float(np.median(v)) for p, v in per.items()} for cell, per in ttm.items()}
    # [median, p25, p75] over all trials of the cell (Fig. 13 pools trials).
    out["time_to_membrane_s"] = {
        fb: {key(d): percentiles([v for vs in ttm[(fb, d)].values() for v in vs]) for d in depths if (fb, d) in ttm}
        for fb in FEEDBACKS}
    out["time_to_membrane_wilcoxon_p"] = {
        key(d): wilcoxon_p(*_paired(ttm_pp.get(("tip", d), {}), ttm_pp.get(("tip+shaft", d), {}))) for d in depths}

    # Fig. 14: pressing velocity (eq. 22), successful vs unsuccessful, mean and std, t-test.
    vel: dict = {}
    vp: dict = {}
    for fb in FEEDBACKS:
        for d in depths:
            groups = {"success": [], "unsuccessful": []}
            for r in rows_s:
                v = r.get("pressing_velocity_mps")
                if r["feedback"] == fb and r["membrane_depth_mm"] == d and v is not None and math.isfinite(v):
                    groups["success" if r["outcome"] == "success" else "unsuccessful"].append(v)
            vel.setdefault(fb, {})[key(d)] = {
                g: {"n": len(v), "mean_mps": float(np.mean(v)) if v else math.nan,
                    "std_mps": float(np.std(v, ddof=1)) if len(v) > 1 else math.nan}
                for g, v in groups.items()}
            vp.setdefault(fb, {})[key(d)] = t_test_p(groups["success"], groups["unsuccessful"])
    out["pressing_velocity"] = vel
    out["velocity_t_test_p"] = vp
    out["paper"] = PAPER
    return out
