"""Tissue force law (flat-array functions): air, front indentation and rupture, cutting law, layer lookup."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from backend.config import LayerConfig, TissueConfig
from backend.plant import tissue as T


def _one_layer(**kw) -> tuple:
    cfg = TissueConfig(layers=(LayerConfig(**kw),), membranes=())
    tp = T.pack_tissue(cfg, 0.005)
    return cfg, tp, T.new_state(tp)


def test_no_force_in_air():
    _, tp, ts = _one_layer()
    assert T.tip_force(tp, ts, -0.001, 0.002) == (0.0, 0.0, 0.0)
    assert T.layer_at(tp, -0.001) == T.LAYER_AIR and T.layer_at(tp, 1.0) == T.LAYER_BEYOND


def test_front_indents_nonlinearly_then_ruptures_and_cutting_follows_seed000_eq2():
    cfg, tp, ts = _one_layer(front_stiffness_n_per_m=50.0, front_stiffening_n_per_m2=2e4, rupture_force_n=0.2,
                             cutting_force_n=0.1, cutting_damping_n_s_per_m=50.0)
    u = 0.001
    assert T.tip_force(tp, ts, u, 0.002)[0] == pytest.approx(50.0 * u + 2e4 * u * u)
    d = 0.0
    while ts[T.S_NPUNCT] == 0:
        d += 1e-5
        T.update_state(tp, ts, d, 2e-4)
    assert 50.0 * d + 2e4 * d * d >= 0.2 > 50.0 * (d - 1e-5) + 2e4 * (d - 1e-5) ** 2
    v = 0.002
    _, cut, dcut = T.tip_force(tp, ts, d, v)
    lay = cfg.layers[0]
    th = math.tanh(v / cfg.cutting_slip_vel_mps)
    assert cut == pytest.approx((lay.cutting_force_n + lay.cutting_damping_n_s_per_m * v) * th)
    assert dcut >= 0.0


@given(depth=st.floats(-0.05, 0.2), vel=st.floats(-0.05, 0.05))
def test_tip_forces_finite_and_non_negative_damping(depth, vel):
    _, tp, ts = _one_layer()
    f_el, cut, dcut = T.tip_force(tp, ts, depth, vel)
    assert all(math.isfinite(x) for x in (f_el, cut, dcut))
    assert f_el >= 0.0 and cut >= 0.0 and dcut >= 0.0


def test_fast_tanh_is_within_a_few_ulp_of_numpy():
    x = np.concatenate([np.linspace(-30.0, 30.0, 20001), np.logspace(-12, 1.5, 2000), -np.logspace(-12, 1.5, 2000)])
    got = np.array([T._tanh(float(v)) for v in x])
    want = np.tanh(x)
    assert np.all(np.abs(got - want) <= 4 * np.spacing(np.abs(want)))


def test_friction_relaxation_factors_follow_a_change_of_dt():
    """The cached exp(-dt/tau) is per dt: switching dt gives what a fresh state at that dt gives."""
    cfg = TissueConfig(layers=(LayerConfig(thickness_m=0.02, friction_n_per_m=18.0, shaft_grip_n=0.2),
                               LayerConfig(thickness_m=0.03, friction_n_per_m=30.0, friction_relax_s=5.0)), membranes=())
    tp = T.pack_tissue(cfg, 0.005)
    ts = T.new_state(tp)
    ts[T.S_FRONT] = 2.0  # two layers cut: their elements hold friction
    ts[T.S_ELEM:T.S_ELEM + 4] = (0.05, 0.02, 0.03, 0.01)
    fresh = ts.copy()
    T.friction_step(tp, ts, 0.04, 1e-6, 1e-3, 2e-4)  # caches the factors for 0.2 ms
    once = ts.copy()
    ts[:] = fresh
    ts[T.S_DECAY_DT] = 1e-4  # a stale cache for another dt must be recomputed, not used
    T.friction_step(tp, ts, 0.04, 1e-6, 1e-3, 2e-4)
    np.testing.assert_array_equal(ts, once)
    assert once[T.S_DECAY_DT] == 2e-4
