"""Benchmark the control step: safety_check + ctrl_update + safety_limit per sample, compiled and via the classes.

  compiled_us   the three flat functions called from one compiled loop (as the compiled
                pipeline calls them); the loop synthesises each reading in place (seq, time,
                a slow sinusoidal position, forces) so every step passes the checks and the
                controller runs in NORMAL state
  baseline_us   the same loop without the three calls (synthesising the reading only)
  net_us        compiled_us - baseline_us: the cost of the three calls
  wrapper_us    SafetySupervisor.check + AdmittanceController.update + SafetySupervisor.limit
                from Python on a Reading (the per-sample Python kernel's path), minus the
                same Python loop without the three calls
Times are this process's CPU time (time.process_time: other jobs on the shared 2-core machine
do not inflate it), best of 5 runs (3 for the Python loops); `*_wall_us` are the same runs
timed by the wall clock. Compile time is excluded by a warm-up.

    python benchmarks/control.py --json out.json [--steps N]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import write_result  # noqa: E402
from backend.config import ControllerConfig, DeviceConfig, SafetyConfig  # noqa: E402
from backend.control.admittance import (  # noqa: E402
    AdmittanceController, ctrl_reset, ctrl_update, new_controller_state, pack_controller,
)
from backend.control.safety import (  # noqa: E402
    SS_STATE, SafetySupervisor, new_safety_state, pack_safety, safety_check, safety_limit,
)
from backend.types import N_RD, RD_HAND, RD_LINK_OK, RD_POS, RD_SEQ, RD_SHAFT, RD_T, RD_TIP, RD_VEL, Reading  # noqa: E402

DT = 2e-4


@njit
def _fill(rd, i):
    t = i * DT
    rd[RD_SEQ] = i
    rd[RD_T] = t
    rd[RD_POS] = 0.06 + 0.004 * math.sin(0.5 * t)
    rd[RD_VEL] = 0.002 * math.cos(0.5 * t)
    rd[RD_TIP] = 0.3 + 0.1 * math.sin(3.0 * t)
    rd[RD_SHAFT] = 0.5
    rd[RD_HAND] = 1.0 + 0.5 * math.sin(2.0 * t)


@njit
def _loop(sp, ss, cp, cs, rd, i0, n, calls):
    acc = 0.0
    for i in range(i0, i0 + n):
        _fill(rd, i)
        if calls:
            safety_check(sp, ss, rd, 0.0)
            f = 0.0
            if ss[SS_STATE] == 0.0:
                f = ctrl_update(cp, cs, rd[RD_HAND], rd[RD_TIP], rd[RD_SHAFT], rd[RD_POS], DT)
            acc += safety_limit(sp, ss, f, rd)
        else:
            acc += rd[RD_HAND]
    return acc


def best_of(fn, runs: int = 5) -> tuple[float, float]:
    """(best CPU seconds, best wall seconds) of `runs` calls after a warm-up."""
    fn()
    cpu = wall = math.inf
    for _ in range(runs):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        cpu, wall = min(cpu, time.process_time() - c0), min(wall, time.perf_counter() - w0)
    return cpu, wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--steps", type=int, default=2_000_000)
    args = ap.parse_args()
    n = args.steps
    cfg, dev, ccfg = SafetyConfig(), DeviceConfig(), ControllerConfig()
    sp, cp, rd = pack_safety(cfg, dev, DT), pack_controller(ccfg, cfg), np.zeros(N_RD)
    rd[RD_LINK_OK] = 1.0

    def run(calls: bool) -> None:
        ss, cs = new_safety_state(), new_controller_state()
        ctrl_reset(cp, cs, 0.06)
        _loop(sp, ss, cp, cs, rd, 1, n, calls)
        assert ss[SS_STATE] == 0.0, "the synthetic stream must stay NORMAL"

    compiled, compiled_wall = (x / n * 1e6 for x in best_of(lambda: run(True)))
    baseline, baseline_wall = (x / n * 1e6 for x in best_of(lambda: run(False)))

    n_py = min(n, 200_000)
    sup, ctrl, r = SafetySupervisor(cfg, dev, DT), AdmittanceController(ccfg, cfg), Reading()

    def run_wrapper(calls: bool) -> None:
        sup.reset()
        ctrl.reset(0.06)
        for i in range(1, n_py + 1):
            _fill(rd, i)
            r.seq, r.t_s, r.pos_m, r.vel_mps = i, float(rd[RD_T]), float(rd[RD_POS]), float(rd[RD_VEL])
            r.tip_force_n, r.shaft_force_n, r.hand_force_n = float(rd[RD_TIP]), float(rd[RD_SHAFT]), float(rd[RD_HAND])
            if calls:
                sup.check(r, 0.0)
                f = ctrl.update(r.hand_force_n, r.tip_force_n, r.shaft_force_n, r.pos_m, DT)
                sup.limit(f, r)
        assert not calls or sup.state == 0

    wrapper, wrapper_wall = (x / n_py * 1e6 for x in best_of(lambda: run_wrapper(True), runs=3))
    wrapper_base, wrapper_base_wall = (x / n_py * 1e6 for x in best_of(lambda: run_wrapper(False), runs=3))
    write_result(args.json, {
        "steps": n,
        "compiled_us": round(compiled, 4),
        "baseline_us": round(baseline, 4),
        "net_us": round(compiled - baseline, 4),
        "compiled_wall_us": round(compiled_wall, 4),
        "net_wall_us": round(compiled_wall - baseline_wall, 4),
        "wrapper_steps": n_py,
        "wrapper_us": round(wrapper - wrapper_base, 3),
        "wrapper_wall_us": round(wrapper_wall - wrapper_base_wall, 3),
        "load_average_1min": round(os.getloadavg()[0], 2),
    })
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
