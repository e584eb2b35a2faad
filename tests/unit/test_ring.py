"""Shared-memory rings: ordering, wrap-around, overrun detection."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.runtime.ring import Ring, Telemetry
from backend.types import EVENT_DTYPE, SAMPLE_DTYPE

DT = np.dtype([("seq", "<i8"), ("x", "<f8")])


def _ring(cap: int) -> Ring:
    return Ring(memoryview(bytearray(Ring.nbytes(DT, cap))), 0, DT, cap)


def test_read_returns_rows_in_order_and_advances_cursor():
    r = _ring(8)
    for i in range(5):
        r.write((i + 1, i * 0.5))
    rows, cur, lost = r.read(0)
    assert rows["seq"].tolist() == [1, 2, 3, 4, 5]
    assert (cur, lost) == (5, 0)
    rows, cur, lost = r.read(cur)
    assert len(rows) == 0 and cur == 5


@settings(max_examples=200, deadline=None)
@given(cap=st.integers(4, 64), writes=st.lists(st.integers(0, 100), min_size=1, max_size=20))
def test_reader_never_sees_gaps_it_does_not_report(cap, writes):
    """Interleave bursts of writes with reads: rows + lost always account for every row written."""
    r = _ring(cap)
    n = 0
    cursor = 0
    seen: list[int] = []
    lost_total = 0
    for burst in writes:
        for _ in range(burst):
            n += 1
            r.write((n, float(n)))
        rows, cursor, lost = r.read(cursor)
        lost_total += lost
        seen += rows["seq"].tolist()
    assert len(seen) + lost_total == n
    assert seen == sorted(seen) and len(set(seen)) == len(seen)
    assert all(b - a >= 1 for a, b in zip(seen, seen[1:]))
    # Lost rows are always the oldest ones of a burst: what we saw is contiguous within bursts.
    assert cursor == n


def test_overrun_reports_lost_rows():
    r = _ring(4)
    for i in range(10):
        r.write((i + 1, 0.0))
    rows, cur, lost = r.read(0)
    assert rows["seq"].tolist() == [7, 8, 9, 10]
    assert lost == 6 and cur == 10


def test_max_rows_limits_a_read():
    r = _ring(16)
    for i in range(10):
        r.write((i + 1, 0.0))
    rows, cur, _ = r.read(0, max_rows=3)
    assert rows["seq"].tolist() == [1, 2, 3] and cur == 3


def test_telemetry_block_round_trip_between_handles():
    t = Telemetry.create(4096, 64)
    try:
        other = Telemetry.attach(t.name, 4096, 64)
        row = tuple(np.zeros(1, SAMPLE_DTYPE)[0].tolist())
        t.samples.write((1,) + row[1:])
        t.events.write(tuple([1] + list(np.zeros(1, EVENT_DTYPE)[0].tolist())[1:]))
        rows, _, _ = other.samples.read(0)
        assert rows["seq"].tolist() == [1]
        assert other.events.head == 1
        other.close()
    finally:
        t.close()
