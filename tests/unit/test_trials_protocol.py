"""backend/trials/protocol.py: TOML parsing, the built-in seed001 design, reproducible schedules."""

from __future__ import annotations

import collections

import pytest
from hypothesis import given, settings, strategies as st

from backend.config import ConfigError
from backend.trials.protocol import (
    SEED001_TOML, ProtocolError, load_protocol, make_schedule, parse_protocol,
)


def test_seed001_is_the_papers_full_factorial():
    p = load_protocol("seed001")
    assert p.trials_per_participant == 36
    conds = p.conditions
    assert len(set(conds)) == 36
    assert {c.feedback for c in conds} == {"tip", "tip+shaft"}
    assert {c.membrane_thickness_mm for c in conds} == {0.4, 0.8}
    assert {c.membrane_depth_mm for c in conds} == {15.0, 35.0, 55.0}
    assert {c.alpha for c in conds} == {3.0, 6.0, 9.0}


def test_same_seed_same_schedule_other_seed_other_order():
    p = load_protocol("seed001")
    a, b = make_schedule(p, 7), make_schedule(p, 7)
    assert a == b
    c = make_schedule(p, 8)
    assert [t.condition for t in a] != [t.condition for t in c]
    # every condition exactly once per participant, whatever the order
    assert sorted(map(repr, (t.condition for t in a))) == sorted(map(repr, p.conditions))
    assert [t.index for t in a] == list(range(36))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32), repeats=st.integers(1, 3), practice=st.integers(0, 40))
def test_schedule_balances_every_condition(seed, repeats, practice):
    text = SEED001_TOML.replace("repeats = 1", f"repeats = {repeats}").replace(
        "practice_trials = 0", f"practice_trials = {practice}")
    p = parse_protocol(text)
    sched = make_schedule(p, seed)
    assert len(sched) == 36 * repeats + practice
    assert all(t.practice for t in sched[:practice]) and not any(t.practice for t in sched[practice:])
    counts = collections.Counter(t.condition for t in sched if not t.practice)
    assert set(counts.values()) == {repeats} and len(counts) == 36
    assert make_schedule(p, seed) == sched


def test_practice_block_comes_first():
    p = parse_protocol(SEED001_TOML.replace("practice_trials = 0", "practice_trials = 4"))
    s = make_schedule(p, 3)
    assert [t.practice for t in s[:5]] == [True, True, True, True, False]


def test_protocol_file_on_disk(tmp_path):
    f = tmp_path / "small.toml"
    f.write_text('[protocol]\nname = "small"\n[factors]\nfeedback = ["tip"]\nmembrane_thickness_mm = [0.8]\n'
                 'membrane_depth_mm = [20, 40]\nalpha = [6]\n')
    p = load_protocol(str(f))
    assert p.name == "small" and p.trials_per_participant == 2


@pytest.mark.parametrize("edit, field", [
    (("alpha = [3, 6, 9]", "alpha = [3, 60, 9]"), "factors.alpha[1]"),
    (("alpha = [3, 6, 9]", "alpha = [3, 3]"), "factors.alpha"),
    (("alpha = [3, 6, 9]", "alpha = []"), "factors.alpha"),
    (('feedback = ["tip", "tip+shaft"]', 'feedback = ["tip", "shaft"]'), "factors.feedback[1]"),
    (("membrane_depth_mm = [15, 35, 55]", 'membrane_depth_mm = [15, "deep"]'), "factors.membrane_depth_mm[1]"),
    (("membrane_thickness_mm = [0.4, 0.8]", "membrane_thickness_mm = [0.4, -0.8]"),
     "factors.membrane_thickness_mm[1]"),
    (("membrane_thickness_mm = [0.4, 0.8]\n", ""), "factors.membrane_thickness_mm: missing"),
    (("alpha = [3, 6, 9]", "alpha = [3]\nstiffness = [1]"), "factors.stiffness"),
    (("repeats = 1", "repeats = 0"), "protocol.repeats"),
    (("practice_trials = 0", "practice_trials = -2"), "protocol.practice_trials"),
    (('name = "seed001"', 'name = ""'), "protocol.name"),
    (("repeats = 1", "repeat = 1"), "protocol.repeat"),
    (("[factors]", "[factor]"), "factor"),
])
def test_bad_files_name_the_field(edit, field):
    with pytest.raises(ProtocolError) as exc:
        parse_protocol(SEED001_TOML.replace(*edit))
    assert str(exc.value).startswith(field), str(exc.value)
    assert isinstance(exc.value, ConfigError)


def test_not_toml_and_unknown_protocol():
    with pytest.raises(ProtocolError, match="not valid TOML"):
        parse_protocol("[protocol\nname=")
    with pytest.raises(ProtocolError, match="unknown protocol 'seed999'"):
        load_protocol("seed999")
    with pytest.raises(ProtocolError, match="session.seed"):
        make_schedule(load_protocol("seed001"), -1)
