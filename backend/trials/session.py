"""Blinded study sessions: per-trial state machine, the session record and its invariants.

Trial states: pending -> ready -> running -> scoring -> done, or -> aborted (with a reason)
from any non-terminal state. Anything else raises TrialTransitionError. A session runs its
schedule in order; at most one trial is past `pending` and not terminal at a time. Times
are loop times (s) given by the caller; wall timestamps are passed in from the API edge
(only backend/clock.py reads the OS clock).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import uuid
from dataclasses import dataclass, field
from enum import Enum

from backend.trials.protocol import Protocol, ScheduledTrial, make_schedule


class TrialState(str, Enum):
    PENDING = "pending"
    READY = "ready"  # condition applied to plant/controller; waiting for the start
    RUNNING = "running"  # operator inserting; presses count
    SCORING = "scoring"  # insertion finished; score being computed
    DONE = "done"
    ABORTED = "aborted"


TERMINAL = frozenset({TrialState.DONE, TrialState.ABORTED})
TRANSITIONS: dict[TrialState, frozenset[TrialState]] = {
    TrialState.PENDING: frozenset({TrialState.READY, TrialState.ABORTED}),
    TrialState.READY: frozenset({TrialState.RUNNING, TrialState.ABORTED}),
    TrialState.RUNNING: frozenset({TrialState.SCORING, TrialState.ABORTED}),
    TrialState.SCORING: frozenset({TrialState.DONE, TrialState.ABORTED}),
    TrialState.DONE: frozenset(),
    TrialState.ABORTED: frozenset(),
}


class TrialTransitionError(RuntimeError):
    """An illegal trial state transition (the message says which and why)."""


class SessionError(ValueError):
    """A session cannot be created or driven as asked (bad field or wrong moment)."""


# Participant and operator codes are pseudonyms: up to 4 letters, then digits ("P07", "S-012").
# Anything else (e.g. a name) is refused so a record never holds a person's name.
CODE_RE = re.compile(r"^[A-Za-z]{0,4}[-_]?[0-9]{1,6}$")


def validate_code(code: str, field_name: str) -> str:
    if not isinstance(code, str) or not CODE_RE.fullmatch(code.strip()):
        raise SessionError(f"{field_name}: must be a pseudonymous code such as 'P07' (up to 4 letters, then "
                           f"1-6 digits), not a name; got {code!r}")
    return code.strip()


@dataclass(slots=True)
class Press:
    """One press of "Membrane detected" during a running trial (loop time and depth)."""

    t_s: float
    tip_depth_m: float
    pos_m: float
    press_id: int
    event_seq: int = 0  # the loop event that answered it (the store's presses table key, with the run)


@dataclass(slots=True)
class Trial:
    """One scheduled insertion. `score` (a scoring.TrialScore) is set when it is done."""

    scheduled: ScheduledTrial
    state: TrialState = TrialState.PENDING
    abort_reason: str | None = None
    t_start_s: float | None = None  # loop time of the start
    t_end_s: float | None = None  # loop time at finish/abort
    presses: list[Press] = field(default_factory=list)
    score: object | None = None
    phantom_confirmed: bool = False  # the supervisor confirmed the mounted phantom (hardware)
    first_sample_seq: int | None = None  # the captured samples the score came from
    last_sample_seq: int | None = None

    @property
    def index(self) -> int:
        return self.scheduled.index

    def transition(self, new: TrialState) -> None:
        if new not in TRANSITIONS[self.state]:
            raise TrialTransitionError(
                f"trial {self.index + 1}: cannot go from {self.state.value} to {new.value}")
        self.state = new


def config_hash(settings) -> str:
    """sha256 of everything that shapes the physics and control (tokens and ports excluded)."""
    d = dataclasses.asdict(settings)
    d.pop("api", None)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()


class Session:
    """One participant's run of a protocol (in memory; see docs/architecture.md "Trials")."""

    def __init__(self, *, participant: str, operator: str, protocol: Protocol, seed: int,
                 software_version: str, config_sha256: str, created_wall_s: float,
                 session_id: str | None = None) -> None:
        self.participant = validate_code(participant, "session.participant")
        self.operator = validate_code(operator, "session.operator")
        self.protocol = protocol
        self.seed = seed
        self.schedule = make_schedule(protocol, seed)
        self.trials = [Trial(s) for s in self.schedule]
        self.software_version = software_version
        self.config_sha256 = config_sha256
        self.created_wall_s = created_wall_s
        self.finished_wall_s: float | None = None
        self.id = session_id or uuid.uuid4().hex[:12]

    # -- queries ---------------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.trials)

    @property
    def current(self) -> Trial | None:
        """The trial in ready/running/scoring, if any."""
        for t in self.trials:
            if t.state in (TrialState.READY, TrialState.RUNNING, TrialState.SCORING):
                return t
        return None

    @property
    def next_pending(self) -> Trial | None:
        for t in self.trials:
            if t.state == TrialState.PENDING:
                return t
        return None

    @property
    def complete(self) -> bool:
        return all(t.state in TERMINAL for t in self.trials)

    @property
    def running(self) -> Trial | None:
        cur = self.current
        return cur if cur is not None and cur.state == TrialState.RUNNING else None

    # -- driving ---------------------------------------------------------------------
    def prepare_next(self) -> Trial:
        """pending -> ready for the next trial in schedule order."""
        cur = self.current
        if cur is not None:
            raise TrialTransitionError(f"trial {cur.index + 1} is {cur.state.value}; finish or abort it first")
        nxt = self.next_pending
        if nxt is None:
            raise TrialTransitionError("every trial of this session is done or aborted")
        nxt.transition(TrialState.READY)
        return nxt

    def _need(self, state: TrialState, verb: str) -> Trial:
        cur = self.current
        if cur is None or cur.state != state:
            what = f"trial {cur.index + 1} is {cur.state.value}" if cur is not None else "no trial is ready or running"
            raise TrialTransitionError(f"cannot {verb}: {what}")
        return cur

    def start(self, t_s: float) -> Trial:
        t = self._need(TrialState.READY, "start")
        t.transition(TrialState.RUNNING)
        t.t_start_s = t_s
        return t

    def press(self, p: Press) -> Trial:
        t = self._need(TrialState.RUNNING, "record a press")
        t.presses.append(p)
        return t

    def finish(self, t_s: float) -> Trial:
        """running -> scoring; the caller scores and then calls `scored`."""
        t = self._need(TrialState.RUNNING, "finish")
        t.transition(TrialState.SCORING)
        t.t_end_s = t_s
        return t

    def scored(self, score: object) -> Trial:
        t = self._need(TrialState.SCORING, "store a score")
        t.score = score
        t.transition(TrialState.DONE)
        return t

    def abort(self, reason: str, t_s: float | None = None) -> Trial:
        """Abort the current trial (or, with none current, the next pending one)."""
        if not reason or not reason.strip():
            raise SessionError("abort.reason: must say why the trial is aborted")
        t = self.current or self.next_pending
        if t is None:
            raise TrialTransitionError("cannot abort: every trial of this session is done or aborted")
        t.transition(TrialState.ABORTED)
        t.abort_reason = reason.strip()
        if t_s is not None:
            t.t_end_s = t_s
        return t
