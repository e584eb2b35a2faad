"""`needle-console evaluate estimator|detector`: seed 000 Tables 2-3 and detector recall/precision/latency, on simulation.

Both run the real kernel offline (plant -> safety -> controller -> detectors -> estimator) on a
preset, then score against the ring's ground-truth columns, which never reach the operator.
Ground-truth phases: I = tip in tissue before any friction acts, II = friction acting with the
tip in tissue, III = tip beyond the block (true_layer -2); only the first advance is scored.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from backend.config import Settings
from backend.estimation.friction import VARIANTS, EstimatorConfig, estimate_offline
from backend.types import EVENT_DTYPE, SAMPLE_DTYPE, EventKind, Phase

MU0S = (6.63, 0.663)  # seed 000: Table 1 and its robustness test (mu / 10)
SEED000_RMSE_N = {"I": 0.07, "II": 0.14, "III": 0.24}
_FRICTION_ON_N = 1e-3


def preset_settings(preset: str, seed: int) -> Settings:
    """Settings for a plant preset (backend/plant/presets) with the loop seed set."""
    s = Settings.build(env={}, preset=preset)
    return s.replace(loop=dataclasses.replace(s.loop, seed=seed))


def default_seconds(s: Settings) -> float:
    """Time for the operator's first advance (plus 2 s), from the operator config."""
    op = s.operator
    travel = op.travel_m if op.policy == "stage" else op.target_pos_m - op.start_pos_m
    return travel / op.speed_mps + 2.0


def simulate(s: Settings, seconds: float, stop_after_rupture_s: float | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the kernel offline: (sample rows, event rows, total force (n,) the base sensor read).

    With `stop_after_rupture_s`, end that long after the first membrane rupture (if earlier).
    """
    from backend.plant import make_plant
    from backend.runtime.kernel import Kernel
    from backend.runtime.ring import Ring

    n = int(round(seconds / s.loop.dt_s))
    samples = Ring(memoryview(bytearray(Ring.nbytes(SAMPLE_DTYPE, n))), 0, SAMPLE_DTYPE, n)
    events = Ring(memoryview(bytearray(Ring.nbytes(EVENT_DTYPE, 8192))), 0, EVENT_DTYPE, 8192)
    k = Kernel(s, make_plant(s.plant, s), samples, events)
    total = np.empty(n)
    has_total = hasattr(k.reading, "total_force_n")
    stop_at = n
    for i in range(n):
        k.step()
        r = k.reading
        total[i] = r.total_force_n if has_total else r.tip_force_n + r.shaft_force_n
        if stop_after_rupture_s is not None and stop_at == n and r.true_membrane_state == 2:
            stop_at = min(n, i + 1 + int(round(stop_after_rupture_s / s.loop.dt_s)))
        if i + 1 >= stop_at:
            break
    m = samples.head
    return samples.rows[:m].copy(), events.rows[:events.head].copy(), total[:m]


def true_phases(rows: np.ndarray) -> np.ndarray:
    """Ground-truth phase code per sample (AIR/I/II/III) from the truth columns, first advance only (-1 after)."""
    depth = rows["tip_depth_m"]
    layer = rows["true_layer"]
    fric = np.abs(rows["true_friction_n"]) > _FRICTION_ON_N
    inside = (depth > 0.0) & (layer != -1)
    seen_friction = np.maximum.accumulate(fric & inside)
    out = np.full(len(rows), int(Phase.AIR))
    out[inside] = np.where(seen_friction[inside], int(Phase.II), int(Phase.I))
    out[layer == -2] = int(Phase.III)
    last = int(np.argmax(rows["pos_m"]))  # the operator turns back here
    out[last + 1:] = -1
    return out


def error_rows(preset: str, variant: str, mu0: float, truth: np.ndarray, est: np.ndarray, phase: np.ndarray) -> list[dict]:
    """Seed 000 Table 2-3 rows: error = true - estimated friction (N), per true phase."""
    rows = []
    for ph in (Phase.I, Phase.II, Phase.III):
        m = phase == int(ph)
        e = truth[m] - est[m]
        rows.append({
            "preset": preset, "variant": variant, "mu0": mu0, "phase": ph.label,
            "mean_error_n": float(e.mean()) if m.any() else None,
            "max_error_n": float(e[np.argmax(np.abs(e))]) if m.any() else None,
            "rmse_n": float(np.sqrt(np.mean(e * e))) if m.any() else None,
            "samples": int(m.sum()),
        })
    return rows


def evaluate_estimator(preset: str, runs: int, seed: int, seconds: float | None = None) -> tuple[list[dict], dict]:
    """Rows pooled over `runs` seeds, and the first run's traces for the plot."""
    pooled: dict[tuple[str, float], list[np.ndarray]] = {}
    first = None
    for i in range(runs):
        s = preset_settings(preset, seed + i)
        rows, _, total = simulate(s, seconds or default_seconds(s))
        phase_true = true_phases(rows)
        truth = rows["true_friction_n"]
        for variant in VARIANTS:
            for mu0 in MU0S:
                cfg = EstimatorConfig(variant=variant, friction_coefficient=mu0)
                est = estimate_offline(cfg, s.loop.dt_s, total, rows["tip_depth_m"], rows["phase"])["friction_n"]
                pooled.setdefault((variant, mu0), []).append(np.stack([truth, est, phase_true]))
                if i == 0 and mu0 == MU0S[0]:
                    first = first or {"depth_m": rows["tip_depth_m"], "truth": truth, "phase": phase_true}
                    first[variant] = est
    out = []
    for (variant, mu0), parts in pooled.items():
        a = np.concatenate(parts, axis=1)
        out += error_rows(preset, variant, mu0, a[0], a[1], a[2].astype(int))
    return out, first


def _print_estimator_table(rows: list[dict]) -> None:
    print(f"{'preset':14} {'variant':12} {'mu0':>6} {'phase':5} {'mean_N':>8} {'max_N':>8} {'rmse_N':>8} "
          f"{'seed000':>8} {'samples':>8}")
    fmt = lambda v: f"{v:8.3f}" if v is not None else f"{'-':>8}"  # noqa: E731
    for r in rows:
        print(f"{r['preset']:14} {r['variant']:12} {r['mu0']:6.3f} {r['phase']:5} {fmt(r['mean_error_n'])} "
              f"{fmt(r['max_error_n'])} {fmt(r['rmse_n'])} {SEED000_RMSE_N[r['phase']]:8.2f} {r['samples']:8d}")


def _plot_estimator(first: dict, path: str, preset: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keep = first["phase"] > 0
    d = first["depth_m"][keep] * 1e3
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    ax.plot(d, first["truth"][keep], "k", lw=1.2, label="true friction")
    for v, c in (("paper", "tab:orange"), ("phase-aware", "tab:blue")):
        ax.plot(d, first[v][keep], c, lw=0.8, label=f"estimate ({v})")
        ax2.plot(d, first["truth"][keep] - first[v][keep], c, lw=0.8, label=v)
    for ph, col in ((Phase.I, "#eeeeee"), (Phase.III, "#dddddd")):
        m = first["phase"][keep] == int(ph)
        if m.any():
            for a in (ax, ax2):
                a.axvspan(d[m].min(), d[m].max(), color=col, zorder=0)
    ax.set_ylabel("friction [N]")
    ax2.set_ylabel("error true - est [N]")
    ax2.set_xlabel("tip depth [mm]")
    ax.set_title(f"{preset}: friction estimate, seed 000 style (simulation), mu0 = 6.63")
    ax.legend(fontsize=8)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cmd_estimator(args: argparse.Namespace) -> int:
    rows, first = evaluate_estimator(args.preset, args.runs, args.seed, args.seconds)
    _print_estimator_table(rows)
    print("(simulation, not tissue; seed 000 RMSE column is the paper's pork-rib result)")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "runs": args.runs, "seed": args.seed,
                                                "note": "simulated plant; error = true - estimated friction"}, indent=2))
    if args.plot:
        _plot_estimator(first, args.plot, args.preset)
    return 0


# -- detectors -------------------------------------------------------------------------------

DETECTOR_KINDS = {"puncture": EventKind.PUNCTURE, "membrane_contact": EventKind.MEMBRANE_CONTACT}
# Truth from the simulation (`true_membrane_state`: 0 intact, 1 tenting, 2 ruptured):
# - membrane contact = the first tenting sample of each tenting episode (state enters 1); a
#   detection counts if it comes while the membrane is still tented (until the sample the
#   episode ends: rupture or backing off) plus MEMBRANE_GRACE_S of the tracker's smoothing.
#   Declared after a 0.1 N rise, it lags contact by the time tenting takes to build that.
# - puncture = the rupture sample (state enters 2); a detection counts within PUNCTURE_WINDOW_S
#   (a puncture must be reported at once; a later one is a miss plus a false positive).
# Every detection of the kind that matches no truth event is a false positive, including any at
# the phantom's surface: there the parenchyma tears at 0.15 N straight into cutting at ~0.16 N,
# so no tip-force drop exists to detect and the surface tear is not a truth event.
PUNCTURE_WINDOW_S = 0.05
MEMBRANE_GRACE_S = 0.01
DETECTOR_POLICIES = ("constant", "move-pause-move", "stop-after-puncture")
DETECTOR_AFTER_RUPTURE_S = 1.0  # each run ends this long after the rupture (post-puncture hold + 0.5 s)
DETECTOR_APPROACH_M = 0.001  # each run starts this far above the surface


def truth_events(rows: np.ndarray, grace_samples: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per kind, (truth sample seq (k,), last sample seq a detection may have (k,)); window start = truth.

    Puncture windows are left open (-1) for the caller, who knows the window length.
    """
    st = rows["true_membrane_state"].astype(int)
    prev = np.concatenate(([0], st[:-1]))
    seq = rows["seq"]
    rup = seq[(prev < 2) & (st == 2)]
    enter = np.flatnonzero((prev != 1) & (st == 1))
    leave = np.flatnonzero((prev == 1) & (st != 1))
    ends = []
    for i in enter:
        later = leave[leave > i]
        ends.append(seq[later[0]] + grace_samples if len(later) else seq[-1])
    return {"membrane_contact": (seq[enter], np.asarray(ends, dtype=np.int64)),
            "puncture": (rup, np.full(len(rup), -1, dtype=np.int64))}


def match(truth_seq: np.ndarray, window_end: np.ndarray, det_seq: np.ndarray) -> tuple[int, int, list[int]]:
    """Greedy one-to-one: each truth takes the first unused detection in [t, end]. (tp, fp, latencies in samples)."""
    used = np.zeros(len(det_seq), bool)
    lat = []
    for t, end in zip(truth_seq, window_end):
        ok = np.flatnonzero(~used & (det_seq >= t) & (det_seq <= end))
        if len(ok):
            used[ok[0]] = True
            lat.append(int(det_seq[ok[0]] - t))
    return len(lat), int((~used).sum()), lat


def random_settings(seed: int, run: int) -> Settings:
    """Randomised brain-phantom run `run` of `seed` (independent of the other runs).

    Membrane depth U(12, 55) mm (seed 001: 15/35/55) and thickness 0.4 or 0.8 mm, operator
    speed U(1, 4) mm/s and policy, sensor noise x U(0.5, 2) of seed 001's, loop seed.
    """
    rng = np.random.default_rng([seed, run])
    s = preset_settings("brain-phantom", seed * 100_003 + run)
    t = s.tissue
    depth = float(rng.uniform(0.012, 0.055))
    mem = dataclasses.replace(t.membranes[0], depth_m=depth, thickness_m=float(rng.choice([0.0004, 0.0008])))
    op = dataclasses.replace(s.operator, speed_mps=float(rng.uniform(0.001, 0.004)),
                             policy=str(rng.choice(DETECTOR_POLICIES)),
                             start_pos_m=t.surface_pos_m - DETECTOR_APPROACH_M,
                             target_pos_m=t.surface_pos_m + depth + 0.01)
    noise = float(rng.uniform(0.5, 2.0))
    dev = s.device
    dev = dataclasses.replace(dev, tip_noise_n=dev.tip_noise_n * noise, shaft_noise_n=dev.shaft_noise_n * noise)
    return s.replace(tissue=dataclasses.replace(t, membranes=(mem,)), operator=op, device=dev)


def detector_run(seed: int, run: int) -> dict[str, tuple[int, int, int, list[float]]]:
    """One randomised run: per kind (truth events, true positives, false positives, latencies ms)."""
    s = random_settings(seed, run)
    op = s.operator
    slow = 2.0 if op.policy == "move-pause-move" else 1.0  # it spends about half its time paused
    seconds = slow * (op.target_pos_m - op.start_pos_m) / op.speed_mps + 1.0
    rows, events, _ = simulate(s, seconds, stop_after_rupture_s=DETECTOR_AFTER_RUPTURE_S)
    dt = s.loop.dt_s
    truth = truth_events(rows, int(round(MEMBRANE_GRACE_S / dt)))
    out = {}
    for name, kind in DETECTOR_KINDS.items():
        t, end = truth[name]
        if name == "puncture":
            end = t + int(round(PUNCTURE_WINDOW_S / dt))
        tp, fp, lat = match(t, end, events["sample_seq"][events["kind"] == kind])
        out[name] = (len(t), tp, fp, [v * dt * 1e3 for v in lat])
    return out


def detector_scores(per_run: list[dict]) -> dict:
    """{"puncture": {recall, precision, latency_ms_p50, latency_ms_p95, events}, "membrane_contact": {...}}."""
    out = {}
    for name in DETECTOR_KINDS:
        n = sum(r[name][0] for r in per_run)
        tp = sum(r[name][1] for r in per_run)
        fp = sum(r[name][2] for r in per_run)
        lat = np.array([v for r in per_run for v in r[name][3]])
        out[name] = {
            "recall": tp / n if n else None,
            "precision": tp / (tp + fp) if tp + fp else None,
            "latency_ms_p50": float(np.percentile(lat, 50)) if len(lat) else None,
            "latency_ms_p95": float(np.percentile(lat, 95)) if len(lat) else None,
            "events": n,
        }
    return out


def evaluate_detector(runs: int, seed: int, jobs: int = 1) -> tuple[dict, list[dict]]:
    """(scores, per-run counts). Runs are independent, so `jobs` > 1 runs them in worker processes."""
    if jobs > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(jobs) as pool:
            per_run = pool.starmap(detector_run, [(seed, i) for i in range(runs)])
    else:
        per_run = [detector_run(seed, i) for i in range(runs)]
    return detector_scores(per_run), per_run


def cmd_detector(args: argparse.Namespace) -> int:
    res, per_run = evaluate_detector(args.runs, args.seed, args.jobs)
    f = lambda v, spec: format(v, spec) if v is not None else "-"  # noqa: E731
    for name, r in res.items():
        fp = sum(p[name][2] for p in per_run)
        print(f"{name:17} recall {f(r['recall'], '.4f')}  precision {f(r['precision'], '.4f')}  "
              f"latency p50 {f(r['latency_ms_p50'], '.2f')} ms  p95 {f(r['latency_ms_p95'], '.2f')} ms  "
              f"events {r['events']}  false positives {fp}")
    no_truth = sum(1 for p in per_run if p["puncture"][0] == 0)
    print(f"{args.runs} runs, seed {args.seed}; {no_truth} runs never reached the membrane. Windows: puncture "
          f"{PUNCTURE_WINDOW_S * 1e3:.0f} ms after rupture; membrane contact while tented (+{MEMBRANE_GRACE_S * 1e3:.0f} ms).")
    print("Measured on the SIMULATED brain phantom, not tissue: published detectors on real porcine pleura "
          "reach <= 23 % precision.")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


def register(sub) -> None:
    p = sub.add_parser("estimator", help="friction estimator per phase vs truth (seed 000 Tables 2-3), on simulation")
    p.add_argument("--preset", default="pork-ribs")
    p.add_argument("--runs", type=int, default=9)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--seconds", type=float, default=None, help="simulated time per run (default: the first advance)")
    p.add_argument("--json", default=None)
    p.add_argument("--plot", default=None)
    p.set_defaults(func=cmd_estimator)
    p = sub.add_parser("detector", help="puncture / membrane-contact recall, precision, latency on randomised phantoms")
    p.add_argument("--runs", type=int, default=200)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--jobs", type=int, default=1, help="worker processes (runs are independent)")
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_detector)
