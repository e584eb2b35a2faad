"""Event detectors: contact, puncture, membrane contact and exit, as transitions of the causal phase tracker.

Each detection carries a confidence in (0, 1): r / (1 + r) with r the tracker's `evidence`
(the triggering statistic over its threshold, >= 1 at the trigger), so 0.5 means "just at
threshold" and values near 1 a wide margin. It is a margin score, not a calibrated probability.

One implementation: `detector_update` (numba, flat arrays; the layout and `pack_detector`,
`new_detector_state`, `detector_reset` live in phases.py beside `tracker_update`, which it
calls) is the step of `InsertionDetector` and of the compiled pipeline.
"""

from __future__ import annotations

from backend._jit import njit
from backend.estimation.phases import (  # noqa: F401 - re-exported: the detector's flat-array API
    DS_CHANGED, DS_CONFIDENCE, DS_EVENT, DS_EVIDENCE, DS_PHASE, N_DET_P, N_DET_S, PHASES, DetectorArrays, PhaseConfig,
    detector_reset, new_detector_state, pack_detector, tracker_update,
)
from backend.types import EventKind, Phase

_AIR, _I, _II, _III = int(Phase.AIR), int(Phase.I), int(Phase.II), int(Phase.III)
_MEMB, _POST = int(Phase.MEMBRANE_CONTACT), int(Phase.POST_PUNCTURE)
_EV_CONTACT, _EV_PUNCTURE = int(EventKind.CONTACT), int(EventKind.PUNCTURE)
_EV_MEMBRANE, _EV_EXIT = int(EventKind.MEMBRANE_CONTACT), int(EventKind.EXIT)


@njit(inline=True)
def transition_event(old, new):
    """EventKind code of a phase transition (Phase codes) that is a detection, else 0."""
    if old == _AIR and new == _I:
        return _EV_CONTACT
    if new == _POST and (old == _I or old == _MEMB):
        return _EV_PUNCTURE
    if new == _MEMB:
        return _EV_MEMBRANE
    if new == _III and (old == _II or old == _MEMB or old == _POST):
        return _EV_EXIT
    return 0


@njit(inline=True)
def detector_update(p, s, tip_force_n, shaft_force_n, vel_mps, dt_s):
    """Feed measured tip/shaft force (N) and velocity (m/s); returns the detected EventKind code or 0.

    Leaves in `s`: DS_PHASE, DS_CHANGED (1.0 if the phase changed), DS_EVENT, and DS_CONFIDENCE
    (of the last detection; unchanged when this update detected nothing).
    """
    old = int(s[DS_PHASE])
    new = tracker_update(p, s, tip_force_n, shaft_force_n, vel_mps, dt_s)
    if new == old:
        s[DS_CHANGED] = 0.0
        s[DS_EVENT] = 0.0
        return 0
    s[DS_CHANGED] = 1.0
    ev = transition_event(old, new)
    s[DS_EVENT] = ev
    if ev != 0:
        r = s[DS_EVIDENCE]
        s[DS_CONFIDENCE] = r / (1.0 + r) if r > 0.0 else 0.0
    return ev


class InsertionDetector(DetectorArrays):
    """Phase tracker + detections; `update` once per sample. A thin wrapper over `detector_update`.

    Holds `p` (N_DET_P,) and `s` (N_DET_S,), the arrays a compiled pipeline may share. After
    `update` (read from `s`): `phase`, `changed` (phase differs from the previous sample),
    `event` (EventKind code or 0) and `confidence` of the last detection.
    """

    __slots__ = ()

    def update(self, tip_force_n: float, shaft_force_n: float, vel_mps: float, dt_s: float) -> int:
        """Feed measured tip/shaft force (N) and velocity (m/s); returns the detected EventKind code or 0."""
        return detector_update(self.p, self.s, float(tip_force_n), float(shaft_force_n), float(vel_mps), float(dt_s))

    @property
    def changed(self) -> bool:
        return bool(self.s[DS_CHANGED] != 0.0)

    @property
    def event(self) -> int:
        return int(self.s[DS_EVENT])

    @property
    def confidence(self) -> float:
        return float(self.s[DS_CONFIDENCE])
