"""backend/trials/report.py + the report CLI: session file -> HTML (embedded PNGs), JSON, CSV."""

from __future__ import annotations

import csv
import json

import numpy as np

from backend.cli import main
from backend.trials.protocol import load_protocol
from backend.trials.report import TRIAL_COLUMNS, session_record
from backend.trials.scoring import score_trial
from backend.trials.session import Press, Session
from tests.unit.test_trials_scoring import T_C, T_E, trace


def _session(participant: str, seed: int, rng) -> Session:
    s = Session(participant=participant, operator="OP1", protocol=load_protocol("seed001"), seed=seed,
                software_version="0.1.0", config_sha256="c" * 64, created_wall_s=1.7e9)
    tr = trace()
    for k in range(s.n):
        s.prepare_next()
        if k == 5:
            s.abort("phantom slipped")
            continue
        s.start(0.0)
        t_press = float(rng.choice([10.0, (T_C + T_E) / 2, 24.0]))
        s.press(Press(t_press, 0.0, 0.0, k + 1))
        s.finish(25.0)
        s.scored(score_trial(tr, [t_press]))
    return s


def test_report_cli_writes_html_json_csv(tmp_path, capsys):
    rng = np.random.default_rng(3)
    files = []
    for i in range(3):
        f = tmp_path / f"P0{i}.json"
        f.write_text(json.dumps(session_record(_session(f"P0{i}", i, rng))))
        files.append(str(f))
    out = tmp_path / "rep" / "report.html"
    assert main(["report", *files, "--out", str(out)]) == 0
    page = out.read_text()
    assert page.count("data:image/png;base64,") == 4
    assert "Table I" in page and "seed 001" in page and "0.0031" in page  # paper's p beside ours
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["n_participants"] == 3 and summary["n_trials_scored"] == 3 * 35
    assert summary["n_trials_aborted"] == 3 and summary["score_sources"] == ["simulation-truth"]
    assert set(summary["success_rate_median"]) == {"tip", "tip+shaft"}
    assert set(summary["success_rate_median"]["tip"]) == {"15", "35", "55"}
    with open(out.with_suffix(".csv")) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 * 36 and tuple(rows[0]) == TRIAL_COLUMNS
    assert all(c == "trial" or c.endswith(("_s", "_m", "_mps", "_n", "_mm")) or c in (
        "session_id", "participant", "practice", "state", "abort_reason", "feedback", "alpha", "press_count",
        "source", "outcome") for c in TRIAL_COLUMNS)  # units in the header
    aborted = [r for r in rows if r["state"] == "aborted"]
    assert len(aborted) == 3 and aborted[0]["abort_reason"] == "phantom slipped"
    assert "wrote" in capsys.readouterr().out


def test_report_cli_rejects_bad_file(tmp_path, capsys):
    f = tmp_path / "x.json"
    f.write_text("{}")
    assert main(["report", str(f), "--out", str(tmp_path / "r.html")]) == 2
    assert "not a needle-console session file" in capsys.readouterr().err
