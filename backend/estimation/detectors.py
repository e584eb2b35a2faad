"""Event detectors: contact, puncture, membrane contact and exit, as transitions of the causal phase tracker.

Each detection carries a confidence in (0, 1): r / (1 + r) with r the tracker's `evidence`
(the triggering statistic over its threshold, >= 1 at the trigger), so 0.5 means "just at
threshold" and values near 1 a wide margin. It is a margin score, not a calibrated probability.
"""

from __future__ import annotations

from backend.estimation.phases import PhaseConfig, PhaseTracker
from backend.types import EventKind, Phase

_INSIDE = (Phase.II, Phase.MEMBRANE_CONTACT, Phase.POST_PUNCTURE)


def transition_event(old: Phase, new: Phase) -> int:
    """EventKind of a phase transition that is a detection, else 0."""
    if old == Phase.AIR and new == Phase.I:
        return EventKind.CONTACT
    if new == Phase.POST_PUNCTURE and old in (Phase.I, Phase.MEMBRANE_CONTACT):
        return EventKind.PUNCTURE
    if new == Phase.MEMBRANE_CONTACT:
        return EventKind.MEMBRANE_CONTACT
    if new == Phase.III and old in _INSIDE:
        return EventKind.EXIT
    return 0


class InsertionDetector:
    """Phase tracker + detections; `update` once per sample (allocation-free).

    After `update`: `phase`, `changed` (phase differs from the previous sample), `event`
    (EventKind or 0) and `confidence` of that event.
    """

    __slots__ = ("tracker", "phase", "changed", "event", "confidence")

    def __init__(self, cfg: PhaseConfig | None = None) -> None:
        self.tracker = PhaseTracker(cfg)
        self.reset()

    def reset(self) -> None:
        self.tracker.reset()
        self.phase = self.tracker.phase
        self.changed = False
        self.event = 0
        self.confidence = 0.0

    def update(self, tip_force_n: float, shaft_force_n: float, vel_mps: float, dt_s: float) -> int:
        """Feed measured tip/shaft force (N) and velocity (m/s); returns the detected EventKind or 0."""
        old = self.phase
        new = self.tracker.update(tip_force_n, shaft_force_n, dt_s, vel_mps)
        self.phase = new
        if new == old:
            self.changed = False
            self.event = 0
            return 0
        self.changed = True
        ev = transition_event(old, new)
        self.event = ev
        if ev:
            r = self.tracker.evidence
            self.confidence = r / (1.0 + r) if r > 0.0 else 0.0
        return ev
