"""Bearer-token roles: an observer watches, an operator also presses, a supervisor may do everything."""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass
from enum import Enum


class Role(str, Enum):
    OBSERVER = "observer"  # read-only: the blinded view, no command
    OPERATOR = "operator"
    SUPERVISOR = "supervisor"


# What each token grants: every higher role holds the lower ones' rights.
GRANTS = {
    Role.SUPERVISOR: frozenset({Role.SUPERVISOR, Role.OPERATOR, Role.OBSERVER}),
    Role.OPERATOR: frozenset({Role.OPERATOR, Role.OBSERVER}),
    Role.OBSERVER: frozenset({Role.OBSERVER}),
}


@dataclass(frozen=True, slots=True)
class Principal:
    """Who sent a request: the token's role and an id for the audit log (never the token)."""

    role: Role
    token_id: str

    @property
    def roles(self) -> frozenset[Role]:
        return GRANTS[self.role]


def token_id(role: Role, token: str) -> str:
    """`role:` and 8 hex digits of the token's SHA-256: names a token in logs without revealing it."""
    return f"{role.value}:{hashlib.sha256(token.encode()).hexdigest()[:8]}"


class TokenTable:
    """Maps a presented token to its principal (constant-time comparison against every token)."""

    __slots__ = ("_entries",)

    def __init__(self, *, operator_token: str, supervisor_token: str, observer_token: str = "") -> None:
        entries = [(supervisor_token, Role.SUPERVISOR), (operator_token, Role.OPERATOR)]
        if observer_token:
            entries.append((observer_token, Role.OBSERVER))
        if len({t for t, _ in entries}) != len(entries):
            raise ValueError("every role needs its own token")
        self._entries = tuple((t.encode(), Principal(r, token_id(r, t))) for t, r in entries)

    def principal(self, token: str | None) -> Principal | None:
        if not token:
            return None
        presented = token.encode()
        found = None
        for known, who in self._entries:  # no early exit: the time does not say which one matched
            if hmac.compare_digest(presented, known):
                found = who
        return found

    def roles(self, token: str | None) -> frozenset[Role]:
        who = self.principal(token)
        return who.roles if who else frozenset()

    def primary_role(self, token: str | None) -> Role | None:
        who = self.principal(token)
        return who.role if who else None
