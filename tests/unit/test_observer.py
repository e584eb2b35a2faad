"""Disturbance observer (seed 000 eq. 3-10): exact ZOH, Ackermann gain, convergence, lfilter form."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from backend.estimation.friction import EstimatorConfig
from backend.estimation.observer import (
    DisturbanceObserver, ackermann_observer_gain, continuous_model, design, discretise_zoh, observer_lfilter,
)

DT = 2e-4
CFG = EstimatorConfig()
M_KG, S, K = CFG.needle_mass_kg, CFG.velocity_coefficient_n_s_per_m, CFG.stiffness_n_per_m


def test_plant_poles_are_stiff_as_the_issue_says():
    M, _, _ = continuous_model(M_KG, S, K)
    poles = np.sort(np.linalg.eigvals(M).real)
    assert poles[0] == pytest.approx(-9.04e4, rel=1e-2)
    assert poles[1] == pytest.approx(-1.078, rel=1e-3)
    assert poles[2] == 0.0
    # Forward Euler: eigenvalue 1 + p dt leaves the unit circle once dt > 2/|p| (~22 us).
    assert 2.0 / abs(poles[0]) == pytest.approx(22e-6, rel=0.05)


def test_zoh_matches_series_definition_and_step_response():
    M, N, _ = continuous_model(M_KG, S, K)
    Ad, Bd = discretise_zoh(M, N, DT)
    assert np.allclose(Ad, scipy.linalg.expm(M * DT), rtol=1e-12, atol=1e-15)
    # Bd = int_0^dt expm(M t) N dt by quadrature on a fine grid (Simpson).
    ts = np.linspace(0.0, DT, 2001)
    vals = np.array([scipy.linalg.expm(M * t) @ N for t in ts])
    quad = scipy.integrate.simpson(vals, x=ts, axis=0)
    assert np.allclose(Bd, quad, rtol=1e-6, atol=1e-15)
    # Same as scipy.signal.cont2discrete (zoh).
    ad2, bd2, *_ = scipy.signal.cont2discrete((M, N[:, None], np.eye(3), np.zeros((3, 1))), DT, method="zoh")
    assert np.allclose(Ad, ad2, rtol=1e-9, atol=1e-15) and np.allclose(Bd, bd2[:, 0], rtol=1e-9, atol=1e-15)


def test_discrete_gain_achieves_the_triple_pole():
    Ad, Bd, L = design(M_KG, S, K, DT, 2000.0)
    z = math.exp(-2000.0 * DT)
    F = Ad - np.outer(L, [1.0, 0.0, 0.0])
    # Characteristic polynomial is the design's (z - p)^3 to rounding; a triple root's eigenvalues
    # are only accurate to ~eps^(1/3) relative, so check them more loosely.
    assert np.allclose(np.poly(F), np.poly([z, z, z]), atol=1e-9)
    assert np.allclose(np.linalg.eigvals(F), z, atol=1e-3)


def test_ackermann_on_a_random_system_places_distinct_poles():
    rng = np.random.default_rng(3)
    A = rng.standard_normal((3, 3))
    C = np.array([1.0, 0.5, -0.2])
    poles = np.array([0.1, 0.3, -0.4])
    L = ackermann_observer_gain(A, C, poles)
    assert np.allclose(np.sort(np.linalg.eigvals(A - np.outer(L, C)).real), np.sort(poles), atol=1e-9)


def test_continuous_gain_with_m_in_grams_as_kg_reproduces_seed000_values():
    # Seed 000 lists L = [5.90e3, 1.14e7, -1.74e10] and plant poles [-1.09, -89.3, 0]: both follow
    # from m = 2.18 used as kg (with 2.18 g the fast pole is -9.0e4 as the issue says).
    M, _, O = continuous_model(2.18, S, K)
    assert np.sort(np.linalg.eigvals(M).real)[:2] == pytest.approx([-89.3, -1.09], abs=0.05)
    L = ackermann_observer_gain(M, O, [-2000.0] * 3)
    assert L == pytest.approx([5.90e3, 1.14e7, -1.74e10], rel=0.01)


def _true_plant(omega_n: float, lam_n: float, n: int):
    """Exact sampled response of m x'' + s x' + k x + w = lam from rest (w, lam constant)."""
    M, N, _ = continuous_model(M_KG, S, K)
    Ad, Bd = discretise_zoh(M, N, DT)
    z = np.array([0.0, 0.0, omega_n])
    ys = np.empty(n)
    for i in range(n):
        ys[i] = z[0]
        z = Ad @ z + Bd * lam_n
    return ys


def test_observer_matches_matrix_reference_step_by_step():
    Ad, Bd, L = design(M_KG, S, K, DT, 2000.0)
    rng = np.random.default_rng(0)
    lam = rng.standard_normal(500)
    y = np.cumsum(rng.standard_normal(500)) * 1e-5
    ob = DisturbanceObserver(Ad, Bd, L)
    z = np.zeros(3)
    for i in range(500):
        z = Ad @ z + Bd * lam[i] + L * (y[i] - z[0])
        w = ob.step(lam[i], y[i])
        assert (ob.x_m, ob.v_mps, w) == pytest.approx(tuple(z), rel=1e-9, abs=1e-12)


def test_observer_converges_to_a_constant_disturbance_within_5_over_pole():
    omega, lam, n = 0.7, 1.2, 200
    y = _true_plant(omega, lam, n)
    Ad, Bd, L = design(M_KG, S, K, DT, 2000.0)
    ob = DisturbanceObserver(Ad, Bd, L)
    w = np.array([ob.step(lam, yi) for yi in y])
    # Error dynamics e[n] = (Ad - L O)^n e0 with e0 = [0, 0, omega]: compare with it exactly.
    F = Ad - np.outer(L, [1.0, 0.0, 0.0])
    e = np.array([0.0, 0.0, omega])
    ref = []
    for _ in range(n):
        e = F @ e
        ref.append(omega - e[2])
    assert np.allclose(w, ref, atol=1e-9)
    # Triple pole at -2000 rad/s: the continuous analogue leaves e^-5 (1 + 5 + 12.5) = 12 % at 5/|p|.
    i5 = int(round(5.0 / 2000.0 / DT))
    assert abs(w[i5] - omega) < 0.15 * omega
    assert abs(w[int(round(20.0 / 2000.0 / DT))] - omega) < 1e-4 * omega


def test_lfilter_form_equals_step_form_to_1e6_newton():
    Ad, Bd, L = design(M_KG, S, K, DT, 2000.0)
    rng = np.random.default_rng(1)
    n = 200_000  # 40 s: a ramp into 38 mm of tissue, with sensor noise and encoder quanta
    t = np.arange(n) * DT
    y = np.round((np.clip(0.002 * (t - 1.0), 0.0, None) + 2e-6 * rng.standard_normal(n)) / 1e-5) * 1e-5
    lam = 0.5 * (y > 0) + 20.0 * y + 0.03 * rng.standard_normal(n)
    ob = DisturbanceObserver(Ad, Bd, L)
    w = np.empty(n)
    v = np.empty(n)
    for i in range(n):
        w[i] = ob.step(lam[i], y[i])
        v[i] = ob.v_mps
    v_lf, w_lf = observer_lfilter(Ad, Bd, L, lam, y)
    assert np.abs(w_lf - w).max() < 1e-6
    assert np.abs(v_lf - v).max() < 1e-9
