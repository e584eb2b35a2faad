"""Safety supervisor: an explicit state machine that checks every reading and limits every command.

States: NORMAL -> STOPPING (category-1 controlled stop) -> SAFE (actuator force off), or
NORMAL/STOPPING -> SAFE directly (category 0). SAFE is latched until `acknowledge()`, which
is refused while the fault is still present. Every fault is acted on in the same step it is
detected: `check(reading)` then `limit(command, reading)` on that reading.

Stop categories (IEC 60204-1), `CAT0` below; everything else is category 1:
- cat 0 (force off at once) where braking would need information we no longer have:
  a NaN/Inf reading, an encoder jump (> v_max*dt + one quantum), a stale reading (sequence
  number not exactly one more than the last, or reading time not advancing), and a lost link
  (`Reading.link_ok` False or readings further apart than `link_timeout_s`: the velocity is
  unknown and a command may not even reach the device, whose own watchdog must also drop the
  force). The actuator lets go; the needle stays in the operator's hand.
- cat 1 (brake with `brake_damping_n_s_per_m` until below `stop_vel_mps`, or for at most
  `stop_timeout_s` since the hand may keep pushing, then force off) where the encoder is still
  trustworthy: e-stop, a saturated force sensor, a loop overrun streak, and alarms raised
  outside the loop (recorder faults, via `trip`).

Limits on the command actually sent, in every state: |F| <= max_force_n (10 N), never NaN;
above v_max (10 mm/s) the command brakes against the motion; the allowed speed towards a
soft stroke limit (`soft_margin_m` inside 0-130 mm) shrinks to zero at it
(distance / `decel_time_s`), and past a soft limit the command never pushes further out.
When a limit acts the supervisor raises a medium-priority STROKE_LIMIT / VELOCITY_LIMIT
alarm (`limit_alarm`, at most once per `limit_alarm_hold_s`); these do not stop the device.
"""

from __future__ import annotations

import math

from backend.config import DeviceConfig, SafetyConfig
from backend.types import AlarmCode, Reading, SafetyState

CAT0 = frozenset({AlarmCode.NONFINITE_READING, AlarmCode.ENCODER_JUMP, AlarmCode.STALE_READING,
                  AlarmCode.LINK_LOST})


class SafetyTransitionError(RuntimeError):
    """An illegal safety state transition was requested (e.g. acknowledge while NORMAL)."""


class SafetySupervisor:
    __slots__ = (
        "cfg", "state", "alarm", "max_force_n", "max_vel_mps", "soft_min_m", "soft_max_m",
        "jump_limit_m", "tip_fs_n", "other_fs_n", "_last_seq", "_last_pos_m", "_last_t_s", "_late_streak",
        "longest_streak", "_fault_now", "_stop_steps", "_stop_limit_steps", "coaxial", "dt_s",
        "limit_alarm", "_limit_hold_steps", "_limit_quiet_steps",
    )

    def __init__(self, cfg: SafetyConfig, device: DeviceConfig, dt_s: float) -> None:
        self.cfg = cfg
        self.dt_s = dt_s
        self.max_force_n = min(cfg.max_force_n, device.max_force_n)
        self.max_vel_mps = min(cfg.max_vel_mps, device.max_vel_mps)
        self.soft_min_m = cfg.stroke_min_m + cfg.soft_margin_m
        self.soft_max_m = cfg.stroke_max_m - cfg.soft_margin_m
        # An encoder may move at most v_max*dt plus one quantum between samples.
        self.jump_limit_m = self.max_vel_mps * dt_s + device.encoder_resolution_m * 1.0001
        self._stop_limit_steps = max(1, int(round(cfg.stop_timeout_s / dt_s)))
        self._limit_hold_steps = max(1, int(round(cfg.limit_alarm_hold_s / dt_s)))
        self.tip_fs_n = device.tip_full_scale_n
        self.other_fs_n = device.other_full_scale_n
        # A conventional needle has no tip/shaft sensors (NaN in the reading): its base sensor
        # reads total_force_n instead. Check only the channels the device has.
        self.coaxial = device.needle == "coaxial"
        self.reset()

    def reset(self) -> None:
        self.state = SafetyState.NORMAL
        self.alarm = AlarmCode.NONE
        self._last_seq = -1
        self._last_pos_m = math.nan
        self._last_t_s = math.nan
        self._late_streak = 0
        self.longest_streak = 0
        self._fault_now = AlarmCode.NONE
        self._stop_steps = 0
        self.limit_alarm = AlarmCode.NONE
        self._limit_quiet_steps = self._limit_hold_steps

    # -- checks -------------------------------------------------------------------------
    def _classify(self, r: Reading) -> AlarmCode:
        if not r.link_ok:
            return AlarmCode.LINK_LOST  # checked first: the other fields are stale then
        if self.coaxial:
            vals = (r.t_s, r.pos_m, r.vel_mps, r.tip_force_n, r.shaft_force_n, r.hand_force_n, r.actuator_force_n)
            tip, other = abs(r.tip_force_n), max(abs(r.shaft_force_n), abs(r.hand_force_n), abs(r.actuator_force_n))
        else:
            vals = (r.t_s, r.pos_m, r.vel_mps, r.total_force_n, r.hand_force_n, r.actuator_force_n)
            tip, other = 0.0, max(abs(r.total_force_n), abs(r.hand_force_n), abs(r.actuator_force_n))
        for v in vals:
            if not math.isfinite(v):
                return AlarmCode.NONFINITE_READING
        if self._last_seq >= 0 and r.seq != self._last_seq + 1:
            return AlarmCode.STALE_READING
        last_t = self._last_t_s
        if last_t == last_t:
            gap = r.t_s - last_t
            if gap <= 0.0:
                return AlarmCode.STALE_READING
            if gap > self.cfg.link_timeout_s:
                return AlarmCode.LINK_LOST
        if self._last_pos_m == self._last_pos_m and abs(r.pos_m - self._last_pos_m) > self.jump_limit_m:
            return AlarmCode.ENCODER_JUMP
        if tip >= self.tip_fs_n or other >= self.other_fs_n:
            return AlarmCode.SENSOR_SATURATED
        return AlarmCode.NONE

    def check(self, r: Reading, lag_s: float) -> AlarmCode:
        """Check one reading (and the loop's lag for it, s). Returns a newly raised alarm or NONE."""
        code = self._classify(r)
        self._last_seq = r.seq
        self._last_pos_m = r.pos_m if math.isfinite(r.pos_m) else math.nan
        self._last_t_s = r.t_s if math.isfinite(r.t_s) else math.nan
        if not (lag_s <= self.cfg.overrun_lag_s):  # NaN lag counts as late
            self._late_streak += 1
            if self._late_streak > self.longest_streak:
                self.longest_streak = self._late_streak
            if code == AlarmCode.NONE and self._late_streak >= self.cfg.overrun_streak_limit:
                code = AlarmCode.LOOP_OVERRUN
        else:
            self._late_streak = 0
        self._fault_now = code
        if code != AlarmCode.NONE:
            return self.trip(code)
        return AlarmCode.NONE

    def trip(self, code: AlarmCode) -> AlarmCode:
        """Enter the safe path for `code`. Returns `code` if it is a new alarm, else NONE."""
        if self.state == SafetyState.SAFE:
            return AlarmCode.NONE  # already latched
        if code in CAT0:
            self.state = SafetyState.SAFE
        elif self.state == SafetyState.NORMAL:
            self.state = SafetyState.STOPPING
            self._stop_steps = 0
        else:
            return AlarmCode.NONE  # already stopping for an earlier alarm
        self.alarm = code
        return code

    def estop(self) -> AlarmCode:
        return self.trip(AlarmCode.ESTOP)

    def acknowledge(self) -> None:
        """Leave the latched safe state; only legal in SAFE with the fault gone."""
        if self.state == SafetyState.NORMAL:
            raise SafetyTransitionError("nothing to acknowledge: no alarm is active")
        if self.state == SafetyState.STOPPING:
            raise SafetyTransitionError("controlled stop still in progress; acknowledge once stopped")
        if self._fault_now != AlarmCode.NONE:
            raise SafetyTransitionError(f"fault still present: {self._fault_now.name}")
        self.state = SafetyState.NORMAL
        self.alarm = AlarmCode.NONE
        self._late_streak = 0

    # -- limits -------------------------------------------------------------------------
    def limit(self, force_n: float, r: Reading) -> float:
        """The command actually sent (N): within +-max force, finite, braking above v_max and near the ends.

        Sets `limit_alarm` to STROKE_LIMIT / VELOCITY_LIMIT when a limit newly acts (NONE otherwise).
        """
        cfg = self.cfg
        self.limit_alarm = AlarmCode.NONE
        v = r.vel_mps
        x = r.pos_m
        if self.state == SafetyState.SAFE:
            return 0.0
        if not (math.isfinite(v) and math.isfinite(x)):
            # Blind: no braking or stroke limit is possible. `check` has tripped cat 0 on this
            # reading already; this only guards a caller that skipped it.
            self.trip(AlarmCode.NONFINITE_READING)
            return 0.0
        if self.state == SafetyState.STOPPING:
            self._stop_steps += 1
            if abs(v) < cfg.stop_vel_mps or self._stop_steps >= self._stop_limit_steps:
                self.state = SafetyState.SAFE  # stopped, or braking timed out: force off
                return 0.0
            force_n = -cfg.brake_damping_n_s_per_m * v
        else:
            if not math.isfinite(force_n):
                force_n = 0.0
            # Allowed speed shrinks linearly towards each soft limit (deceleration before the end).
            v_fwd = min(self.max_vel_mps, max(self.soft_max_m - x, 0.0) / cfg.decel_time_s)
            v_bwd = min(self.max_vel_mps, max(x - self.soft_min_m, 0.0) / cfg.decel_time_s)
            code = AlarmCode.NONE
            if v > v_fwd:
                force_n = min(force_n, -cfg.brake_damping_n_s_per_m * (v - v_fwd))
                code = AlarmCode.VELOCITY_LIMIT if v > self.max_vel_mps else AlarmCode.STROKE_LIMIT
            elif v < -v_bwd:
                force_n = max(force_n, cfg.brake_damping_n_s_per_m * (-v_bwd - v))
                code = AlarmCode.VELOCITY_LIMIT if v < -self.max_vel_mps else AlarmCode.STROKE_LIMIT
            # Past a soft limit the actuator never pushes further out, even from standstill.
            if x >= self.soft_max_m and force_n > 0.0:
                force_n = 0.0
                code = code or AlarmCode.STROKE_LIMIT
            elif x <= self.soft_min_m and force_n < 0.0:
                force_n = 0.0
                code = code or AlarmCode.STROKE_LIMIT
            if code:
                if self._limit_quiet_steps >= self._limit_hold_steps:
                    self.limit_alarm = code
                self._limit_quiet_steps = 0
            elif self._limit_quiet_steps < self._limit_hold_steps:
                self._limit_quiet_steps += 1
        m = self.max_force_n
        return min(max(force_n, -m), m)
