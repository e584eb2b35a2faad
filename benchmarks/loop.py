"""Benchmark the live loop while the API serves stream clients and a REST load.

Starts `needle-console backend` on free loopback ports with frames at `--frame-rate-hz` (60)
and the loop's wake trace on (NEEDLE_CONSOLE_LOOP_TRACE). Phase 1 (idle): no client. Phase 2
(loaded): N WebSocket stream clients reading every message plus a REST loop polling
GET /api/state. The loop's statistics cover its last 10 000 steps (2 s), so they are
snapshotted every 2 s of each phase; the JSON gives the worst and median snapshot, and per
phase the wake trace (histograms of wake gaps / lateness / in-loop work, and the stalls >
2 ms with their cause), the machine's load average and the CPU time stolen by the hypervisor
(/proc/stat), since this machine is shared.
Sample -> client latency: now - (loop epoch + sample loop time) for the newest sample of each
frame (an upper bound: the due time precedes the sample's creation).
Before the server starts, `gc` times the kernel step offline (private rings) under three
collector policies, which is what the loop's gc.freeze() + gc.disable() rests on.

    python benchmarks/loop.py --json out.json [--seconds 10] [--clients 10] [--rest-hz 50]
        [--frame-rate-hz 60] [--spin-s S] [--wake-s S] [--cpu N] [--gc-steps 25000]
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import multiprocessing
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import httpx
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import free_port, wait_healthy, write_result  # noqa: E402


@dataclass
class Backend:
    """A running `needle-console backend` on a free loopback port (see `backend`)."""

    port: int
    token: str  # supervisor token
    operator_token: str
    trace_path: Path  # the loop's wake trace (NEEDLE_CONSOLE_LOOP_TRACE)

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def headers(self) -> dict:
        return {"Authorization": f"Bearer {self.token}"}


@contextlib.contextmanager
def backend(extra_env: dict[str, str] | None = None):
    """Start the real server (`needle-console backend`, own data folder, loop trace on), wait
    until healthy, yield a Backend; stop it with SIGINT (as Ctrl-C) and remove its data."""
    port = free_port()
    tok = "bench-" + os.urandom(8).hex()
    data_dir = tempfile.mkdtemp(prefix="needle-console-bench-")
    b = Backend(port, tok, tok + "-op", Path(data_dir) / "loop-trace.json")
    env = dict(os.environ, NEEDLE_CONSOLE_TOKEN=tok, NEEDLE_CONSOLE_OPERATOR_TOKEN=b.operator_token,
               NEEDLE_CONSOLE_DATA=data_dir, NEEDLE_CONSOLE_LOOP_TRACE=str(b.trace_path), **(extra_env or {}))
    cli = Path(sys.executable).parent / "needle-console"
    proc = subprocess.Popen([str(cli), "backend", "--api-port", str(port)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        try:
            wait_healthy(b.base, proc)
        except RuntimeError as exc:
            err = proc.stderr.read().decode(errors="replace")[-2000:] if proc.poll() is not None else ""
            raise RuntimeError(f"{exc}: {err}") from None
        yield b
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(10)
        shutil.rmtree(data_dir, ignore_errors=True)


def percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q / 100.0 * (len(v) - 1))))]


class StreamReader(threading.Thread):
    def __init__(self, url: str, epoch_s: float, stop: threading.Event) -> None:
        super().__init__(daemon=True)
        self.url, self.epoch_s, self.stop = url, epoch_s, stop
        self.frames = 0
        self.gaps = 0
        self.latency_ms: list[float] = []

    def run(self) -> None:
        last = None
        with connect(self.url, open_timeout=10.0, max_size=2**23) as ws:
            while not self.stop.is_set():
                try:
                    raw = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                now = time.monotonic()
                msg = json.loads(raw)
                if msg["type"] != "frame":
                    continue
                self.frames += 1
                self.latency_ms.append((now - (self.epoch_s + msg["last"]["t_s"])) * 1e3)
                if last is not None and msg["seq_first"] != last + 1:
                    self.gaps += 1
                last = msg["seq_last"]


def rest_load(base: str, headers: dict, hz: float, stop: threading.Event, count: list[int]) -> None:
    with httpx.Client(base_url=base, headers=headers, timeout=5.0) as c:
        while not stop.is_set():
            c.get("/api/state")
            count[0] += 1
            stop.wait(1.0 / hz)


def snapshots(base: str, headers: dict, seconds: float) -> tuple[list[dict], dict, dict]:
    first = httpx.get(base + "/api/state", headers=headers, timeout=5).json()["loop"]
    snaps = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        time.sleep(min(2.0, max(0.0, end - time.monotonic())))
        snaps.append(httpx.get(base + "/api/state", headers=headers, timeout=5).json()["loop"])
    return snaps, first, snaps[-1]


def read_trace(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def steal_s() -> dict[str, float]:
    """CPU seconds the hypervisor has stolen, per CPU ("cpu0", ...) and in all ("cpu"), from /proc/stat."""
    out = {}
    try:
        with open("/proc/stat") as f:
            for line in f:
                if line.startswith("cpu"):
                    fields = line.split()
                    out[fields[0]] = int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        pass
    return out


def trace_delta(before: dict | None, after: dict | None) -> dict | None:
    """The loop's wake trace over one phase: histogram counts after minus before, stalls in between."""
    if not before or not after:
        return None

    def diff(a: dict, b: dict) -> dict:
        return {k: b[k] - a.get(k, 0) for k in b if b[k] - a.get(k, 0)}

    t0 = max((st["at_s"] for st in before["stalls"]), default=-1.0)
    return {
        "wakes": after["wakes"] - before["wakes"],
        "wake_gap_ms_hist": diff(before["wake_gap_ms_hist"], after["wake_gap_ms_hist"]),
        "wake_late_ms_hist": diff(before["wake_late_ms_hist"], after["wake_late_ms_hist"]),
        "work_ms_hist": {p: diff(before["work_ms_hist"][p], h) for p, h in after["work_ms_hist"].items()},
        "stalls": [st for st in after["stalls"] if st["at_s"] > t0],
    }


def phase(base: str, headers: dict, seconds: float, trace_path: Path) -> dict:
    """Snapshots over one phase plus what the machine did meanwhile."""
    tr0, st0 = read_trace(trace_path), steal_s()
    result = summarise(*snapshots(base, headers, seconds))
    time.sleep(1.1)  # the loop rewrites its trace every second
    tr1, st1 = read_trace(trace_path), steal_s()
    result["load_average_1min"] = os.getloadavg()[0]
    result["steal_s"] = {k: round(st1[k] - st0[k], 3) for k in st1 if k in st0}
    result["trace"] = trace_delta(tr0, tr1)
    return result


def gc_study(steps: int, cpu: int | None) -> dict:
    """Kernel step time (private rings, no clock pacing) under three collector policies.

    Runs in a process of its own placed like the loop (pinned, SCHED_FIFO when permitted), so
    scheduling by the shared machine does not drown what the collector does."""
    import dataclasses

    from backend.config import Settings
    from backend.runtime.loop import _real_time, private_kernel

    settings = Settings.build(env={})
    rt = _real_time(dataclasses.replace(settings.loop, cpu=cpu))
    out = {"steps": steps, "objects_tracked": len(gc.get_objects()), "fifo": rt.fifo, "cpu": rt.cpu}
    collections = [0]

    def count(phase_name: str, info: dict) -> None:
        if phase_name == "start":
            collections[0] += 1

    gc.callbacks.append(count)
    try:
        for policy in ("enabled", "frozen", "frozen+disabled"):
            kernel = private_kernel(settings)
            try:
                for _ in range(200):  # compile / cache load, first-touch of the rows
                    kernel.step()
                gc.collect()
                if policy != "enabled":
                    gc.freeze()
                if policy == "frozen+disabled":
                    gc.disable()
                collections[0] = 0
                times = []
                now = time.perf_counter
                step = kernel.step
                for _ in range(steps):
                    a = now()
                    step()
                    times.append(now() - a)
            finally:
                gc.enable()
                gc.unfreeze()
                kernel.plant.close()
            us = [t * 1e6 for t in times]
            out[policy] = {"step_us_p50": percentile(us, 50), "step_us_p99": percentile(us, 99),
                           "step_us_p99_9": percentile(us, 99.9), "step_us_max": max(us),
                           "collections": collections[0]}
    finally:
        gc.callbacks.remove(count)
    return out


def summarise(snaps: list[dict], first: dict, last: dict) -> dict:
    p99 = [s["lag_ms_p99"] for s in snaps]
    due = last["steps_due"] - first["steps_due"]
    return {
        "lag_ms_p50": statistics.median(s["lag_ms_p50"] for s in snaps),
        "lag_ms_p99": max(p99),
        "lag_ms_p99_median_window": statistics.median(p99),
        "step_us_median": statistics.median(s["step_us_median"] for s in snaps),
        "steps_run_fraction": (last["steps_run"] - first["steps_run"]) / due if due else None,
        "overruns": last["overruns"] - first["overruns"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True, help="output file")
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each phase")
    ap.add_argument("--clients", type=int, default=10)
    ap.add_argument("--rest-hz", type=float, default=50.0)
    ap.add_argument("--frame-rate-hz", type=float, default=60.0, help="the server's stream frame rate")
    ap.add_argument("--spin-s", type=float, default=None, help="loop.spin_s for this run (default: the config's)")
    ap.add_argument("--wake-s", type=float, default=None, help="loop.wake_period_s for this run (default: the config's)")
    ap.add_argument("--cpu", default=None, help="loop.cpu for this run: an index or 'none' (default: the config's)")
    ap.add_argument("--gc-steps", type=int, default=25000, help="steps per policy of the offline gc study (0 = skip)")
    args = ap.parse_args()

    load_start = os.getloadavg()
    gc_result = None
    if args.gc_steps:
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            cpu = -1 if args.cpu is None else None if args.cpu.lower() == "none" else int(args.cpu)
            gc_result = pool.submit(gc_study, args.gc_steps, cpu).result()
    extra = {"NEEDLE_CONSOLE_FRAME_RATE_HZ": str(args.frame_rate_hz)}
    if args.spin_s is not None:
        extra["NEEDLE_CONSOLE_LOOP_SPIN_S"] = str(args.spin_s)
    if args.wake_s is not None:
        extra["NEEDLE_CONSOLE_LOOP_WAKE_S"] = str(args.wake_s)
    if args.cpu is not None:
        extra["NEEDLE_CONSOLE_LOOP_CPU"] = str(args.cpu)
    with backend(extra) as b:
        time.sleep(2.0)  # past the start-up transient
        idle = phase(b.base, b.headers, args.seconds, b.trace_path)

        epoch = httpx.get(b.base + "/api/state", headers=b.headers, timeout=5).json()["loop"]["epoch_monotonic_s"]
        stop = threading.Event()
        readers = [StreamReader(f"ws://127.0.0.1:{b.port}/api/stream?token={b.token}", epoch, stop)
                   for _ in range(args.clients)]
        rest_count = [0]
        rest = threading.Thread(target=rest_load, args=(b.base, b.headers, args.rest_hz, stop, rest_count),
                                daemon=True)
        for r in readers:
            r.start()
        rest.start()
        loaded = phase(b.base, b.headers, args.seconds, b.trace_path)
        stop.set()
        for r in readers:
            r.join(2)
        rest.join(2)
        real_time = read_trace(b.trace_path) or {}

    lat = [x for r in readers for x in r.latency_ms]
    frame_rate = [r.frames / args.seconds for r in readers]
    result = {
        "benchmark": "loop",
        "seconds_per_phase": args.seconds,
        "clients": args.clients,
        "frame_rate_hz": args.frame_rate_hz,
        "rest_requests": rest_count[0],
        "loop_fifo": real_time.get("fifo"),
        "loop_cpu": real_time.get("cpu"),
        "loop_spin": real_time.get("spin"),
        "loop_warnings": real_time.get("warnings"),
        "step_us_median": loaded["step_us_median"],
        "steps_run_fraction": loaded["steps_run_fraction"],
        "lag_ms_p50": loaded["lag_ms_p50"],
        "lag_ms_p99": loaded["lag_ms_p99"],
        "lag_ms_p99_idle": idle["lag_ms_p99"],
        "lag_p99_loaded_over_idle": loaded["lag_ms_p99"] / idle["lag_ms_p99"] if idle["lag_ms_p99"] else None,
        "overruns_loaded": loaded["overruns"],
        "overruns_idle": idle["overruns"],
        "steps_run_fraction_idle": idle["steps_run_fraction"],
        "ws_latency_ms_p50": percentile(lat, 50),
        "ws_latency_ms_p95": percentile(lat, 95),
        "ws_frames_per_s_per_client_min": min(frame_rate) if frame_rate else None,
        "ws_frame_gaps": sum(r.gaps for r in readers),
        "load_average_at_start": load_start[0],
        "idle": idle,
        "loaded": loaded,
        "gc": gc_result,
        "note": "lag_ms_p99 = worst 2-s window of the phase; latency is an upper bound (from due time)",
    }
    write_result(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
