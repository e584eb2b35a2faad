"""Phase tracker on synthetic force traces."""

from __future__ import annotations

from backend.estimation.phases import PhaseTracker
from backend.types import Phase

DT = 2e-4


def _feed(tr: PhaseTracker, tip: float, shaft: float, seconds: float) -> list[Phase]:
    return [tr.update(tip, shaft, DT) for _ in range(int(seconds / DT))]


def test_sequence_air_contact_inside_membrane_puncture():
    tr = PhaseTracker()
    assert _feed(tr, 0.0, 0.0, 0.2)[-1] == Phase.AIR
    assert _feed(tr, 0.15, 0.0, 0.2)[-1] == Phase.I
    assert _feed(tr, 0.15, 0.3, 0.5)[-1] == Phase.II
    seen = []
    for i in range(2000):  # tip force ramps over 0.4 s: membrane tenting
        seen.append(tr.update(0.15 + 0.3 * i / 2000, 0.3, DT))
    assert Phase.MEMBRANE_CONTACT in seen
    assert _feed(tr, 0.15, 0.5, 0.01)[-1] == Phase.POST_PUNCTURE
    assert _feed(tr, 0.15, 0.5, 1.0)[-1] == Phase.II
    assert _feed(tr, 0.0, 0.0, 0.5)[-1] == Phase.AIR


def test_brief_dropout_does_not_leave_contact():
    tr = PhaseTracker()
    _feed(tr, 0.15, 0.0, 0.2)
    assert _feed(tr, 0.0, 0.0, 0.02)[-1] == Phase.I
