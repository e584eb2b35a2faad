"""The Plant protocol every plant implements, and the factory that picks one by name."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, Protocol, runtime_checkable

from backend.types import Command, Reading

if TYPE_CHECKING:
    from backend.config import Settings


class PlantError(RuntimeError):
    """A plant could not be built or failed irrecoverably."""


CLOCK_FIXED_DT = "fixed_dt"
CLOCK_DEVICE = "device"


@dataclass(frozen=True, slots=True)
class PlantCapabilities:
    """What a plant declares about itself; the kernel, the loop and the routes decide by these,
    never by the plant's class.

    - `simulated`: the physics is computed here (the compiled simulator's arrays exist).
    - `clock`: who owns time. `fixed_dt` (simulator, replay): a step is computed whenever the
      loop asks, so a loop that fell behind catches up exactly and lateness is only a display
      matter (a warning). `device`: the device samples on its own clock, a late step is a
      missed cycle of the real actuator, so a run of late steps is a safety fault (LOOP_OVERRUN).
    - `recorded`: a recording played back: no actuator, pacing is a viewing control.
    - `can_swap_phantom`: a trial condition can be set on the plant (CMD_PHANTOM).
    - `has_manual_operator`: the simulated hand follows POST /api/operator.
    - `has_ground_truth`: readings carry the simulator's true tip force/friction/layer.
    """

    simulated: bool
    clock: Literal["fixed_dt", "device"]
    recorded: bool = False
    can_swap_phantom: bool = False
    has_manual_operator: bool = False
    has_ground_truth: bool = False

    @property
    def overrun_is_fault(self) -> bool:
        """Whether a streak of late steps latches LOOP_OVERRUN (only where the device owns the clock)."""
        return self.clock == CLOCK_DEVICE


@runtime_checkable
class Plant(Protocol):
    """One step of the physical (or simulated, or recorded) device.

    `step` applies `command` for `dt_s` seconds and returns the plant's own Reading object,
    overwritten in place: callers copy what they keep. `reading.applied_force_n` is the
    command after the plant's saturation. `capabilities` says what the plant is.
    """

    capabilities: PlantCapabilities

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
