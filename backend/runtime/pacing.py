"""Loop pacing arithmetic: which fixed-dt steps are due at a given wall time, at a speed, paused or not.

Pure: the caller passes wall times (any monotonic origin, seconds); no clock is read here.
Loop time ("virtual" time) advances at `speed` x wall time while running and stands still
while paused. It is kept as an anchor (virtual time `v0_s` at wall time `w0_s`) re-set at
every speed change or pause, so at a constant speed there is no accumulated rounding:
with speed 1 and no pause, step k (1-based) is due at exactly `w0_s + k * dt_s`, the
catch-up pacing of the live loop.

A replay is a display (no actuator, backend/plant/replay.py), so it does not catch up
without bound: `max_backlog_s` (wall seconds) caps how far loop time may run ahead of the
steps actually taken, and the excess is dropped (`slipped_s` counts it in loop seconds).
The live loop passes None: there every missed step is run and its lateness counted.
"""

from __future__ import annotations

import math

REPLAY_SPEED_MIN = 0.25
REPLAY_SPEED_MAX = 8.0


class PacingError(ValueError):
    """An invalid speed or backlog bound."""


def check_speed(speed: float) -> float:
    """`speed` if finite and within [REPLAY_SPEED_MIN, REPLAY_SPEED_MAX], else PacingError."""
    if not (math.isfinite(speed) and REPLAY_SPEED_MIN <= speed <= REPLAY_SPEED_MAX):
        raise PacingError(f"replay speed must be in [{REPLAY_SPEED_MIN:g}, {REPLAY_SPEED_MAX:g}], got {speed!r}")
    return float(speed)


class Pacer:
    """Due steps of a fixed-dt loop whose time runs at `speed` x wall time, with pause.

    `dt_s`: step of loop time (s). `now_s`: wall time (s) at which loop time is 0.
    """

    __slots__ = ("dt_s", "speed", "paused", "max_backlog_s", "slipped_s", "_v0_s", "_w0_s")

    def __init__(self, dt_s: float, now_s: float, speed: float = 1.0, max_backlog_s: float | None = None) -> None:
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise PacingError(f"dt_s must be a finite positive step, got {dt_s!r}")
        if max_backlog_s is not None and not max_backlog_s > 0.0:
            raise PacingError(f"max_backlog_s must be > 0 or None, got {max_backlog_s!r}")
        self.dt_s = dt_s
        self.speed = float(speed) if speed == 1.0 else check_speed(speed)
        self.paused = False
        self.max_backlog_s = max_backlog_s
        self.slipped_s = 0.0  # loop time dropped because the steps could not keep up (replay only)
        self._v0_s = 0.0
        self._w0_s = now_s

    def loop_time_s(self, now_s: float) -> float:
        """Loop time (s) the pacing has reached at wall time `now_s` (stands still while paused)."""
        if self.paused:
            return self._v0_s
        return self._v0_s + (now_s - self._w0_s) * self.speed

    def due(self, now_s: float, steps_done: int) -> int:
        """Total number of steps due by wall time `now_s`, given `steps_done` already run (never fewer)."""
        n = int(self.loop_time_s(now_s) / self.dt_s)
        cap = self.max_backlog_s
        if cap is not None and not self.paused:
            limit = steps_done + max(1, int(cap * self.speed / self.dt_s))
            if n > limit:
                # Re-anchor so loop time is `limit` steps at `now_s`: the excess is dropped, not owed.
                v = limit * self.dt_s
                self.slipped_s += self.loop_time_s(now_s) - v
                self._v0_s, self._w0_s = v, now_s
                n = limit
        return n if n > steps_done else steps_done

    def lag_s(self, step: int, now_s: float) -> float:
        """Wall seconds by which step `step` (1-based; due at loop time step*dt) is late at `now_s`."""
        due_wall = self._w0_s + (step * self.dt_s - self._v0_s) / self.speed
        return now_s - due_wall

    def wait_s(self, steps_done: int, now_s: float) -> float:
        """Wall seconds until the next step is due (inf while paused)."""
        if self.paused:
            return math.inf
        return -self.lag_s(steps_done + 1, now_s)

    def set_speed(self, speed: float, now_s: float) -> None:
        """Loop time keeps its value at `now_s` and advances at the new speed from there."""
        speed = check_speed(speed)
        self._v0_s = self.loop_time_s(now_s)
        self._w0_s = now_s
        self.speed = speed

    def pause(self, now_s: float, steps_done: int) -> None:
        """Stop loop time at the last step run: nothing is due while paused, nothing is owed after."""
        if self.paused:
            return
        self._v0_s = min(self.loop_time_s(now_s), steps_done * self.dt_s)
        self._w0_s = now_s
        self.paused = True

    def resume(self, now_s: float) -> None:
        if not self.paused:
            return
        self._w0_s = now_s
        self.paused = False
