"""`needle-console evaluate alpha`: the seed 001 Fig. 10 alpha sweep (backend/control/alpha_sweep.py) as JSON and a plot."""

from __future__ import annotations

import argparse
import json
import sys

from backend.config import CONTROL_MODES, Settings


def parse_alphas(text: str) -> list[float]:
    """'1:40' (integers 1..40), '1:40:0.5' (with a step) or '3,6,9'."""
    if ":" in text:
        parts = [float(p) for p in text.split(":")]
        lo, hi = parts[0], parts[1]
        step = parts[2] if len(parts) > 2 else 1.0
        if step <= 0 or hi < lo:
            raise argparse.ArgumentTypeError(f"bad alpha range {text!r}")
        n = int(round((hi - lo) / step))
        return [round(lo + i * step, 6) for i in range(n + 1)]
    return [float(p) for p in text.split(",") if p]


def cmd_alpha(args: argparse.Namespace) -> int:
    from backend.control.alpha_sweep import DURATION_S, summarise, sweep
    from backend.control.stability import StabilityGuard, max_stable_alpha
    from backend.types import FeedbackMode

    base = Settings.build(env={})
    alphas = parse_alphas(args.alpha)
    if any(not (1.0 <= a <= 40.0) for a in alphas):
        print("needle-console: alpha must lie in [1, 40]", file=sys.stderr)
        return 2
    results = sweep(base, args.mode, alphas, args.duration or DURATION_S)
    doc = summarise(args.mode, results)
    guard = StabilityGuard(base.device, base.hand, base.loop.dt_s)
    mode = FeedbackMode.parse(args.mode)
    doc["guard_alpha_limit"] = max_stable_alpha(guard.model, base.controller, mode)
    doc["linear_onset_alpha"] = max_stable_alpha(guard.model, base.controller, mode, rho_max=1.0)
    for p in doc["points"]:
        p["rho"] = guard.rho(base.controller, mode, p["alpha"])
    text = json.dumps(doc, indent=2)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    for p in doc["points"]:
        print(f"alpha {p['alpha']:5.1f}  rmse {p['rmse_n'] * 1000:7.2f} mN  {'stable  ' if p['stable'] else 'UNSTABLE'} "
              f"{p['reason']:<24} osc {p['osc_rms_n'] * 1000:7.1f} mN  rho {p['rho']:.6f}")
    print(f"mode {args.mode}: onset_alpha {doc['onset_alpha']}, min_rmse_alpha {doc['min_rmse_alpha']}, "
          f"guard limit {doc['guard_alpha_limit']}, linear onset {doc['linear_onset_alpha']}")
    if args.plot:
        _plot(doc, args.plot)
    return 0


def _plot(doc: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = doc["points"]
    fig, ax = plt.subplots(figsize=(7, 4))
    a = [p["alpha"] for p in pts]
    r = [p["rmse_n"] * 1000 for p in pts]
    ax.plot(a, r, "-", color="0.6")
    ax.plot([p["alpha"] for p in pts if p["stable"]], [p["rmse_n"] * 1000 for p in pts if p["stable"]], "o",
            color="tab:blue", label="stable")
    ax.plot([p["alpha"] for p in pts if not p["stable"]], [p["rmse_n"] * 1000 for p in pts if not p["stable"]], "x",
            color="tab:red", label="unstable")
    if doc.get("guard_alpha_limit"):
        ax.axvline(doc["guard_alpha_limit"], ls="--", color="k", label=f"guard limit {doc['guard_alpha_limit']:.1f}")
    ax.set_xlabel("alpha")
    ax.set_ylabel("RMSE(F_h/alpha - F_t) (mN)")
    ax.set_title(f"alpha sweep, {doc['mode']} feedback (seed 001 Fig. 10)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def register(sub) -> None:
    p = sub.add_parser("alpha", help="seed 001 Fig. 10: RMSE and stability over alpha (Fig. 5 profile, simulated device)")
    p.add_argument("--mode", choices=[m for m in CONTROL_MODES if m != "stage"], default="tip")
    p.add_argument("--alpha", default="1:40", help="alphas: 'lo:hi[:step]' or a comma list (default 1:40)")
    p.add_argument("--duration", type=float, default=None, help="stop each run after this many seconds (default 30)")
    p.add_argument("--json", default=None, help="write the result JSON here")
    p.add_argument("--plot", default=None, help="write a PNG of RMSE over alpha here")
    p.set_defaults(func=cmd_alpha)
