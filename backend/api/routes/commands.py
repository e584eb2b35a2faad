"""Commands to the loop (press, control, e-stop, reset) and the recent-event log."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends, HTTPException, Query, Request, status

from backend.api.audit import audit
from backend.api.auth import Principal, Role
from backend.api.deps import Runtime, get_runtime, require
from backend.api.stream import role_view, viewer_events
from backend.api.schemas import CommandAck, ControlRequest, ErrorBody, EventMsg, PressAck
from backend.recording.recorder import RecorderFault
from backend.runtime.loop import CommandQueueFull
from backend.runtime.kernel import CMD_ACK, CMD_CONTROL, CMD_ESTOP, CMD_PRESS, GAIN_FIELDS
from backend.types import FeedbackMode

router = APIRouter(prefix="/api", tags=["commands"])

ACK_TIMEOUT_S = 2.0
_ERRORS = {401: {"model": ErrorBody}, 403: {"model": ErrorBody}, 503: {"model": ErrorBody}}


async def send_and_wait(rt: Runtime, who: Principal, kind: str, value_a: float = 0.0, value_b: float = 0.0,
                        more: tuple[float, ...] = ()) -> EventMsg:
    """Queue a command for the loop, wait for the event that answers it, and commit both the
    event and an audit row (role, token id, outcome) to the store before returning: nothing is
    acknowledged before it is on disk (503 with the reason if the commit fails; the recorder
    raises its alarm)."""
    if not rt.loop.alive:
        await audit(rt, who, kind, 0, None, "refused: control loop is not running", must_commit=False)
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "control loop is not running")
    if rt.recorder is not None:
        try:  # while recording is faulted only the e-stop and the acknowledgement go through
            rt.recorder.check_command(kind)
        except RecorderFault as exc:
            await audit(rt, who, kind, 0, None, f"refused: {exc}", must_commit=False)
            raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc)) from None
    cmd_id = rt.hub.new_cmd_id()
    fut = rt.hub.expect(cmd_id)
    try:
        rt.loop.send(kind, cmd_id, value_a, value_b, *more)
    except CommandQueueFull as exc:
        rt.hub.forget(cmd_id)
        await audit(rt, who, kind, cmd_id, None, f"refused: {exc}", must_commit=False)
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc)) from None
    try:
        ev = await asyncio.wait_for(fut, ACK_TIMEOUT_S)
    except asyncio.TimeoutError:
        rt.hub.forget(cmd_id)
        await audit(rt, who, kind, cmd_id, None, "timeout", must_commit=False)
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "control loop did not answer in time") from None
    await audit(rt, who, kind, cmd_id, ev.seq, ev.kind)
    return ev


@router.post("/press", response_model=PressAck, responses={**_ERRORS, 409: {"model": ErrorBody}})
async def press(request: Request, rt: Runtime = Depends(get_runtime),
                who: Principal = Depends(require(Role.OPERATOR))) -> PressAck:
    """"Membrane detected": applied at the next sample boundary; answers where and when, once on disk.

    While a trial session is active a press counts only during a running trial (409 otherwise).
    """
    trials = getattr(request.app.state, "trials", None)
    session = trials.active if trials is not None else None
    if session is not None and session.running is None:
        raise HTTPException(status.HTTP_409_CONFLICT, "no trial is running: wait until the trial is started")
    ev = await send_and_wait(rt, who, CMD_PRESS)
    shown = role_view(who.role, ev)  # blinding: the depth would reveal the membrane's
    ack = PressAck(press_id=int(ev.value), event_seq=ev.seq, loop_time_s=ev.t_s, seq=ev.sample_seq,
                   pos_m=shown.pos_m if shown else None, tip_depth_m=shown.tip_depth_m if shown else None)
    if session is not None and session.running is not None:
        from backend.api.routes.trials import broadcast
        from backend.trials.session import Press

        # Committed to the study store (when recording) before the answer; off the event loop.
        await asyncio.to_thread(trials.record_press, Press(ev.t_s, ev.tip_depth_m, ev.pos_m, ack.press_id, ev.seq))
        broadcast(rt, trials)
    return ack


@router.post("/control", response_model=CommandAck, responses={**_ERRORS, 409: {"model": ErrorBody}, 422: {"model": ErrorBody}})
async def control(body: ControlRequest, request: Request, rt: Runtime = Depends(get_runtime),
                  who: Principal = Depends(require(Role.SUPERVISOR))) -> CommandAck:
    """Set feedback mode, alpha and optionally the gains k_if/k_pf/k_a (bumpless at the next sample).

    422 with the limit if the stability guard refuses the set (checked against the gains the
    loop runs with); nothing reaches the loop then.
    """
    from dataclasses import replace

    from backend.control.stability import StabilityError, checked_control

    current = getattr(request.app.state, "controller", rt.settings.controller)  # gains the loop acknowledged
    gains = {f: getattr(body, f) for f in GAIN_FIELDS if getattr(body, f) is not None}
    mode = FeedbackMode.parse(body.mode)
    try:  # the eigenvalue check runs here (~10 ms for a new gain set, then cached), never in the loop
        more = await asyncio.to_thread(checked_control, rt.settings, current, mode, body.alpha, gains)
    except StabilityError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY, str(exc)) from None
    # more = (k_if, k_pf, k_a, alpha_limit): the whole set, never NaN, and its verified limit.
    ev = await send_and_wait(rt, who, CMD_CONTROL, float(mode), body.alpha, more=more)
    if ev.kind == "rejected":
        if ev.label == "UNSTABLE":
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY, f"{ev.message}: alpha <= {ev.value:.2f}")
        raise HTTPException(status.HTTP_409_CONFLICT, ev.message)
    request.app.state.controller = replace(current, **dict(zip(GAIN_FIELDS, more[:3])))
    return CommandAck(ok=True, event=ev)


@router.post("/estop", response_model=CommandAck, responses=_ERRORS)
async def estop(rt: Runtime = Depends(get_runtime), who: Principal = Depends(require(Role.OPERATOR))) -> CommandAck:
    """Latched emergency stop (category 1: brake, then force off)."""
    return CommandAck(ok=True, event=role_view(who.role, await send_and_wait(rt, who, CMD_ESTOP)))


@router.post("/reset", response_model=CommandAck, responses={**_ERRORS, 409: {"model": ErrorBody}})
async def reset(rt: Runtime = Depends(get_runtime), who: Principal = Depends(require(Role.SUPERVISOR))) -> CommandAck:
    """Acknowledge the latched alarm and resume control; 409 if there is nothing to acknowledge or
    the fault persists (a recorder that cannot record again refuses: nothing runs unrecorded)."""
    if rt.recorder is not None and rt.recorder.faulted:
        try:  # restart the writer, probe the disk and the store (seconds at worst): off the event loop
            await asyncio.to_thread(rt.recorder.recover)
        except RecorderFault as exc:
            await audit(rt, who, CMD_ACK, 0, None, f"refused: {exc}", must_commit=False)
            raise HTTPException(status.HTTP_409_CONFLICT, f"the fault persists: {exc}") from None
    ev = await send_and_wait(rt, who, CMD_ACK)
    if ev.kind == "rejected":
        raise HTTPException(status.HTTP_409_CONFLICT, ev.message)
    if rt.recorder is not None:
        rt.recorder.raise_alarm_if_faulted()  # a fault between recover() and the acknowledgement: alarm again
    return CommandAck(ok=True, event=ev)


@router.get("/events", response_model=list[EventMsg])
async def events(rt: Runtime = Depends(get_runtime), who: Principal = Depends(require(Role.OBSERVER)),
                 since: int = Query(0, ge=0, le=2**62, description="only events with seq > since"),
                 kind: str | None = Query(None, max_length=32, description="filter by kind, e.g. press")
                 ) -> list[EventMsg]:
    """Recent events (the last 1000) as this role may see them. Async on purpose: it reads the
    hub's deque on the event loop's thread, where the pump appends to it."""
    return viewer_events(who.role, rt.hub.recent_events, since, kind)
