"""Admittance controller of seed 001 eq. (1)-(2) with hard clamps; pure, no I/O, takes dt_s.

    e_f = F_h - alpha * F_e               F_e = F_t (tip) or F_t + F_s (tip+shaft)
    x_d = k_if * integral(e_f) + k_pf * e_f      (eq. 1)
    F_a = k_a * (x_d - x_a)                      (eq. 2)

Units: k_if m/(N s), k_pf m/N, k_a N/m, forces N, positions m. The integral term is kept
as a position (`x_int_m = k_if * integral(e_f)` plus the start position), clamped to the
stroke, rate-limited to the velocity limit and held within the actuator's force reach
(anti-windup). Mode/alpha switches shift the integral so x_d, and so F_a, stays continuous.
"""

from __future__ import annotations

from backend.config import ControllerConfig, SafetyConfig
from backend.types import FeedbackMode


class AdmittanceController:
    __slots__ = (
        "k_if", "k_pf", "k_a", "alpha", "mode", "max_force_n", "max_vel_mps",
        "stroke_min_m", "stroke_max_m", "x_int_m", "x_d_m", "e_f_n",
    )

    def __init__(self, cfg: ControllerConfig, limits: SafetyConfig) -> None:
        self.k_if = cfg.k_if_m_per_n_s
        self.k_pf = cfg.k_pf_m_per_n
        self.k_a = cfg.k_a_n_per_m
        self.alpha = cfg.alpha
        self.mode = FeedbackMode.parse(cfg.mode)
        self.max_force_n = limits.max_force_n
        self.max_vel_mps = limits.max_vel_mps
        self.stroke_min_m = limits.stroke_min_m
        self.stroke_max_m = limits.stroke_max_m
        self.reset(0.0)

    def reset(self, pos_m: float) -> None:
        """Start (or restart after a stop) with x_d at the current position: no jump."""
        self.x_int_m = min(max(pos_m, self.stroke_min_m), self.stroke_max_m)
        self.x_d_m = self.x_int_m
        self.e_f_n = 0.0

    def env_force(self, tip_force_n: float, shaft_force_n: float) -> float:
        return tip_force_n + shaft_force_n if self.mode == FeedbackMode.TIP_SHAFT else tip_force_n

    def set_params(self, mode: FeedbackMode, alpha: float, hand_force_n: float,
                   tip_force_n: float, shaft_force_n: float) -> None:
        """Switch mode/alpha bumplessly at the current sample (x_d unchanged across the switch)."""
        e_old = hand_force_n - self.alpha * self.env_force(tip_force_n, shaft_force_n)
        self.mode = mode
        self.alpha = alpha
        e_new = hand_force_n - self.alpha * self.env_force(tip_force_n, shaft_force_n)
        self.x_int_m -= self.k_pf * (e_new - e_old)

    def update(self, hand_force_n: float, tip_force_n: float, shaft_force_n: float,
               pos_m: float, dt_s: float) -> float:
        """One control step; returns the actuator force command (N), within +-max_force_n."""
        e = hand_force_n - self.alpha * self.env_force(tip_force_n, shaft_force_n)
        step = self.k_if * e * dt_s
        lim = self.max_vel_mps * dt_s
        step = min(max(step, -lim), lim)
        reach = self.max_force_n / self.k_a
        x_int = self.x_int_m + step
        x_int = min(max(x_int, pos_m - reach), pos_m + reach)
        x_int = min(max(x_int, self.stroke_min_m), self.stroke_max_m)
        self.x_int_m = x_int
        x_d = x_int + self.k_pf * e
        x_d = min(max(x_d, self.stroke_min_m), self.stroke_max_m)
        self.x_d_m = x_d
        self.e_f_n = e
        f = self.k_a * (x_d - pos_m)
        return min(max(f, -self.max_force_n), self.max_force_n)
