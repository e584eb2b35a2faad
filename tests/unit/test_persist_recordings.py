"""backend/trials/persist.py with a recorder: a trial's own MCAP file is opened by the save that starts it,
closed by the save that ends it (after the commit), linked in trials.recording_id; a refused file or a
failed commit leaves no trial running unrecorded."""

from __future__ import annotations

import pytest

from backend.recording.recorder import RecorderFault
from backend.recording.store import Store, StoreError
from backend.trials.manager import TrialManager
from backend.trials.persist import TrialStore
from backend.trials.session import Press, TrialState
from tests.unit.test_trials_persist import T_C, _session, trace


class FakeRecorder:
    """Records the calls; registers recordings rows as the real one does, on a connection of its own."""

    def __init__(self, store: Store, run: int) -> None:
        self.store, self.run = Store(store.path), run
        self.trial = None
        self.calls: list[tuple] = []
        self.refuse = False
        self.run_rec = store.open_recording(run, "run.mcap", 1.7e9)
        self.current = self.run_rec

    @property
    def recording_id(self) -> int:
        return self.current

    def open_trial(self, session_id, trial_index, from_t_s=None):
        self.calls.append(("open", session_id, trial_index, from_t_s))
        if self.refuse:
            raise RecorderFault("recording refused: disk full (injected)")
        self.current = self.store.open_recording(self.run, f"trial{trial_index}.mcap", 1.7e9, session_id, trial_index)
        self.trial = (session_id, trial_index)
        return self.current

    def close_trial(self):
        self.calls.append(("close",) + self.trial)
        self.trial = None
        self.current = self.run_rec


@pytest.fixture()
def setup(tmp_path):
    store = Store(tmp_path / "study.sqlite3")
    run = store.begin_run(1.7e9, "0.1.0", "{}")
    rec = FakeRecorder(store, run)
    ts = TrialStore(store, run, lambda: rec.recording_id, recorder=rec)
    yield store, rec, ts, TrialManager(ts)
    rec.store.close()
    store.close()


def _linked(store, sid):
    return store.execute("SELECT t.trial_index, t.state, r.session_id, r.trial_index FROM trials t "
                         "LEFT JOIN recordings r ON r.id = t.recording_id WHERE t.session_id=? AND t.trial_index < 3 "
                         "ORDER BY t.trial_index", (sid,))


def _ready(m: TrialManager):
    """A new session whose first trial is ready (phantom confirmed)."""
    s = _session()
    m.add(s)
    m.prepare_next()
    m.confirm_phantom()
    return s


def test_start_opens_presses_keep_finish_and_abort_close(setup):
    store, rec, _, m = setup
    s = _ready(m)
    assert rec.calls == []  # ready is not recording yet
    m.start(1.5)
    assert rec.calls == [("open", s.id, 0, 1.5)]
    m.on_samples(trace())
    m.record_press(Press(T_C + 0.3, 0.035, 0.055, 1, 7))
    m.finish(25.0, "simulation-truth")
    assert rec.calls == [("open", s.id, 0, 1.5), ("close", s.id, 0)] and rec.trial is None
    m.prepare_next()
    m.abort("phantom slipped", 30.0)  # never started: no file
    m.prepare_next()
    m.confirm_phantom()
    m.start(40.0)
    m.abort("operator left", 41.0)
    assert rec.calls[2:] == [("open", s.id, 2, 40.0), ("close", s.id, 2)]
    assert _linked(store, s.id) == [(0, "done", s.id, 0), (1, "aborted", None, None), (2, "aborted", s.id, 2)]


def test_a_refused_recording_refuses_the_start(setup):
    store, rec, _, m = setup
    s = _ready(m)
    rec.refuse = True
    with pytest.raises(RecorderFault, match="refused"):
        m.start(0.0)
    assert s.trials[0].state == TrialState.READY and s.running is None
    assert store.execute("SELECT state FROM trials WHERE session_id=? AND trial_index=0", (s.id,)) == [("ready",)]
    rec.refuse = False
    m.start(0.0)
    assert _linked(store, s.id)[0] == (0, "running", s.id, 0)


def test_a_start_whose_commit_fails_closes_the_file_it_opened(setup):
    store, rec, ts, m = setup
    s = _ready(m)
    real = store.transaction

    def failing():
        raise StoreError("store: commit failed: disk I/O error (injected)")

    store.transaction = failing
    try:
        with pytest.raises(StoreError, match="injected"):
            m.start(0.0)
    finally:
        store.transaction = real
    assert rec.calls == [("open", s.id, 0, 0.0), ("close", s.id, 0)] and rec.trial is None
    assert s.trials[0].state == TrialState.READY
    # A finish whose commit fails keeps the trial running, and recording.
    m.start(0.0)
    m.on_samples(trace())
    store.transaction = failing
    try:
        with pytest.raises(StoreError):
            m.finish(25.0, "simulation-truth")
    finally:
        store.transaction = real
    assert rec.trial == (s.id, 0) and s.trials[0].state == TrialState.RUNNING
    m.finish(25.0, "simulation-truth")
    assert rec.trial is None
