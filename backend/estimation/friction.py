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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from backend.config import ConfigError
from backend.estimation.observer import DisturbanceObserver, design
from backend.estimation.rls import ScalarRLS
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


class FrictionEstimator:
    """Live, allocation-free estimator: call `step` once per sample at the design dt.

    After `step`: friction_n, tip_force_n, disturbance_n (w, N), param_n_per_m2 (Delta(mu P)),
    contact_m (the regressor: x for `paper`, L for `phase-aware`).
    """

    __slots__ = ("cfg", "dt_s", "k0", "phase_aware", "obs", "rls", "lim_f", "lim_x", "dpi",
                 "inside", "exited", "x_p", "l_exit", "friction_n", "tip_force_n", "disturbance_n",
                 "param_n_per_m2", "contact_m", "matrices")

    def __init__(self, cfg: EstimatorConfig, dt_s: float) -> None:
        cfg.validate()
        self.cfg = cfg
        self.dt_s = dt_s
        self.k0 = cfg.stiffness_n_per_m
        self.phase_aware = cfg.variant == "phase-aware"
        self.matrices = design(cfg.needle_mass_kg, cfg.velocity_coefficient_n_s_per_m, self.k0, dt_s, cfg.observer_pole_rad_s)
        self.obs = DisturbanceObserver(*self.matrices)
        self.rls = ScalarRLS(cfg.forgetting, cfg.rls_floor_m2)
        self.lim_f = cfg.max_input_force_n
        self.lim_x = cfg.max_input_pos_m
        self.dpi = cfg.needle_diameter_m * math.pi
        self.reset()

    def reset(self) -> None:
        self.obs.reset()
        self.rls.reset()
        self.inside = False
        self.exited = False
        self.x_p = 0.0
        self.l_exit = 0.0
        self.friction_n = 0.0
        self.tip_force_n = 0.0
        self.disturbance_n = 0.0
        self.param_n_per_m2 = 0.0
        self.contact_m = 0.0

    def step(self, total_force_n: float, depth_m: float, phase: int) -> float:
        """One sample: total force (N), tip depth below the surface (m), current Phase; returns friction (N)."""
        lim = self.lim_f
        lam = total_force_n
        if lam != lam:  # NaN: hold the input at zero rather than poisoning the state
            lam = 0.0
        lam = lam if lam < lim else lim
        lam = lam if lam > -lim else -lim
        x = depth_m if depth_m > 0.0 else 0.0  # displacement into the tissue (NaN -> 0)
        if x > self.lim_x:
            x = self.lim_x
        w = self.obs.step(lam, x)
        k0 = self.k0
        if self.phase_aware:
            if phase == _AIR or phase == _I:
                self.inside = self.exited = False
                reg = target = 0.0
            else:
                if not self.inside:
                    self.inside = True
                    self.x_p = x
                reg = x - self.x_p
                if reg < 0.0:
                    reg = 0.0
                if phase == _III:
                    if not self.exited:
                        self.exited = True
                        self.l_exit = reg
                    reg = self.l_exit
                    target = lam - k0 * reg
                else:
                    self.exited = False
                    target = w + k0 * (x - reg)
        else:
            reg = x
            target = w
        theta = self.rls.update(reg, target)
        f = (k0 + theta) * reg
        self.friction_n = f
        self.tip_force_n = lam - f
        self.disturbance_n = w
        self.param_n_per_m2 = theta / self.dpi
        self.contact_m = reg
        return f


@njit(cache=True)
def _estimate_loop(ad, bd, ld, phase_aware, k0, dpi, forget, p_floor, lim_f, lim_x, total, depth, phase,
                   f_out, tip_out, w_out, param_out, reg_out):
    """`FrictionEstimator.step` (with `DisturbanceObserver.step` and `ScalarRLS.update`) line for
    line over whole arrays: the same float operations in the same order, so every output equals
    the live step bit for bit.

    ad (9,), bd (3,), ld (3,): the observer's Ad (row-major), Bd, L. Inputs (n,): total force (N),
    tip depth (m), phase codes. Writes friction, tip force, disturbance (N), Delta(mu P) (N/m^2)
    and the regressor (m). Compiled by numba (cached); under NUMBA_DISABLE_JIT=1 it runs as Python.
    """
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = ad[0], ad[1], ad[2], ad[3], ad[4], ad[5], ad[6], ad[7], ad[8]
    b0, b1, b2 = bd[0], bd[1], bd[2]
    l0, l1, l2 = ld[0], ld[1], ld[2]
    zx = zv = zw = 0.0
    fl = (1.0 - forget) * p_floor
    p = fl / (1.0 - forget)  # ScalarRLS.reset with prior 0
    r = 0.0
    inside = False
    exited = False
    x_p = 0.0
    l_exit = 0.0
    for i in range(total.shape[0]):
        lam = total[i]
        if lam != lam:
            lam = 0.0
        lam = lam if lam < lim_f else lim_f
        lam = lam if lam > -lim_f else -lim_f
        x = depth[i]
        x = x if x > 0.0 else 0.0
        if x > lim_x:
            x = lim_x
        e = x - zx
        zx, zv, zw = (a00 * zx + a01 * zv + a02 * zw + b0 * lam + l0 * e,
                      a10 * zx + a11 * zv + a12 * zw + b1 * lam + l1 * e,
                      a20 * zx + a21 * zv + a22 * zw + b2 * lam + l2 * e)
        w = zw
        ph = phase[i]
        if phase_aware:
            if ph == _AIR or ph == _I:
                inside = exited = False
                reg = target = 0.0
            else:
                if not inside:
                    inside = True
                    x_p = x
                reg = x - x_p
                if reg < 0.0:
                    reg = 0.0
                if ph == _III:
                    if not exited:
                        exited = True
                        l_exit = reg
                    reg = l_exit
                    target = lam - k0 * reg
                else:
                    exited = False
                    target = w + k0 * (x - reg)
        else:
            reg = x
            target = w
        p = forget * p + reg * reg + fl
        r = forget * r + reg * target
        theta = r / p
        f = (k0 + theta) * reg
        f_out[i] = f
        tip_out[i] = lam - f
        w_out[i] = w
        param_out[i] = theta / dpi
        reg_out[i] = reg


def estimate_offline(cfg: EstimatorConfig, dt_s: float, total_force_n: np.ndarray, depth_m: np.ndarray,
                     phase: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Whole-record form of `FrictionEstimator`: the same numbers (bit for bit), > 10 M samples/s.

    Arrays (n,): total force (N), tip depth (m), phase codes (needed by `phase-aware`).
    Returns friction_n, tip_force_n, disturbance_n, param_n_per_m2, contact_m, each (n,).
    `observer.observer_lfilter` is the observer's transfer-function form, an independent check
    (equal to < 1e-6 N, tests/unit/test_observer.py).
    """
    cfg.validate()
    k0 = cfg.stiffness_n_per_m
    Ad, Bd, L = design(cfg.needle_mass_kg, cfg.velocity_coefficient_n_s_per_m, k0, dt_s, cfg.observer_pole_rad_s)
    total = np.ascontiguousarray(total_force_n, dtype=np.float64)
    depth = np.ascontiguousarray(depth_m, dtype=np.float64)
    phase_aware = cfg.variant == "phase-aware"
    if phase is None:
        if phase_aware:
            raise ValueError("phase-aware estimation needs the phase sequence")
        phase = np.zeros(total.shape[0], dtype=np.int32)
    out = {k: np.empty_like(total) for k in ("friction_n", "tip_force_n", "disturbance_n", "param_n_per_m2", "contact_m")}
    _estimate_loop(np.ascontiguousarray(Ad, dtype=np.float64).ravel(), np.asarray(Bd, dtype=np.float64),
                   np.asarray(L, dtype=np.float64), phase_aware, k0, cfg.needle_diameter_m * math.pi,
                   cfg.forgetting, cfg.rls_floor_m2, cfg.max_input_force_n, cfg.max_input_pos_m,
                   total, depth, np.ascontiguousarray(phase), *out.values())
    return out
