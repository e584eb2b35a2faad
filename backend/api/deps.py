"""Request-scoped dependencies: the shared runtime objects and role checks."""

from __future__ import annotations

from dataclasses import dataclass

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from backend.api.auth import Principal, Role, TokenTable
from backend.api.stream import TelemetryHub
from backend.config import Settings
from backend.runtime.loop import LoopProcess
from backend.recording.recorder import Recorder


@dataclass(frozen=True, slots=True)
class Runtime:
    """What the app shares between requests (built in the lifespan, stored on app.state)."""

    settings: Settings
    loop: LoopProcess
    hub: TelemetryHub
    tokens: TokenTable
    recorder: Recorder | None = None  # None when recording is disabled


def get_runtime(request: Request) -> Runtime:
    rt = getattr(request.app.state, "runtime", None)
    if rt is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "backend is starting")
    return rt


_bearer = HTTPBearer(auto_error=False)


def bearer_token(headers, query_params=None) -> str | None:
    """The token a request or WebSocket presents: `Authorization: Bearer` or `?token=` (pages)."""
    header = headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip() or None
    return query_params.get("token") if query_params is not None else None


def require(role: Role):
    """Dependency: the request carries `Authorization: Bearer <token>` of a token granting `role`;
    returns its Principal (role and audit id)."""

    def check(
        request: Request,
        creds: HTTPAuthorizationCredentials | None = Depends(_bearer),
        rt: Runtime = Depends(get_runtime),
    ) -> Principal:
        who = rt.tokens.principal(creds.credentials if creds else None)
        request.state.principal = who  # for the audit row of routes audited as a whole (backend/api/audit.py)
        if who is None:
            raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing or invalid bearer token",
                                headers={"WWW-Authenticate": "Bearer"})
        if role not in who.roles:
            raise HTTPException(status.HTTP_403_FORBIDDEN, f"this action needs the {role.value} role")
        return who

    return check
