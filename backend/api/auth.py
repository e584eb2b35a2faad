"""Bearer-token roles: an operator token presses and watches; a supervisor token may do everything."""

from __future__ import annotations

import hmac
from enum import Enum


class Role(str, Enum):
    OPERATOR = "operator"
    SUPERVISOR = "supervisor"


class TokenTable:
    """Maps a presented token to its roles (constant-time comparison)."""

    __slots__ = ("_entries",)

    def __init__(self, *, operator_token: str, supervisor_token: str) -> None:
        self._entries = (
            (supervisor_token, frozenset({Role.SUPERVISOR, Role.OPERATOR})),
            (operator_token, frozenset({Role.OPERATOR})),
        )

    def roles(self, token: str | None) -> frozenset[Role]:
        if not token:
            return frozenset()
        found: frozenset[Role] = frozenset()
        for known, roles in self._entries:
            if hmac.compare_digest(token.encode(), known.encode()):
                found = roles
        return found

    def primary_role(self, token: str | None) -> Role | None:
        roles = self.roles(token)
        if Role.SUPERVISOR in roles:
            return Role.SUPERVISOR
        if Role.OPERATOR in roles:
            return Role.OPERATOR
        return None
