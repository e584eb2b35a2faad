"""`needle-console report SESSION... --out report.html`: the study report from session files."""

from __future__ import annotations

import argparse
import sys


def cmd_report(args: argparse.Namespace) -> int:
    from backend.trials.report import load_rows, write_report

    try:
        rows, heads = load_rows(args.sessions)
    except ValueError as exc:
        print(f"needle-console report: {exc}", file=sys.stderr)
        return 2
    paths = write_report(rows, heads, args.out)
    print("\n".join(f"wrote {p}" for p in paths.values()))
    return 0


def register(sub) -> None:
    p = sub.add_parser("report", help="statistics report (HTML + JSON + CSV) of one session or a study of several")
    p.add_argument("sessions", nargs="+", metavar="SESSION", help="session file(s) exported by the API")
    p.add_argument("--out", default="report.html", help="HTML path; .json and .csv are written beside it")
    p.set_defaults(func=cmd_report)
