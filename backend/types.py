"""Shared value types: enums, the ring sample/event dtypes and the loop-internal Reading/Command.

Inside the 5 kHz loop there is no per-sample object: a plant owns one `Reading` and
overwrites it each step, the kernel owns one `Command`. Samples leave the loop only as
rows of `SAMPLE_DTYPE` in the shared-memory ring. SI units everywhere; names carry them.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from types import MappingProxyType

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
    TRANSPARENT = 2  # alpha = 1, F_e = F_t + F_s: what a plain needle feels
    STAGE = 3  # autonomous constant-velocity insertion (seed 000's motorised stage), no force feedback

    @property
    def label(self) -> str:
        return MODE_LABELS[self]

    @classmethod
    def parse(cls, text: str) -> "FeedbackMode":
        for mode in cls:
            if mode.label == text:
                return mode
        raise ValueError(f"unknown feedback mode {text!r}; expected one of {', '.join(MODE_LABELS.values())}")


MODE_LABELS = {
    FeedbackMode.TIP: "tip",
    FeedbackMode.TIP_SHAFT: "tip+shaft",
    FeedbackMode.TRANSPARENT: "transparent",
    FeedbackMode.STAGE: "stage",
}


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
    # Detector events (backend/estimation/detectors.py); value = detector confidence in (0, 1).
    CONTACT = 9  # tip met tissue
    PUNCTURE = 10  # tip-force drop: a membrane or the surface tore
    MEMBRANE_CONTACT = 11  # tip force rising against its cutting baseline
    EXIT = 12  # tip left the far side (seed 000 phase III)
    REPLAY = 13  # replay pacing changed or the recording ended; code = ReplayStatus, value = speed
    OPERATOR = 14  # manual operator: intended hand velocity applied; value = velocity (m/s)
    PHANTOM = 15  # simulated phantom's membrane changed (trial condition); value = membrane depth (m)
    # A non-latching warning's condition ended (WARNING_ALARMS); code = AlarmCode, value = its worst
    # measure while active (BEHIND_REAL_TIME: the largest lag, s).
    ALARM_CLEARED = 16
    # A device's drive (motor power stage) changed state; code = backend.plant.base DRIVE_* value.
    DRIVE = 17


class DriveState(IntEnum):
    """A plant's drive (actuator power stage), as the kernel reports it in DRIVE events."""

    NONE = 0  # no actuator (a replay)
    DISABLED = 1
    ENABLING = 2  # enable requested; a device grants it after a run of good link cycles
    ENABLED = 3
    REFUSED = 4  # the device refused ENABLE (link quality, a fault still present)


class ReplayStatus(IntEnum):
    """State of a replay run's pacing (code of a REPLAY event; backend/runtime/pacing.py)."""

    PLAYING = 0
    PAUSED = 1
    ENDED = 2  # the recording has no more samples: the loop holds the last one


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
    RECORDER_FAULT = 10  # disk full / I/O error while recording (raised by the API-side recorder)
    RECORDER_BEHIND = 11  # the recorder fell behind the sample ring (data at risk)
    # A fixed-dt plant's loop ran late (the host stalled it); it catches up exactly, so this only
    # warns (cleared by an ALARM_CLEARED event). A device-clocked plant latches LOOP_OVERRUN instead.
    BEHIND_REAL_TIME = 12
    # The backend was restarted after a crash: latched until a supervisor acknowledges.
    BACKEND_RESTARTED = 13
    # Device link (backend/plant/hardware.py, docs/device-protocol.md "Host rules").
    LINK_DEGRADED = 14  # warning: link success < 0.95 over 500 cycles, or the device held a command >= 1 ms
    LINK_FAULT = 15  # link success < 0.90 over 500 cycles
    LINK_TIMEOUT = 16  # the device went 100 cycles without a valid command: it disabled its motor
    DEVICE_RESTARTED = 17  # the device rebooted (a new session): full handshake after acknowledgement
    DEVICE_FAULT = 18  # the device latched a fault of its own or dropped its drive
    ENABLE_REFUSED = 19  # the device refused ENABLE when the drive was brought back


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
    AlarmCode.RECORDER_FAULT: 3,
    AlarmCode.RECORDER_BEHIND: 2,
    AlarmCode.BEHIND_REAL_TIME: 1,
    AlarmCode.BACKEND_RESTARTED: 3,
    AlarmCode.LINK_DEGRADED: 2,
    AlarmCode.LINK_FAULT: 3,
    AlarmCode.LINK_TIMEOUT: 3,
    AlarmCode.DEVICE_RESTARTED: 3,
    AlarmCode.DEVICE_FAULT: 3,
    AlarmCode.ENABLE_REFUSED: 3,
}

# Alarms that report a limit acting on the command; they do not stop the device or latch.
LIMIT_ALARMS = frozenset({AlarmCode.STROKE_LIMIT, AlarmCode.VELOCITY_LIMIT})
# Warnings: raised as ALARM events but never latched (nothing to acknowledge, the device keeps running).
WARNING_ALARMS = LIMIT_ALARMS | {AlarmCode.BEHIND_REAL_TIME, AlarmCode.LINK_DEGRADED}
# Warnings that stay raised until their ALARM_CLEARED event; the limit warnings are one-shot
# notices instead (raised again each time the limit newly acts).
CLEARED_WARNINGS = WARNING_ALARMS - LIMIT_ALARMS

ALARM_MESSAGES = {
    AlarmCode.NONFINITE_READING: "sensor reading is NaN or infinite",
    AlarmCode.SENSOR_SATURATED: "force sensor at full scale",
    AlarmCode.ENCODER_JUMP: "encoder position jumped further than the velocity limit allows",
    AlarmCode.STALE_READING: "sensor reading is stale (sequence number or time not advancing by one step)",
    AlarmCode.LOOP_OVERRUN: "control loop fell behind real time for too many steps",
    AlarmCode.LINK_LOST: "link to the device lost",
    AlarmCode.ESTOP: "emergency stop pressed",
    AlarmCode.STROKE_LIMIT: "carriage reached the soft stroke limit",
    AlarmCode.VELOCITY_LIMIT: "carriage velocity above the 10 mm/s limit",
    AlarmCode.RECORDER_FAULT: "recording failed (disk full or I/O error): insertion stopped, new trials refused",
    AlarmCode.RECORDER_BEHIND: "recorder fell behind the 5 kHz data: samples at risk",
    AlarmCode.BEHIND_REAL_TIME: ("simulation fell behind real time (host stall): catching up exactly, "
                                 "no sample lost; the display may skip"),
    AlarmCode.BACKEND_RESTARTED: "the backend restarted after a crash: acknowledge to resume control",
    AlarmCode.LINK_DEGRADED: "device link degraded (packets lost or late); the device is holding commands",
    AlarmCode.LINK_FAULT: "device link too poor to drive (under 90 % of cycles answered): motor released",
    AlarmCode.LINK_TIMEOUT: "device got no command for 20 ms and disabled its motor: acknowledge to re-enable",
    AlarmCode.DEVICE_RESTARTED: "device rebooted: acknowledge to handshake, tare and enable it again",
    AlarmCode.DEVICE_FAULT: "device reported a fault and released its motor",
    AlarmCode.ENABLE_REFUSED: "device refused to enable its motor (link not ready or fault present)",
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
        "total_force_n", "true_punctures", "link_ok",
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
        # What a conventional needle's base sensor measures (tip + shaft); on a conventional
        # needle tip_force_n and shaft_force_n are NaN (not measured) and this is the only force.
        self.total_force_n = 0.0
        self.true_punctures = 0  # fronts (surface, membranes) ruptured so far in this insertion
        # Hook for a hardware plant: False when no fresh packet arrived within its timeout (the
        # other fields then hold stale values). The safety supervisor trips LINK_LOST on it.
        self.link_ok = True


# The same reading as a flat float64 array (shape (N_RD,)), for the compiled kernels
# (backend/_jit.py): index constants mirror Reading's slots; ints (seq, layer, ...) and
# link_ok (1.0/0.0) are stored as floats.
RD_SEQ, RD_T, RD_POS, RD_VEL, RD_DEPTH = 0, 1, 2, 3, 4
RD_TIP, RD_SHAFT, RD_HAND, RD_ACT, RD_APPLIED = 5, 6, 7, 8, 9
RD_TRUE_TIP, RD_TRUE_FRICTION, RD_TRUE_LAYER, RD_TRUE_MEMBRANE = 10, 11, 12, 13
RD_TOTAL, RD_TRUE_PUNCTURES, RD_LINK_OK = 14, 15, 16
N_RD = 17


def reading_to_rd(r: Reading, rd: np.ndarray) -> np.ndarray:
    """Copy a Reading into the flat array `rd` (shape (N_RD,)) and return it."""
    rd[RD_SEQ] = r.seq
    rd[RD_T] = r.t_s
    rd[RD_POS] = r.pos_m
    rd[RD_VEL] = r.vel_mps
    rd[RD_DEPTH] = r.tip_depth_m
    rd[RD_TIP] = r.tip_force_n
    rd[RD_SHAFT] = r.shaft_force_n
    rd[RD_HAND] = r.hand_force_n
    rd[RD_ACT] = r.actuator_force_n
    rd[RD_APPLIED] = r.applied_force_n
    rd[RD_TRUE_TIP] = r.true_tip_force_n
    rd[RD_TRUE_FRICTION] = r.true_friction_n
    rd[RD_TRUE_LAYER] = r.true_layer
    rd[RD_TRUE_MEMBRANE] = r.true_membrane_state
    rd[RD_TOTAL] = r.total_force_n
    rd[RD_TRUE_PUNCTURES] = r.true_punctures
    rd[RD_LINK_OK] = 1.0 if r.link_ok else 0.0
    return rd


def rd_to_reading(rd: np.ndarray, r: Reading) -> Reading:
    """Copy the flat array `rd` back into the Reading `r` (in place) and return it."""
    r.seq = int(rd[RD_SEQ])
    r.t_s = float(rd[RD_T])
    r.pos_m = float(rd[RD_POS])
    r.vel_mps = float(rd[RD_VEL])
    r.tip_depth_m = float(rd[RD_DEPTH])
    r.tip_force_n = float(rd[RD_TIP])
    r.shaft_force_n = float(rd[RD_SHAFT])
    r.hand_force_n = float(rd[RD_HAND])
    r.actuator_force_n = float(rd[RD_ACT])
    r.applied_force_n = float(rd[RD_APPLIED])
    r.true_tip_force_n = float(rd[RD_TRUE_TIP])
    r.true_friction_n = float(rd[RD_TRUE_FRICTION])
    r.true_layer = int(rd[RD_TRUE_LAYER])
    r.true_membrane_state = int(rd[RD_TRUE_MEMBRANE])
    r.total_force_n = float(rd[RD_TOTAL])
    r.true_punctures = int(rd[RD_TRUE_PUNCTURES])
    r.link_ok = bool(rd[RD_LINK_OK] != 0.0)
    return r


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
    # Friction estimator (backend/estimation/friction.py) from the total force only.
    ("est_friction_n", "<f8"),
    ("est_tip_force_n", "<f8"),
    ("est_disturbance_n", "<f8"),  # observer disturbance w (N)
    ("est_param_n_per_m2", "<f8"),  # RLS estimate of Delta(mu P)
    ("est_friction_error_n", "<f8"),  # est - measured shaft force (coaxial needle); tip error is its negative
    # Base-sensor total force the estimator reads: recorded so a replay feeds it the same input.
    ("total_force_n", "<f8"),
    ("true_punctures", "<i4"),  # truth: fronts (surface, membranes) ruptured so far in this insertion
)
SAMPLE_DTYPE = np.dtype(list(SAMPLE_FIELDS))

# Channels a display may see (no ground truth): decimated with min/max per bucket.
DISPLAY_CHANNELS: tuple[str, ...] = (
    "pos_m", "tip_depth_m", "tip_force_n", "shaft_force_n", "hand_force_n", "actuator_force_n",
    "est_friction_n", "est_tip_force_n", "est_friction_error_n",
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
    UNSTABLE = 6  # refused by the stability guard (backend/control/stability.py); event value = alpha limit
    NOT_MANUAL = 7  # an operator velocity for a plant whose operator policy is not `manual`
    NOT_SIMULATED = 8  # a phantom change for a plant that is not simulated (mount it by hand)
    # A control command without a verified alpha limit for its gain set (a gain change always
    # needs one; backend/control/stability.py `checked_control` computes it outside the loop).
    UNVERIFIED = 9
    INTERNAL = 10  # applying the command raised an error; the loop refused it and kept running


REJECT_MESSAGES = {
    RejectReason.NOTHING_TO_ACK: "nothing to acknowledge: no alarm is active",
    RejectReason.STOP_IN_PROGRESS: "controlled stop still in progress; acknowledge once stopped",
    RejectReason.FAULT_PRESENT: "the fault is still present; clear it before acknowledging",
    RejectReason.UNKNOWN_COMMAND: "unknown command",
    RejectReason.INVALID_VALUE: "invalid value",
    RejectReason.UNSTABLE: "refused by the stability guard: alpha above the stability limit (event value)",
    RejectReason.NOT_MANUAL: "the plant's operator is not manual (start with --operator manual)",
    RejectReason.NOT_SIMULATED: "the plant is not simulated: mount the phantom by hand and confirm",
    RejectReason.UNVERIFIED: "no verified stability limit for this gain set: send the change through the API",
    RejectReason.INTERNAL: "internal error while applying the command: refused, the loop keeps running",
}


@dataclass(frozen=True, slots=True)
class Bound:
    """A closed-above interval for a command value: low < v <= high (low <= v if low_inclusive).
    NaN and infinities are outside every bound."""

    low: float
    high: float
    low_inclusive: bool = False

    def contains(self, v: float) -> bool:
        return (v >= self.low if self.low_inclusive else v > self.low) and v <= self.high and v - v == 0.0

    def field_kwargs(self) -> dict[str, float]:
        """The same bound as pydantic Field constraints (`Field(..., **b.field_kwargs())`)."""
        return {("ge" if self.low_inclusive else "gt"): self.low, "le": self.high}


# Fixed bounds on what a control command may set: the API's ControlRequest schema and the loop's
# kernel (backend/runtime/kernel.py CMD_CONTROL) check the same constants. The stability limit
# for a gain set (<= ALPHA_BOUNDS.high) is computed outside the loop and travels with the command.
ALPHA_BOUNDS = Bound(1.0, 40.0, low_inclusive=True)
GAIN_BOUNDS = MappingProxyType({  # ControllerConfig field -> bound (about 50-100x the defaults)
    "k_if_m_per_n_s": Bound(0.0, 1.0),  # integral gain, m/(N s); default 0.02
    "k_pf_m_per_n": Bound(0.0, 0.01, low_inclusive=True),  # proportional gain, m/N; default 1e-4
    "k_a_n_per_m": Bound(0.0, 1.0e5),  # actuator stiffness, N/m; default 2000
})


class OperatorCode(IntEnum):
    """Code of an OPERATOR event (manual operator policy)."""

    SET = 0  # a CMD_OPERATOR velocity applied (the event answers it: cmd_id set)
    # No CMD_OPERATOR for MANUAL_DEADMAN_S of loop time while the hand was moving: its intended
    # velocity went to 0 (event value 0.0, cmd_id 0). Emitted once per lapse.
    DEADMAN = 1


OPERATOR_LABELS = {OperatorCode.SET: "manual-velocity", OperatorCode.DEADMAN: "manual-deadman"}
# A moving manual hand stops unless a CMD_OPERATOR re-arms it within this much loop time (s);
# counted in samples by the kernel (backend/runtime/kernel.py), never on the OS clock. The
# console re-sends a non-zero velocity every 0.1 s.
MANUAL_DEADMAN_S = 0.25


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
    # When loop time 0 was: CLOCK_MONOTONIC seconds (same machine) and Unix seconds (anywhere).
    # A sample at loop time t was due at epoch + t, so "now - (epoch + t)" bounds its latency.
    epoch_monotonic_s: float = 0.0
    epoch_wall_s: float = 0.0
    pid: int = 0  # the loop process (0 = not started), for supervision and fault-injection tests
