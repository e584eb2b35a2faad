"""Causal insertion-phase tracker from measured tip and shaft forces and velocity (no look-ahead, takes dt_s).

Phases: air -> I (tip in contact, before the first puncture) -> II (inside: the shaft is in
contact, or the tip force dropped at a surface puncture) with the layered phantom's
membrane-contact (tip force rising above its cutting baseline) and post-puncture (the
tip-force drop at rupture, held for `post_hold_s`) -> III (tip exited the far side: tip force
~0 for `exit_dwell_s` while advancing with the shaft still in tissue, seed 000 phase III).
Each transition records `evidence`: the triggering statistic over its threshold (>= 1).
"""

from __future__ import annotations

from dataclasses import dataclass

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


_INSIDE = (Phase.II, Phase.MEMBRANE_CONTACT, Phase.POST_PUNCTURE)


class PhaseTracker:
    __slots__ = ("cfg", "phase", "tip_f", "shaft_f", "baseline", "peak", "env", "hold_s", "low_s", "exit_s",
                 "evidence")

    def __init__(self, cfg: PhaseConfig | None = None) -> None:
        self.cfg = cfg or PhaseConfig()
        self.reset()

    def reset(self) -> None:
        self.phase = Phase.AIR
        self.tip_f = 0.0
        self.shaft_f = 0.0
        self.baseline = 0.0
        self.peak = 0.0
        self.env = 0.0
        self.hold_s = 0.0
        self.low_s = 0.0
        self.exit_s = 0.0
        self.evidence = 0.0

    def update(self, tip_force_n: float, shaft_force_n: float, dt_s: float, vel_mps: float = 0.0) -> Phase:
        """Feed one sample of measured forces (N) and velocity (m/s, + = insertion); returns the phase."""
        c = self.cfg
        a = dt_s / (dt_s + c.smooth_tau_s)
        self.tip_f += a * (tip_force_n - self.tip_f)
        self.shaft_f += a * (abs(shaft_force_n) - self.shaft_f)
        tip, shaft = self.tip_f, self.shaft_f
        env = self.env - c.puncture_release_n_per_s * dt_s
        self.env = env = tip if tip > env else env
        advancing = vel_mps > c.exit_min_vel_mps
        ph = self.phase
        if ph == Phase.AIR:
            if tip > c.tip_contact_n:
                ph = Phase.I
                self.peak = tip
                self.evidence = tip / c.tip_contact_n
        elif tip < 0.5 * c.tip_contact_n and shaft < 0.5 * c.shaft_contact_n:
            self.low_s += dt_s
            if self.low_s >= c.air_dwell_s:
                ph = Phase.AIR
        elif ph == Phase.I:
            if tip > self.peak:
                self.peak = tip
            if self.peak > c.surface_peak_min_n and tip < env - c.puncture_drop_fraction * self.peak:
                ph = Phase.POST_PUNCTURE  # the surface tore: a puncture, then inside
                self.evidence = self.peak / c.surface_peak_min_n
                self.baseline = tip
                self.hold_s = 0.0
            elif shaft > c.shaft_contact_n:
                ph = Phase.II
                self.baseline = tip
                self.evidence = shaft / c.shaft_contact_n
        elif ph == Phase.III:
            if tip > c.tip_contact_n:  # the tip met tissue again
                ph = Phase.II
                self.baseline = tip
                self.evidence = tip / c.tip_contact_n
        elif ph == Phase.II:
            # Frozen while the tip force rises, and while not advancing: cutting stops with the
            # needle, and a pause must not drag the baseline down (move-pause-move).
            if advancing and tip < self.baseline + 0.5 * c.membrane_rise_n:
                self.baseline += dt_s / (dt_s + c.baseline_tau_s) * (tip - self.baseline)
            if tip > self.baseline + c.membrane_rise_n:
                ph = Phase.MEMBRANE_CONTACT
                self.peak = tip
                self.hold_s = 0.0
                self.evidence = (tip - self.baseline) / c.membrane_rise_n
        elif ph == Phase.MEMBRANE_CONTACT:
            if tip > self.peak:
                self.peak = tip
            # At least the contact threshold: a needle stick-slipping against the membrane makes the
            # tip force oscillate by ~0.1 N peak to peak (simulated plant under admittance control).
            drop = max(c.puncture_drop_fraction * (self.peak - self.baseline), c.membrane_rise_n)
            if tip < env - drop:  # a fast fall: the membrane tore
                ph = Phase.POST_PUNCTURE
            elif tip < self.baseline + 0.5 * c.membrane_rise_n and env - tip < 0.25 * drop:
                # Slowly back to the cutting level (the force follows its envelope) and staying
                # there longer than a stick-slip cycle: the needle backed off.
                self.hold_s += dt_s
                if self.hold_s >= c.backoff_dwell_s:
                    ph = Phase.II
            else:
                self.hold_s = 0.0
            if ph != Phase.MEMBRANE_CONTACT:
                self.evidence = (self.peak - self.baseline) / c.membrane_rise_n
                self.hold_s = 0.0
        elif ph == Phase.POST_PUNCTURE:
            self.hold_s += dt_s
            # Back to II only once advancing again: the new cutting baseline needs cutting.
            if self.hold_s >= c.post_hold_s and advancing:
                ph = Phase.II
                self.baseline = tip
        if ph in _INSIDE and ph == self.phase:
            if tip < c.exit_tip_n and shaft > c.shaft_contact_n and vel_mps > c.exit_min_vel_mps:
                self.exit_s += dt_s
                if self.exit_s >= c.exit_dwell_s:
                    ph = Phase.III
                    self.evidence = shaft / c.shaft_contact_n
            else:
                self.exit_s = 0.0
        else:
            self.exit_s = 0.0
        if ph != self.phase or not (tip < 0.5 * c.tip_contact_n and shaft < 0.5 * c.shaft_contact_n):
            self.low_s = 0.0
        self.phase = ph
        return ph
