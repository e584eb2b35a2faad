"""backend/trials/session.py: trial state machine (every edge), session invariants, pseudonymous codes."""

from __future__ import annotations

import itertools

import pytest

from backend.config import Settings
from backend.trials.protocol import load_protocol
from backend.trials.session import (
    TRANSITIONS, Press, Session, SessionError, Trial, TrialState, TrialTransitionError, config_hash,
    validate_code,
)
from backend.trials.protocol import ScheduledTrial, Condition

LEGAL = {(a, b) for a, bs in TRANSITIONS.items() for b in bs}
ALL_EDGES = set(itertools.product(TrialState, TrialState))


def _trial(state: TrialState) -> Trial:
    return Trial(ScheduledTrial(0, False, Condition("tip", 0.8, 35.0, 6.0)), state=state)


def test_legal_edges_are_the_documented_ones():
    S = TrialState
    assert LEGAL == {(S.PENDING, S.READY), (S.READY, S.RUNNING), (S.RUNNING, S.SCORING), (S.SCORING, S.DONE),
                     (S.PENDING, S.ABORTED), (S.READY, S.ABORTED), (S.RUNNING, S.ABORTED),
                     (S.SCORING, S.ABORTED)}


@pytest.mark.parametrize("edge", sorted(LEGAL, key=str))
def test_legal_edge(edge):
    t = _trial(edge[0])
    t.transition(edge[1])
    assert t.state == edge[1]


@pytest.mark.parametrize("edge", sorted(ALL_EDGES - LEGAL, key=str))
def test_every_illegal_edge_raises_named_error(edge):
    t = _trial(edge[0])
    with pytest.raises(TrialTransitionError, match=f"from {edge[0].value} to {edge[1].value}"):
        t.transition(edge[1])
    assert t.state == edge[0]  # unchanged


def _session(**kw) -> Session:
    args = dict(participant="P07", operator="OP1", protocol=load_protocol("seed001"), seed=11,
                software_version="0.1.0", config_sha256="x" * 64, created_wall_s=1.0e9)
    args.update(kw)
    return Session(**args)


def test_session_walks_the_schedule_in_order():
    s = _session()
    assert s.n == 36 and s.current is None
    t = s.prepare_next()
    assert t.index == 0 and t.state == TrialState.READY
    with pytest.raises(TrialTransitionError, match="trial 1 is ready"):
        s.prepare_next()  # a second trial cannot become current
    with pytest.raises(TrialTransitionError, match="cannot record a press"):
        s.press(Press(0.1, 0.0, 0.0, 1))
    s.start(1.0)
    with pytest.raises(TrialTransitionError, match="cannot start"):
        s.start(1.5)
    s.press(Press(2.0, 0.03, 0.05, 1))
    s.finish(3.0)
    assert t.state == TrialState.SCORING and t.t_end_s == 3.0
    s.scored({"outcome": "success"})
    assert t.state == TrialState.DONE and s.current is None
    t2 = s.prepare_next()
    assert t2.index == 1
    s.abort("participant asked for a pause")
    assert t2.state == TrialState.ABORTED and t2.abort_reason == "participant asked for a pause"
    with pytest.raises(SessionError, match="abort.reason"):
        s.abort("  ")
    assert s.prepare_next().index == 2


def test_complete_session_refuses_more():
    s = _session(protocol=load_protocol("seed001"))
    for _ in range(s.n):
        s.abort("skip")
    assert s.complete
    with pytest.raises(TrialTransitionError, match="every trial"):
        s.prepare_next()
    with pytest.raises(TrialTransitionError, match="every trial"):
        s.abort("again")


def test_same_seed_same_schedule_across_sessions():
    assert _session(seed=5).schedule == _session(seed=5).schedule
    assert _session(seed=5).schedule != _session(seed=6).schedule


@pytest.mark.parametrize("code", ["P07", "S-012", "op_3", "12", "ABCD123456"])
def test_codes_accepted(code):
    assert validate_code(code, "session.participant") == code


@pytest.mark.parametrize("code", ["John", "John Smith", "P", "", "ABCDE1", "P07 Smith", "1234567", None])
def test_names_refused(code):
    with pytest.raises(SessionError, match="session.participant"):
        validate_code(code, "session.participant")


def test_session_rejects_names_for_participant_and_operator():
    with pytest.raises(SessionError, match="session.participant"):
        _session(participant="Alice")
    with pytest.raises(SessionError, match="session.operator"):
        _session(operator="Dr Bob")


def test_config_hash_ignores_tokens_but_not_physics():
    a = Settings.build(env={})
    b = Settings.build(env={})
    assert a.api.supervisor_token != b.api.supervisor_token
    assert config_hash(a) == config_hash(b)
    c = a.replace(controller=a.controller.__class__(alpha=3.0))
    assert config_hash(c) != config_hash(a)
