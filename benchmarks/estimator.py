"""Benchmark the friction estimator: offline replay (observer lfilter + RLS) samples/s, and the live step cost.

Replay: a synthetic 10-minute 5 kHz record (3 M samples: repeated insertions with noise and
encoder quanta) through `estimate_offline` (observer + RLS, one numba loop) for each variant,
best of 5 after a warm-up call, wall and CPU time. Live: median cost of one
`detector_update` + `estimator_step` (the 5 kHz path) inside a compiled loop (what the compiled
pipeline pays), timed per 10 000-sample batch; and the same pair called from Python through the
`InsertionDetector` / `FrictionEstimator` wrappers, timed per 100-call batch.

    python benchmarks/estimator.py --json out.json [--minutes 10]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import write_result  # noqa: E402
from backend.estimation.detectors import DS_PHASE, InsertionDetector, detector_update  # noqa: E402
from backend.estimation.friction import (  # noqa: E402
    VARIANTS, EstimatorConfig, FrictionEstimator, estimate_offline, estimator_step,
)
from backend.types import Phase  # noqa: E402

DT = 2e-4


@numba.njit(cache=False)  # not cached: a cache here would not see edits to the inlined callees
def _live_loop(dp, ds, ep, es, tip, shaft, vel, total, depth, dt_s):
    """detector_update + estimator_step per sample, as the compiled pipeline calls them; returns a checksum."""
    acc = 0.0
    for i in range(tip.shape[0]):
        acc += detector_update(dp, ds, tip[i], shaft[i], vel[i], dt_s)
        acc += estimator_step(ep, es, total[i], depth[i], int(ds[DS_PHASE]))
    return acc


def record(minutes: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    n = int(minutes * 60 / DT)
    t = np.arange(n) * DT
    cyc = np.mod(t, 20.0)  # 20 s cycles: 15 s advancing at 3 mm/s, then back
    depth = np.where(cyc < 15.0, 0.003 * cyc - 0.005, 0.04 - 0.008 * (cyc - 15.0))
    depth = np.round(depth / 1e-5) * 1e-5
    phase = np.select([depth <= 0, depth < 0.005, depth < 0.025], [Phase.AIR, Phase.I, Phase.II], Phase.III)
    tip = np.where((phase == Phase.I) | (phase == Phase.II), 0.5, 0.0)
    fric = 20.0 * np.clip(np.minimum(depth, 0.025) - 0.005, 0, None)
    total = tip + fric + 0.03 * rng.standard_normal(n)
    return total, depth, phase.astype(np.int32), tip, fric


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--step-samples", type=int, default=200_000)
    args = ap.parse_args()
    total, depth, phase, tip, fric = record(args.minutes)
    n = len(total)
    result = {"benchmark": "estimator", "samples": n, "record_minutes": args.minutes}
    for variant in VARIANTS:
        cfg = EstimatorConfig(variant=variant)
        estimate_offline(cfg, DT, total[:1000], depth[:1000], phase[:1000])  # numba compile / cache load
        best = best_cpu = float("inf")
        for _ in range(5):
            t0, c0 = time.perf_counter(), time.process_time()
            estimate_offline(cfg, DT, total, depth, phase)
            best = min(best, time.perf_counter() - t0)
            best_cpu = min(best_cpu, time.process_time() - c0)
        result[f"replay_samples_per_s_{variant}"] = n / best
        result[f"replay_samples_per_cpu_s_{variant}"] = n / best_cpu  # less sensitive to a shared machine
    # Live path, compiled: detectors + estimator per sample inside one compiled loop, per 10 000-sample batch.
    est = FrictionEstimator(EstimatorConfig(), DT)
    det = InsertionDetector()
    m = min(args.step_samples, n)
    vel = np.full(n, 0.003)
    _live_loop(det.p, det.s, est.p, est.s, tip[:10], fric[:10], vel[:10], total[:10], depth[:10], DT)  # compile
    det.reset()
    est.reset()
    per_sample = []
    for b in range(0, n - 10_000 + 1, 10_000):
        sl = slice(b, b + 10_000)
        t0 = time.perf_counter_ns()
        _live_loop(det.p, det.s, est.p, est.s, tip[sl], fric[sl], vel[sl], total[sl], depth[sl], DT)
        per_sample.append((time.perf_counter_ns() - t0) / 10_000 / 1e3)
    result["step_compiled_us_median"] = float(np.median(per_sample))
    result["step_compiled_us_p99"] = float(np.percentile(per_sample, 99))
    # Live path through the Python wrappers (one compiled call each), timed in batches of 100 calls.
    det.reset()
    est.reset()
    lam, dep, tp, sh = total[:m].tolist(), depth[:m].tolist(), tip[:m].tolist(), fric[:m].tolist()
    per_call = []
    clock = time.perf_counter_ns
    for b in range(0, m - 100, 100):
        t0 = clock()
        for i in range(b, b + 100):
            det.update(tp[i], sh[i], 0.003, DT)
            est.step(lam[i], dep[i], det.phase)
        per_call.append((clock() - t0) / 100 / 1e3)
    result["step_us_median"] = float(np.median(per_call))
    result["step_us_p99"] = float(np.percentile(per_call, 99))
    result["note"] = ("step_compiled = detector_update + estimator_step inside a compiled loop, median over "
                      "10 000-sample batches; step = InsertionDetector.update + FrictionEstimator.step called "
                      "from Python (wrappers over the same compiled functions), median over 100-call batches")
    write_result(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
