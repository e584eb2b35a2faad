"""Plants declare what they are (backend/plant/base.py PlantCapabilities); the loop and kernel decide by it."""

from __future__ import annotations

import dataclasses

import numpy as np

from backend.config import Settings
from backend.plant.base import CLOCK_DEVICE, CLOCK_FIXED_DT, PlantCapabilities
from backend.plant.replay import ReplayPlant
from backend.plant.sim import SimPlant
from backend.types import SAMPLE_DTYPE


def test_only_a_device_clock_makes_a_late_streak_a_fault():
    assert PlantCapabilities(simulated=False, clock=CLOCK_DEVICE).overrun_is_fault
    assert not PlantCapabilities(simulated=True, clock=CLOCK_FIXED_DT).overrun_is_fault


def test_the_simulator_is_fixed_dt_with_ground_truth_and_a_swappable_phantom():
    st = Settings.build(env={})
    caps = SimPlant(st).capabilities
    assert caps == PlantCapabilities(simulated=True, clock=CLOCK_FIXED_DT, can_swap_phantom=True,
                                     has_manual_operator=False, has_ground_truth=True)
    manual = st.replace(operator=dataclasses.replace(st.operator, policy="manual"))
    assert SimPlant(manual).capabilities.has_manual_operator


def test_a_replay_is_a_fixed_dt_recording_that_drives_nothing():
    caps = ReplayPlant(np.zeros(3, dtype=SAMPLE_DTYPE)).capabilities
    assert caps.recorded and caps.clock == CLOCK_FIXED_DT and not caps.simulated
    assert not (caps.can_swap_phantom or caps.has_manual_operator or caps.overrun_is_fault)
