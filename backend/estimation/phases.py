"""Causal insertion-phase tracker from measured tip and shaft forces (no look-ahead, takes dt_s).

Phases: air -> I (tip in contact, shaft not yet) -> II (shaft inside) with the layered
phantom's membrane-contact (tip force rising above its cutting baseline) and
post-puncture (the tip-force drop at rupture, held for `post_hold_s`).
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
    puncture_window_s: float = 0.05  # ... within this time after the peak
    baseline_tau_s: float = 3.0
    smooth_tau_s: float = 0.002
    post_hold_s: float = 0.5
    air_dwell_s: float = 0.1  # forces must stay low this long before "air" (stick-slip at entry)


class PhaseTracker:
    __slots__ = ("cfg", "phase", "tip_f", "shaft_f", "baseline", "peak", "hold_s", "low_s")

    def __init__(self, cfg: PhaseConfig | None = None) -> None:
        self.cfg = cfg or PhaseConfig()
        self.reset()

    def reset(self) -> None:
        self.phase = Phase.AIR
        self.tip_f = 0.0
        self.shaft_f = 0.0
        self.baseline = 0.0
        self.peak = 0.0
        self.hold_s = 0.0
        self.low_s = 0.0

    def update(self, tip_force_n: float, shaft_force_n: float, dt_s: float) -> Phase:
        """Feed one sample of measured forces (N); returns the current phase."""
        c = self.cfg
        a = dt_s / (dt_s + c.smooth_tau_s)
        self.tip_f += a * (tip_force_n - self.tip_f)
        self.shaft_f += a * (abs(shaft_force_n) - self.shaft_f)
        tip, shaft = self.tip_f, self.shaft_f
        ph = self.phase
        if ph == Phase.AIR:
            if tip > c.tip_contact_n:
                ph = Phase.I
        elif tip < 0.5 * c.tip_contact_n and shaft < 0.5 * c.shaft_contact_n:
            self.low_s += dt_s
            if self.low_s >= c.air_dwell_s:
                ph = Phase.AIR
        elif ph == Phase.I:
            if shaft > c.shaft_contact_n:
                ph = Phase.II
                self.baseline = tip
        elif ph == Phase.II:
            if tip < self.baseline + 0.5 * c.membrane_rise_n:  # frozen while the tip force rises
                self.baseline += dt_s / (dt_s + c.baseline_tau_s) * (tip - self.baseline)
            if tip > self.baseline + c.membrane_rise_n:
                ph = Phase.MEMBRANE_CONTACT
                self.peak = tip
        elif ph == Phase.MEMBRANE_CONTACT:
            if tip >= self.peak:
                self.peak = tip
                self.hold_s = 0.0  # time since the peak
            else:
                self.hold_s += dt_s
            if tip < self.peak - c.puncture_drop_fraction * (self.peak - self.baseline):
                # A fast fall from the peak is a rupture; a slow one is the needle backing off.
                ph = Phase.POST_PUNCTURE if self.hold_s <= c.puncture_window_s else Phase.II
                self.hold_s = 0.0
        elif ph == Phase.POST_PUNCTURE:
            self.hold_s += dt_s
            if self.hold_s >= c.post_hold_s:
                ph = Phase.II
                self.baseline = tip
        if ph != self.phase or not (tip < 0.5 * c.tip_contact_n and shaft < 0.5 * c.shaft_contact_n):
            self.low_s = 0.0
        self.phase = ph
        return ph
