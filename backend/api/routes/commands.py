"""Commands to the loop (press, control, e-stop, reset) and the recent-event log."""

from __future__ import annotations

import asyncio
import math

from fastapi import APIRouter, Depends, HTTPException, Query, Request, status

from backend.api.auth import Role
from backend.api.deps import Runtime, get_runtime, require
from backend.api.stream import operator_view
from backend.api.schemas import CommandAck, ControlRequest, ErrorBody, EventMsg, PressAck
from backend.recording.recorder import RecorderFault
from backend.runtime.kernel import CMD_ACK, CMD_CONTROL, CMD_ESTOP, CMD_PRESS, GAIN_FIELDS
from backend.types import FeedbackMode

router = APIRouter(prefix="/api", tags=["commands"])

ACK_TIMEOUT_S = 2.0
_ERRORS = {401: {"model": ErrorBody}, 403: {"model": ErrorBody}, 503: {"model": ErrorBody}}


async def send_and_wait(rt: Runtime, kind: str, value_a: float = 0.0, value_b: float = 0.0,
                        role: Role = Role.OPERATOR, more: tuple[float, ...] = ()) -> EventMsg:
    """Queue a command for the loop, wait for the event that answers it, and commit both the
    event and an audit row to the store before returning: nothing is acknowledged before it
    is on disk (503 with the reason if the commit fails; the recorder raises its alarm)."""
    if not rt.loop.alive:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "control loop is not running")
    cmd_id = rt.hub.new_cmd_id()
    fut = rt.hub.expect(cmd_id)
    rt.loop.send(kind, cmd_id, value_a, value_b, *more)
    try:
        ev = await asyncio.wait_for(fut, ACK_TIMEOUT_S)
    except asyncio.TimeoutError:
        rt.hub.forget(cmd_id)
        await _audit(rt, role, kind, cmd_id, None, "timeout", must_commit=False)
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "control loop did not answer in time") from None
    await _audit(rt, role, kind, cmd_id, ev.seq, ev.kind)
    return ev


async def _audit(rt: Runtime, role: Role, kind: str, cmd_id: int, event_seq: int | None, result: str,
                 must_commit: bool = True) -> None:
    if rt.recorder is None:
        return
    try:
        # SQLite commits (synchronous=FULL) fsync: off the event loop.
        await asyncio.to_thread(rt.recorder.commit_command, role.value, kind, cmd_id, event_seq, result)
    except RecorderFault as exc:
        if must_commit:
            raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc)) from None


@router.post("/press", response_model=PressAck, responses={**_ERRORS, 409: {"model": ErrorBody}})
async def press(request: Request, rt: Runtime = Depends(get_runtime),
                role: Role = Depends(require(Role.OPERATOR))) -> PressAck:
    """"Membrane detected": applied at the next sample boundary; answers where and when, once on disk.

    While a trial session is active a press counts only during a running trial (409 otherwise).
    """
    trials = getattr(request.app.state, "trials", None)
    session = trials.active if trials is not None else None
    if session is not None and session.running is None:
        raise HTTPException(status.HTTP_409_CONFLICT, "no trial is running: wait until the trial is started")
    ev = await send_and_wait(rt, CMD_PRESS, role=role)
    hide = role == Role.OPERATOR and rt.hub.blind_operator()  # blinding: the depth would reveal the membrane's
    ack = PressAck(press_id=int(ev.value), event_seq=ev.seq, loop_time_s=ev.t_s, seq=ev.sample_seq,
                   pos_m=None if hide else ev.pos_m, tip_depth_m=None if hide else ev.tip_depth_m)
    if session is not None and session.running is not None:
        from backend.api.routes.trials import broadcast
        from backend.trials.session import Press

        # Committed to the study store (when recording) before the answer; off the event loop.
        await asyncio.to_thread(trials.record_press, Press(ev.t_s, ev.tip_depth_m, ev.pos_m, ack.press_id, ev.seq))
        broadcast(rt, trials)
    return ack


@router.post("/control", response_model=CommandAck, responses={**_ERRORS, 409: {"model": ErrorBody}, 422: {"model": ErrorBody}})
async def control(body: ControlRequest, request: Request, rt: Runtime = Depends(get_runtime),
                  role: Role = Depends(require(Role.SUPERVISOR))) -> CommandAck:
    """Set feedback mode, alpha and optionally the gains k_if/k_pf/k_a (bumpless at the next sample).

    422 with the limit if the stability guard refuses the set (checked against the gains the
    loop runs with); nothing reaches the loop then.
    """
    from dataclasses import replace

    from backend.control.stability import StabilityError, make_guard

    current = getattr(request.app.state, "controller", rt.settings.controller)  # gains the loop acknowledged
    gains = {f: getattr(body, f) for f in GAIN_FIELDS if getattr(body, f) is not None}
    wanted = replace(current, **gains)
    try:  # a few small eigenvalue problems (< 10 ms): checked here so a refused request never reaches the loop
        make_guard(rt.settings).check(wanted, FeedbackMode.parse(body.mode), body.alpha)
    except StabilityError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY, str(exc)) from None
    # Gains travel as NaN = unchanged (the kernel re-checks the whole set with its own guard).
    more = tuple(float(gains.get(f, math.nan)) for f in GAIN_FIELDS)
    ev = await send_and_wait(rt, CMD_CONTROL, float(FeedbackMode.parse(body.mode)), body.alpha, role=role, more=more)
    if ev.kind == "rejected":
        if ev.label == "UNSTABLE":
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY, f"{ev.message}: alpha <= {ev.value:.2f}")
        raise HTTPException(status.HTTP_409_CONFLICT, ev.message)
    request.app.state.controller = wanted
    return CommandAck(ok=True, event=ev)


@router.post("/estop", response_model=CommandAck, responses=_ERRORS)
async def estop(rt: Runtime = Depends(get_runtime), role: Role = Depends(require(Role.OPERATOR))) -> CommandAck:
    """Latched emergency stop (category 1: brake, then force off)."""
    return CommandAck(ok=True, event=await send_and_wait(rt, CMD_ESTOP, role=role))


@router.post("/reset", response_model=CommandAck, responses={**_ERRORS, 409: {"model": ErrorBody}})
async def reset(rt: Runtime = Depends(get_runtime), role: Role = Depends(require(Role.SUPERVISOR))) -> CommandAck:
    """Acknowledge the latched alarm and resume control; 409 if there is nothing to acknowledge."""
    ev = await send_and_wait(rt, CMD_ACK, role=role)
    if ev.kind == "rejected":
        raise HTTPException(status.HTTP_409_CONFLICT, ev.message)
    return CommandAck(ok=True, event=ev)


@router.get("/events", response_model=list[EventMsg])
def events(rt: Runtime = Depends(get_runtime), role: Role = Depends(require(Role.OPERATOR)),
           since: int = Query(0, ge=0, description="only events with seq > since"),
           kind: str | None = Query(None, description="filter by kind, e.g. press")) -> list[EventMsg]:
    blinded = rt.hub.blind_operator()
    shown = (e if role != Role.OPERATOR else operator_view(e, blinded) for e in rt.hub.recent_events
             if e.seq > since and (kind is None or e.kind == kind))
    return [e for e in shown if e is not None]
