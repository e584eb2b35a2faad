"""Export of recorded data: one CSV per recording (units in the header) and a summary, for a session or a run."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from backend.recording.mcap_io import read_recording
from backend.recording.store import Store

_UNITS = (("_n_per_m2", "N/m^2"), ("_n_per_m", "N/m"), ("_mps", "m/s"), ("_n", "N"), ("_m", "m"), ("_s", "s"))


class ExportError(ValueError):
    """Nothing to export for the given session/run; the message says what was looked for."""


def unit_of(column: str) -> str:
    """Unit from the name suffix (the codebase's naming rule); '' for codes and counts."""
    for suffix, unit in _UNITS:
        if column.endswith(suffix):
            return unit
    return ""


def header(dtype: np.dtype) -> list[str]:
    return [f"{n} [{unit_of(n)}]" if unit_of(n) else n for n in dtype.names]


def write_csv(path: Path, rows: np.ndarray) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header(rows.dtype))
        cols = [rows[n].tolist() for n in rows.dtype.names]
        w.writerows(zip(*cols))


def export(store: Store, selector: str, out_dir: Path) -> dict:
    """Export the recordings of session `selector` (a session id) or of run `run:N` / `N`.

    Writes `<out>/<stem>.samples.csv`, `<stem>.events.csv` per recording and `summary.json`.
    """
    if selector.startswith("run:") or selector.isdigit():
        run = int(selector.split(":", 1)[-1])
        recs = store.execute("SELECT id, path, status, trial_index FROM recordings WHERE run_id=? ORDER BY id", (run,))
    else:
        recs = store.execute("SELECT id, path, status, trial_index FROM recordings WHERE session_id=? ORDER BY id",
                             (selector,))
    if not recs:
        raise ExportError(f"no recordings for {selector!r} (give a session id, or run:N)")
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = {"selector": selector, "recordings": []}
    for rec_id, path, status, trial in recs:
        data = read_recording(path)
        stem = f"recording{rec_id:05d}" + (f"-trial{trial:03d}" if trial is not None else "")
        write_csv(out_dir / f"{stem}.samples.csv", data.samples)
        write_csv(out_dir / f"{stem}.events.csv", data.events)
        s = data.samples
        summary["recordings"].append({
            "recording_id": rec_id, "trial_index": trial, "status": status, "file": str(path),
            "samples": int(len(s)), "events": int(len(data.events)), "truncated": data.truncated,
            "t_s_first": float(s["t_s"][0]) if len(s) else None, "t_s_last": float(s["t_s"][-1]) if len(s) else None,
            "csv": [f"{stem}.samples.csv", f"{stem}.events.csv"],
        })
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
