"""Safety supervisor: an explicit state machine that checks every reading and limits every command.

States: NORMAL -> STOPPING (category-1 controlled stop) -> SAFE (actuator force off), or
NORMAL -> SAFE directly (category 0). SAFE is latched until `acknowledge()`.

Stop categories (IEC 60204-1):
- cat 0 (force off at once) for faults that make the sensors untrustworthy: a NaN/Inf
  reading, an encoder jump, a stale/repeated reading. Braking needs a velocity we can no
  longer believe, so the actuator lets go and the needle stays in the operator's hand.
- cat 1 (brake to standstill, then force off) for faults where the encoder is still
  trustworthy: e-stop, a saturated force sensor, a loop overrun streak, a lost link.
  Braking ends at standstill or after `stop_timeout_s` (the operator's hand may keep
  pushing the needle, so standstill is not guaranteed); the force is then off.
"""

from __future__ import annotations

import math

from backend.config import DeviceConfig, SafetyConfig
from backend.types import AlarmCode, Reading, SafetyState

CAT0 = frozenset({AlarmCode.NONFINITE_READING, AlarmCode.ENCODER_JUMP, AlarmCode.STALE_READING})


class SafetyTransitionError(RuntimeError):
    """An illegal safety state transition was requested (e.g. acknowledge while NORMAL)."""


class SafetySupervisor:
    __slots__ = (
        "cfg", "state", "alarm", "max_force_n", "max_vel_mps", "soft_min_m", "soft_max_m",
        "jump_limit_m", "tip_fs_n", "other_fs_n", "_last_seq", "_last_pos_m", "_late_streak",
        "longest_streak", "_fault_now", "_stop_steps", "_stop_limit_steps",
    )

    def __init__(self, cfg: SafetyConfig, device: DeviceConfig, dt_s: float) -> None:
        self.cfg = cfg
        self.max_force_n = min(cfg.max_force_n, device.max_force_n)
        self.max_vel_mps = min(cfg.max_vel_mps, device.max_vel_mps)
        self.soft_min_m = cfg.stroke_min_m + cfg.soft_margin_m
        self.soft_max_m = cfg.stroke_max_m - cfg.soft_margin_m
        # An encoder may move at most v_max*dt plus one quantum between samples.
        self.jump_limit_m = self.max_vel_mps * dt_s + device.encoder_resolution_m * 1.0001
        self._stop_limit_steps = max(1, int(round(cfg.stop_timeout_s / dt_s)))
        self.tip_fs_n = device.tip_full_scale_n
        self.other_fs_n = device.other_full_scale_n
        self.reset()

    def reset(self) -> None:
        self.state = SafetyState.NORMAL
        self.alarm = AlarmCode.NONE
        self._last_seq = -1
        self._last_pos_m = math.nan
        self._late_streak = 0
        self.longest_streak = 0
        self._fault_now = AlarmCode.NONE
        self._stop_steps = 0

    # -- checks -------------------------------------------------------------------------
    def _classify(self, r: Reading) -> AlarmCode:
        vals = (r.pos_m, r.vel_mps, r.tip_force_n, r.shaft_force_n, r.hand_force_n, r.actuator_force_n)
        for v in vals:
            if not math.isfinite(v):
                return AlarmCode.NONFINITE_READING
        if self._last_seq >= 0 and r.seq != self._last_seq + 1:
            return AlarmCode.STALE_READING
        if self._last_pos_m == self._last_pos_m and abs(r.pos_m - self._last_pos_m) > self.jump_limit_m:
            return AlarmCode.ENCODER_JUMP
        if abs(r.tip_force_n) >= self.tip_fs_n or max(
            abs(r.shaft_force_n), abs(r.hand_force_n), abs(r.actuator_force_n)
        ) >= self.other_fs_n:
            return AlarmCode.SENSOR_SATURATED
        return AlarmCode.NONE

    def check(self, r: Reading, lag_s: float) -> AlarmCode:
        """Check one reading (and the loop's lag for it). Returns a newly raised alarm or NONE."""
        code = self._classify(r)
        self._last_seq = r.seq
        self._last_pos_m = r.pos_m if math.isfinite(r.pos_m) else math.nan
        if lag_s > self.cfg.overrun_lag_s:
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
        """The command actually sent: within +-max force, braking above v_max and near the ends."""
        cfg = self.cfg
        v = r.vel_mps if math.isfinite(r.vel_mps) else 0.0
        if self.state == SafetyState.SAFE:
            return 0.0
        if self.state == SafetyState.STOPPING:
            self._stop_steps += 1
            if abs(v) < cfg.stop_vel_mps or self._stop_steps >= self._stop_limit_steps:
                self.state = SafetyState.SAFE  # stopped, or braking timed out: force off
                return 0.0
            force_n = -cfg.brake_damping_n_s_per_m * v
        elif not math.isfinite(force_n):
            force_n = 0.0
        else:
            x = r.pos_m
            # Allowed speed shrinks linearly towards each soft limit (deceleration before the end).
            v_fwd = min(self.max_vel_mps, max(self.soft_max_m - x, 0.0) / 0.3)
            v_bwd = min(self.max_vel_mps, max(x - self.soft_min_m, 0.0) / 0.3)
            if v > v_fwd:
                force_n = min(force_n, -cfg.brake_damping_n_s_per_m * (v - v_fwd))
            elif v < -v_bwd:
                force_n = max(force_n, cfg.brake_damping_n_s_per_m * (-v_bwd - v))
        m = self.max_force_n
        return min(max(force_n, -m), m)
