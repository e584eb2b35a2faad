"""Admittance law (seed 001 eq. 1-2): the law itself, its clamps and bumpless switching."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from backend.config import ControllerConfig, SafetyConfig
from backend.control.admittance import AdmittanceController
from backend.types import FeedbackMode

DT = 2e-4
finite = st.floats(-50.0, 50.0, allow_nan=False)


def _ctrl(**kw) -> AdmittanceController:
    c = AdmittanceController(ControllerConfig(**kw), SafetyConfig())
    c.reset(0.05)
    return c


def test_one_step_matches_equations_1_and_2():
    c = _ctrl(alpha=6.0, mode="tip")
    fh, ft, fs, x = 1.0, 0.1, 0.5, 0.05
    f = c.update(fh, ft, fs, x, DT)
    e = fh - 6.0 * ft
    x_d = 0.05 + c.k_if * e * DT + c.k_pf * e
    assert c.e_f_n == pytest.approx(e)
    assert f == pytest.approx(c.k_a * (x_d - x))


def test_tip_shaft_mode_feeds_back_both():
    c = _ctrl(alpha=3.0, mode="tip+shaft")
    c.update(1.0, 0.1, 0.5, 0.05, DT)
    assert c.e_f_n == pytest.approx(1.0 - 3.0 * 0.6)


@given(fh=finite, ft=finite, fs=finite, x=st.floats(-0.01, 0.14), steps=st.integers(1, 300))
def test_command_within_limits(fh, ft, fs, x, steps):
    c = _ctrl(alpha=40.0)
    lim = SafetyConfig()
    prev = c.x_int_m
    for _ in range(steps):
        f = c.update(fh, ft, fs, x, DT)
        assert abs(f) <= lim.max_force_n and math.isfinite(f)
        assert lim.stroke_min_m <= c.x_d_m <= lim.stroke_max_m
        assert abs(c.x_int_m - prev) <= lim.max_vel_mps * DT + 1e-12 or c.x_int_m in (lim.stroke_min_m, lim.stroke_max_m) \
            or abs(c.x_int_m - x) <= lim.max_force_n / c.k_a + 1e-12
        prev = c.x_int_m


@pytest.mark.parametrize("to_mode, to_alpha", [(FeedbackMode.TIP_SHAFT, 3.0), (FeedbackMode.TIP, 40.0)])
def test_mode_and_alpha_switch_is_bumpless(to_mode, to_alpha):
    c = _ctrl(alpha=6.0)
    fh, ft, fs, x = 1.2, 0.15, 0.8, 0.05
    for _ in range(100):
        before = c.update(fh, ft, fs, x, DT)
    c.set_params(to_mode, to_alpha, fh, ft, fs)
    after = c.update(fh, ft, fs, x, DT)
    # Only the integral step of one sample separates the two commands.
    assert abs(after - before) < 0.1
