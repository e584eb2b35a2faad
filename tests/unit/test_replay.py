"""Replay: ReplayPlant follows the Plant protocol; a recording re-run through the kernel reproduces the live outputs bit for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from backend.plant import make_plant
from backend.plant.base import Plant, PlantError
from backend.plant.replay import ReplayEnd, ReplayPlant
from backend.recording.mcap_io import read_recording
from backend.recording.replay import computed_columns, per_phase_errors, replay
from backend.types import SAMPLE_DTYPE, Command, Phase
from tests.recording_fixtures import live_run, settings, write_recording

N = 12000  # 2.4 s: air, then contact and the shaft entering (phases air -> I -> II)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    st = settings()
    st = dataclasses.replace(st, operator=dataclasses.replace(st.operator, start_pos_m=st.tissue.surface_pos_m - 0.001))
    samples, events = live_run(st, N)
    path = tmp_path_factory.mktemp("rec") / "live.mcap"
    write_recording(path, samples, events, st)
    return st, samples, events, path


def test_replay_plant_is_a_plant_and_plays_the_readings(recorded):
    _, samples, _, path = recorded
    plant = make_plant("replay:" + str(path), None)
    assert isinstance(plant, Plant)
    r = plant.reset()
    for i in range(3):
        r = plant.step(Command(1.5), 0.0002)
        assert r.tip_force_n == samples["tip_force_n"][i] and r.pos_m == samples["pos_m"][i]
        assert r.applied_force_n == 1.5 and r.seq == i + 1
    with pytest.raises(PlantError, match="needs a recording"):
        make_plant("replay", None)


def test_replay_plant_ends_cleanly():
    rows = np.zeros(2, SAMPLE_DTYPE)
    p = ReplayPlant(rows)
    p.reset()
    p.step(Command(0.0), 0.0002)
    p.step(Command(0.0), 0.0002)
    with pytest.raises(ReplayEnd):
        p.step(Command(0.0), 0.0002)


def test_replay_with_recorded_configuration_is_bit_exact(recorded):
    _, samples, events, path = recorded
    phases = set(np.unique(samples["phase"]).tolist())
    assert {Phase.AIR, Phase.I} <= phases  # the run really entered the tissue
    res = replay(read_recording(path))
    assert res.from_loop_start
    assert set(res.compared) == set(computed_columns(SAMPLE_DTYPE))
    assert "phase" in res.compared and "command_force_n" in res.compared
    assert res.mismatches == {}
    for c in res.compared:
        assert res.samples[c].tobytes() == samples[c].tobytes(), c
    # Same events too (phase changes, detector events, command answers), apart from the cmd_ids.
    live = events[events["kind"] != 8]
    again = res.events
    assert [(int(e["kind"]), int(e["code"]), int(e["sample_seq"])) for e in again] == \
        [(int(e["kind"]), int(e["code"]), int(e["sample_seq"])) for e in live]


def test_replay_with_other_settings_differs(recorded):
    st, _, _, path = recorded
    other = dataclasses.replace(st, controller=dataclasses.replace(st.controller, k_a_n_per_m=1500.0))
    res = replay(read_recording(path), other)
    assert "command_force_n" in res.mismatches


def test_per_phase_errors_against_numpy(recorded):
    _, samples, _, _ = recorded
    out = per_phase_errors(samples)
    key = "tip_force_n vs true_tip_force_n"
    m = samples["phase"] == Phase.I
    err = samples["tip_force_n"][m] - samples["true_tip_force_n"][m]
    got = out[key]["I"]
    assert got["samples"] == int(m.sum())
    assert got["rmse"] == pytest.approx(float(np.sqrt(np.mean(err ** 2))))
    assert got["max_abs"] == pytest.approx(float(np.abs(err).max()))


# -- live replay (needle-console run --replay) ------------------------------------------


def _replay_kernel(samples):
    from backend.runtime.kernel import Kernel
    from backend.runtime.ring import Ring
    from backend.types import EVENT_DTYPE

    st = settings()
    s = Ring(memoryview(bytearray(Ring.nbytes(SAMPLE_DTYPE, 4096))), 0, SAMPLE_DTYPE, 4096)
    e = Ring(memoryview(bytearray(Ring.nbytes(EVENT_DTYPE, 256))), 0, EVENT_DTYPE, 256)
    return Kernel(st, ReplayPlant(samples), s, e), e


def test_live_settings_use_the_recorded_configuration_without_recording(tmp_path):
    from backend.recording.mcap_io import RecordingFormatError
    from backend.recording.replay import live_settings
    from backend.types import EVENT_DTYPE

    st = settings()
    st = dataclasses.replace(st, operator=dataclasses.replace(st.operator, start_pos_m=0.004))
    path = tmp_path / "rec.mcap"
    write_recording(path, np.zeros(10, SAMPLE_DTYPE), np.zeros(0, EVENT_DTYPE), st)
    base = dataclasses.replace(settings(), plant="sim")
    live = live_settings(path, base)
    assert live.plant == "replay:" + str(path.resolve())
    assert live.recording.enabled is False
    assert live.api == base.api  # this run's tokens and ports, not the recorded (removed) ones
    assert base.operator != st.operator and live.operator == st.operator and live.tissue == st.tissue
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"\x00" * 64)
    with pytest.raises(RecordingFormatError, match="not an MCAP file"):
        live_settings(bad, base)


def test_replay_commands_answer_with_the_resulting_status():
    import math

    from backend.api.stream import event_msg
    from backend.runtime.loop import CMD_REPLAY, _apply_replay
    from backend.runtime.pacing import Pacer
    from backend.types import EventKind, ReplayStatus

    kernel, events = _replay_kernel(np.zeros(100, SAMPLE_DTYPE))
    pacer = Pacer(kernel.dt_s, 0.0, max_backlog_s=0.05)
    _apply_replay(kernel, pacer, (CMD_REPLAY, 7, 2.0, math.nan), 0.0, 0, False)
    _apply_replay(kernel, pacer, (CMD_REPLAY, 8, math.nan, 1.0), 0.5, 10, False)
    _apply_replay(kernel, pacer, (CMD_REPLAY, 9, 20.0, 0.0), 0.6, 10, False)  # refused: nothing changes
    _apply_replay(kernel, pacer, (CMD_REPLAY, 10, math.nan, 0.0), 0.7, 10, True)  # ended: stays so
    rows, _, _ = events.read(0)
    got = [(int(r["cmd_id"]), int(r["kind"]), int(r["code"]), float(r["value"])) for r in rows]
    assert got == [(7, EventKind.REPLAY, ReplayStatus.PLAYING, 2.0), (8, EventKind.REPLAY, ReplayStatus.PAUSED, 2.0),
                   (9, EventKind.REJECTED, 5, 2.0), (10, EventKind.REPLAY, ReplayStatus.ENDED, 2.0)]
    assert pacer.paused and pacer.speed == 2.0
    msgs = [event_msg(r) for r in rows]
    assert [m.label for m in msgs] == ["playing", "paused", "INVALID_VALUE", "ended"]
    assert "holding the last sample" in msgs[-1].message
