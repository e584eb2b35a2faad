"""Shared value types: enums, the ring sample/event dtypes and the loop-internal Reading/Command.

Inside the 5 kHz loop there is no per-sample object: a plant owns one `Reading` and
overwrites it each step, the kernel owns one `Command`. Samples leave the loop only as
rows of `SAMPLE_DTYPE` in the shared-memory ring. SI units everywhere; names carry them.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class Phase(IntEnum):
    """Insertion phase (seed 000 phases I/II/III plus the layered-phantom phases of seed 001)."""

    AIR = 0
    I = 1  # noqa: E741 - the papers' name: contact, before the first puncture
    II = 2  # inside the tissue
    III = 3  # tip exited the far side
    MEMBRANE_CONTACT = 4
    POST_PUNCTURE = 5

    @property
    def label(self) -> str:
        return PHASE_LABELS[self]


PHASE_LABELS = {
    Phase.AIR: "air",
    Phase.I: "I",
    Phase.II: "II",
    Phase.III: "III",
    Phase.MEMBRANE_CONTACT: "membrane-contact",
    Phase.POST_PUNCTURE: "post-puncture",
}


class FeedbackMode(IntEnum):
    """What the admittance controller scales and feeds back (seed 001 Fig. 3)."""

    TIP = 0  # F_e = F_t
    TIP_SHAFT = 1  # F_e = F_t + F_s

    @property
    def label(self) -> str:
        return "tip" if self is FeedbackMode.TIP else "tip+shaft"

    @classmethod
    def parse(cls, text: str) -> "FeedbackMode":
        for mode in cls:
            if mode.label == text:
                return mode
        raise ValueError(f"unknown feedback mode {text!r}; expected 'tip' or 'tip+shaft'")


class SafetyState(IntEnum):
    """Safety supervisor states (see backend/control/safety.py)."""

    NORMAL = 0
    STOPPING = 1  # IEC 60204-1 category 1: controlled stop in progress
    SAFE = 2  # actuator force off, alarm latched until acknowledged


class EventKind(IntEnum):
    """Kinds of event rows in the event ring. Every event reaches the stream unthinned."""

    PRESS = 1  # "membrane detected" pressed; value = press id
    PHASE = 2  # phase change; code = new Phase
    ALARM = 3  # code = AlarmCode; value = priority
    ALARM_ACK = 4  # alarms acknowledged, safety back to NORMAL
    ESTOP = 5
    CONTROL = 6  # mode/alpha applied; code = FeedbackMode, value = alpha
    REJECTED = 7  # a command the loop refused; code = AlarmCode-like reason
    LOOP_STARTED = 8


class AlarmCode(IntEnum):
    """Alarm codes carried by ALARM events. Priority in ALARM_PRIORITY."""

    NONE = 0
    NONFINITE_READING = 1
    SENSOR_SATURATED = 2
    ENCODER_JUMP = 3
    STALE_READING = 4
    LOOP_OVERRUN = 5
    LINK_LOST = 6
    ESTOP = 7
    STROKE_LIMIT = 8
    VELOCITY_LIMIT = 9


ALARM_PRIORITY = {  # 3 = high, 2 = medium, 1 = low
    AlarmCode.NONFINITE_READING: 3,
    AlarmCode.SENSOR_SATURATED: 3,
    AlarmCode.ENCODER_JUMP: 3,
    AlarmCode.STALE_READING: 3,
    AlarmCode.LOOP_OVERRUN: 3,
    AlarmCode.LINK_LOST: 3,
    AlarmCode.ESTOP: 3,
    AlarmCode.STROKE_LIMIT: 2,
    AlarmCode.VELOCITY_LIMIT: 2,
}

ALARM_MESSAGES = {
    AlarmCode.NONFINITE_READING: "sensor reading is NaN or infinite",
    AlarmCode.SENSOR_SATURATED: "force sensor at full scale",
    AlarmCode.ENCODER_JUMP: "encoder position jumped further than the velocity limit allows",
    AlarmCode.STALE_READING: "sensor reading is stale (sequence number repeated or old)",
    AlarmCode.LOOP_OVERRUN: "control loop fell behind real time for too many steps",
    AlarmCode.LINK_LOST: "link to the device lost",
    AlarmCode.ESTOP: "emergency stop pressed",
    AlarmCode.STROKE_LIMIT: "carriage reached the soft stroke limit",
    AlarmCode.VELOCITY_LIMIT: "carriage velocity above the 10 mm/s limit",
}


class Reading:
    """One plant reading, overwritten in place by the plant each step (no per-sample object).

    Measured fields are what sensors report; `true_*` fields are simulation ground truth and
    never reach the blinded operator view. `applied_force_n` is the actuator command after
    the plant's own saturation.
    """

    __slots__ = (
        "seq", "t_s", "pos_m", "vel_mps", "tip_depth_m",
        "tip_force_n", "shaft_force_n", "hand_force_n", "actuator_force_n", "applied_force_n",
        "true_tip_force_n", "true_friction_n", "true_layer", "true_membrane_state",
    )

    def __init__(self) -> None:
        self.seq = 0
        self.t_s = 0.0
        self.pos_m = 0.0
        self.vel_mps = 0.0  # derived from the encoder, not ground truth
        self.tip_depth_m = 0.0  # tip below the tissue surface, negative in air
        self.tip_force_n = 0.0
        self.shaft_force_n = 0.0
        self.hand_force_n = 0.0
        self.actuator_force_n = 0.0
        self.applied_force_n = 0.0
        self.true_tip_force_n = 0.0
        self.true_friction_n = 0.0
        self.true_layer = -1  # -1 = air
        self.true_membrane_state = 0  # 0 intact/not reached, 1 tenting, 2 ruptured


class Command:
    """Actuator command for one step: force along the needle axis (N, + = insertion)."""

    __slots__ = ("force_n",)

    def __init__(self, force_n: float = 0.0) -> None:
        self.force_n = force_n


# One row per 5 kHz sample in the shared-memory ring. Order matters: the kernel writes rows
# as tuples in exactly this order (see runtime/kernel.py).
SAMPLE_FIELDS: tuple[tuple[str, str], ...] = (
    ("seq", "<i8"),
    ("t_s", "<f8"),
    ("pos_m", "<f8"),
    ("vel_mps", "<f8"),
    ("tip_depth_m", "<f8"),
    ("tip_force_n", "<f8"),
    ("shaft_force_n", "<f8"),
    ("hand_force_n", "<f8"),
    ("actuator_force_n", "<f8"),
    ("command_force_n", "<f8"),
    ("x_d_m", "<f8"),
    ("phase", "<i4"),
    ("safety", "<i4"),
    ("mode", "<i4"),
    ("alpha", "<f8"),
    ("true_tip_force_n", "<f8"),
    ("true_friction_n", "<f8"),
    ("true_layer", "<i4"),
    ("true_membrane_state", "<i4"),
)
SAMPLE_DTYPE = np.dtype(list(SAMPLE_FIELDS))

# Channels a display may see (no ground truth): decimated with min/max per bucket.
DISPLAY_CHANNELS: tuple[str, ...] = (
    "pos_m", "tip_depth_m", "tip_force_n", "shaft_force_n", "hand_force_n", "actuator_force_n",
)

EVENT_FIELDS: tuple[tuple[str, str], ...] = (
    ("seq", "<i8"),  # event sequence number (1, 2, ...)
    ("kind", "<i4"),  # EventKind
    ("code", "<i4"),  # kind-specific code (Phase, AlarmCode, FeedbackMode)
    ("t_s", "<f8"),  # loop time of the sample it belongs to
    ("sample_seq", "<i8"),
    ("pos_m", "<f8"),
    ("tip_depth_m", "<f8"),
    ("value", "<f8"),  # kind-specific value (alpha, priority, press id)
    ("cmd_id", "<i8"),  # command that caused it (0 = none)
)
EVENT_DTYPE = np.dtype(list(EVENT_FIELDS))


class RejectReason(IntEnum):
    """Why the loop refused a command (code of a REJECTED event)."""

    NOTHING_TO_ACK = 1
    STOP_IN_PROGRESS = 2
    FAULT_PRESENT = 3
    UNKNOWN_COMMAND = 4
    INVALID_VALUE = 5


REJECT_MESSAGES = {
    RejectReason.NOTHING_TO_ACK: "nothing to acknowledge: no alarm is active",
    RejectReason.STOP_IN_PROGRESS: "controlled stop still in progress; acknowledge once stopped",
    RejectReason.FAULT_PRESENT: "the fault is still present; clear it before acknowledging",
    RejectReason.UNKNOWN_COMMAND: "unknown command",
    RejectReason.INVALID_VALUE: "invalid value",
}


@dataclass(frozen=True, slots=True)
class LoopStats:
    """Snapshot of the loop statistics (API edge); also the wire shape of `State.loop`."""

    running: bool
    loop_time_s: float
    steps_run: int
    steps_due: int
    lag_ms_p50: float
    lag_ms_p99: float
    lag_ms_max: float
    overruns: int
    longest_overrun_streak: int
    step_us_median: float
    step_us_p99: float
    heartbeat_age_s: float
