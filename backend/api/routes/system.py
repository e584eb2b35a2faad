"""Health, state and the published wire schema."""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, status
from fastapi.responses import JSONResponse

from backend import __version__
from backend.api.auth import Role
from backend.api.deps import Runtime, get_runtime, require
from backend.api.schemas import ErrorBody, Health, SafetyModel, State, StreamEnvelope
from backend.api.stream import SAFETY_LABELS
from backend.runtime.loop import HEARTBEAT_MAX_AGE_S
from backend.types import ALARM_MESSAGES, PHASE_LABELS, FeedbackMode, Phase, SafetyState

router = APIRouter(prefix="/api", tags=["system"])




@router.get("/health", response_model=Health, responses={503: {"model": Health}})
def health(rt: Runtime = Depends(get_runtime)) -> JSONResponse:
    st = rt.loop.stats()
    if st.running and st.heartbeat_age_s < HEARTBEAT_MAX_AGE_S:
        word = "ok"
    elif rt.loop.alive:
        word = "starting"
    else:
        word = "down"
    body = Health(status=word, loop_running=st.running, heartbeat_age_s=st.heartbeat_age_s, version=__version__)
    return JSONResponse(body.model_dump(), status_code=200 if word == "ok" else 503)


# Fields of State an operator does not get while a trial session is active (issue 7 blinding).
BLINDED_STATE_FIELDS = ("pos_m", "tip_depth_m", "tip_force_n", "shaft_force_n", "hand_force_n", "actuator_force_n",
                        "phase", "mode", "alpha")


@router.get("/state", response_model=State, responses={503: {"model": ErrorBody}})
def state(rt: Runtime = Depends(get_runtime), role: Role = Depends(require(Role.OPERATOR))) -> State:
    """The latest sample, safety and loop statistics; 503 with the reason while the loop is lost
    (its last sample would look live)."""
    ok, reason, _ = rt.loop.status()
    if not ok:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, f"backend lost: {reason}")
    full = _state(rt)
    if role == Role.OPERATOR and rt.hub.blind_operator():
        return full.model_copy(update={**dict.fromkeys(BLINDED_STATE_FIELDS), "blinded": True})
    return full


def _state(rt: Runtime) -> State:
    row = rt.hub.latest_row()
    stats = rt.loop.stats()
    if row is None:
        return State(loop_time_s=0.0, seq=0, pos_m=0.0, tip_depth_m=0.0, tip_force_n=0.0, shaft_force_n=0.0,
                     hand_force_n=0.0, actuator_force_n=0.0, phase="air", mode=rt.settings.controller.mode,
                     alpha=rt.settings.controller.alpha, safety=SafetyModel(state="normal"), loop=stats,
                     presses=rt.hub.presses)
    safety_state = SafetyState(int(row["safety"]))
    alarm = rt.hub.active_alarm if safety_state != SafetyState.NORMAL else None
    return State(
        loop_time_s=float(row["t_s"]), seq=int(row["seq"]), pos_m=float(row["pos_m"]),
        tip_depth_m=float(row["tip_depth_m"]), tip_force_n=float(row["tip_force_n"]),
        shaft_force_n=float(row["shaft_force_n"]), hand_force_n=float(row["hand_force_n"]),
        actuator_force_n=float(row["actuator_force_n"]), phase=PHASE_LABELS[Phase(int(row["phase"]))],
        mode=FeedbackMode(int(row["mode"])).label, alpha=float(row["alpha"]),
        safety=SafetyModel(state=SAFETY_LABELS[safety_state], alarm=alarm.name if alarm else None,
                           alarm_message=ALARM_MESSAGES.get(alarm) if alarm else None,
                           warnings=sorted(w.name for w in rt.hub.active_warnings)),
        loop=stats, presses=rt.hub.presses,
    )


@router.get("/schema")
def schema() -> dict:
    """JSON Schema of every stream message (the console and static pages read these shapes)."""
    return StreamEnvelope.model_json_schema()

