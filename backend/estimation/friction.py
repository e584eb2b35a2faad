"""Friction / tip-force estimation from the total force (seed 000: DOB + RLS), variants `paper` and `phase-aware`.

A conventional needle measures only the total force lam (N). The disturbance observer
(observer.py) estimates w in m*x'' + s*x' + k0*x + w = lam; RLS (rls.py, forgetting K) regresses
a disturbance on a regressor r to track the friction-slope change Delta(mu P) * d * pi:

- `paper` (seed 000 as published): r = x, the displacement into the tissue; target w;
  friction = (k0 + theta) * x. Seed 000 eq. (1)-(2), (15)-(17).
- `phase-aware` (ours): r = L, the contact length: 0 before the first puncture, depth minus the
  puncture depth inside, frozen once the tip has exited (phase III). Inside, the target moves
  the model's k0*x onto L: target = w + k0*(x - L). In phase III there is no tip force, so the
  model is lam = m*x'' + k0*L + w; the inertial term is below 1 mN at these accelerations
  (2 g needle), so target = lam - k0*L. (Using the observer there instead would put the
  observer's velocity transient at the exit, s * v^ ~ 5 N for ~2 ms, into the friction.)
  friction = (k0 + theta) * L.

Estimated tip force = lam - friction. Phases come from the causal phase tracker (phases.py).

One implementation: `estimator_step` (numba, flat arrays from `pack_estimator`) is the step of
the live `FrictionEstimator`, of `estimate_offline` and of the compiled pipeline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from backend._jit import njit
from backend.config import ConfigError
from backend.estimation.observer import (N_OBS_P, N_OBS_S, OBS_W, design, observer_reset,
                                         observer_step, pack_observer)
from backend.estimation.rls import N_RLS_P, N_RLS_S, pack_rls, rls_reset, rls_update
from backend.types import Phase

VARIANTS = ("paper", "phase-aware")
_AIR, _I, _III = int(Phase.AIR), int(Phase.I), int(Phase.III)


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """Seed 000 Table 1 defaults; observer poles (triple) at -observer_pole_rad_s, RLS forgetting K = 0.8."""

    variant: str = "phase-aware"
    needle_diameter_m: float = 1.6e-3
    needle_mass_kg: float = 2.18e-3
    friction_coefficient: float = 6.63  # mu (dimensionless), seed 000 Table 1
    tissue_pressure_n_per_m2: float = 63.7e2  # P
    velocity_coefficient_n_s_per_m: float = 197.0  # s of eq. (2): f_tip = s * x'
    observer_pole_rad_s: float = 2000.0
    forgetting: float = 0.8  # K of eq. (16)
    rls_floor_m2: float = 1e-8  # information floor: covariance H <= 1/rls_floor_m2
    max_input_force_n: float = 100.0  # inputs are clipped here (sensor full scale is 40 N)
    max_input_pos_m: float = 1.0

    @property
    def stiffness_n_per_m(self) -> float:
        """k0 = mu P d pi (N/m), seed 000 eq. (2)."""
        return self.friction_coefficient * self.tissue_pressure_n_per_m2 * self.needle_diameter_m * math.pi

    def validate(self, name: str = "estimator") -> "EstimatorConfig":
        def req(cond: bool, field: str, why: str) -> None:
            if not cond:
                raise ConfigError(f"{name}.{field}: {why}")

        req(self.variant in VARIANTS, "variant", f"must be one of {', '.join(VARIANTS)}")
        for f in ("needle_diameter_m", "needle_mass_kg", "velocity_coefficient_n_s_per_m", "observer_pole_rad_s",
                  "rls_floor_m2", "max_input_force_n", "max_input_pos_m"):
            v = getattr(self, f)
            req(math.isfinite(v) and v > 0.0, f, "must be a finite number > 0")
        for f in ("friction_coefficient", "tissue_pressure_n_per_m2"):
            v = getattr(self, f)
            req(math.isfinite(v) and v >= 0.0, f, "must be a finite number >= 0")
        req(0.0 < self.forgetting < 1.0, "forgetting", "must be in (0, 1)")
        return self


# Seed 000 "Simulation conditions", as printed: observer gain L (continuous time, rows x, x', w) and
# the observer poles it was designed for. Only m = 2.18 kg (not Table 1's 2.18e-3 kg) with
# D = -1/m reproduces them (and the printed plant poles [-1.09, -89.3, 0]): the exact gain for a
# triple pole at -2000 rad/s is [5909.6, 1.14659e7, -1.744e10], which the text prints truncated to
# 3 figures. With the printed 3-figure gain the poles are -2443 and -1773 +- 348j rad/s. Running
# the printed gain itself (exact ZOH of the continuous observer) is not offered yet: a first
# attempt settled at the wrong disturbance (+1.49 N where -1.50 N is right) and was taken out;
# `paper-poles` (m = 2.18 kg, our discrete design at the printed poles) is the paper's observer here.
PAPER_OBSERVER_GAIN = (5.90e3, 1.14e7, -1.74e10)
PAPER_OBSERVER_POLES_RAD_S = (-2.0e3, -2.0e3, -2.0e3)
PAPER_OBSERVER_MASS_KG = 2.18


def forgetting_for_memory(memory_s: float, dt_s: float) -> float:
    """RLS forgetting K per sample for a memory of `memory_s` seconds at period dt_s: K = 1 - dt/S.

    The memory is the weight sum of eq. (16)'s exponential window in seconds, dt * sum_n K^n =
    dt / (1 - K) (the steady information is x^2 / (1 - K)); seed 000's K = 0.8 at 1 kHz is 5 ms.
    The decay time constant -dt / ln K equals it to first order in dt/S only (S (1 - dt/(2S) - ...)).
    """
    if not (math.isfinite(memory_s) and memory_s > dt_s > 0.0):
        raise ConfigError(f"forgetting memory must be a finite number of seconds > dt ({dt_s} s)")
    return 1.0 - dt_s / memory_s


def forgetting_memory_s(forgetting: float, dt_s: float) -> float:
    """Inverse of `forgetting_for_memory`: memory dt / (1 - K) in seconds."""
    return dt_s / (1.0 - forgetting)


# Parameters (p[...]): the observer's N_OBS_P from EP_OBS, the RLS's N_RLS_P from EP_RLS, k0 (N/m),
# d*pi (m), input clips (N, m), variant flag (1.0 = phase-aware).
EP_OBS, EP_RLS = 0, 15
EP_K0, EP_DPI, EP_LIM_F, EP_LIM_X, EP_PHASE_AWARE = 18, 19, 20, 21, 22
N_EST_P = 23
# State (s[...]): observer z = [x, v, w] from ES_OBS (its w is ES_DIST, N), RLS from ES_RLS,
# contact bookkeeping (inside/exited flags 0.0/1.0, puncture depth x_p and frozen exit length, m),
# and the last step's outputs: friction, tip force (N), Delta(mu P) (N/m^2), regressor (m).
ES_OBS, ES_RLS = 0, 3
ES_DIST = ES_OBS + OBS_W
ES_INSIDE, ES_EXITED, ES_XP, ES_LEXIT = 6, 7, 8, 9
ES_FRIC, ES_TIP, ES_PARAM, ES_CONTACT = 10, 11, 12, 13
N_EST_S = 14
assert EP_RLS == EP_OBS + N_OBS_P and EP_K0 == EP_RLS + N_RLS_P
assert ES_RLS == ES_OBS + N_OBS_S and ES_INSIDE == ES_RLS + N_RLS_S


def pack_estimator(cfg: EstimatorConfig, dt_s: float) -> np.ndarray:
    """Params (N_EST_P,) for a validated config at the loop period dt_s (observer designed for that dt)."""
    cfg.validate()
    k0 = cfg.stiffness_n_per_m
    p = np.zeros(N_EST_P)
    pack_observer(p, EP_OBS, *design(cfg.needle_mass_kg, cfg.velocity_coefficient_n_s_per_m, k0, dt_s,
                                     cfg.observer_pole_rad_s))
    pack_rls(p, EP_RLS, cfg.forgetting, cfg.rls_floor_m2)
    p[EP_K0] = k0
    p[EP_DPI] = cfg.needle_diameter_m * math.pi
    p[EP_LIM_F] = cfg.max_input_force_n
    p[EP_LIM_X] = cfg.max_input_pos_m
    p[EP_PHASE_AWARE] = 1.0 if cfg.variant == "phase-aware" else 0.0
    return p


def new_estimator_state() -> np.ndarray:
    """Zeroed state (N_EST_S,); call `estimator_reset` before the first step."""
    return np.zeros(N_EST_S)


@njit
def estimator_reset(p, s):
    """Observer at rest at x = 0, RLS at its floor (theta = 0), no contact, outputs 0."""
    s[:] = 0.0
    observer_reset(s, ES_OBS, 0.0)
    rls_reset(p, s, EP_RLS, ES_RLS)


@njit(inline=True)
def estimator_step(p, s, total_force_n, depth_m, phase):
    """One sample: total force (N), tip depth below the surface (m), current Phase code (int); returns friction (N).

    Also leaves in `s`: ES_TIP (estimated tip force = total - friction, N), ES_DIST (observer
    disturbance, N), ES_PARAM (Delta(mu P), N/m^2), ES_CONTACT (regressor, m), ES_FRIC.
    """
    lim = p[EP_LIM_F]
    lam = total_force_n
    if lam != lam:  # NaN: hold the input at zero rather than poisoning the state
        lam = 0.0
    lam = lam if lam < lim else lim
    lam = lam if lam > -lim else -lim
    x = depth_m if depth_m > 0.0 else 0.0  # displacement into the tissue (NaN -> 0)
    if x > p[EP_LIM_X]:
        x = p[EP_LIM_X]
    w = observer_step(p, s, EP_OBS, ES_OBS, lam, x)
    k0 = p[EP_K0]
    if p[EP_PHASE_AWARE] != 0.0:
        if phase == _AIR or phase == _I:
            s[ES_INSIDE] = 0.0
            s[ES_EXITED] = 0.0
            reg = 0.0
            target = 0.0
        else:
            if s[ES_INSIDE] == 0.0:
                s[ES_INSIDE] = 1.0
                s[ES_XP] = x
            reg = x - s[ES_XP]
            if reg < 0.0:
                reg = 0.0
            if phase == _III:
                if s[ES_EXITED] == 0.0:
                    s[ES_EXITED] = 1.0
                    s[ES_LEXIT] = reg
                reg = s[ES_LEXIT]
                target = lam - k0 * reg
            else:
                s[ES_EXITED] = 0.0
                target = w + k0 * (x - reg)
    else:
        reg = x
        target = w
    theta = rls_update(p, s, EP_RLS, ES_RLS, reg, target)
    f = (k0 + theta) * reg
    s[ES_FRIC] = f
    s[ES_TIP] = lam - f
    s[ES_PARAM] = theta / p[EP_DPI]
    s[ES_CONTACT] = reg
    return f


class FrictionEstimator:
    """Live estimator: `step` once per sample at the design dt; a thin wrapper over `estimator_step`.

    Holds `p` (N_EST_P,) and `s` (N_EST_S,), the arrays a compiled pipeline may share. After
    `step` (read from `s`): friction_n, tip_force_n, disturbance_n (w, N), param_n_per_m2
    (Delta(mu P)), contact_m (the regressor: x for `paper`, L for `phase-aware`).
    """

    __slots__ = ("cfg", "dt_s", "k0", "p", "s")

    def __init__(self, cfg: EstimatorConfig, dt_s: float) -> None:
        self.p = pack_estimator(cfg, dt_s)
        self.cfg = cfg
        self.dt_s = dt_s
        self.k0 = cfg.stiffness_n_per_m
        self.s = new_estimator_state()
        self.reset()

    def reset(self) -> None:
        estimator_reset(self.p, self.s)

    def step(self, total_force_n: float, depth_m: float, phase: int) -> float:
        """One sample: total force (N), tip depth below the surface (m), current Phase; returns friction (N)."""
        return estimator_step(self.p, self.s, float(total_force_n), float(depth_m), int(phase))

    @property
    def friction_n(self) -> float:
        return float(self.s[ES_FRIC])

    @property
    def tip_force_n(self) -> float:
        return float(self.s[ES_TIP])

    @property
    def disturbance_n(self) -> float:
        return float(self.s[ES_DIST])

    @property
    def param_n_per_m2(self) -> float:
        return float(self.s[ES_PARAM])

    @property
    def contact_m(self) -> float:
        return float(self.s[ES_CONTACT])


@njit
def _estimate_loop(p, s, total, depth, phase, f_out, tip_out, w_out, param_out, reg_out):
    """`estimator_step` over whole arrays (n,) from the state in `s`; writes its outputs per sample."""
    for i in range(total.shape[0]):
        f_out[i] = estimator_step(p, s, total[i], depth[i], phase[i])
        tip_out[i] = s[ES_TIP]
        w_out[i] = s[ES_DIST]
        param_out[i] = s[ES_PARAM]
        reg_out[i] = s[ES_CONTACT]


def estimate_offline(cfg: EstimatorConfig, dt_s: float, total_force_n: np.ndarray, depth_m: np.ndarray,
                     phase: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Whole-record form of `FrictionEstimator`: one compiled loop over `estimator_step` (bit for bit the live step).

    Arrays (n,): total force (N), tip depth (m), phase codes (needed by `phase-aware`).
    Returns friction_n, tip_force_n, disturbance_n, param_n_per_m2, contact_m, each (n,).
    `observer.observer_lfilter` is the observer's transfer-function form, an independent check
    (equal to < 1e-6 N, tests/unit/test_observer.py).
    """
    p = pack_estimator(cfg, dt_s)
    total = np.ascontiguousarray(total_force_n, dtype=np.float64)
    depth = np.ascontiguousarray(depth_m, dtype=np.float64)
    if phase is None:
        if cfg.variant == "phase-aware":
            raise ValueError("phase-aware estimation needs the phase sequence")
        phase = np.zeros(total.shape[0], dtype=np.int64)
    s = new_estimator_state()
    estimator_reset(p, s)
    out = {k: np.empty_like(total) for k in ("friction_n", "tip_force_n", "disturbance_n", "param_n_per_m2", "contact_m")}
    _estimate_loop(p, s, total, depth, np.ascontiguousarray(phase, dtype=np.int64), *out.values())
    return out
