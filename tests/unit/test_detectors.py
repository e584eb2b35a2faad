"""Detections as tracker transitions: kinds, confidence range, and no event without a transition."""

from __future__ import annotations

from backend.estimation.detectors import InsertionDetector, transition_event
from backend.types import EventKind, Phase

DT = 2e-4


def test_transition_events():
    assert transition_event(Phase.AIR, Phase.I) == EventKind.CONTACT
    assert transition_event(Phase.I, Phase.POST_PUNCTURE) == EventKind.PUNCTURE
    assert transition_event(Phase.MEMBRANE_CONTACT, Phase.POST_PUNCTURE) == EventKind.PUNCTURE
    assert transition_event(Phase.II, Phase.MEMBRANE_CONTACT) == EventKind.MEMBRANE_CONTACT
    assert transition_event(Phase.II, Phase.III) == EventKind.EXIT
    assert transition_event(Phase.I, Phase.II) == 0  # shaft contact: a phase change, not a detection
    assert transition_event(Phase.MEMBRANE_CONTACT, Phase.II) == 0  # slow fall = backing off


def test_membrane_insertion_yields_contact_membrane_and_puncture_with_confidence():
    det = InsertionDetector()
    events = []

    def feed(tip, shaft, n, vel=0.002):
        for _ in range(n):
            ev = det.update(tip, shaft, vel, DT)
            if ev:
                events.append((ev, det.confidence))
            else:
                assert not det.changed or det.event == 0

    feed(0.0, 0.0, 500)
    feed(0.15, 0.0, 1000)
    feed(0.15, 0.3, 2500)
    for i in range(2000):  # tenting
        ev = det.update(0.15 + 0.3 * i / 2000, 0.3, 0.002, DT)
        if ev:
            events.append((ev, det.confidence))
    feed(0.15, 0.5, 100)
    assert [e for e, _ in events] == [EventKind.CONTACT, EventKind.MEMBRANE_CONTACT, EventKind.PUNCTURE]
    assert all(0.5 <= c < 1.0 for _, c in events)
    assert events[2][1] > events[1][1]  # the full rise (0.3 N) is stronger evidence than the trigger
