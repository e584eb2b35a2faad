"""The real-time loop process: fixed-dt catch-up stepping of the kernel, commands between samples.

Catch-up pacing (simulated plant): wake about every `wake_period_s`, run every step whose
due time has passed, at fixed dt; lag = wall time at the step - the step's due time. The
loop only writes the shared-memory rings; it never blocks on the web side. It exits on a
"stop" command or when its parent process dies (no orphans).
"""

from __future__ import annotations

import gc
import multiprocessing as mp
import os
import queue
import signal
import sys

import numpy as np

from backend.clock import MonotonicClock, wall_time_s
from backend.config import Settings
from backend.plant import make_plant
from backend.plant.replay import ReplayEnd, ReplayPlant
from backend.runtime.kernel import Kernel
from backend.runtime.pacing import Pacer, PacingError
from backend.runtime.ring import Ring, Stat, Telemetry
from backend.types import EventKind, LoopStats, RejectReason, ReplayStatus

CMD_STOP = "stop"
# Replay runs only: value_a = speed (NaN = unchanged), value_b = 1 pause / 0 resume (NaN = unchanged).
# Answered by a REPLAY event (code = ReplayStatus, value = speed); REJECTED for a bad speed.
CMD_REPLAY = "replay"
# A replay is a display: it never owes more than this much wall time of steps (backend/runtime/pacing.py).
REPLAY_MAX_BACKLOG_S = 0.05


class LoopStartError(RuntimeError):
    """The loop process did not come up."""


def _publish_stats(stats: np.ndarray, now_s: float, kernel: Kernel, steps_due: int, lags: np.ndarray,
                   costs: np.ndarray, filled: int, overruns: int, lag_max_s: float) -> None:
    if filled:
        lw = lags[:filled]
        cw = costs[:filled]
        p50, p99 = np.percentile(lw, (50.0, 99.0))
        c50, c99 = np.percentile(cw, (50.0, 99.0))
        stats[Stat.LAG_P50_S] = p50
        stats[Stat.LAG_P99_S] = p99
        stats[Stat.STEP_US_MEDIAN] = c50 * 1e6
        stats[Stat.STEP_US_P99] = c99 * 1e6
    stats[Stat.LAG_MAX_S] = lag_max_s
    stats[Stat.LOOP_TIME_S] = kernel.reading.t_s
    stats[Stat.STEPS_RUN] = kernel.n
    stats[Stat.STEPS_DUE] = steps_due
    stats[Stat.OVERRUNS] = overruns
    stats[Stat.LONGEST_STREAK] = kernel.safety.longest_streak
    stats[Stat.HEARTBEAT_WALL_S] = now_s


LOOP_FIFO_PRIORITY = 10
LOOP_NICE = -10


def _raise_priority() -> str:
    """Give the loop process CPU precedence over the web side and the display (same machine).

    SCHED_FIFO when permitted (root or CAP_SYS_NICE); else a lower niceness; else normal
    priority with a warning. The loop sleeps every wake, so FIFO cannot starve the machine.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(LOOP_FIFO_PRIORITY))
        return f"loop process priority: SCHED_FIFO {LOOP_FIFO_PRIORITY}"
    except (PermissionError, OSError, AttributeError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, LOOP_NICE)
        msg = f"loop process priority: nice {LOOP_NICE} (SCHED_FIFO not permitted)"
    except (PermissionError, OSError) as exc:
        msg = f"loop process priority: normal (neither SCHED_FIFO nor nice {LOOP_NICE} permitted: {exc})"
    print(f"needle-console: warning: {msg}", file=sys.stderr, flush=True)
    return msg


WARM_UP_STEPS = 20


def _warm_up(settings: Settings) -> None:
    """Run a throwaway kernel for a few steps (private rings, own plant) so every compiled
    function is compiled, or loaded from numba's cache, before the clock starts and before the
    process gets real-time priority: a first-call compile inside the loop would stall it for
    seconds (and, at SCHED_FIFO, hog a core while doing so)."""
    from backend.types import EVENT_DTYPE, SAMPLE_DTYPE

    n = WARM_UP_STEPS + 1
    samples = Ring(memoryview(bytearray(Ring.nbytes(SAMPLE_DTYPE, 4096))), 0, SAMPLE_DTYPE, 4096)
    events = Ring(memoryview(bytearray(Ring.nbytes(EVENT_DTYPE, 256))), 0, EVENT_DTYPE, 256)
    plant = make_plant(settings.plant, settings)
    try:
        kernel = Kernel(settings, plant, samples, events)
        for _ in range(n):
            kernel.step()
    except ReplayEnd:
        pass
    finally:
        plant.close()


def run_loop(settings: Settings, shm_name: str, commands: "mp.Queue", ready: "mp.Event") -> None:
    """Entry point of the loop process (spawned)."""
    # The parent owns shutdown: Ctrl-C in a terminal reaches the whole process group.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _warm_up(settings)
    _raise_priority()
    cfg = settings.loop
    tele = Telemetry.attach(shm_name, cfg.ring_samples, cfg.ring_events)
    plant = make_plant(settings.plant, settings)
    kernel = Kernel(settings, plant, tele.samples, tele.events)
    clock = MonotonicClock()
    stats = tele.stats
    dt = kernel.dt_s
    window = cfg.stats_window_steps
    lags = np.zeros(window)
    costs = np.zeros(window)
    filled = 0
    wi = 0
    overruns = 0
    lag_max = 0.0
    overrun_lag = settings.safety.overrun_lag_s
    # A replay feeds the kernel lag 0 (the recording's own timing is what it was, as offline
    # replay does); its pacing lag still reaches the statistics.
    replay = isinstance(plant, ReplayPlant)
    ended = False
    parent = os.getppid()
    # Warm up before the clock starts: touch every ring page (no page faults mid-loop; no reader
    # looks before `ready`) and the statistics code path.
    tele.samples.rows[:] = np.zeros(1, dtype=tele.samples.rows.dtype)
    tele.events.rows[:] = np.zeros(1, dtype=tele.events.rows.dtype)
    np.percentile(lags[:16], (50.0, 99.0))
    # The step allocates only floats (no reference cycles): keep the collector from pausing it.
    gc.collect()
    gc.freeze()
    gc.disable()

    t0 = clock.now_s()
    pacer = Pacer(dt, t0, max_backlog_s=REPLAY_MAX_BACKLOG_S if replay else None)
    stats[Stat.PID] = os.getpid()
    stats[Stat.STARTED_WALL_S] = t0
    stats[Stat.EPOCH_WALL_S] = wall_time_s() - (clock.now_s() - t0)
    stats[Stat.RUNNING] = 1.0
    kernel.emit(EventKind.LOOP_STARTED)
    _publish_stats(stats, t0, kernel, 0, lags, costs, 0, 0, 0.0)
    ready.set()
    steps = 0
    next_stats = t0 + 0.1
    next_parent_check = t0 + 0.2
    now_fn = clock.now_s
    try:
        while True:
            # Commands apply between samples, in arrival order.
            while True:
                try:
                    cmd = commands.get_nowait()
                except queue.Empty:
                    break
                if cmd[0] == CMD_STOP:
                    return
                if cmd[0] == CMD_REPLAY and replay:
                    _apply_replay(kernel, pacer, cmd, now_fn(), steps, ended)
                    continue
                kernel.apply(*cmd)
            now = now_fn()
            due = pacer.due(now, steps)
            while steps < due:
                ta = now_fn()
                lag = pacer.lag_s(steps + 1, ta)
                try:
                    kernel.step(0.0 if replay else lag)
                except ReplayEnd:
                    # Hold the last sample (the ring's newest row) and say so; nothing more is due.
                    ended = True
                    pacer.pause(ta, steps)
                    kernel.emit(EventKind.REPLAY, ReplayStatus.ENDED, pacer.speed)
                    due = steps
                    break
                tb = now_fn()
                steps += 1
                lags[wi] = lag
                costs[wi] = tb - ta
                wi += 1
                if wi == window:
                    wi = 0
                if filled < window:
                    filled += 1
                if lag > overrun_lag:
                    overruns += 1
                if lag > lag_max:
                    lag_max = lag
            if now >= next_stats:
                _publish_stats(stats, now, kernel, due, lags, costs, filled, overruns, lag_max)
                next_stats = now + 0.1
            if now >= next_parent_check:
                if os.getppid() != parent:
                    return  # parent died: never leave an orphan driving the plant
                next_parent_check = now + 0.2
            rest = pacer.wait_s(steps, now_fn())
            clock.sleep_s(min(max(rest, 0.0002), cfg.wake_period_s))
    finally:
        stats[Stat.RUNNING] = 0.0
        plant.close()
        tele.close()


def _apply_replay(kernel: Kernel, pacer: Pacer, cmd: tuple, now_s: float, steps: int, ended: bool) -> None:
    """Speed and pause of a replay (CMD_REPLAY), answered by a REPLAY event with the resulting status."""
    _, cmd_id, speed, pause = cmd
    try:
        if speed == speed:  # not NaN
            pacer.set_speed(speed, now_s)
    except PacingError:
        kernel.emit(EventKind.REJECTED, RejectReason.INVALID_VALUE, pacer.speed, cmd_id)
        return
    if pause == pause and not ended:
        if pause:
            pacer.pause(now_s, steps)
        else:
            pacer.resume(now_s)
    status = ReplayStatus.ENDED if ended else ReplayStatus.PAUSED if pacer.paused else ReplayStatus.PLAYING
    kernel.emit(EventKind.REPLAY, status, pacer.speed, cmd_id)


class LoopProcess:
    """API-side handle of the loop process: owns the shared memory and the command queue."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        cfg = settings.loop
        self.telemetry = Telemetry.create(cfg.ring_samples, cfg.ring_events)
        ctx = mp.get_context("spawn")
        self._commands = ctx.Queue()
        self._ready = ctx.Event()
        self._proc = ctx.Process(
            target=run_loop,
            args=(settings, self.telemetry.name, self._commands, self._ready),
            name="needle-console-loop",
            daemon=True,
        )
        self._clock = MonotonicClock()

    def start(self, timeout_s: float = 30.0) -> None:
        self._proc.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise LoopStartError(f"loop process did not start within {timeout_s:.0f} s")

    def send(self, kind: str, cmd_id: int, value_a: float = 0.0, value_b: float = 0.0, *more: float) -> None:
        self._commands.put((kind, cmd_id, value_a, value_b, *more))

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def stats(self) -> LoopStats:
        s = self.telemetry.stats
        return LoopStats(
            running=bool(s[Stat.RUNNING]) and self.alive,
            loop_time_s=float(s[Stat.LOOP_TIME_S]),
            steps_run=int(s[Stat.STEPS_RUN]),
            steps_due=int(s[Stat.STEPS_DUE]),
            lag_ms_p50=float(s[Stat.LAG_P50_S]) * 1e3,
            lag_ms_p99=float(s[Stat.LAG_P99_S]) * 1e3,
            lag_ms_max=float(s[Stat.LAG_MAX_S]) * 1e3,
            overruns=int(s[Stat.OVERRUNS]),
            longest_overrun_streak=int(s[Stat.LONGEST_STREAK]),
            step_us_median=float(s[Stat.STEP_US_MEDIAN]),
            step_us_p99=float(s[Stat.STEP_US_P99]),
            heartbeat_age_s=max(0.0, self._clock.now_s() - float(s[Stat.HEARTBEAT_WALL_S])),
            epoch_monotonic_s=float(s[Stat.STARTED_WALL_S]),
            epoch_wall_s=float(s[Stat.EPOCH_WALL_S]),
        )

    def stop(self, timeout_s: float = 1.5) -> None:
        """Stop the loop (graceful, then terminate, then kill) and release the shared memory."""
        if self._proc.is_alive():
            try:
                self._commands.put((CMD_STOP, 0, 0.0, 0.0))
            except (ValueError, OSError):
                pass
            self._proc.join(timeout_s)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(0.5)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(0.5)
        self._commands.close()
        self._commands.join_thread()
        self.telemetry.close()
