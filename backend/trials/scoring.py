"""Score one trial from its time series and presses (seed 001 §II-D, Fig. 7a events A-E).

Pure: numpy arrays in, a frozen TrialScore out; no clock, no I/O. Events:
A motion in air, B tissue entry, C membrane contact, E puncture. Outcome from the first
press: success if in [C, E), false positive if before C (or C never happened), overshoot
if at/after E, miss if there was no press. Time to reach the membrane is C - B, pressing
velocity v = (p(E) - p(C)) / (t(E) - t(C)) (seed 001 eq. 22).

Ground truth: the simulation's truth columns (`true_layer`, `true_membrane_state`) when
present ("simulation-truth"); otherwise the phase tracker's events computed causally
from the measured coaxial tip force ("tip-force-events": B = phase I, C = membrane-contact,
E = post-puncture; see backend/estimation/phases.py — its C lags true contact by the
0.1 N rise it needs).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from backend.types import Phase

SOURCE_TRUTH = "simulation-truth"
SOURCE_TIP_FORCE = "tip-force-events"
SOURCES = (SOURCE_TRUTH, SOURCE_TIP_FORCE)
OUTCOMES = ("success", "false_positive", "overshoot", "miss")
MOTION_VEL_MPS = 0.0005  # forward speed that counts as "moving" for event A (0.5 mm/s)
REQUIRED = ("t_s", "pos_m", "vel_mps", "tip_depth_m", "tip_force_n", "hand_force_n")
MEMBRANE_TENTING, MEMBRANE_RUPTURED = 1, 2  # values of true_membrane_state (plant/tissue.py)


class ScoringError(ValueError):
    """The time series cannot be scored (missing columns, empty, wrong source)."""


@dataclass(frozen=True, slots=True)
class TrialScore:
    """Events (loop time s, tip depth m; NaN = did not happen), outcome and derived measures."""

    source: str
    outcome: str
    t_a_s: float
    depth_a_m: float
    t_b_s: float
    depth_b_m: float
    t_c_s: float
    depth_c_m: float
    t_e_s: float
    depth_e_m: float
    press_t_s: tuple[float, ...]
    press_depth_m: tuple[float, ...]
    time_to_membrane_s: float  # C - B
    pressing_velocity_mps: float  # eq. 22
    peak_tip_force_n: float
    peak_hand_force_n: float  # largest |F_h|
    overshoot_depth_m: float  # deepest tip depth after E minus the depth at E

    def as_dict(self) -> dict:
        d = asdict(self)
        d["press_t_s"] = list(self.press_t_s)
        d["press_depth_m"] = list(self.press_depth_m)
        return d


def _first(mask: np.ndarray, start: int = 0) -> int:
    """Index of the first True at or after `start`, or -1."""
    if start < 0 or start >= mask.shape[0]:
        return -1
    hits = np.flatnonzero(mask[start:])
    return int(hits[0]) + start if hits.size else -1


def choose_source(samples: np.ndarray, source: str = "auto") -> str:
    names = samples.dtype.names or ()
    has_truth = "true_layer" in names and "true_membrane_state" in names
    if source == "auto":
        # Hardware rows carry the truth columns too, filled with their defaults (-1 / 0 throughout).
        if has_truth and bool(np.any(samples["true_layer"] != -1)):
            return SOURCE_TRUTH
        source = SOURCE_TIP_FORCE
    if source == SOURCE_TRUTH and not has_truth:
        raise ScoringError("source: simulation-truth needs the true_layer and true_membrane_state columns")
    if source == SOURCE_TIP_FORCE and "phase" not in names:
        raise ScoringError("source: tip-force-events needs the phase column")
    if source not in SOURCES:
        raise ScoringError(f"source: must be 'auto' or one of {', '.join(SOURCES)}, got {source!r}")
    return source


def outcome_of(first_press_t_s: float, t_c_s: float, t_e_s: float) -> str:
    """Seed 001 §II-D: success iff the first press falls in [C, E). NaN times = did not happen."""
    if math.isnan(first_press_t_s):
        return "miss"
    if math.isnan(t_c_s) or first_press_t_s < t_c_s:
        return "false_positive"
    if not math.isnan(t_e_s) and first_press_t_s >= t_e_s:
        return "overshoot"
    return "success"


def score_trial(samples: np.ndarray, press_t_s, press_depth_m=None, *, source: str = "auto") -> TrialScore:
    """Score one trial.

    samples: structured array of shape (n,), time-ordered, with fields REQUIRED, plus
    `true_layer`/`true_membrane_state` (simulation truth) and/or `phase` (Phase codes).
    press_t_s: loop times (s) of the presses during the trial; press_depth_m: tip depth (m)
    the loop recorded at each press (looked up in `samples` when omitted).
    """
    names = samples.dtype.names or ()
    missing = [c for c in REQUIRED if c not in names]
    if missing:
        raise ScoringError(f"samples.{missing[0]}: missing column")
    if samples.shape[0] == 0:
        raise ScoringError("samples: empty time series")
    src = choose_source(samples, source)
    t = samples["t_s"]
    depth = samples["tip_depth_m"]
    pos = samples["pos_m"]

    a = _first((samples["vel_mps"] > MOTION_VEL_MPS) & (depth <= 0.0))
    if src == SOURCE_TRUTH:
        layer = samples["true_layer"]
        mem = samples["true_membrane_state"]
        b = _first(layer != -1, max(a, 0))
        c = _first(mem >= MEMBRANE_TENTING, b) if b >= 0 else -1
        e = _first(mem >= MEMBRANE_RUPTURED, c) if c >= 0 else -1
    else:
        ph = samples["phase"]
        b = _first(ph != Phase.AIR, max(a, 0))
        c = _first(ph == Phase.MEMBRANE_CONTACT, b) if b >= 0 else -1
        e = _first(ph == Phase.POST_PUNCTURE, c) if c >= 0 else -1

    def at(i: int, col: np.ndarray) -> float:
        return float(col[i]) if i >= 0 else math.nan

    presses = tuple(sorted(float(p) for p in press_t_s))
    if press_depth_m is None:
        idx = np.clip(np.searchsorted(t, presses), 0, t.shape[0] - 1)
        press_depth = tuple(float(depth[i]) for i in idx)
    else:
        order = np.argsort(np.asarray(press_t_s, dtype=float), kind="stable")
        press_depth = tuple(float(np.asarray(press_depth_m, dtype=float)[i]) for i in order)
    t_b, t_c, t_e = at(b, t), at(c, t), at(e, t)
    first = presses[0] if presses else math.nan
    vel = math.nan
    if c >= 0 and e >= 0 and t_e > t_c:
        vel = (float(pos[e]) - float(pos[c])) / (t_e - t_c)  # seed 001 eq. 22
    overshoot = math.nan
    if e >= 0:
        overshoot = max(0.0, float(np.max(depth[e:])) - float(depth[e]))
    return TrialScore(
        source=src, outcome=outcome_of(first, t_c, t_e),
        t_a_s=at(a, t), depth_a_m=at(a, depth), t_b_s=t_b, depth_b_m=at(b, depth),
        t_c_s=t_c, depth_c_m=at(c, depth), t_e_s=t_e, depth_e_m=at(e, depth),
        press_t_s=presses, press_depth_m=press_depth,
        time_to_membrane_s=t_c - t_b,
        pressing_velocity_mps=vel,
        peak_tip_force_n=float(np.max(samples["tip_force_n"])),
        peak_hand_force_n=float(np.max(np.abs(samples["hand_force_n"]))),
        overshoot_depth_m=overshoot,
    )
