"""GET /api/samples: full-rate samples for a sequence range, from the ring (headless tests, analysis)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, Query, status

from backend.api.auth import Role
from backend.api.deps import Runtime, get_runtime, require
from backend.api.schemas import ErrorBody, SampleRange
from backend.types import DISPLAY_CHANNELS

router = APIRouter(prefix="/api", tags=["samples"])

MAX_SAMPLES = 50_000  # 10 s at 5 kHz per request


@router.get("/samples", response_model=SampleRange,
            responses={404: {"model": ErrorBody, "description": "the range has been overwritten in the ring"}})
def samples(
    rt: Runtime = Depends(get_runtime),
    _: Role = Depends(require(Role.SUPERVISOR)),
    from_seq: int = Query(..., ge=1, description="first sample sequence number (inclusive)"),
    to_seq: int = Query(..., ge=1, description="last sample sequence number (inclusive)"),
) -> SampleRange:
    """Every sample in [from_seq, to_seq] still held in the ring (about the last 13 s), as
    columns of display channels (no ground truth). 404 if the range has been overwritten,
    422 if it is empty, inverted or longer than 50 000 samples."""
    if to_seq < from_seq or to_seq - from_seq + 1 > MAX_SAMPLES:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                            f"range must be non-empty and at most {MAX_SAMPLES} samples")
    ring = rt.loop.telemetry.samples
    head = ring.head  # sample seq n lives at ring index n - 1
    if to_seq > head:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY, f"to_seq {to_seq} is in the future (latest {head})")
    rows, _, lost = ring.read(from_seq - 1, max_rows=to_seq - from_seq + 1)
    if lost:
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            f"samples before {from_seq + lost} are no longer in the ring (it holds ~{ring.capacity} samples)")
    return SampleRange(
        from_seq=from_seq, to_seq=to_seq, seq=rows["seq"].tolist(), t_s=rows["t_s"].tolist(),
        channels={name: rows[name].tolist() for name in DISPLAY_CHANNELS},
    )
