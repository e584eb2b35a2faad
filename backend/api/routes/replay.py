"""GET/POST /api/replay: speed (x0.25-x8) and pause of a replay run (`needle-console run --replay FILE`).

Both roles: a replay drives no device (the replay plant has no actuator, it ignores every
command) and is no study trial, so changing how fast it is shown is a viewing control like
scrolling a graph. Every viewer shares the one loop, so a change shows on every client.
"""

from __future__ import annotations

import math

from fastapi import APIRouter, Depends, HTTPException, status

from backend.api.auth import Role
from backend.api.deps import Runtime, get_runtime, require
from backend.api.routes.commands import send_and_wait
from backend.api.schemas import ErrorBody, ReplayRequest, ReplayState
from backend.api.stream import REPLAY_LABELS
from backend.runtime.loop import CMD_REPLAY

router = APIRouter(prefix="/api", tags=["replay"])
REPLAY_PREFIX = "replay:"


def replay_state(rt: Runtime) -> ReplayState | None:
    """The replay's pacing as the loop last answered it; None when the backend runs a live plant."""
    plant = rt.settings.plant
    if not plant.startswith(REPLAY_PREFIX):
        return None
    row = rt.hub.latest_row()
    return ReplayState(file=plant[len(REPLAY_PREFIX):], status=REPLAY_LABELS[rt.hub.replay_status],
                       speed=rt.hub.replay_speed, loop_time_s=float(row["t_s"]) if row is not None else 0.0)


def _require_replay(rt: Runtime) -> ReplayState:
    st = replay_state(rt)
    if st is None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"not a replay: the backend runs the {rt.settings.plant!r} plant")
    return st


_ERRORS = {401: {"model": ErrorBody}, 409: {"model": ErrorBody}, 503: {"model": ErrorBody}}


@router.get("/replay", response_model=ReplayState, responses=_ERRORS)
def get_replay(rt: Runtime = Depends(get_runtime), _: Role = Depends(require(Role.OPERATOR))) -> ReplayState:
    """Pacing of the replay; 409 when the backend runs a live plant."""
    return _require_replay(rt)


@router.post("/replay", response_model=ReplayState, responses=_ERRORS)
async def set_replay(body: ReplayRequest, rt: Runtime = Depends(get_runtime),
                     role: Role = Depends(require(Role.OPERATOR))) -> ReplayState:
    """Change speed and/or pause; answers once the loop has applied it (loop time then advances at
    speed x wall time, and not at all while paused). After the recording ended it stays ended."""
    _require_replay(rt)
    speed = math.nan if body.speed is None else body.speed
    pause = math.nan if body.paused is None else float(body.paused)
    ev = await send_and_wait(rt, CMD_REPLAY, speed, pause, role=role)
    if ev.kind == "rejected":
        raise HTTPException(status.HTTP_409_CONFLICT, ev.message)
    return _require_replay(rt)
