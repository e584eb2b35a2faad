"""The one wire contract: every REST body and WebSocket message is a pydantic model here.

Stream messages carry `type`; the static pages and the console read these same shapes
(`GET /api/schema` serves their JSON Schema). Units are in field names; display code
converts to mm and mN at the edge.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, field_validator

from backend.types import LoopStats

PROTOCOL_VERSION = 1


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Health(_Model):
    status: Literal["ok", "starting", "down"]
    loop_running: bool
    heartbeat_age_s: float
    version: str


class SafetyModel(_Model):
    state: Literal["normal", "stopping", "safe"]
    alarm: str | None = Field(None, description="active alarm code name, None when normal")
    alarm_message: str | None = None


class SampleView(_Model):
    """Latest measured values (no simulation ground truth: the operator view is blinded)."""

    seq: int
    t_s: float
    pos_m: float
    vel_mps: float
    tip_depth_m: float
    tip_force_n: float
    shaft_force_n: float
    hand_force_n: float
    actuator_force_n: float
    command_force_n: float
    phase: str
    safety: Literal["normal", "stopping", "safe"]
    mode: Literal["tip", "tip+shaft"]
    alpha: float


class State(_Model):
    """GET /api/state."""

    loop_time_s: float
    seq: int = Field(description="sequence number of the latest sample")
    pos_m: float
    tip_depth_m: float
    tip_force_n: float
    shaft_force_n: float
    hand_force_n: float
    actuator_force_n: float
    phase: str
    mode: Literal["tip", "tip+shaft"]
    alpha: float
    safety: SafetyModel
    loop: LoopStats
    presses: int


class EventMsg(_Model):
    """One loop event (press, phase change, alarm, ...); sent on the stream unthinned."""

    type: Literal["event"] = "event"
    seq: int
    kind: str
    label: str = Field(description="phase name, alarm code, mode, ... depending on kind")
    t_s: float
    sample_seq: int
    pos_m: float
    tip_depth_m: float
    value: float
    priority: Literal["high", "medium", "low"] | None = None
    message: str = ""
    cmd_id: int = 0


class ChannelBuckets(_Model):
    min: list[float]
    max: list[float]


class FrameMsg(_Model):
    """Display frame: every sample in [seq_first, seq_last], as min/max per bucket."""

    type: Literal["frame"] = "frame"
    seq_first: int
    seq_last: int
    lost: int = Field(0, description="samples lost to ring overrun just before seq_first")
    dropped_frames: int = Field(0, description="frames skipped because this client was slow")
    bucket_t_s: list[float] = Field(description="loop time of each bucket's first sample")
    channels: dict[str, ChannelBuckets]
    last: SampleView


class HelloMsg(_Model):
    type: Literal["hello"] = "hello"
    protocol: int = PROTOCOL_VERSION
    version: str
    role: str
    dt_s: float
    bucket_samples: int
    frame_rate_hz: float
    channels: list[str]
    tissue_surface_pos_m: float
    tissue_thickness_m: float
    stroke_m: float
    tip_to_shaft_m: float


StreamMsg = Annotated[Union[HelloMsg, FrameMsg, EventMsg], Field(discriminator="type")]


class StreamEnvelope(_Model):
    """Wrapper used only to publish the discriminated union's schema."""

    msg: StreamMsg


class PressAck(_Model):
    """POST /api/press answer: when and where the loop applied the press."""

    press_id: int
    event_seq: int
    loop_time_s: float
    seq: int = Field(description="sample sequence number at which the press was applied")
    pos_m: float
    tip_depth_m: float


class ControlRequest(_Model):
    mode: Literal["tip", "tip+shaft"]
    alpha: float = Field(ge=1.0, le=40.0, allow_inf_nan=False, description="force scaling gain, 1-40")

    @field_validator("alpha")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("alpha must be finite")
        return v


class CommandAck(_Model):
    ok: bool
    event: EventMsg


class ErrorBody(_Model):
    detail: str
