"""One step of the pipeline: plant -> safety -> controller -> phase tracker/detectors -> friction estimator -> ring.

Used by the live loop (which passes the measured lag) and by offline runs (lag 0). The
kernel owns the only Command object; commands from outside are applied between samples
through `apply`. No clock, no I/O besides writing the telemetry rings.
"""

from __future__ import annotations

import dataclasses
import math

from backend.config import Settings
from backend.control.admittance import AdmittanceController
from backend.control.safety import SafetySupervisor, SafetyTransitionError
from backend.control.stability import StabilityError, make_guard, max_stable_alpha
from backend.estimation.detectors import InsertionDetector
from backend.estimation.friction import EstimatorConfig, FrictionEstimator
from backend.plant.base import Plant
from backend.runtime.ring import Ring
from backend.types import ALARM_PRIORITY, AlarmCode, Command, EventKind, FeedbackMode, RejectReason, SafetyState

# Command kinds sent through the loop's queue as (kind, cmd_id, value_a, value_b).
CMD_PRESS = "press"
CMD_CONTROL = "control"  # value_a = FeedbackMode, value_b = alpha, then optional GAIN_FIELDS values (NaN = unchanged)
GAIN_FIELDS = ("k_if_m_per_n_s", "k_pf_m_per_n", "k_a_n_per_m")  # ControllerConfig fields, in this order
MODE_VALUES = frozenset(int(m) for m in FeedbackMode)
CMD_ESTOP = "estop"
CMD_ACK = "ack"
CMD_ALARM = "alarm"  # value_a = AlarmCode raised outside the loop (recorder faults) -> safe state
CMD_OPERATOR = "operator"  # value_a = intended hand velocity (m/s) for the manual operator policy


class Kernel:
    def __init__(self, settings: Settings, plant: Plant, samples: Ring, events: Ring,
                 estimator: EstimatorConfig | None = None) -> None:
        self.settings = settings
        self.dt_s = settings.loop.dt_s
        self.plant = plant
        self.samples = samples
        self.events = events
        self.safety = SafetySupervisor(settings.safety, settings.device, self.dt_s)
        self.ctrl = AdmittanceController(settings.controller, settings.safety)
        self.guard = make_guard(settings)
        self.ctrl_cfg = settings.controller  # the gains in use (changed by CMD_CONTROL), for the guard
        self.detector = InsertionDetector()
        self.estimator = FrictionEstimator(estimator or EstimatorConfig(), self.dt_s)
        self.cmd = Command(0.0)
        self.n = samples.head  # samples written so far (continue a ring after restart)
        self.event_seq = events.head
        self.reading = plant.reset(seed=settings.loop.seed)
        self.ctrl.reset(self.reading.pos_m)
        self.phase = self.detector.phase
        self.presses = 0

    def emit(self, kind: int, code: int = 0, value: float = 0.0, cmd_id: int = 0) -> None:
        r = self.reading
        self.event_seq += 1
        self.events.write((self.event_seq, kind, code, r.t_s, self.n, r.pos_m, r.tip_depth_m, value, cmd_id))

    def step(self, lag_s: float = 0.0) -> None:
        dt = self.dt_s
        r = self.plant.step(self.cmd, dt)
        self.reading = r
        safety = self.safety
        new_alarm = safety.check(r, lag_s)
        if new_alarm:
            self.emit(EventKind.ALARM, new_alarm, ALARM_PRIORITY.get(new_alarm, 3))
        ctrl = self.ctrl
        if safety.state == SafetyState.NORMAL:
            f = ctrl.update(r.hand_force_n, r.tip_force_n, r.shaft_force_n, r.pos_m, dt)
        else:
            f = 0.0
            if math.isfinite(r.pos_m):
                ctrl.reset(r.pos_m)  # restart from where the needle is once acknowledged
        self.cmd.force_n = safety.limit(f, r)
        if safety.limit_alarm:  # medium-priority warning: a stroke/velocity limit acted on the command
            self.emit(EventKind.ALARM, safety.limit_alarm, ALARM_PRIORITY[safety.limit_alarm])
        det = self.detector
        ev = det.update(r.tip_force_n, r.shaft_force_n, r.vel_mps, dt)
        ph = det.phase
        est = self.estimator
        # The estimator sees only what a conventional needle's base sensor reads: the total force.
        est_f = est.step(r.total_force_n, r.tip_depth_m, ph)
        self.n += 1
        if det.changed:
            self.phase = ph
            self.emit(EventKind.PHASE, ph)
            if ev:
                self.emit(ev, ph, det.confidence)
        self.samples.write((
            self.n, r.t_s, r.pos_m, r.vel_mps, r.tip_depth_m, r.tip_force_n, r.shaft_force_n,
            r.hand_force_n, r.actuator_force_n, self.cmd.force_n, ctrl.x_d_m, ph, safety.state,
            ctrl.mode, ctrl.alpha, r.true_tip_force_n, r.true_friction_n, r.true_layer,
            r.true_membrane_state, est_f, est.tip_force_n, est.disturbance_n, est.param_n_per_m2,
            est_f - r.shaft_force_n, r.total_force_n,
        ))

    def apply(self, kind: str, cmd_id: int, value_a: float = 0.0, value_b: float = 0.0, *more: float) -> None:
        """Apply one command between samples; every command answers with an event carrying cmd_id."""
        if kind == CMD_PRESS:
            self.presses += 1
            self.emit(EventKind.PRESS, 0, float(self.presses), cmd_id)
        elif kind == CMD_CONTROL:
            alpha = float(value_b)
            if not (math.isfinite(alpha) and 1.0 <= alpha <= 40.0) or int(value_a) not in MODE_VALUES:
                self.emit(EventKind.REJECTED, RejectReason.INVALID_VALUE, 0.0, cmd_id)
                return
            gains = {}
            for f, v in zip(GAIN_FIELDS, more):
                v = float(v)
                if v != v:
                    continue  # NaN: keep this gain
                if not (math.isfinite(v) and (v >= 0.0 if f == "k_pf_m_per_n" else v > 0.0)):
                    self.emit(EventKind.REJECTED, RejectReason.INVALID_VALUE, 0.0, cmd_id)
                    return
                gains[f] = v
            cfg = dataclasses.replace(self.ctrl_cfg, **gains) if gains else self.ctrl_cfg
            r = self.reading
            mode = FeedbackMode(int(value_a))
            try:  # the API checks first (422); this keeps the loop safe against any other sender
                self.guard.check(cfg, mode, alpha)
            except StabilityError:
                limit = max_stable_alpha(self.guard.model, cfg, mode)
                self.emit(EventKind.REJECTED, RejectReason.UNSTABLE, limit or 0.0, cmd_id)
                return
            if gains:  # bumpless: x_d and F_a kept across the gain change
                self.ctrl.set_gains(cfg.k_if_m_per_n_s, cfg.k_pf_m_per_n, cfg.k_a_n_per_m,
                                    r.hand_force_n, r.tip_force_n, r.shaft_force_n, r.pos_m)
                self.ctrl_cfg = cfg
            self.ctrl.set_params(mode, alpha, r.hand_force_n, r.tip_force_n, r.shaft_force_n)
            self.emit(EventKind.CONTROL, mode, alpha, cmd_id)
        elif kind == CMD_ESTOP:
            self.safety.estop()
            self.emit(EventKind.ESTOP, AlarmCode.ESTOP, ALARM_PRIORITY[AlarmCode.ESTOP], cmd_id)
        elif kind == CMD_ACK:
            try:
                self.safety.acknowledge()
            except SafetyTransitionError:
                st = self.safety.state
                reason = (RejectReason.NOTHING_TO_ACK if st == SafetyState.NORMAL
                          else RejectReason.STOP_IN_PROGRESS if st == SafetyState.STOPPING
                          else RejectReason.FAULT_PRESENT)
                self.emit(EventKind.REJECTED, reason, 0.0, cmd_id)
                return
            self.ctrl.reset(self.reading.pos_m)
            self.emit(EventKind.ALARM_ACK, 0, 0.0, cmd_id)
        elif kind == CMD_ALARM:
            try:
                code = AlarmCode(int(value_a))
            except (ValueError, OverflowError):
                self.emit(EventKind.REJECTED, RejectReason.INVALID_VALUE, 0.0, cmd_id)
                return
            # Latched like any alarm; the event answers the command even if one is already latched.
            self.safety.trip(code)
            self.emit(EventKind.ALARM, code, ALARM_PRIORITY.get(code, 3), cmd_id)
        elif kind == CMD_OPERATOR:
            # The simulated person's hand, not the actuator: the safety supervisor still limits
            # what the motor does, whatever the hand intends.
            vel = float(value_a)
            set_velocity = getattr(self.plant, "set_operator_velocity", None)
            if not (math.isfinite(vel) and abs(vel) <= 0.010):
                self.emit(EventKind.REJECTED, RejectReason.INVALID_VALUE, 0.0, cmd_id)
                return
            try:
                if set_velocity is None:
                    raise ValueError("plant has no operator")
                set_velocity(vel)
            except ValueError:
                self.emit(EventKind.REJECTED, RejectReason.NOT_MANUAL, 0.0, cmd_id)
                return
            self.emit(EventKind.OPERATOR, 0, vel, cmd_id)
        else:
            self.emit(EventKind.REJECTED, RejectReason.UNKNOWN_COMMAND, 0.0, cmd_id)
