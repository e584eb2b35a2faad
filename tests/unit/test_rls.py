"""Scalar RLS with forgetting (seed 000 eq. 16-17): against weighted lstsq, eq. 16 itself, bounded covariance."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.estimation.rls import ScalarRLS, rls_offline


def _weighted_lstsq(x, w, k, p_floor, upto, prior=0.0):
    """argmin sum_i k^(n-i) [(w_i - x_i th)^2 + (1-k) p_floor (th - prior)^2] + k^(n+1) p0 (th - prior)^2."""
    n = upto + 1
    wts = k ** np.arange(n - 1, -1, -1, dtype=float)
    q = (1.0 - k) * p_floor
    p0 = q / (1.0 - k)
    rows = [np.sqrt(wts) * x[:n], np.sqrt(wts * q), [math.sqrt(k ** n * p0)]]
    rhs = [np.sqrt(wts) * w[:n], np.sqrt(wts * q) * prior, [math.sqrt(k ** n * p0) * prior]]
    A = np.concatenate(rows)[:, None]
    b = np.concatenate(rhs)
    return np.linalg.lstsq(A, b, rcond=None)[0][0]


def test_matches_exponentially_weighted_lstsq():
    rng = np.random.default_rng(0)
    x = rng.uniform(0.0, 0.03, 300)
    w = 40.0 * x + 0.01 * rng.standard_normal(300)
    for k in (0.8, 0.99):
        rls = ScalarRLS(k, 1e-8, theta_prior=5.0)
        for i in range(300):
            th = rls.update(x[i], w[i])
            if i % 37 == 0 or i == 299:
                assert th == pytest.approx(_weighted_lstsq(x, w, k, 1e-8, i, prior=5.0), rel=1e-9)


def test_equals_seed000_eq16_without_floor_while_excited():
    rng = np.random.default_rng(1)
    x = rng.uniform(0.005, 0.03, 200)
    w = rng.standard_normal(200)
    k = 0.8
    rls = ScalarRLS(k, 0.0)
    rls.p, rls.r = 1e-3, 0.0  # same start for both: H(0) = 1000, theta(0) = 0
    # eq. (16)-(17) literally.
    H, th = 1.0 / rls.p, 0.0
    for i in range(200):
        e = x[i] * th - w[i]
        gain = H * x[i] / (k + x[i] * H * x[i])
        th = th - gain * e
        H = (H - H * x[i] * x[i] * H / (k + x[i] * H * x[i])) / k
        assert rls.update(x[i], w[i]) == pytest.approx(th, rel=1e-9, abs=1e-12)
        assert rls.covariance == pytest.approx(H, rel=1e-9)


def test_covariance_bounded_without_excitation():
    rls = ScalarRLS(0.8, 1e-8)
    for _ in range(100_000):  # eq. (16) alone overflows after ~3 000 such steps
        rls.update(0.0, 0.3)
    assert math.isfinite(rls.theta) and rls.covariance <= 1e8 * (1 + 1e-12)
    assert rls.update(0.01, 0.4) == pytest.approx(40.0, rel=1e-3)  # and still tracks at once


def test_offline_form_equals_step_form():
    rng = np.random.default_rng(2)
    x = np.where(rng.random(5000) < 0.3, 0.0, rng.uniform(0, 0.05, 5000))
    w = rng.standard_normal(5000)
    rls = ScalarRLS(0.8, 1e-8, theta_prior=2.0)
    step = np.array([rls.update(a, b) for a, b in zip(x, w)])
    assert np.allclose(rls_offline(0.8, 1e-8, x, w, theta_prior=2.0), step, rtol=1e-12, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(-1.0, 1.0), st.floats(-1e3, 1e3)), min_size=1, max_size=200),
       st.floats(0.5, 0.999))
def test_never_nan_for_bounded_inputs(seq, k):
    rls = ScalarRLS(k, 1e-8)
    for x, w in seq:
        assert math.isfinite(rls.update(x, w))
    assert 0.0 < rls.covariance <= 1e8 * (1 + 1e-9)
