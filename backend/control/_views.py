"""Attributes of the control wrappers that are views of one element of their flat p/s arrays (no copies)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def view(array: str, index: int, convert: Callable[[float], Any] = float, doc: str = "",
         writable: bool = False) -> property:
    """A property reading `convert(self.<array>[index])` (and writing it, if `writable`)."""
    def get(self):
        return convert(getattr(self, array)[index])

    def put(self, value: float) -> None:
        getattr(self, array)[index] = value

    return property(get, put if writable else None, doc=doc)
