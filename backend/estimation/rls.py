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

from backend._jit import njit

# Parameters (p[po + ...]): forgetting K, per-step floor (1 - K) p_floor, prior theta.
RLS_FORGET, RLS_FLOOR, RLS_PRIOR = 0, 1, 2
N_RLS_P = 3
# State (s[so + ...]): information P, correlation R, estimate theta = R / P.
RLS_INFO, RLS_CORR, RLS_THETA = 0, 1, 2
N_RLS_S = 3


def pack_rls(p: np.ndarray, po: int, forget: float, p_floor: float, theta_prior: float = 0.0) -> None:
    """Write the RLS parameters into p[po:po + N_RLS_P]."""
    p[po + RLS_FORGET] = forget
    p[po + RLS_FLOOR] = (1.0 - forget) * p_floor
    p[po + RLS_PRIOR] = theta_prior


@njit
def rls_reset(p, s, po, so):
    """Start at the steady-state floor: theta = prior until the regressor says otherwise."""
    info = p[po + RLS_FLOOR] / (1.0 - p[po + RLS_FORGET])
    s[so + RLS_INFO] = info
    s[so + RLS_CORR] = info * p[po + RLS_PRIOR]
    s[so + RLS_THETA] = p[po + RLS_PRIOR]


@njit(inline=True)
def rls_update(p, s, po, so, x, w):
    """One sample of regressor x and target w; returns theta (w/x units). Params at p[po:], state at s[so:]."""
    k = p[po + RLS_FORGET]
    fl = p[po + RLS_FLOOR]
    info = k * s[so + RLS_INFO] + x * x + fl
    corr = k * s[so + RLS_CORR] + x * w + fl * p[po + RLS_PRIOR]
    th = corr / info
    s[so + RLS_INFO] = info
    s[so + RLS_CORR] = corr
    s[so + RLS_THETA] = th
    return th


class ScalarRLS:
    """theta estimate of w ~ x * theta. Units: x and w as the caller's; theta in w/x.

    A thin wrapper over `rls_update` on its own arrays `rp` (N_RLS_P,) and `rs` (N_RLS_S,).
    """

    __slots__ = ("rp", "rs")

    def __init__(self, forget: float, p_floor: float, theta_prior: float = 0.0) -> None:
        self.rp = np.zeros(N_RLS_P)
        pack_rls(self.rp, 0, forget, p_floor, theta_prior)
        self.rs = np.zeros(N_RLS_S)
        self.reset()

    def reset(self) -> None:
        rls_reset(self.rp, self.rs, 0, 0)

    @property
    def p(self) -> float:
        """Information P(n) = 1 / H(n)."""
        return float(self.rs[RLS_INFO])

    @p.setter
    def p(self, v: float) -> None:
        self.rs[RLS_INFO] = v

    @property
    def r(self) -> float:
        return float(self.rs[RLS_CORR])

    @r.setter
    def r(self, v: float) -> None:
        self.rs[RLS_CORR] = v

    @property
    def theta(self) -> float:
        return float(self.rs[RLS_THETA])

    @property
    def covariance(self) -> float:
        """H(n) of seed 000 eq. (16); never above 1/p_floor."""
        return 1.0 / self.p

    def update(self, x: float, w: float) -> float:
        return rls_update(self.rp, self.rs, 0, 0, float(x), float(w))


def rls_offline(forget: float, p_floor: float, x: np.ndarray, w: np.ndarray, theta_prior: float = 0.0) -> np.ndarray:
    """theta after each sample (n,), equal to `ScalarRLS.update` from reset, for arrays x, w (n,).

    An independent form (two first-order linear filters) to check the step against.
    """
    fl = (1.0 - forget) * p_floor
    p0 = fl / (1.0 - forget)
    a = [1.0, -forget]
    # Initial conditions put the reset state (p0, p0*prior) one step back in the recursion.
    p = scipy.signal.lfilter([1.0], a, x * x + fl, zi=[forget * p0])[0]
    r = scipy.signal.lfilter([1.0], a, x * w + fl * theta_prior, zi=[forget * p0 * theta_prior])[0]
    return r / p
