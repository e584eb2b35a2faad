"""Offline recordings for the recording tests: the real kernel on the simulated plant, written as the recorder writes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from backend.config import Settings
from backend.plant import make_plant
from backend.recording.mcap_io import EVENTS_TOPIC, SAMPLES_TOPIC, RecordingWriter
from backend.recording.store import settings_json
from backend.runtime.kernel import CMD_ACK, CMD_CONTROL, CMD_ESTOP, CMD_PRESS, Kernel
from backend.runtime.ring import Ring
from backend.types import EVENT_DTYPE, SAMPLE_DTYPE, EventKind, FeedbackMode

# (before sample n+1, command, value_a, value_b): a mode/alpha change, a press, an e-stop and its acknowledge.
COMMANDS = ((3000, CMD_CONTROL, float(FeedbackMode.TIP_SHAFT), 9.0), (5000, CMD_PRESS, 0.0, 0.0),
            (9000, CMD_ESTOP, 0.0, 0.0), (14000, CMD_ACK, 0.0, 0.0), (14500, CMD_ACK, 0.0, 0.0))


def settings() -> Settings:
    return Settings.build(env={"NEEDLE_CONSOLE_TOKEN": "t" * 20, "NEEDLE_CONSOLE_OPERATOR_TOKEN": "o" * 20})


def live_run(st: Settings, n: int, commands=COMMANDS) -> tuple[np.ndarray, np.ndarray]:
    """Run the kernel on the sim plant for n samples as the loop does; returns (samples, events)."""
    s = Ring(memoryview(bytearray(Ring.nbytes(SAMPLE_DTYPE, n))), 0, SAMPLE_DTYPE, n)
    e = Ring(memoryview(bytearray(Ring.nbytes(EVENT_DTYPE, 4096))), 0, EVENT_DTYPE, 4096)
    k = Kernel(st, make_plant("sim", st), s, e)
    k.emit(EventKind.LOOP_STARTED)
    todo = sorted(commands)
    ci = 0
    for i in range(n):
        while ci < len(todo) and todo[ci][0] == i:
            _, cmd, a, b = todo[ci]
            k.apply(cmd, 1000 + ci, a, b)
            ci += 1
        k.step(0.0)
    ev, _, _ = e.read(0)
    return s.rows.copy(), ev


def write_recording(path: Path, samples: np.ndarray, events: np.ndarray, st: Settings | None = None, *,
                    close: bool = True, chunk_rows: int = 25) -> RecordingWriter:
    """Write as the recorder does: events, then samples one flushed chunk per `chunk_rows`."""
    w = RecordingWriter(path, {SAMPLES_TOPIC: samples.dtype, EVENTS_TOPIC: events.dtype},
                        {"configuration": settings_json(st) if st is not None else "{}"})
    w.write(EVENTS_TOPIC, events)
    for i in range(0, len(samples), chunk_rows):
        w.write(SAMPLES_TOPIC, samples[i:i + chunk_rows])
        w.flush()
    if close:
        w.close()
    return w
