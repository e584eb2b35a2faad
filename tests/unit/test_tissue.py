"""Tissue force law: air, cutting, friction linear in contact length, membrane tenting and rupture."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from backend.config import MembraneConfig, TissueConfig
from backend.plant.tissue import INTACT, RUPTURED, TENTING, LayeredTissue


def test_no_force_in_air():
    t = LayeredTissue(TissueConfig())
    assert t.forces(-0.001, 0.002) == (0.0, 0.0, 0.0, 0.0)
    assert t.layer_at(-0.001) == -1


def test_friction_is_linear_in_contact_length_when_sliding():
    cfg = TissueConfig(membranes=())
    t = LayeredTissue(cfg)
    depths = np.linspace(0.006, 0.07, 30)
    fr = np.array([t.forces(d, 0.002)[2] for d in depths])
    contact = depths - cfg.tip_to_shaft_m
    slope, icpt = np.polyfit(contact, fr, 1)
    assert slope == pytest.approx(cfg.friction_n_per_m * math.tanh(0.002 / cfg.friction_slip_vel_mps), rel=1e-9)
    assert icpt == pytest.approx(0.0, abs=1e-12)


def test_cutting_force_follows_seed000_velocity_term():
    cfg = TissueConfig(membranes=())
    t = LayeredTissue(cfg)
    v = 0.003
    tip = t.forces(0.01, v)[0]
    expected = (cfg.cutting_force_n + cfg.cutting_damping_n_s_per_m * v) * math.tanh(v / cfg.friction_slip_vel_mps)
    assert tip == pytest.approx(expected)


def test_membrane_tents_then_ruptures_and_grips_the_shaft():
    m = MembraneConfig(depth_m=0.02, stiffness_n_per_m=250.0, rupture_force_n=0.35, shaft_grip_n=0.25)
    t = LayeredTissue(TissueConfig(membranes=(m,)))
    v = 0.001
    for d in np.arange(0.0, 0.02, 1e-4):
        t.forces(d, v)
    tips = []
    d = 0.02
    fr_before = t.forces(d, v)[2]
    while True:
        d += 1e-5
        tip, _, fr, _ = t.forces(d, v)
        if t.state[0] == RUPTURED:
            break
        fr_before = fr
        tips.append(tip)
        assert t.state[0] in (TENTING, RUPTURED)
    assert all(b >= a for a, b in zip(tips, tips[1:]))  # rises monotonically while tenting
    assert max(tips) == pytest.approx(m.rupture_force_n, rel=0.02)
    tip_after, _, fr_after = tip, None, fr
    assert tip_after < 0.8 * max(tips)
    assert fr_after > fr_before + 0.9 * m.shaft_grip_n * math.tanh(v / TissueConfig().friction_slip_vel_mps)


def test_withdrawal_resets_the_phantom():
    m = MembraneConfig(depth_m=0.01, rupture_force_n=0.05)
    t = LayeredTissue(TissueConfig(membranes=(m,)))
    for d in np.arange(0.0, 0.02, 1e-4):
        t.forces(d, 0.002)
    assert t.state[0] == RUPTURED
    t.forces(-0.001, -0.002)
    assert t.state[0] == INTACT and t.cut_depth_m == 0.0


@given(depth=st.floats(-0.05, 0.2), vel=st.floats(-0.05, 0.05))
def test_forces_finite_and_resist_motion(depth, vel):
    t = LayeredTissue(TissueConfig())
    tip, dtip, fr, dfr = t.forces(depth, vel)
    assert all(math.isfinite(x) for x in (tip, dtip, fr, dfr))
    assert fr * vel >= 0.0  # friction opposes motion
    assert dfr >= 0.0 and dtip >= 0.0  # non-negative damping: the implicit step stays stable
