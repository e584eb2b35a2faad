"""The Plant protocol every plant implements, and the factory that picks one by name."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

from backend.types import Command, Reading

if TYPE_CHECKING:
    from backend.config import Settings


class PlantError(RuntimeError):
    """A plant could not be built or failed irrecoverably."""


@runtime_checkable
class Plant(Protocol):
    """One step of the physical (or simulated, or recorded) device.

    `step` applies `command` for `dt_s` seconds and returns the plant's own Reading object,
    overwritten in place: callers copy what they keep. `reading.applied_force_n` is the
    command after the plant's saturation.
    """

    def reset(self, *, seed: int | None = None) -> Reading: ...

    def step(self, command: Command, dt_s: float) -> Reading: ...

    def close(self) -> None: ...


PLANTS = ("sim", "replay")


def make_plant(name: str, settings: "Settings", source: str | None = None) -> Plant:
    """Build the plant called `name` from validated settings.

    "replay" plays a recording back: `source` (or the name's form "replay:FILE") is the MCAP file.
    """
    if name == "sim":
        from backend.plant.sim import SimPlant

        return SimPlant(settings)
    if name == "replay" or name.startswith("replay:"):
        from backend.plant.replay import ReplayPlant

        path = source or name.partition(":")[2]
        if not path:
            raise PlantError("plant: replay needs a recording file (replay:FILE)")
        return ReplayPlant.from_file(path)
    raise PlantError(f"plant: unknown plant {name!r}; expected one of {', '.join(PLANTS)}")
