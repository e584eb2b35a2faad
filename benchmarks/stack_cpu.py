"""Benchmark the CPU the idle `needle-console run` stack takes, per process, without and with a console page.

Starts the real `needle-console run` on free loopback ports (own data folder, tokens chosen
here), finds every process of the stack among the run process and its children (psutil) and
names each: `api` (the parent of the loop: uvicorn, telemetry hub, recorder threads; the run
process itself, or the backend child it supervises, which is then `run`), `loop`, `recorder
writer` (the loop's sibling that holds the run's MCAP file open), `console` (`-m console`)
and `resource tracker` (multiprocessing's). Phase 1 (idle): no client for `--seconds`.
Phase 2 (with page): one console page open in headless Chromium (Debian's, flags of
tests/browser/conftest.py), same length; the browser's own processes are not children of the
stack, so their CPU is not counted (reported apart as `browser_cores_excluded`).

CPU of a process = user + system seconds of all its threads (/proc via psutil) over the
phase; `cores` = CPU seconds / wall seconds. These figures barely depend on what else runs
on the machine (unlike latency), but the JSON gives the load average around each phase. The
busiest threads of each process (name from /proc/PID/task/TID/comm) are listed too, which is
where to look first. The loop's scheduling (SCHED_FIFO or not, priority, CPU affinity) and its
wake/spin settings are reported as granted by the OS.

    python benchmarks/stack_cpu.py --json out.json [--seconds 30] [--no-page] [--env NAME=VALUE ...]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import cpu_cores, free_port, stop_group, write_result  # noqa: E402

GOAL_IDLE_CORES = 0.5
WARM_UP_S = 3.0  # after start-up (numba cache load, first frames) before the idle phase
TOP_THREADS = 4
START_TIMEOUT_S = 180.0  # numba cache loads and imports are slow on a loaded 2-core machine


@dataclass
class Stack:
    """A running `needle-console run`: its process, URLs and tokens."""

    proc: subprocess.Popen
    api_url: str
    console_url: str
    operator_token: str
    supervisor_token: str
    log_path: Path


@contextlib.contextmanager
def run_stack(extra_env: dict[str, str]):
    """Start `needle-console run` (own data folder, loopback ports), wait until the API is healthy
    and the console's viser server is up; stop the group with SIGINT (as Ctrl-C) afterwards."""
    api_port, console_port = free_port(), free_port()
    tmp = Path(tempfile.mkdtemp(prefix="needle-console-stack-cpu-"))
    env = dict(os.environ, NEEDLE_CONSOLE_DATA=str(tmp / "data"), NEEDLE_CONSOLE_TOKEN="sup-" + os.urandom(12).hex(),
               NEEDLE_CONSOLE_OPERATOR_TOKEN="op-" + os.urandom(12).hex(), **extra_env)
    log_path = tmp / "run.log"
    cli = Path(sys.executable).parent / "needle-console"
    with open(log_path, "w") as log:
        proc = subprocess.Popen([str(cli), "run", "--api-port", str(api_port), "--console-port", str(console_port)],
                                stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    st = Stack(proc, f"http://127.0.0.1:{api_port}",
               f"http://127.0.0.1:{api_port}/console/?token={env['NEEDLE_CONSOLE_OPERATOR_TOKEN']}",
               env["NEEDLE_CONSOLE_OPERATOR_TOKEN"], env["NEEDLE_CONSOLE_TOKEN"], log_path)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        with httpx.Client(timeout=1.0) as http:  # one client: each httpx.get builds an SSL context
            while True:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"needle-console run did not come up (exit {proc.poll()}):\n"
                                       f"{log_path.read_text(errors='replace')[-3000:]}")
                try:
                    ok = http.get(st.api_url + "/api/health").status_code == 200
                except httpx.HTTPError:
                    ok = False
                if ok and "console: viser on" in log_path.read_text(errors="replace"):
                    break
                time.sleep(0.2)
        yield st
    finally:
        stop_group(proc, 10.0)
        shutil.rmtree(tmp, ignore_errors=True)


def _spawned_child(p: psutil.Process) -> bool:
    return any("spawn_main" in a for a in p.cmdline())


def find_processes(run_pid: int) -> dict[str, psutil.Process]:
    """The stack's processes by role: the run process and its descendants (see the module doc).

    `api` is the parent of the loop (the run process itself, or the backend child it
    supervises, named `run` then). Raises RuntimeError when a role is missing."""
    run = psutil.Process(run_pid)
    found: dict[str, psutil.Process] = {}
    spawned = []
    others = []
    for c in run.children(recursive=True):
        cmd = " ".join(c.cmdline())
        if "-m console" in cmd:
            found["console"] = c
        elif "resource_tracker" in cmd:
            found["resource tracker"] = c
        elif _spawned_child(c):
            spawned.append(c)
        else:
            others.append(c)
    for c in spawned:
        try:
            writer = any(f.path.endswith(".mcap") for f in c.open_files())
        except psutil.Error:
            writer = False
        found["recorder writer" if writer else "loop"] = c
    if "loop" in found:
        api = psutil.Process(found["loop"].ppid())
        found["api"] = api
        if api.pid != run.pid:
            found["run"] = run
    for c in others:
        if c.pid != found.get("api", run).pid:
            found[f"other {c.pid}"] = c
    missing = {"api", "loop", "recorder writer", "console"} - found.keys()
    if missing or len(spawned) != 2:
        raise RuntimeError(f"stack processes not all found (missing {sorted(missing)}; spawned children "
                           f"{[c.pid for c in spawned]})")
    return found


def thread_cpu_s(p: psutil.Process) -> dict[int, tuple[str, float]]:
    """{tid: (thread name, user+system CPU seconds)} of every thread of `p` (empty if it is gone)."""
    out = {}
    try:
        for t in p.threads():
            try:
                name = Path(f"/proc/{p.pid}/task/{t.id}/comm").read_text().strip()
            except OSError:
                name = "?"
            out[t.id] = (name, t.user_time + t.system_time)
    except psutil.Error:
        pass
    return out


def process_cpu_s(p: psutil.Process) -> float:
    """User + system CPU seconds of `p` (all threads; its children not included)."""
    t = p.cpu_times()
    return t.user + t.system


def loop_scheduling(p: psutil.Process) -> dict:
    """How the OS schedules the loop process: policy, FIFO priority, niceness, CPUs."""
    policy = os.sched_getscheduler(p.pid)
    names = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}
    return {"policy": names.get(policy, str(policy)), "fifo": policy == os.SCHED_FIFO,
            "priority": os.sched_getparam(p.pid).sched_priority, "nice": p.nice(),
            "cpus": sorted(p.cpu_affinity())}


def browser_cpu_s(pids: set[int]) -> float:
    total = 0.0
    for pid in pids:
        with contextlib.suppress(psutil.Error):
            total += process_cpu_s(psutil.Process(pid))
    return total


def measure(procs: dict[str, psutil.Process], seconds: float, extra_pids=lambda: set()) -> dict:
    """CPU per process (cores) and its busiest threads over `seconds` of wall time."""
    load0 = os.getloadavg()
    extra0 = extra_pids()
    b0 = browser_cpu_s(extra0)
    t0 = time.monotonic()
    c0 = {name: process_cpu_s(p) for name, p in procs.items()}
    th0 = {name: thread_cpu_s(p) for name, p in procs.items()}
    time.sleep(seconds)
    wall = time.monotonic() - t0
    c1 = {name: process_cpu_s(p) for name, p in procs.items()}
    th1 = {name: thread_cpu_s(p) for name, p in procs.items()}
    extra1 = extra_pids()
    b1 = browser_cpu_s(extra0 & extra1)
    per = {}
    for name in procs:
        threads = []
        for tid, (tname, cpu) in th1[name].items():
            before = th0[name].get(tid, (tname, 0.0))[1]
            threads.append({"tid": tid, "name": tname, "cores": round(cpu_cores(before, cpu, wall), 4)})
        threads.sort(key=lambda d: -d["cores"])
        per[name] = {"pid": procs[name].pid, "cpu_s": round(c1[name] - c0[name], 3),
                     "cores": round(cpu_cores(c0[name], c1[name], wall), 4), "threads": threads[:TOP_THREADS]}
    return {"wall_s": round(wall, 3), "cores": round(sum(d["cores"] for d in per.values()), 4),
            "processes": per, "load_average_before": load0, "load_average_after": os.getloadavg(),
            "browser_cores_excluded": round(cpu_cores(b0, b1, wall), 4) if extra0 else None}


def with_page(st: Stack, procs: dict[str, psutil.Process], seconds: float) -> dict:
    """`measure` while one console page is open in headless Chromium (its CPU excluded)."""
    from playwright.sync_api import sync_playwright

    from tests.browser.conftest import CHROMIUM, CHROMIUM_ARGS  # the one set of Chromium flags

    stack_pids = {p.pid for p in procs.values()}
    me = psutil.Process()

    def browser_pids() -> set[int]:
        return {c.pid for c in me.children(recursive=True)} - stack_pids - {st.proc.pid}

    profile = tempfile.mkdtemp(prefix="needle-console-chromium-")
    try:
        with sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True,
                                                        args=CHROMIUM_ARGS, viewport={"width": 1280, "height": 900})
            try:
                page = ctx.new_page()
                page.goto(st.console_url)
                page.wait_for_function("() => /Needle depth:/.test(document.body.innerText)", timeout=60_000)
                page.wait_for_timeout(WARM_UP_S * 1e3)
                result = measure(procs, seconds, browser_pids)
                # The page was live throughout: its depth text still changes at the end.
                a = page.evaluate("document.body.innerText.match(/Needle depth: [^\\n]*/)[0]")
                page.wait_for_timeout(1000)
                b = page.evaluate("document.body.innerText.match(/Needle depth: [^\\n]*/)[0]")
                result["page_live"] = a != b
            finally:
                ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True, help="output file")
    ap.add_argument("--seconds", type=float, default=30.0, help="length of each phase")
    ap.add_argument("--no-page", action="store_true", help="skip the phase with a console page open")
    ap.add_argument("--env", action="append", default=[], metavar="NAME=VALUE",
                    help="extra environment for the stack (e.g. NEEDLE_CONSOLE_LOOP_WAKE_S=0.001)")
    args = ap.parse_args()
    extra = dict(kv.split("=", 1) for kv in args.env)
    with run_stack(extra) as st:
        procs = find_processes(st.proc.pid)
        time.sleep(WARM_UP_S)
        sched = loop_scheduling(procs["loop"])
        loop_state = httpx.get(st.api_url + "/api/state", headers={"Authorization": f"Bearer {st.supervisor_token}"},
                               timeout=5).json()["loop"]
        idle = measure(procs, args.seconds)
        page = None if args.no_page else with_page(st, procs, args.seconds)
        from backend.config import Settings

        cfg = Settings.build(env={**{k: v for k, v in os.environ.items() if k.startswith("NEEDLE_CONSOLE_")},
                                  **extra}).loop
    result = {
        "benchmark": "stack_cpu",
        "seconds_per_phase": args.seconds,
        "cpus": os.cpu_count(),
        "env": extra,
        "idle_cores": idle["cores"],
        "with_page_cores": page["cores"] if page else None,
        "goal_idle_cores": GOAL_IDLE_CORES,
        "idle_cores_per_process": {k: v["cores"] for k, v in idle["processes"].items()},
        "with_page_cores_per_process": {k: v["cores"] for k, v in page["processes"].items()} if page else None,
        "load_average_1min": [idle["load_average_before"][0], idle["load_average_after"][0],
                              page["load_average_after"][0] if page else None],
        "loop_scheduling": sched,
        "loop_wake_period_s": cfg.wake_period_s,
        "loop_spin_s": cfg.spin_s,
        "loop_lag_ms_p99_at_start": loop_state["lag_ms_p99"],
        "idle": idle,
        "with_page": page,
        "note": "cores = CPU seconds (user+system, all threads) / wall seconds; browser excluded",
    }
    write_result(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
