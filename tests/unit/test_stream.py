"""Telemetry fan-out: decimation keeps extremes, frames cover every sample, slow clients drop frames only."""

from __future__ import annotations

import asyncio
import concurrent.futures

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from backend.api.stream import StreamClient, build_frame, decimate
from backend.types import DISPLAY_CHANNELS, SAMPLE_DTYPE


@settings(max_examples=200, deadline=None)
@given(values=arrays(np.float64, st.integers(1, 500), elements=st.floats(-1e3, 1e3)), bucket=st.integers(1, 60))
def test_decimate_keeps_every_extreme(values, bucket):
    starts, mins, maxs = decimate(values, bucket)
    for i, s in enumerate(starts):
        chunk = values[s: s + bucket]
        assert mins[i] == chunk.min() and maxs[i] == chunk.max()
    assert mins.min() == values.min() and maxs.max() == values.max()


def test_a_5ms_spike_survives_a_frame():
    rows = np.zeros(500, SAMPLE_DTYPE)
    rows["seq"] = np.arange(1, 501)
    rows["t_s"] = rows["seq"] * 2e-4
    rows["tip_force_n"][240:265] = 0.8  # 5 ms at 5 kHz
    f = build_frame(rows, 25, lost=0)
    assert max(f.channels["tip_force_n"].max) == 0.8
    assert (f.seq_first, f.seq_last) == (1, 500)
    assert set(f.channels) == set(DISPLAY_CHANNELS)
    assert len(f.bucket_t_s) == 20


def test_slow_client_drops_frames_but_never_events():
    rows = np.zeros(10, SAMPLE_DTYPE)
    rows["seq"] = np.arange(1, 11)
    c = StreamClient(max_frames=3)
    from backend.api.schemas import EventMsg
    for i in range(10):
        c.put_frame(build_frame(rows, 5, 0))
        c.put_event(EventMsg(seq=i + 1, kind="phase", label="I", t_s=0.0, sample_seq=1, pos_m=0.0,
                             tip_depth_m=0.0, value=0.0))
    # Own thread, own event loop: a session-scoped Playwright may own this thread's loop.
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        out = pool.submit(asyncio.run, c.next_messages()).result()
    events = [m for m in out if m.type == "event"]
    frames = [m for m in out if m.type == "frame"]
    assert [e.seq for e in events] == list(range(1, 11))
    assert 1 <= len(frames) <= 3
    assert frames[0].dropped_frames > 0


def test_estimator_channels_reach_frames_from_a_kernel_run():
    from backend.estimation.cli_evaluate import preset_settings, simulate

    s = preset_settings("pork-ribs", 1)
    rows, _, _ = simulate(s, 2.2)  # 2.2 s at 3 mm/s: the tip is 6.6 mm in, past the skin (5 mm)
    f = build_frame(rows[-2500:], 25, lost=0)
    for name in ("est_friction_n", "est_tip_force_n", "est_friction_error_n"):
        _, mins, maxs = decimate(rows[-2500:][name], 25)
        assert f.channels[name].min == mins.tolist() and f.channels[name].max == maxs.tolist()
    assert max(f.channels["est_tip_force_n"].max) > 0.1  # the estimator really ran
