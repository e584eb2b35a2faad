"""MCAP layer: ros1msg schemas derived from the dtypes, byte-exact round trip, truncated files, recovery, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings as hsettings, strategies as st
from mcap.reader import make_reader

from backend.recording.mcap_io import (
    SAMPLES_TOPIC, RecordingFormatError, dtype_from_ros1, read_recording, recover,
    ros1_schema,
)
from backend.types import EVENT_DTYPE, SAMPLE_DTYPE
from tests.recording_fixtures import write_recording


def _rows(n: int, dtype=SAMPLE_DTYPE, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = np.zeros(n, dtype)
    for name in dtype.names:
        if dtype[name].kind == "f":
            r[name] = rng.standard_normal(n)
        else:
            r[name] = rng.integers(-5, 5, n)
    r["seq"] = np.arange(1, n + 1)
    r["t_s"] = r["seq"] / 5000.0
    return r


def _write(path, samples, events=None, close=True):
    return write_recording(path, samples, _rows(3, EVENT_DTYPE) if events is None else events, close=close)


def test_schema_is_derived_from_the_dtype():
    text = ros1_schema(SAMPLE_DTYPE)
    assert text.splitlines() == [
        f"{ {'f': 'float64', 'i': 'int64' if SAMPLE_DTYPE[n].itemsize == 8 else 'int32'}[SAMPLE_DTYPE[n].kind]} {n}"
        for n in SAMPLE_DTYPE.names]
    assert dtype_from_ros1(text) == SAMPLE_DTYPE
    assert dtype_from_ros1(ros1_schema(EVENT_DTYPE)) == EVENT_DTYPE


@given(st.lists(st.sampled_from(["<f8", "<f4", "<i8", "<i4", "<i2", "i1", "<u4", "u1", "?"]), min_size=1, max_size=12))
@hsettings(max_examples=50, deadline=None)
def test_schema_round_trips_any_packed_dtype(types):
    dt = np.dtype([(f"c{i}", t) for i, t in enumerate(types)] + [("arr", "<f8", (3,))])
    assert dtype_from_ros1(ros1_schema(dt)) == dt


def test_new_columns_are_recorded_without_code_changes(tmp_path):
    wider = np.dtype(SAMPLE_DTYPE.descr + [("zz_added_force_n", "<f8"), ("zz_added_state", "<i4")])
    rows = _rows(100, wider)
    _write(tmp_path / "w.mcap", rows)
    got = read_recording(tmp_path / "w.mcap")
    assert got.samples.dtype == wider and got.samples.tobytes() == rows.tobytes()


def test_round_trip_is_byte_exact_and_opens_with_the_mcap_reader(tmp_path):
    rows = _rows(1000)
    _write(tmp_path / "a.mcap", rows)
    got = read_recording(tmp_path / "a.mcap")
    assert not got.truncated
    assert got.samples.tobytes() == rows.tobytes()
    with open(tmp_path / "a.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 1003
        topics = {c.topic: c for c in summary.channels.values()}
        assert topics[SAMPLES_TOPIC].message_encoding == "ros1"
        assert summary.schemas[topics[SAMPLES_TOPIC].schema_id].encoding == "ros1msg"
        first = next(reader.iter_messages(topics=[SAMPLES_TOPIC]))[2]
        assert first.data == rows[:1].tobytes() and first.log_time == 200_000


def test_unfinished_file_keeps_every_flushed_chunk(tmp_path):
    """A writer killed before finish(): everything flushed is readable; summary missing is flagged."""
    rows = _rows(1000)
    w = _write(tmp_path / "k.mcap", rows, close=False)
    got = read_recording(tmp_path / "k.mcap")
    assert got.truncated and got.samples.tobytes() == rows.tobytes()
    w.abandon()


@pytest.mark.parametrize("frac", [0.31, 0.5, 0.77, 0.999])
def test_torn_tail_keeps_complete_chunks_only(tmp_path, frac):
    rows = _rows(1000)
    _write(tmp_path / "a.mcap", rows)
    blob = (tmp_path / "a.mcap").read_bytes()
    (tmp_path / "t.mcap").write_bytes(blob[:int(len(blob) * frac)])
    got = read_recording(tmp_path / "t.mcap")
    n = len(got.samples)
    assert got.samples.tobytes() == rows[:n].tobytes()  # a prefix, never a torn row
    assert n % 25 == 0 or n == 1000


def test_recover_finishes_a_truncated_file(tmp_path):
    rows = _rows(1000)
    _write(tmp_path / "a.mcap", rows)
    blob = (tmp_path / "a.mcap").read_bytes()
    (tmp_path / "t.mcap").write_bytes(blob[:len(blob) // 2])
    kept = len(read_recording(tmp_path / "t.mcap").samples)
    rec = recover(tmp_path / "t.mcap")
    assert not rec.truncated and len(rec.samples) == kept
    again = read_recording(tmp_path / "t.mcap")
    assert not again.truncated and again.samples.tobytes() == rows[:kept].tobytes()
    assert again.metadata["recovered"] == "true"
    with open(tmp_path / "t.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == kept + 3


def test_foreign_and_corrupt_files_give_one_clear_error(tmp_path):
    (tmp_path / "text.mcap").write_text("hello, not a recording\n")
    with pytest.raises(RecordingFormatError, match="not an MCAP file"):
        read_recording(tmp_path / "text.mcap")
    with pytest.raises(RecordingFormatError, match="cannot open"):
        read_recording(tmp_path / "missing.mcap")
    # A valid MCAP file from someone else: no /samples channel.
    from mcap.writer import Writer

    with open(tmp_path / "foreign.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/other", "json", sid)
        w.add_message(cid, 0, b"{}", 0)
        w.finish()
    with pytest.raises(RecordingFormatError, match="not a needle-console recording"):
        read_recording(tmp_path / "foreign.mcap")
    rows = _rows(200)
    _write(tmp_path / "a.mcap", rows)
    blob = bytearray((tmp_path / "a.mcap").read_bytes())
    (tmp_path / "head.mcap").write_bytes(bytes(blob[:40]))
    with pytest.raises(RecordingFormatError, match="corrupt or empty"):
        read_recording(tmp_path / "head.mcap")


def test_chunk_and_message_indexes_find_every_message_by_time(tmp_path):
    """The summary's chunk indexes and each chunk's message indexes (written from whole batches of
    rows, not per message) are what mcap's indexed reader uses: a time window returns exactly
    the rows in it, across chunks cut at CHUNK_BYTES and with both channels in one chunk."""
    from backend.recording.mcap_io import CHUNK_BYTES, EVENTS_TOPIC, RecordingWriter

    rows = _rows(3000)
    events = _rows(4, EVENT_DTYPE)
    events["t_s"] = [0.05, 0.2, 0.35, 0.5]
    w = RecordingWriter(tmp_path / "i.mcap", {SAMPLES_TOPIC: SAMPLE_DTYPE, EVENTS_TOPIC: EVENT_DTYPE}, {"k": "v"})
    w.write(SAMPLES_TOPIC, rows[:2000])  # one batch bigger than a chunk: cut into several
    w.flush()
    for i in range(2000, 3000, 25):  # the recorder's 5 ms flushes: events and samples in one chunk
        if i % 500 == 0:
            w.write(EVENTS_TOPIC, events[(i - 2000) // 500 + 1:(i - 2000) // 500 + 2])
        w.write(SAMPLES_TOPIC, rows[i:i + 25])
        w.flush()
    w.write(EVENTS_TOPIC, events[:1])
    w.close()
    record = SAMPLE_DTYPE.itemsize + 31
    with open(tmp_path / "i.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        st = summary.statistics
        assert st.message_count == 3003 and st.chunk_count == len(summary.chunk_indexes)
        assert st.message_start_time == 200_000 and st.message_end_time == 600_000_000  # rows[0] .. rows[-1]
        per_chunk = CHUNK_BYTES // record + 1  # a chunk ends at the message that takes it past CHUNK_BYTES
        assert st.chunk_count == -(-2000 // per_chunk) + 40 + 1
        topics = {c.topic: c.id for c in summary.channels.values()}
        assert st.channel_message_counts == {topics[SAMPLES_TOPIC]: 3000, topics[EVENTS_TOPIC]: 3}
        assert all(ci.message_index_length > 0 for ci in summary.chunk_indexes)
        got = [(ch.topic, m.sequence, m.data) for _, ch, m in
               reader.iter_messages(start_time=int(0.1e9), end_time=int(0.42e9), log_time_order=True)]
    want_samples = [r for r in rows if 0.1 <= r["t_s"] < 0.42]
    assert [g for g in got if g[0] == SAMPLES_TOPIC] == [(SAMPLES_TOPIC, int(r["seq"]), r.tobytes())
                                                         for r in want_samples]
    assert [g[1] for g in got if g[0] == EVENTS_TOPIC] == [2, 3]
    data = read_recording(tmp_path / "i.mcap")
    assert not data.truncated and data.samples.tobytes() == rows.tobytes() and len(data.events) == 3
