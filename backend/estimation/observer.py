"""Full-order disturbance observer of seed 000 eq. (3)-(10), discretised exactly (ZOH) at the loop dt.

Model (seed 000 eq. 1 with the disturbance on the force balance):
    m*x'' + s*x' + k*x + w = lam,     y = x,     k = mu*P*d*pi
Extended state z = [x (m), x' (m/s), w (N)], w constant between samples (eq. 6-8):
    z' = M z + N lam,   M = [[0, 1, 0], [-k/m, -s/m, -1/m], [0, 0, 0]],   N = [0, 1/m, 0],   O = [1, 0, 0]
With Table 1 values the plant poles are 0, ~-1.08 and ~-9.0e4 rad/s: forward Euler is unstable
above dt ~ 22 us, so `discretise_zoh` uses the matrix exponential, and the observer gain is
designed in discrete time by Ackermann's formula (scipy's place_poles refuses a triple pole).

The observer runs in predictor form, one sample per call (eq. 9 discretised):
    z[n+1] = Ad z[n] + Bd lam[n] + L (y[n] - z0[n])
and reports z[n+1] as the estimate after sample n. The step is `observer_step` on flat float64
arrays (numba-compiled); `DisturbanceObserver` and the friction estimator both call it.
`observer_lfilter` is the same LTI system as transfer functions (float64), an independent
offline check of the step.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.signal

from backend._jit import njit


def continuous_model(mass_kg: float, damping_n_s_per_m: float, stiffness_n_per_m: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M (3,3), N (3,), O (3,)) of the extended system, seed 000 eq. (8)."""
    m, s, k = mass_kg, damping_n_s_per_m, stiffness_n_per_m
    M = np.array([[0.0, 1.0, 0.0], [-k / m, -s / m, -1.0 / m], [0.0, 0.0, 0.0]])
    N = np.array([0.0, 1.0 / m, 0.0])
    O = np.array([1.0, 0.0, 0.0])
    return M, N, O


def discretise_zoh(M: np.ndarray, N: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: Ad = e^{M dt}, Bd = int_0^dt e^{M t} dt N."""
    n = M.shape[0]
    E = np.zeros((n + 1, n + 1))
    E[:n, :n] = M
    E[:n, n] = N
    F = scipy.linalg.expm(E * dt_s)
    return F[:n, :n], F[:n, n]


def ackermann_observer_gain(A: np.ndarray, C: np.ndarray, poles) -> np.ndarray:
    """Observer gain L (n,) such that eig(A - L C) = poles (single output, any multiplicity).

    Ackermann: L = phi(A) Ob^{-1} e_n, phi the desired characteristic polynomial, Ob the
    observability matrix [C; C A; ...; C A^{n-1}].
    """
    n = A.shape[0]
    coeffs = np.real(np.poly(np.asarray(poles)))  # phi(z) = z^n + c1 z^{n-1} + ... + cn
    phi = np.zeros_like(A)
    for c in coeffs:  # Horner in matrices
        phi = phi @ A + c * np.eye(n)
    rows = [C]
    for _ in range(n - 1):
        rows.append(rows[-1] @ A)
    Ob = np.vstack(rows)
    e_n = np.zeros(n)
    e_n[-1] = 1.0
    return phi @ np.linalg.solve(Ob, e_n)


def design(mass_kg: float, damping_n_s_per_m: float, stiffness_n_per_m: float, dt_s: float,
           pole_rad_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Ad (3,3), Bd (3,), L (3,)) for continuous observer poles at -pole_rad_s (triple), mapped z = e^{s dt}."""
    M, N, O = continuous_model(mass_kg, damping_n_s_per_m, stiffness_n_per_m)
    Ad, Bd = discretise_zoh(M, N, dt_s)
    z = float(np.exp(-pole_rad_s * dt_s))
    L = ackermann_observer_gain(Ad, O, [z, z, z])
    return Ad, Bd, L


# Parameters (p[po + ...]): Ad (3x3, row-major), Bd (3,), L (3,).
OBS_A, OBS_B, OBS_L = 0, 9, 12
N_OBS_P = 15
# State (s[so + ...]): the estimate z[n+1] = [x (m), x' (m/s), w (N)].
OBS_X, OBS_V, OBS_W = 0, 1, 2
N_OBS_S = 3


def pack_observer(p: np.ndarray, po: int, Ad: np.ndarray, Bd: np.ndarray, L: np.ndarray) -> None:
    """Write the discrete observer (from `design`) into p[po:po + N_OBS_P]."""
    p[po + OBS_A:po + OBS_A + 9] = np.asarray(Ad, dtype=np.float64).ravel()
    p[po + OBS_B:po + OBS_B + 3] = np.asarray(Bd, dtype=np.float64)
    p[po + OBS_L:po + OBS_L + 3] = np.asarray(L, dtype=np.float64)


@njit
def observer_reset(s, so, x_m):
    s[so + OBS_X] = x_m
    s[so + OBS_V] = 0.0
    s[so + OBS_W] = 0.0


@njit(inline=True)
def observer_step(p, s, po, so, lam_n, y_m):
    """One sample: total force lam (N), measured position y (m); returns the disturbance w (N).

    Params at p[po:], state at s[so:]; the 3x3 product unrolled to floats.
    """
    x = s[so + OBS_X]
    v = s[so + OBS_V]
    w = s[so + OBS_W]
    e = y_m - x
    a = po + OBS_A
    b = po + OBS_B
    g = po + OBS_L
    x_new = p[a] * x + p[a + 1] * v + p[a + 2] * w + p[b] * lam_n + p[g] * e
    v_new = p[a + 3] * x + p[a + 4] * v + p[a + 5] * w + p[b + 1] * lam_n + p[g + 1] * e
    w_new = p[a + 6] * x + p[a + 7] * v + p[a + 8] * w + p[b + 2] * lam_n + p[g + 2] * e
    s[so + OBS_X] = x_new
    s[so + OBS_V] = v_new
    s[so + OBS_W] = w_new
    return w_new


class DisturbanceObserver:
    """Observer step on its own arrays `op` (N_OBS_P,), `os` (N_OBS_S,): a thin wrapper over `observer_step`.

    State after `step`: x_m (position), v_mps (velocity), w_n (disturbance, N) — the estimate
    z[n+1] given samples up to n.
    """

    __slots__ = ("op", "os")

    def __init__(self, Ad: np.ndarray, Bd: np.ndarray, L: np.ndarray) -> None:
        self.op = np.zeros(N_OBS_P)
        pack_observer(self.op, 0, Ad, Bd, L)
        self.os = np.zeros(N_OBS_S)
        self.reset()

    def reset(self, x_m: float = 0.0) -> None:
        observer_reset(self.os, 0, float(x_m))

    @property
    def x_m(self) -> float:
        return float(self.os[OBS_X])

    @property
    def v_mps(self) -> float:
        return float(self.os[OBS_V])

    @property
    def w_n(self) -> float:
        return float(self.os[OBS_W])

    def step(self, lam_n: float, y_m: float) -> float:
        """One sample: total force lam (N) and measured position y (m); returns the disturbance (N)."""
        return observer_step(self.op, self.os, 0, 0, float(lam_n), float(y_m))


def transfer_function(F: np.ndarray, g: np.ndarray, c: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
    """(b, a) in powers of z^-1 of c (zI - F)^-1 g + d, for a 3x3 F, by Faddeev-LeVerrier.

    Exact matrix products only: scipy.signal.ss2tf goes through eigenvalues, and the observer's
    triple pole makes those accurate only to ~eps^(1/3), which shows as 1e-6 N drift.
    """
    eye = np.eye(3)
    c1 = -np.trace(F)
    N1 = F + c1 * eye
    c2 = -np.trace(F @ N1) / 2.0
    N2 = F @ N1 + c2 * eye
    c3 = -np.trace(F @ N2) / 3.0
    a = np.array([1.0, c1, c2, c3])
    b = d * a + np.array([0.0, c @ g, c @ N1 @ g, c @ N2 @ g])
    return b, a


def observer_lfilter(Ad: np.ndarray, Bd: np.ndarray, L: np.ndarray, lam_n: np.ndarray, y_m: np.ndarray,
                     velocity: bool = True) -> tuple[np.ndarray | None, np.ndarray]:
    """Offline form of `DisturbanceObserver` from zero state: (velocity (n,) or None, disturbance (n,)).

    The observer is the LTI system z[n+1] = F z[n] + G [lam; y] with F = Ad - L O; outputs are
    rows 1 and 2 of z[n+1], i.e. C = F[row], D = G[row]. The transfer functions have nearly
    cancelling coefficients, so everything stays float64 (tested against the step form to 1e-6 N).
    """
    F = Ad - np.outer(L, [1.0, 0.0, 0.0])
    G = np.column_stack([Bd, L])
    inputs = (np.asarray(lam_n, dtype=np.float64), np.asarray(y_m, dtype=np.float64))
    out = []
    for row in ((1, 2) if velocity else (2,)):
        total = np.zeros_like(inputs[0])
        for j, u in enumerate(inputs):
            b, a = transfer_function(F, G[:, j], F[row], float(G[row, j]))
            total += scipy.signal.lfilter(b, a, u)
        out.append(total)
    return (out[0] if velocity else None), out[-1]
