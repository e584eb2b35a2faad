"""Scalar recursive least squares with forgetting (seed 000 eq. 16-17), with a bounded covariance.

Seed 000 eq. (16) propagates the covariance H(n) = (H - H^2 x^2 / (K + x^2 H)) / K. For one
parameter this is H(n) = H(n-1) / (K + x^2 H(n-1)), i.e. the information P = 1/H obeys the
linear recursion P(n) = K P(n-1) + x(n)^2. Without excitation (x = 0) P decays as K^n and H
overflows (K = 0.8: ~3 000 steps), then every estimate turns NaN. We keep the information form
and add a constant floor (1 - K) * p_floor per step, so P >= p_floor and H <= 1/p_floor:

    P(n) = K P(n-1) + x(n)^2 + (1 - K) p_floor
    R(n) = K R(n-1) + x(n) w(n) + (1 - K) p_floor theta_prior
    theta(n) = R(n) / P(n)

which is exactly the minimiser of sum_i K^(n-i) [(w_i - x_i theta)^2 + (1 - K) p_floor (theta - theta_prior)^2]
(+ the decaying initial term): exponentially weighted least squares with a small ridge toward the
prior. With p_floor = 0 it equals eq. (16)-(17). Both recursions are linear, so the offline form
is two first-order `lfilter`s (`rls_offline`).
"""

from __future__ import annotations

import numpy as np
import scipy.signal


class ScalarRLS:
    """theta estimate of w ~ x * theta. Units: x and w as the caller's; theta in w/x."""

    __slots__ = ("forget", "floor", "prior", "p", "r", "theta")

    def __init__(self, forget: float, p_floor: float, theta_prior: float = 0.0) -> None:
        self.forget = forget
        self.floor = (1.0 - forget) * p_floor
        self.prior = theta_prior
        self.reset()

    def reset(self) -> None:
        # Start at the steady-state floor: theta = prior until the regressor says otherwise.
        self.p = self.floor / (1.0 - self.forget)
        self.r = self.p * self.prior
        self.theta = self.prior

    @property
    def covariance(self) -> float:
        """H(n) of seed 000 eq. (16); never above 1/p_floor."""
        return 1.0 / self.p

    def update(self, x: float, w: float) -> float:
        k = self.forget
        fl = self.floor
        self.p = p = k * self.p + x * x + fl
        self.r = r = k * self.r + x * w + fl * self.prior
        self.theta = th = r / p
        return th


def rls_offline(forget: float, p_floor: float, x: np.ndarray, w: np.ndarray, theta_prior: float = 0.0) -> np.ndarray:
    """theta after each sample (n,), identical to `ScalarRLS.update` from reset, for arrays x, w (n,)."""
    fl = (1.0 - forget) * p_floor
    p0 = fl / (1.0 - forget)
    a = [1.0, -forget]
    # Initial conditions put the reset state (p0, p0*prior) one step back in the recursion.
    p = scipy.signal.lfilter([1.0], a, x * x + fl, zi=[forget * p0])[0]
    r = scipy.signal.lfilter([1.0], a, x * w + fl * theta_prior, zi=[forget * p0 * theta_prior])[0]
    return r / p
