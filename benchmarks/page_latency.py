"""Benchmark sample -> rendered page latency in headless Chromium (software GL) on loopback.

Starts the real server (`needle-console backend`, frames at `--frame-rate-hz`) and opens the
static status page (static/index.html) with `?latency=1`, which turns on the probe in
static/stream.js: after the page has rendered a frame's newest sample into the DOM it records
the next requestAnimationFrame callback (the animation frame that paints the update) and the
one after it (past that paint: an upper bound). Why the status page: it is the page that
renders every frame the stream sends (the newest sample into its table) and nothing else, so
it measures the transport + parse + render path itself; the supervisor page renders the same
samples through the same stream.js but needs the supervisor token and a trial session to
show most of its panels.

Latency of a frame = page time (Unix ms) - the wall time its newest sample was due
(loop stats `epoch_wall_s` + the sample's `t_s`); the browser and the server read the same
clock on this machine. Due time precedes the sample's creation by the loop's lag (< 1 ms
at p99), so these are upper bounds. JSON: p50/p95/max of sample -> received (WebSocket
message in the page), sample -> rendered (rAF after the update), sample -> after paint
(the next rAF), the sample count and the load average (the machine is shared).

    python benchmarks/page_latency.py --json out.json [--seconds 15] [--frame-rate-hz 60]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import write_result  # noqa: E402
from benchmarks.loop import backend, percentile  # noqa: E402
from tests.browser.conftest import CHROMIUM, CHROMIUM_ARGS  # noqa: E402  (the one set of Chromium flags)

WARM_UP_S = 2.0


def stats(values: list[float]) -> dict:
    return {"p50": percentile(values, 50), "p95": percentile(values, 95), "max": max(values) if values else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True, help="output file")
    ap.add_argument("--seconds", type=float, default=15.0, help="measured time after a 2 s warm-up")
    ap.add_argument("--frame-rate-hz", type=float, default=60.0, help="the server's stream frame rate")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    load_start = os.getloadavg()[0]
    profile = tempfile.mkdtemp(prefix="needle-console-chromium-")
    try:
        with backend({"NEEDLE_CONSOLE_FRAME_RATE_HZ": str(args.frame_rate_hz)}) as b, sync_playwright() as pw:
            loop = httpx.get(b.base + "/api/state", headers=b.headers, timeout=5).json()["loop"]
            epoch_ms = loop["epoch_wall_s"] * 1e3
            ctx = pw.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True,
                                                        args=CHROMIUM_ARGS, viewport={"width": 1280, "height": 900})
            try:
                page = ctx.new_page()
                page.goto(f"{b.base}/?token={b.operator_token}&latency=1")
                page.wait_for_function("document.getElementById('link').textContent === 'stream: connected'",
                                       timeout=30_000)
                page.wait_for_timeout(WARM_UP_S * 1e3)
                page.evaluate("window.needleLatency.length = 0")
                page.wait_for_timeout(args.seconds * 1e3)
                time.sleep(0.1)  # let the last frames' rAF callbacks run
                recs = page.evaluate("window.needleLatency.slice()")
                user_agent = page.evaluate("navigator.userAgent")
            finally:
                ctx.close()
            loop_end = httpx.get(b.base + "/api/state", headers=b.headers, timeout=5).json()["loop"]
    finally:
        shutil.rmtree(profile, ignore_errors=True)

    def lat(key: str) -> list[float]:
        return [r[key] - (epoch_ms + r["t_s"] * 1e3) for r in recs if r[key] is not None]

    rendered = lat("raf_ms")
    result = {
        "benchmark": "page_latency",
        "page": "static/index.html (status page), probe in static/stream.js",
        "browser": user_agent,
        "frame_rate_hz": args.frame_rate_hz,
        "seconds": args.seconds,
        "samples": len(rendered),
        "frames_per_s": len(recs) / args.seconds,
        "received_ms": stats(lat("received_ms")),
        "rendered_ms": stats(rendered),
        "after_paint_ms": stats(lat("next_raf_ms")),
        "rendered_ms_p95": percentile(rendered, 95),
        "goal_rendered_ms_p95": 30.0,  # issue 13 (was 50)
        "frames_out_of_order": sum(1 for a, c in zip(recs, recs[1:]) if c["seq"] <= a["seq"]),
        "loop_lag_ms_p99": loop_end["lag_ms_p99"],
        "load_average_at_start": load_start,
        "load_average_at_end": os.getloadavg()[0],
        "note": "latency from the sample's due time (epoch_wall_s + t_s) to page time: an upper bound by the loop lag",
    }
    write_result(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
