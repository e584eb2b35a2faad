"""Crash-safety benchmark: SIGKILL the backend at random moments while it records; count what was lost.

Each round starts `needle-console backend` on a free loopback port (its own process group,
a data directory shared by all rounds so every start also recovers the previous crash),
presses "membrane detected" (and sets mode/alpha) continuously, kills the whole process
group with SIGKILL after a random 1-4 s, then checks:
- `PRAGMA integrity_check` of the SQLite store;
- every press/control the API acknowledged (HTTP 200) is in `events` (and presses) -> events_lost;
- samples lost = the loop's last sample (its shared-memory ring survives the kill) minus the
  newest sample in the run's MCAP files, in ms of loop time;
- the 1-minute load average at each kill (the machine is shared with other jobs).
Only processes this script started are killed; their shared memory is unlinked afterwards,
and so are the POSIX semaphores (`/dev/shm/sem.mp-*`, multiprocessing's queue and event locks)
they had mapped just before the kill: SIGKILL also kills the resource tracker that would
unlink them. Names are read from /proc/PID/maps of this script's process group only, so
semaphores of any other program are never touched.

    python benchmarks/kill_recording.py --kills 100 --json out.json [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from multiprocessing import shared_memory
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backend.recording.mcap_io import RecordingFormatError, read_recording  # noqa: E402
from backend.recording.store import STORE_FILE  # noqa: E402
from backend.runtime.ring import N_STATS  # noqa: E402
from benchmarks.common import free_port, wait_healthy  # noqa: E402

DT_MS = 0.2
MAX_ROUND_S = 120.0
START_ATTEMPTS = 3  # a backend that does not come up is started again (its failure is reported)


def group_semaphores(pgid: int) -> set[str]:
    """Paths of the POSIX named semaphores (/dev/shm/sem.*) mapped by the processes of group `pgid`."""
    found: set[str] = set()
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat") as f:
                # pgrp is the 3rd field after the parenthesised command (which may contain spaces).
                if int(f.read().rpartition(")")[2].split()[2]) != pgid:
                    continue
            with open(f"/proc/{entry.name}/maps") as f:
                for line in f:
                    path = line.rstrip("\n").partition("/dev/shm/")[2]
                    if path.startswith("sem.mp-") and "/" not in path:
                        found.add("/dev/shm/" + path.removesuffix(" (deleted)"))
        except (OSError, ValueError, IndexError):
            continue  # exited meanwhile, or not ours to read
    return found


def unlink_all(paths: set[str]) -> int:
    """Unlink what still exists of `paths`; returns how many were removed."""
    n = 0
    for path in paths:
        try:
            os.unlink(path)
            n += 1
        except FileNotFoundError:
            pass
    return n


def _presser(base: str, op: dict, sup: dict, stop: threading.Event, acked: list, errors: list) -> None:
    with httpx.Client(base_url=base, timeout=3.0) as c:
        i = 0
        while not stop.is_set():
            i += 1
            try:
                if i % 5 == 0:
                    r = c.post("/api/control", headers=sup, json={"mode": "tip" if i % 10 else "tip+shaft",
                                                                  "alpha": 3.0 + (i % 3) * 3})
                else:
                    r = c.post("/api/press", headers=op)
            except httpx.HTTPError:
                return  # the backend is gone
            if r.status_code == 200:
                body = r.json()
                acked.append(int(body["event_seq"] if "event_seq" in body else body["event"]["seq"]))
            else:
                errors.append(f"{r.status_code} {r.text[:120]}")


class BackendStartError(RuntimeError):
    """The backend did not come up (e.g. numba recompiling on a loaded machine): no kill was measured."""


def one_round(cli: Path, data_dir: Path, hold_s: float, log: Path) -> dict:
    port = free_port()
    tok = "kill-" + os.urandom(8).hex()
    env = dict(os.environ, NEEDLE_CONSOLE_TOKEN=tok, NEEDLE_CONSOLE_OPERATOR_TOKEN=tok + "-op",
               NEEDLE_CONSOLE_DATA=str(data_dir))
    with open(log, "ab") as lf:
        proc = subprocess.Popen([str(cli), "backend", "--host", "127.0.0.1", "--api-port", str(port)], env=env,
                                stdout=lf, stderr=lf, start_new_session=True, cwd=REPO)
    base = f"http://127.0.0.1:{port}"
    shm_name = ""
    run_id = 0
    acked: list[int] = []
    errors: list[str] = []
    load_1min = None
    stop = threading.Event()
    try:
        try:
            wait_healthy(base, proc)
        except RuntimeError as exc:
            raise BackendStartError(f"{exc}; see {log}") from None
        with sqlite3.connect(data_dir / STORE_FILE) as db:
            run_id, shm_name = db.execute("SELECT id, shm_name FROM runs ORDER BY id DESC LIMIT 1").fetchone()
        t = threading.Thread(target=_presser, args=(base, {"Authorization": f"Bearer {tok}-op"},
                                                    {"Authorization": f"Bearer {tok}"}, stop, acked, errors),
                             daemon=True)
        t.start()
        time.sleep(hold_s)
        acked_at_kill = list(acked)  # a response read before the kill was acknowledged before it
        load_1min = os.getloadavg()[0]  # the machine is shared: say how busy it was
    finally:
        stop.set()
        sems = group_semaphores(proc.pid)  # start_new_session: the group id is the leader's pid
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # the group this script started: API, loop, helpers
        except ProcessLookupError:
            pass
        proc.wait()
        sems_unlinked = unlink_all(sems)
    # The loop's sample ring outlives it in shared memory: its head is the last sample the loop wrote.
    head = None
    if shm_name:
        try:
            shm = shared_memory.SharedMemory(name=shm_name.lstrip("/"), create=False)
            try:
                head = int(np.ndarray((1,), dtype="<i8", buffer=shm.buf, offset=N_STATS * 8)[0])
            finally:
                shm.close()
                shm.unlink()
        except FileNotFoundError:
            pass
    db = sqlite3.connect(data_dir / STORE_FILE)
    try:
        integrity = db.execute("PRAGMA integrity_check").fetchone()[0]
        have = {r[0] for r in db.execute("SELECT seq FROM events WHERE run_id=?", (run_id,))}
        paths = [r[0] for r in db.execute("SELECT path FROM recordings WHERE run_id=? ORDER BY id", (run_id,))]
        audit = db.execute("SELECT COUNT(*) FROM audit WHERE run_id=?", (run_id,)).fetchone()[0]
    finally:
        db.close()
    lost_events = [s for s in acked_at_kill if s not in have]
    # The newest sample on disk, whichever of the run's files (run file, trial files) holds it.
    last = 0
    mcap_error = ""
    for path in paths:
        try:
            rec = read_recording(path)
            last = max(last, int(rec.samples["seq"].max()) if len(rec.samples) else 0)
        except RecordingFormatError as exc:
            mcap_error = str(exc)
    lost_ms = (head - last) * DT_MS if head is not None else None
    return {"run_id": run_id, "hold_s": round(hold_s, 3), "acked": len(acked_at_kill), "events_lost": len(lost_events),
            "audit_rows": audit, "integrity": integrity, "ring_head": head, "mcap_last_seq": last,
            "samples_lost_ms": lost_ms, "mcap_error": mcap_error, "http_errors": errors[:3],
            "semaphores_unlinked": sems_unlinked, "load_1min": load_1min}


def run(kills: int, seed: int = 1, data_dir: Path | None = None, min_s: float = 1.0, max_s: float = 4.0) -> dict:
    cli = Path(sys.executable).parent / "needle-console"
    own = data_dir is None
    data_dir = Path(tempfile.mkdtemp(prefix="needle-kill-")) if own else data_dir
    data_dir.mkdir(parents=True, exist_ok=True)
    rng = random.Random(seed)
    rounds = []
    start_failures: list[str] = []  # starts that never got healthy (retried; not kills)
    t0 = time.monotonic()
    try:
        for _ in range(kills):
            hold = rng.uniform(min_s, max_s)
            for attempt in range(START_ATTEMPTS):
                try:
                    rounds.append(one_round(cli, data_dir, hold, data_dir / "backend.log"))
                    break
                except BackendStartError as exc:
                    start_failures.append(str(exc))
                    if attempt == START_ATTEMPTS - 1:
                        raise
    except BaseException:
        own = False  # keep the data directory and backend.log to see why
        print(f"kill_recording: stopped after {len(rounds)} kills; data kept in {data_dir}", file=sys.stderr)
        raise
    try:
        # One more start recovers the last crash; the store must still be sound.
        final = one_round(cli, data_dir, 0.5, data_dir / "backend.log")
        with sqlite3.connect(data_dir / STORE_FILE) as db:
            statuses = dict(db.execute("SELECT status, COUNT(*) FROM recordings GROUP BY status").fetchall())
    finally:
        if own:
            shutil.rmtree(data_dir, ignore_errors=True)
    lost_ms = [r["samples_lost_ms"] for r in rounds if r["samples_lost_ms"] is not None]
    return {
        "kills": len(rounds),
        "events_acknowledged": sum(r["acked"] for r in rounds),
        "events_lost": sum(r["events_lost"] for r in rounds),
        "integrity_failures": sum(r["integrity"] != "ok" for r in rounds) + (final["integrity"] != "ok"),
        "samples_lost_ms_max": max(lost_ms) if lost_ms else None,
        "samples_lost_ms_p50": float(np.percentile(lost_ms, 50)) if lost_ms else None,
        "samples_lost_ms_p90": float(np.percentile(lost_ms, 90)) if lost_ms else None,
        "samples_lost_ms_all": lost_ms,
        "rounds_over_20ms": sum(x > 20.0 for x in lost_ms),
        "unmeasured_rounds": sum(r["samples_lost_ms"] is None for r in rounds),
        "mcap_errors": [r["mcap_error"] for r in rounds if r["mcap_error"]],
        "recording_statuses_after": statuses,
        "semaphores_unlinked": sum(r["semaphores_unlinked"] for r in rounds) + final["semaphores_unlinked"],
        "start_failures": start_failures,
        "seconds": round(time.monotonic() - t0, 1),
        "cpus": os.cpu_count(),
        "load_1min_at_kills": _spread([r["load_1min"] for r in rounds if r["load_1min"] is not None]),
        "rounds": rounds,
    }


def _spread(xs: list[float]) -> dict | None:
    return {"min": min(xs), "p50": float(np.percentile(xs, 50)), "max": max(xs)} if xs else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=100)
    ap.add_argument("--json", required=True, help="output file")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--data-dir", default=None, help="keep the data here (default: a temporary directory)")
    args = ap.parse_args()
    if not 1 <= args.kills <= 500:
        ap.error("--kills must be in [1, 500]")
    res = run(args.kills, args.seed, Path(args.data_dir) if args.data_dir else None)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(res, indent=2))
    summary = {k: res[k] for k in ("kills", "events_acknowledged", "events_lost", "integrity_failures",
                                   "samples_lost_ms_max", "samples_lost_ms_p50", "samples_lost_ms_p90",
                                   "rounds_over_20ms", "recording_statuses_after", "semaphores_unlinked",
                                   "seconds", "cpus", "load_1min_at_kills")}
    print(json.dumps(summary, indent=2))
    return 0 if res["events_lost"] == 0 and res["integrity_failures"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
