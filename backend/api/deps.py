"""Request-scoped dependencies: the shared runtime objects and role checks."""

from __future__ import annotations

from dataclasses import dataclass

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from backend.api.auth import Role, TokenTable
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


def require(role: Role):
    """Dependency: the request carries `Authorization: Bearer <token>` of a token with `role`."""

    def check(
        creds: HTTPAuthorizationCredentials | None = Depends(_bearer),
        rt: Runtime = Depends(get_runtime),
    ) -> Role:
        roles = rt.tokens.roles(creds.credentials if creds else None)
        if not roles:
            raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing or invalid bearer token",
                                headers={"WWW-Authenticate": "Bearer"})
        if role not in roles:
            raise HTTPException(status.HTTP_403_FORBIDDEN, f"this action needs the {role.value} role")
        return Role.SUPERVISOR if Role.SUPERVISOR in roles else Role.OPERATOR

    return check
