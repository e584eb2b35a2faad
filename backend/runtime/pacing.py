"""Loop pacing arithmetic: which fixed-dt steps are due at a given wall time, at a speed, paused or not,
when to wake next, and a trace of where the loop's wall time went between wakes.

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

Wakes (`Pacer.next_wake_s`) sit on a grid of loop time: the loop sleeps until the step whose
number is the next multiple of `wake_steps` is due, then runs every due step; so at 5 kHz and
1 ms wakes each wake runs 5 steps whose lags are 0.8, 0.6, 0.4, 0.2 and 0 ms plus the wake's
own lateness (the default 0.4 ms wake: 2 steps, 0.2 and 0 ms). `WakeTrace` keeps histograms of wake gaps and wake lateness (the OS side) and of
the loop's own work between wakes (commands, steps, statistics), and the worst stalls with
what preceded them, so a loop-overrun alarm can be traced to its cause.
"""

from __future__ import annotations

import bisect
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

    def next_wake_s(self, steps_done: int, now_s: float, wake_steps: int, max_wait_s: float) -> float:
        """Wall time (s) of the next wake: when the next step numbered a multiple of
        `wake_steps` x speed (at least 1) is due, so a wake finds about `wake_steps` steps due
        and the last one on time. At most `max_wait_s` after `now_s` (also while paused); in the
        past when the loop is behind (the caller then runs at once)."""
        if self.paused:
            return now_s + max_wait_s
        n = max(1, int(round(wake_steps * self.speed)))
        k = (steps_done // n + 1) * n
        return min(now_s - self.lag_s(k, now_s), now_s + max_wait_s)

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


# Bin edges (ms) of the wake-trace histograms: bin i counts values in [edge[i-1], edge[i]).
TRACE_EDGES_MS = (0.05, 0.1, 0.2, 0.5, 0.9, 1.1, 1.5, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0)
WORK_PARTS = ("commands", "steps", "stats")


def _histogram_labels(edges: tuple[float, ...]) -> list[str]:
    lo = ("0",) + tuple(f"{e:g}" for e in edges)
    hi = tuple(f"{e:g}" for e in edges) + ("inf",)
    return [f"{a}-{b}" for a, b in zip(lo, hi)]


class WakeTrace:
    """Where the loop's wall time went between wakes. Pure: every time (s) is passed in.

    Per wake: the gap since the previous wake and the lateness against the planned wake time
    (the OS side: a late wake means the process was not scheduled). Per iteration: the time
    spent applying commands, running steps and publishing statistics (the loop's own side).
    A stall is a wake later than `stall_s`, or a part of the loop's work longer than it;
    the `keep` worst are kept with their context (loop wall time since start, which part,
    how many steps/commands, the last command kind).
    """

    __slots__ = ("stall_s", "keep", "t0_s", "wakes", "gap_hist", "late_hist", "work_hist", "gap_max_s",
                 "late_max_s", "work_max_s", "stalls", "_prev_s")

    def __init__(self, t0_s: float, stall_s: float = 0.002, keep: int = 32) -> None:
        self.stall_s = stall_s
        self.keep = keep
        self.t0_s = t0_s
        self.wakes = 0
        n = len(TRACE_EDGES_MS) + 1
        self.gap_hist = [0] * n
        self.late_hist = [0] * n
        self.work_hist = {p: [0] * n for p in WORK_PARTS}
        self.gap_max_s = 0.0
        self.late_max_s = 0.0
        self.work_max_s = dict.fromkeys(WORK_PARTS, 0.0)
        self.stalls: list[dict] = []
        self._prev_s = t0_s

    def wake(self, now_s: float, planned_s: float, **context) -> None:
        """The loop woke at `now_s`, having planned to wake at `planned_s`; `context` (what the
        loop passes: page faults, run-queue wait and CPU steal since it slept, time since the
        last stats publish) is kept with a stall."""
        gap = now_s - self._prev_s
        late = now_s - planned_s
        self._prev_s = now_s
        self.wakes += 1
        self.gap_hist[bisect.bisect_right(TRACE_EDGES_MS, gap * 1e3)] += 1
        self.late_hist[bisect.bisect_right(TRACE_EDGES_MS, max(late, 0.0) * 1e3)] += 1
        if gap > self.gap_max_s:
            self.gap_max_s = gap
        if late > self.late_max_s:
            self.late_max_s = late
        if late > self.stall_s:
            self._stall(now_s, "wake", late, gap_ms=round(gap * 1e3, 3), **context)

    def work(self, now_s: float, commands_s: float, steps_s: float, stats_s: float, n_steps: int,
             n_commands: int, last_command: str) -> None:
        """One iteration's work after the wake at `now_s`: seconds per part, steps run, commands applied."""
        for part, d in (("commands", commands_s), ("steps", steps_s), ("stats", stats_s)):
            self.work_hist[part][bisect.bisect_right(TRACE_EDGES_MS, d * 1e3)] += 1
            if d > self.work_max_s[part]:
                self.work_max_s[part] = d
            if d > self.stall_s:
                self._stall(now_s, part, d, steps=n_steps, commands=n_commands, last_command=last_command)

    def _stall(self, now_s: float, part: str, duration_s: float, **context) -> None:
        entry = {"at_s": round(now_s - self.t0_s, 4), "part": part, "ms": round(duration_s * 1e3, 3), **context}
        stalls = self.stalls
        if len(stalls) < self.keep:
            stalls.append(entry)
            return
        i = min(range(len(stalls)), key=lambda j: stalls[j]["ms"])
        if stalls[i]["ms"] < entry["ms"]:
            stalls[i] = entry

    def summary(self) -> dict:
        """JSON-ready: histograms keyed by bin ("lo-hi" ms), maxima (ms), the worst stalls in time order."""
        labels = _histogram_labels(TRACE_EDGES_MS)
        return {
            "t0_s": self.t0_s,
            "wakes": self.wakes,
            "stall_ms": self.stall_s * 1e3,
            "wake_gap_ms_hist": dict(zip(labels, self.gap_hist)),
            "wake_late_ms_hist": dict(zip(labels, self.late_hist)),
            "work_ms_hist": {p: dict(zip(labels, h)) for p, h in self.work_hist.items()},
            "wake_gap_ms_max": self.gap_max_s * 1e3,
            "wake_late_ms_max": self.late_max_s * 1e3,
            "work_ms_max": {p: v * 1e3 for p, v in self.work_max_s.items()},
            "stalls": sorted(self.stalls, key=lambda e: e["at_s"]),
        }


class BehindTracker:
    """Whether a fixed-dt loop is behind real time: the warning a simulated or replayed plant
    raises instead of a safety stop. Pure: fed one lag (s) per step.

    Behind = `streak_limit` consecutive steps later than `late_s` (the same rule that latches
    LOOP_OVERRUN on a device-clocked plant). Caught up = `clear_steps` consecutive steps on time
    after that, so a host that stalls again and again raises one warning, not one per stall.
    `step` answers RAISED, CLEARED or 0; `worst_s` is the largest lag of the episode.
    """

    RAISED = 1
    CLEARED = -1
    __slots__ = ("late_s", "streak_limit", "clear_steps", "behind", "idle", "worst_s", "_late", "_on_time")

    def __init__(self, late_s: float, streak_limit: int, clear_steps: int) -> None:
        if not (late_s > 0.0 and streak_limit >= 1 and clear_steps >= 1):
            raise PacingError(f"BehindTracker needs late_s > 0 and counts >= 1, got {late_s!r}, "
                              f"{streak_limit!r}, {clear_steps!r}")
        self.late_s = late_s
        self.streak_limit = streak_limit
        self.clear_steps = clear_steps
        self.behind = False
        self.idle = True  # no late streak building and not behind: an on-time step changes nothing
        self.worst_s = 0.0
        self._late = 0
        self._on_time = 0

    def step(self, lag_s: float) -> int:
        """One step's lag (s; NaN counts as late). Callers may skip on-time steps while `idle`."""
        if not (lag_s <= self.late_s):
            self._on_time = 0
            self._late += 1
            self.idle = False
            lag = lag_s if lag_s == lag_s else math.inf
            if lag > self.worst_s:
                self.worst_s = lag
            if not self.behind and self._late >= self.streak_limit:
                self.behind = True
                return self.RAISED
            return 0
        self._late = 0
        if not self.behind:
            self.idle = True
            self.worst_s = 0.0  # a streak too short to warn is forgotten
            return 0
        self._on_time += 1
        if self._on_time >= self.clear_steps:
            self.behind = False
            self.idle = True
            self._on_time = 0
            return self.CLEARED
        return 0
