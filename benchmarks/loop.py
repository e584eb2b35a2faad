"""Benchmark the live loop: step cost, steps kept vs real time, lag, while the API serves stream clients.

Starts `needle-console backend` on free loopback ports, measures an idle phase (no client),
then a loaded phase with N WebSocket stream clients reading every message. The loop's own
statistics (over its last 10 000 steps) are read from GET /api/state at the end of each phase.

    python benchmarks/loop.py --json out.json [--seconds 10] [--clients 1]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
from websockets.sync.client import connect


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stream_reader(url: str, stop: threading.Event, counts: list[int], idx: int) -> None:
    with connect(url, open_timeout=10.0, max_size=2**23) as ws:
        while not stop.is_set():
            try:
                ws.recv(timeout=0.5)
                counts[idx] += 1
            except TimeoutError:
                continue


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True, help="output file")
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each phase")
    ap.add_argument("--clients", type=int, default=1)
    args = ap.parse_args()

    port = free_port()
    tok = "bench-" + os.urandom(8).hex()
    env = dict(os.environ, NEEDLE_CONSOLE_TOKEN=tok, NEEDLE_CONSOLE_OPERATOR_TOKEN=tok + "-op")
    cli = Path(sys.executable).parent / "needle-console"
    proc = subprocess.Popen([str(cli), "backend", "--api-port", str(port)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    headers = {"Authorization": f"Bearer {tok}"}
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(base + "/api/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        time.sleep(args.seconds)
        idle = httpx.get(base + "/api/state", headers=headers, timeout=5).json()["loop"]

        stop = threading.Event()
        counts = [0] * args.clients
        url = f"ws://127.0.0.1:{port}/api/stream?token={tok}"
        threads = [threading.Thread(target=stream_reader, args=(url, stop, counts, i), daemon=True)
                   for i in range(args.clients)]
        before = httpx.get(base + "/api/state", headers=headers, timeout=5).json()["loop"]
        for t in threads:
            t.start()
        time.sleep(args.seconds)
        loaded = httpx.get(base + "/api/state", headers=headers, timeout=5).json()["loop"]
        stop.set()
        for t in threads:
            t.join(2)
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(10)

    due = loaded["steps_due"] - before["steps_due"]
    run = loaded["steps_run"] - before["steps_run"]
    result = {
        "benchmark": "loop",
        "seconds_per_phase": args.seconds,
        "clients": args.clients,
        "messages_received": counts,
        "step_us_median": loaded["step_us_median"],
        "step_us_p99": loaded["step_us_p99"],
        "steps_run_fraction": run / due if due else None,
        "lag_ms_p50": loaded["lag_ms_p50"],
        "lag_ms_p99": loaded["lag_ms_p99"],
        "lag_ms_max": loaded["lag_ms_max"],
        "lag_ms_p50_idle": idle["lag_ms_p50"],
        "lag_ms_p99_idle": idle["lag_ms_p99"],
        "overruns": loaded["overruns"],
        "longest_overrun_streak": loaded["longest_overrun_streak"],
        "note": "lag percentiles over the loop's last 10 000 steps (2 s); lag_ms_max since start",
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
