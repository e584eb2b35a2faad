"""Benchmark the live loop while the API serves stream clients and a REST load.

Starts `needle-console backend` on free loopback ports. Phase 1 (idle): no client. Phase 2
(loaded): N WebSocket stream clients reading every message plus a REST loop polling
GET /api/state. The loop's statistics cover its last 10 000 steps (2 s), so they are
snapshotted every 2 s of each phase; the JSON gives the worst and median snapshot.
Sample -> client latency: now - (loop epoch + sample loop time) for the newest sample of each
frame (an upper bound: the due time precedes the sample's creation).

    python benchmarks/loop.py --json out.json [--seconds 10] [--clients 10] [--rest-hz 50]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import free_port, wait_healthy, write_result  # noqa: E402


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
    args = ap.parse_args()

    port = free_port()
    tok = "bench-" + os.urandom(8).hex()
    data_dir = tempfile.mkdtemp(prefix="needle-console-bench-")
    env = dict(os.environ, NEEDLE_CONSOLE_TOKEN=tok, NEEDLE_CONSOLE_OPERATOR_TOKEN=tok + "-op",
               NEEDLE_CONSOLE_DATA=data_dir)
    cli = Path(sys.executable).parent / "needle-console"
    proc = subprocess.Popen([str(cli), "backend", "--api-port", str(port)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    headers = {"Authorization": f"Bearer {tok}"}
    try:
        wait_healthy(base, proc)
        time.sleep(2.0)  # past the start-up transient
        idle = summarise(*snapshots(base, headers, args.seconds))

        epoch = httpx.get(base + "/api/state", headers=headers, timeout=5).json()["loop"]["epoch_monotonic_s"]
        stop = threading.Event()
        readers = [StreamReader(f"ws://127.0.0.1:{port}/api/stream?token={tok}", epoch, stop)
                   for _ in range(args.clients)]
        rest_count = [0]
        rest = threading.Thread(target=rest_load, args=(base, headers, args.rest_hz, stop, rest_count), daemon=True)
        for r in readers:
            r.start()
        rest.start()
        loaded = summarise(*snapshots(base, headers, args.seconds))
        stop.set()
        for r in readers:
            r.join(2)
        rest.join(2)
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(10)
        shutil.rmtree(data_dir, ignore_errors=True)

    lat = [x for r in readers for x in r.latency_ms]
    frame_rate = [r.frames / args.seconds for r in readers]
    result = {
        "benchmark": "loop",
        "seconds_per_phase": args.seconds,
        "clients": args.clients,
        "rest_requests": rest_count[0],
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
        "note": "lag_ms_p99 = worst 2-s window of the phase; latency is an upper bound (from due time)",
    }
    write_result(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
