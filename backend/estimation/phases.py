"""Causal insertion-phase tracker from measured tip and shaft forces and velocity (no look-ahead, takes dt_s).

Phases: air -> I (tip in contact, before the first puncture) -> II (inside: the shaft is in
contact, or the tip force dropped at a surface puncture) with the layered phantom's
membrane-contact (tip force rising above its cutting baseline) and post-puncture (the
tip-force drop at rupture, held for `post_hold_s`) -> III (tip exited the far side: tip force
~0 for `exit_dwell_s` while advancing with the shaft still in tissue, seed 000 phase III).
Each transition records `evidence`: the triggering statistic over its threshold (>= 1).

The tracker is `tracker_update` on flat float64 arrays (numba-compiled): params from
`pack_detector`, state from `new_detector_state` (layout shared with detectors.py, whose
`detector_update` calls it). `PhaseTracker` is a thin wrapper over the same function.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from backend._jit import njit
from backend.config import ConfigError
from backend.types import Phase


@dataclass(frozen=True, slots=True)
class PhaseConfig:
    tip_contact_n: float = 0.04  # ~10x the tip sensor noise RMSE (4.2 mN)
    shaft_contact_n: float = 0.12  # ~4x the shaft sensor noise RMSE (30 mN)
    membrane_rise_n: float = 0.10  # tip force above the cutting baseline
    puncture_drop_fraction: float = 0.5  # fraction of (peak - baseline) the tip force must lose
    # A rupture drops the tip force within ~1 ms; stalls, stops and backing off take tens of ms
    # or more. The fall is measured from an envelope that follows the tip force up at once and
    # down at most this fast, so only a fall faster than it (e.g. 0.3 N in < 60 ms) is a rupture,
    # however long the force plateaued before it (a hand-held needle stalls while tenting).
    puncture_release_n_per_s: float = 5.0
    backoff_dwell_s: float = 0.1  # membrane contact ends only after this long back at the cutting level
    baseline_tau_s: float = 3.0
    smooth_tau_s: float = 0.002
    post_hold_s: float = 0.5
    air_dwell_s: float = 0.1  # forces must stay low this long before "air" (stick-slip at entry)
    surface_peak_min_n: float = 0.15  # phase I: a tip-force peak this high that then halves = surface puncture
    exit_tip_n: float = 0.01  # ~10x the smoothed tip noise (4.2 mN * sqrt(dt / 2 tau))
    exit_dwell_s: float = 0.05  # longer than a stiff membrane's tenting onset (250 N/m at 2 mm/s: 40 ms to 0.01 N)
    exit_min_vel_mps: float = 0.0005  # a stopped needle also has zero tip force: exits need advance


    def validate(self, name: str = "phases") -> "PhaseConfig":
        for f in ("tip_contact_n", "shaft_contact_n", "membrane_rise_n", "surface_peak_min_n"):
            v = getattr(self, f)
            if not (math.isfinite(v) and v > 0.0):  # thresholds divide the evidence
                raise ConfigError(f"{name}.{f}: must be a finite number > 0")
        for f in ("puncture_release_n_per_s", "backoff_dwell_s", "baseline_tau_s", "smooth_tau_s", "post_hold_s",
                  "air_dwell_s", "exit_tip_n", "exit_dwell_s", "exit_min_vel_mps"):
            v = getattr(self, f)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"{name}.{f}: must be a finite number >= 0")
        if not 0.0 < self.puncture_drop_fraction <= 1.0:
            raise ConfigError(f"{name}.puncture_drop_fraction: must be in (0, 1]")
        return self


_AIR, _I, _II, _III = int(Phase.AIR), int(Phase.I), int(Phase.II), int(Phase.III)
_MEMB, _POST = int(Phase.MEMBRANE_CONTACT), int(Phase.POST_PUNCTURE)
PHASES = tuple(Phase(i) for i in range(len(Phase)))  # code -> Phase without the enum's lookup

# Parameters (p[...]): the PhaseConfig fields.
DP_TIP_CONTACT, DP_SHAFT_CONTACT, DP_MEMBRANE_RISE, DP_DROP_FRACTION, DP_RELEASE = 0, 1, 2, 3, 4
DP_BACKOFF_DWELL, DP_BASELINE_TAU, DP_SMOOTH_TAU, DP_POST_HOLD, DP_AIR_DWELL = 5, 6, 7, 8, 9
DP_SURFACE_PEAK_MIN, DP_EXIT_TIP, DP_EXIT_DWELL, DP_EXIT_MIN_VEL = 10, 11, 12, 13
N_DET_P = 14
_P_FIELDS = ("tip_contact_n", "shaft_contact_n", "membrane_rise_n", "puncture_drop_fraction",
             "puncture_release_n_per_s", "backoff_dwell_s", "baseline_tau_s", "smooth_tau_s", "post_hold_s",
             "air_dwell_s", "surface_peak_min_n", "exit_tip_n", "exit_dwell_s", "exit_min_vel_mps")
# State (s[...]), shared by the tracker and the detector (detectors.py): the phase code; the
# detector's outputs of the last update (changed 0.0/1.0, EventKind code or 0, confidence); the
# tracker's smoothed tip/shaft force, cutting baseline, peak and release envelope (N), its
# timers (s) and the evidence of the last transition (triggering statistic / threshold).
DS_PHASE, DS_CHANGED, DS_EVENT, DS_CONFIDENCE = 0, 1, 2, 3
DS_TIP_F, DS_SHAFT_F, DS_BASELINE, DS_PEAK, DS_ENV = 4, 5, 6, 7, 8
DS_HOLD, DS_LOW, DS_EXIT, DS_EVIDENCE = 9, 10, 11, 12
N_DET_S = 13


def pack_detector(cfg: PhaseConfig) -> np.ndarray:
    """Params (N_DET_P,) from a validated PhaseConfig (thresholds N, times s, speeds m/s)."""
    cfg.validate()
    return np.array([float(getattr(cfg, f)) for f in _P_FIELDS])


def new_detector_state() -> np.ndarray:
    """State (N_DET_S,) in air; `detector_reset` puts it back."""
    return np.zeros(N_DET_S)


@njit
def detector_reset(p, s):
    """Air, nothing smoothed, no event."""
    s[:] = 0.0
    s[DS_PHASE] = _AIR


@njit(inline=True)
def _inside(ph):
    return ph == _II or ph == _MEMB or ph == _POST


@njit(inline=True)
def tracker_update(p, s, tip_force_n, shaft_force_n, vel_mps, dt_s):
    """Feed one sample of measured forces (N) and velocity (m/s, + = insertion); returns the Phase code."""
    a = dt_s / (dt_s + p[DP_SMOOTH_TAU])
    tip = s[DS_TIP_F] + a * (tip_force_n - s[DS_TIP_F])
    shaft = s[DS_SHAFT_F] + a * (abs(shaft_force_n) - s[DS_SHAFT_F])
    s[DS_TIP_F] = tip
    s[DS_SHAFT_F] = shaft
    env = s[DS_ENV] - p[DP_RELEASE] * dt_s
    env = tip if tip > env else env
    s[DS_ENV] = env
    tip_contact = p[DP_TIP_CONTACT]
    shaft_contact = p[DP_SHAFT_CONTACT]
    rise = p[DP_MEMBRANE_RISE]
    advancing = vel_mps > p[DP_EXIT_MIN_VEL]
    low = tip < 0.5 * tip_contact and shaft < 0.5 * shaft_contact
    prev = int(s[DS_PHASE])
    ph = prev
    if ph == _AIR:
        if tip > tip_contact:
            ph = _I
            s[DS_PEAK] = tip
            s[DS_EVIDENCE] = tip / tip_contact
    elif low:
        s[DS_LOW] += dt_s
        if s[DS_LOW] >= p[DP_AIR_DWELL]:
            ph = _AIR
    elif ph == _I:
        if tip > s[DS_PEAK]:
            s[DS_PEAK] = tip
        peak = s[DS_PEAK]
        if peak > p[DP_SURFACE_PEAK_MIN] and tip < env - p[DP_DROP_FRACTION] * peak:
            ph = _POST  # the surface tore: a puncture, then inside
            s[DS_EVIDENCE] = peak / p[DP_SURFACE_PEAK_MIN]
            s[DS_BASELINE] = tip
            s[DS_HOLD] = 0.0
        elif shaft > shaft_contact:
            ph = _II
            s[DS_BASELINE] = tip
            s[DS_EVIDENCE] = shaft / shaft_contact
    elif ph == _III:
        if tip > tip_contact:  # the tip met tissue again
            ph = _II
            s[DS_BASELINE] = tip
            s[DS_EVIDENCE] = tip / tip_contact
    elif ph == _II:
        # Frozen while the tip force rises, and while not advancing: cutting stops with the
        # needle, and a pause must not drag the baseline down (move-pause-move).
        base = s[DS_BASELINE]
        if advancing and tip < base + 0.5 * rise:
            base += dt_s / (dt_s + p[DP_BASELINE_TAU]) * (tip - base)
            s[DS_BASELINE] = base
        if tip > base + rise:
            ph = _MEMB
            s[DS_PEAK] = tip
            s[DS_HOLD] = 0.0
            s[DS_EVIDENCE] = (tip - base) / rise
    elif ph == _MEMB:
        if tip > s[DS_PEAK]:
            s[DS_PEAK] = tip
        peak = s[DS_PEAK]
        base = s[DS_BASELINE]
        # At least the rise threshold: a needle stick-slipping against the membrane makes the
        # tip force oscillate by ~0.1 N peak to peak (simulated plant under admittance control).
        drop = p[DP_DROP_FRACTION] * (peak - base)
        if rise > drop:
            drop = rise
        if tip < env - drop:  # a fast fall: the membrane tore
            ph = _POST
        elif tip < base + 0.5 * rise and env - tip < 0.25 * drop:
            # Slowly back to the cutting level (the force follows its envelope) and staying
            # there longer than a stick-slip cycle: the needle backed off.
            s[DS_HOLD] += dt_s
            if s[DS_HOLD] >= p[DP_BACKOFF_DWELL]:
                ph = _II
        else:
            s[DS_HOLD] = 0.0
        if ph != _MEMB:
            s[DS_EVIDENCE] = (peak - base) / rise
            s[DS_HOLD] = 0.0
    elif ph == _POST:
        s[DS_HOLD] += dt_s
        # Back to II only once advancing again: the new cutting baseline needs cutting.
        if s[DS_HOLD] >= p[DP_POST_HOLD] and advancing:
            ph = _II
            s[DS_BASELINE] = tip
    if _inside(ph) and ph == prev:
        if tip < p[DP_EXIT_TIP] and shaft > shaft_contact and vel_mps > p[DP_EXIT_MIN_VEL]:
            s[DS_EXIT] += dt_s
            if s[DS_EXIT] >= p[DP_EXIT_DWELL]:
                ph = _III
                s[DS_EVIDENCE] = shaft / shaft_contact
        else:
            s[DS_EXIT] = 0.0
    else:
        s[DS_EXIT] = 0.0
    if ph != prev or not low:
        s[DS_LOW] = 0.0
    s[DS_PHASE] = ph
    return ph


class DetectorArrays:
    """The params `p` (N_DET_P,) and state `s` (N_DET_S,) of one tracker/detector, the arrays a
    compiled pipeline may share; subclasses add the per-sample call."""

    __slots__ = ("cfg", "p", "s")

    def __init__(self, cfg: PhaseConfig | None = None) -> None:
        self.cfg = cfg or PhaseConfig()
        self.p = pack_detector(self.cfg)
        self.s = new_detector_state()
        self.reset()

    def reset(self) -> None:
        detector_reset(self.p, self.s)

    @property
    def phase(self) -> Phase:
        return PHASES[int(self.s[DS_PHASE])]


class PhaseTracker(DetectorArrays):
    """The tracker alone on its own arrays `p`, `s` (a thin wrapper over `tracker_update`)."""

    __slots__ = ()

    @property
    def evidence(self) -> float:
        """The last transition's triggering statistic over its threshold (>= 1 at the trigger)."""
        return float(self.s[DS_EVIDENCE])

    def update(self, tip_force_n: float, shaft_force_n: float, dt_s: float, vel_mps: float = 0.0) -> Phase:
        """Feed one sample of measured forces (N) and velocity (m/s, + = insertion); returns the phase."""
        return PHASES[tracker_update(self.p, self.s, float(tip_force_n), float(shaft_force_n), float(vel_mps),
                                     float(dt_s))]
