"""Commands to the loop (press, control, e-stop, reset) and the recent-event log."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends, HTTPException, Query, status

from backend.api.auth import Role
from backend.api.deps import Runtime, get_runtime, require
from backend.api.schemas import CommandAck, ControlRequest, ErrorBody, EventMsg, PressAck
from backend.runtime.kernel import CMD_ACK, CMD_CONTROL, CMD_ESTOP, CMD_PRESS
from backend.types import FeedbackMode

router = APIRouter(prefix="/api", tags=["commands"])

ACK_TIMEOUT_S = 2.0
_ERRORS = {401: {"model": ErrorBody}, 403: {"model": ErrorBody}, 503: {"model": ErrorBody}}


async def send_and_wait(rt: Runtime, kind: str, value_a: float = 0.0, value_b: float = 0.0) -> EventMsg:
    """Queue a command for the loop and wait for the event that answers it."""
    if not rt.loop.alive:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "control loop is not running")
    cmd_id = rt.hub.new_cmd_id()
    fut = rt.hub.expect(cmd_id)
    rt.loop.send(kind, cmd_id, value_a, value_b)
    try:
        return await asyncio.wait_for(fut, ACK_TIMEOUT_S)
    except asyncio.TimeoutError:
        rt.hub.forget(cmd_id)
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "control loop did not answer in time") from None


@router.post("/press", response_model=PressAck, responses=_ERRORS)
async def press(rt: Runtime = Depends(get_runtime), _: Role = Depends(require(Role.OPERATOR))) -> PressAck:
    """"Membrane detected": applied at the next sample boundary; answers where and when."""
    ev = await send_and_wait(rt, CMD_PRESS)
    return PressAck(press_id=int(ev.value), event_seq=ev.seq, loop_time_s=ev.t_s, seq=ev.sample_seq,
                    pos_m=ev.pos_m, tip_depth_m=ev.tip_depth_m)


@router.post("/control", response_model=CommandAck, responses={**_ERRORS, 409: {"model": ErrorBody}})
async def control(body: ControlRequest, rt: Runtime = Depends(get_runtime),
                  _: Role = Depends(require(Role.SUPERVISOR))) -> CommandAck:
    """Set feedback mode and alpha (bumpless at the next sample)."""
    ev = await send_and_wait(rt, CMD_CONTROL, float(FeedbackMode.parse(body.mode)), body.alpha)
    if ev.kind == "rejected":
        raise HTTPException(status.HTTP_409_CONFLICT, ev.message)
    return CommandAck(ok=True, event=ev)


@router.post("/estop", response_model=CommandAck, responses=_ERRORS)
async def estop(rt: Runtime = Depends(get_runtime), _: Role = Depends(require(Role.OPERATOR))) -> CommandAck:
    """Latched emergency stop (category 1: brake, then force off)."""
    return CommandAck(ok=True, event=await send_and_wait(rt, CMD_ESTOP))


@router.post("/reset", response_model=CommandAck, responses={**_ERRORS, 409: {"model": ErrorBody}})
async def reset(rt: Runtime = Depends(get_runtime), _: Role = Depends(require(Role.SUPERVISOR))) -> CommandAck:
    """Acknowledge the latched alarm and resume control; 409 if there is nothing to acknowledge."""
    ev = await send_and_wait(rt, CMD_ACK)
    if ev.kind == "rejected":
        raise HTTPException(status.HTTP_409_CONFLICT, ev.message)
    return CommandAck(ok=True, event=ev)


@router.get("/events", response_model=list[EventMsg])
def events(rt: Runtime = Depends(get_runtime), _: Role = Depends(require(Role.OPERATOR)),
           since: int = Query(0, ge=0, description="only events with seq > since"),
           kind: str | None = Query(None, description="filter by kind, e.g. press")) -> list[EventMsg]:
    return [e for e in rt.hub.recent_events if e.seq > since and (kind is None or e.kind == kind)]
