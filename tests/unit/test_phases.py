"""Phase tracker on synthetic force traces."""

from __future__ import annotations

from backend.estimation.phases import PhaseTracker
from backend.types import Phase

DT = 2e-4


def _feed(tr: PhaseTracker, tip: float, shaft: float, seconds: float, vel: float = 0.0) -> list[Phase]:
    return [tr.update(tip, shaft, DT, vel) for _ in range(int(seconds / DT))]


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
    assert _feed(tr, 0.15, 0.5, 1.0)[-1] == Phase.POST_PUNCTURE  # stopped: no new cutting baseline yet
    assert _feed(tr, 0.15, 0.5, 0.01, 0.002)[-1] == Phase.II
    assert _feed(tr, 0.0, 0.0, 0.5)[-1] == Phase.AIR


def test_brief_dropout_does_not_leave_contact():
    tr = PhaseTracker()
    _feed(tr, 0.15, 0.0, 0.2)
    assert _feed(tr, 0.0, 0.0, 0.02)[-1] == Phase.I


def test_exit_to_phase_iii_needs_advance_and_shaft_contact():
    tr = PhaseTracker()
    _feed(tr, 0.5, 0.0, 0.2)
    _feed(tr, 0.5, 0.5, 0.2)
    assert tr.phase == Phase.II
    # Tip force gone while the needle stands still: not an exit.
    assert [tr.update(0.0, 0.5, DT, 0.0) for _ in range(1000)][-1] == Phase.II
    # Tip force gone while advancing at 3 mm/s: exit after the dwell.
    seen = [tr.update(0.0, 0.5, DT, 0.003) for _ in range(1000)]
    assert seen[-1] == Phase.III
    first = seen.index(Phase.III) * DT
    assert tr.cfg.exit_dwell_s <= first <= tr.cfg.exit_dwell_s + 0.02  # dwell + smoothing


def test_surface_puncture_in_phase_i_goes_inside():
    tr = PhaseTracker()
    seen = [tr.update(1.5 * i / 2000, 0.0, DT, 0.003) for i in range(2000)]  # surface deforms
    assert seen[-1] == Phase.I
    seen = _feed(tr, 0.5, 0.0, 0.02)  # the surface tears: tip force falls to the cutting level
    assert Phase.POST_PUNCTURE in seen


def _tent_to(tr: PhaseTracker, peak_n: float, vel: float = 0.002) -> None:
    """Inside at a 0.15 N cutting baseline, then a 0.4 s tenting ramp to `peak_n`."""
    _feed(tr, 0.15, 0.0, 0.2, vel)
    _feed(tr, 0.15, 0.3, 0.5, vel)
    for i in range(2000):
        tr.update(0.15 + (peak_n - 0.15) * i / 1999, 0.3, DT, vel)
    assert tr.phase == Phase.MEMBRANE_CONTACT


def test_rupture_after_a_long_stall_is_still_a_puncture():
    # A hand-held needle stalls against the tented membrane: the force plateaus for 2 s.
    tr = PhaseTracker()
    _tent_to(tr, 0.45)
    assert _feed(tr, 0.45, 0.3, 2.0, 0.00005)[-1] == Phase.MEMBRANE_CONTACT
    seen = _feed(tr, 0.0, 0.3, 0.005, 0.0001)  # tears: the tip crosses the gap, nothing to cut
    assert seen[-1] == Phase.POST_PUNCTURE
    assert seen.index(Phase.POST_PUNCTURE) * DT <= 0.003  # smoothing (2 ms) + half the drop


def test_slow_fall_is_backing_off_not_a_puncture():
    tr = PhaseTracker()
    _tent_to(tr, 0.45)
    seen = [tr.update(0.45 - 0.3 * i / 2500, 0.3, DT, -0.001) for i in range(2500)]  # 0.6 N/s fall
    assert Phase.POST_PUNCTURE not in seen
    seen = _feed(tr, 0.15, 0.3, 0.2, -0.001)  # back at the cutting level, longer than backoff_dwell_s
    assert Phase.POST_PUNCTURE not in seen
    assert seen[-1] == Phase.II


def test_pause_does_not_drag_the_baseline_into_a_false_membrane_contact():
    tr = PhaseTracker()
    _feed(tr, 0.15, 0.0, 0.2, 0.002)
    _feed(tr, 0.15, 0.3, 2.0, 0.002)
    assert _feed(tr, 0.0, 0.3, 5.0, 0.0)[-1] == Phase.II  # paused: cutting stops, friction holds
    assert Phase.MEMBRANE_CONTACT not in _feed(tr, 0.15, 0.3, 1.0, 0.002)  # resumes


def test_stick_slip_against_the_membrane_neither_leaves_contact_nor_punctures():
    # 30 Hz, 0.1 N peak-to-peak oscillation of the tip force while tenting (seen in the simulated plant).
    import math

    tr = PhaseTracker()
    _tent_to(tr, 0.30)
    seen = [tr.update(0.30 + 0.05 * math.sin(2 * math.pi * 30 * i * DT), 0.3, DT, 0.0003) for i in range(10_000)]
    assert set(seen) == {Phase.MEMBRANE_CONTACT}
