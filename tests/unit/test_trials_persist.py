"""backend/trials/persist.py + manager.py: sessions, conditions, trials, presses and scores reach the
study store (backend/recording/store.py) on every change, read back identically, and a failed
commit leaves memory as it was."""

from __future__ import annotations

import json

import pytest

from backend.recording.store import Store, StoreError
from backend.trials.manager import TrialManager
from backend.trials.persist import INTERRUPTED_REASON, TrialStore, unit_of
from backend.trials.protocol import load_protocol
from backend.trials.report import clean_json, session_record
from backend.trials.session import Press, Session, TrialState
from tests.unit.test_trials_scoring import T_C, T_E, trace


def _session(seed: int = 4) -> Session:
    return Session(participant="P03", operator="OP2", protocol=load_protocol("seed001"), seed=seed,
                   software_version="0.1.0", config_sha256="c" * 64, created_wall_s=1.7e9)


@pytest.fixture()
def store(tmp_path):
    st = Store(tmp_path / "study.sqlite3")
    yield st
    st.close()


def _run_two_trials(m: TrialManager) -> Session:
    """Trial 1: a pressed, scored insertion (success); trial 2: aborted; then the session is closed."""
    s = _session()
    m.add(s)
    m.prepare_next()
    m.confirm_phantom()
    m.start(0.0)
    m.on_samples(trace())
    m.record_press(Press(T_C + 0.3, 0.0352, 0.0552, 1, event_seq=41))
    t, score = m.finish(25.0, "simulation-truth")
    assert score.outcome == "success" and t.state == TrialState.DONE
    m.prepare_next()
    m.abort("phantom slipped", 30.0)
    m.close_active(1.7e9 + 60.0)
    return s


def _record(s: Session) -> str:
    return json.dumps(clean_json(session_record(s)), sort_keys=True)


def test_round_trip_through_the_store(store, tmp_path):
    run = store.begin_run(1.7e9, "0.1.0", "{}")
    rec = store.open_recording(run, str(tmp_path / "r.mcap"), 1.7e9)
    m = TrialManager(TrialStore(store, run, lambda: rec))
    s = _run_two_trials(m)

    # A fresh connection to the same file reads the same session back.
    again = Store(tmp_path / "study.sqlite3")
    try:
        loaded, states = TrialStore(again).load()
    finally:
        again.close()
    assert list(loaded) == [s.id] and states[s.id] == "closed"
    assert _record(loaded[s.id]) == _record(s)
    t0 = loaded[s.id].trials[0]
    assert t0.presses == [Press(T_C + 0.3, 0.0352, 0.0552, 1, 41)]
    assert t0.score.outcome == "success" and t0.score.t_e_s == pytest.approx(T_E, abs=2e-3)
    assert loaded[s.id].trials[1].abort_reason == "phantom slipped"


def test_tables_hold_conditions_trials_presses_and_scores(store, tmp_path):
    run = store.begin_run(1.7e9, "0.1.0", "{}")
    rec = store.open_recording(run, str(tmp_path / "r.mcap"), 1.7e9)
    s = _run_two_trials(TrialManager(TrialStore(store, run, lambda: rec)))
    conds = store.execute("SELECT trial_index, factor, value FROM conditions WHERE session_id=?", (s.id,))
    assert len(conds) == 36 * 4
    first = {f: v for i, f, v in conds if i == 0}
    c0 = s.trials[0].scheduled.condition
    assert first == {"feedback": c0.feedback, "membrane_thickness_mm": repr(c0.membrane_thickness_mm),
                     "membrane_depth_mm": repr(c0.membrane_depth_mm), "alpha": repr(c0.alpha)}
    rows = store.execute("SELECT trial_index, state, run_id, recording_id, first_sample_seq, last_sample_seq, detail "
                         "FROM trials WHERE session_id=? ORDER BY trial_index", (s.id,))
    assert [r[1] for r in rows[:3]] == ["done", "aborted", "pending"] and len(rows) == 36
    assert rows[0][2:6] == (run, rec, 1, 25_000)  # trace(): seq 1..25000, all after the start at t = 0
    assert rows[2][2] is None and rows[2][3] is None  # a pending trial belongs to no run yet
    detail = json.loads(rows[0][6])
    assert detail["phantom_confirmed"] is True and detail["presses"][0]["event_seq"] == 41
    scores = {n: (v, u) for n, v, u in store.execute(
        "SELECT name, value, unit FROM scores WHERE session_id=? AND trial_index=0", (s.id,))}
    assert scores["t_e_s"][1] == "s" and scores["depth_c_m"][1] == "m" and scores["peak_tip_force_n"][1] == "N"
    assert scores["pressing_velocity_mps"][1] == "m/s" and scores["outcome"] == (None, "")
    outcome = store.execute("SELECT detail FROM scores WHERE session_id=? AND trial_index=0 AND name='outcome'",
                            (s.id,))[0][0]
    assert json.loads(outcome) == "success"
    assert store.execute("SELECT state, ended_wall_s FROM sessions WHERE id=?", (s.id,)) == [("closed", 1.7e9 + 60.0)]


class FailingTrialStore(TrialStore):
    fail = False

    def save(self, *args, **kwargs):
        if self.fail:
            raise StoreError("store: commit failed: disk I/O error (injected)")
        return super().save(*args, **kwargs)


def test_failed_commit_undoes_every_kind_of_change(store):
    ts = FailingTrialStore(store)
    m = TrialManager(ts)
    s = _session()
    m.add(s)

    def refused(fn, *args):
        before = _record(s), m.active, m.phantom_confirmed
        ts.fail = True
        with pytest.raises(StoreError, match="injected"):
            fn(*args)
        ts.fail = False
        assert (_record(s), m.active, m.phantom_confirmed) == before

    refused(m.prepare_next)
    m.prepare_next()
    refused(m.confirm_phantom)
    m.confirm_phantom()
    refused(m.start, 0.0)
    m.start(0.0)
    m.on_samples(trace())
    refused(m.record_press, Press(T_C + 0.3, 0.035, 0.055, 1, 7))
    m.record_press(Press(T_C + 0.3, 0.035, 0.055, 1, 7))
    refused(m.finish, 25.0, "simulation-truth")
    assert s.trials[0].state == TrialState.RUNNING
    _, score = m.finish(25.0, "simulation-truth")  # the samples were kept through the refused finish
    assert score.outcome == "success"
    m.prepare_next()
    refused(m.abort, "why not", 1.0)
    refused(m.close_active, 2.0)
    # What is on disk matches memory after each accepted change.
    loaded, _ = TrialStore(store).load()
    assert _record(loaded[s.id]) == _record(s)

    ts.fail = True
    other = _session(seed=9)
    with pytest.raises(StoreError):
        TrialManager(ts).add(other)
    assert store.execute("SELECT COUNT(*) FROM sessions WHERE id=?", (other.id,)) == [(0,)]


def test_recover_closes_a_session_left_running(store):
    m = TrialManager(TrialStore(store))
    s = _session()
    m.add(s)
    m.prepare_next()
    m.confirm_phantom()
    m.start(0.0)  # ... and the backend stops here

    m2 = TrialManager()
    interrupted = m2.attach(TrialStore(store))
    assert interrupted == [s.id] and m2.active is None and not m2.blinded
    t = m2.sessions[s.id].trials[0]
    assert t.state == TrialState.ABORTED and t.abort_reason == INTERRUPTED_REASON
    assert store.execute("SELECT state FROM sessions WHERE id=?", (s.id,)) == [("interrupted",)]
    assert store.execute("SELECT state FROM trials WHERE session_id=? AND trial_index=0", (s.id,)) == [("aborted",)]
    assert TrialManager().attach(TrialStore(store)) == []  # nothing left to interrupt


def test_a_schedule_its_seed_does_not_reproduce_is_refused(store):
    m = TrialManager(TrialStore(store))
    s = _session()
    m.add(s)
    c = s.trials[0].scheduled.condition
    other = "tip" if c.feedback == "tip+shaft" else "tip+shaft"
    store._db.execute("UPDATE conditions SET value=? WHERE session_id=? AND trial_index=0 AND factor='feedback'",
                      (other, s.id))
    ts = TrialStore(store)
    loaded, _ = ts.load()  # skipped and named, never fatal: old data must not stop the backend
    assert s.id not in loaded
    assert len(ts.load_errors) == 1 and s.id in ts.load_errors[0] and "trial 1" in ts.load_errors[0]
    assert "PersistError" in ts.load_errors[0]


@pytest.mark.parametrize("name,unit", [("t_c_s", "s"), ("depth_e_m", "m"), ("pressing_velocity_mps", "m/s"),
                                       ("peak_hand_force_n", "N"), ("outcome", "")])
def test_units_from_names(name, unit):
    assert unit_of(name) == unit
