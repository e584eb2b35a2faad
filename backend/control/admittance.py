"""Admittance controller of seed 001 eq. (1)-(2) in four modes, with hard clamps; pure, no I/O, takes dt_s.

    e_f = F_h - alpha * F_e                      (seed 001 Fig. 3)
    x_d = k_if * integral(e_f) + k_pf * e_f      (eq. 1)
    F_a = k_a * (x_d - x_a)                      (eq. 2)

Modes (`FeedbackMode`): `tip` (F_e = F_t), `tip+shaft` (F_e = F_t + F_s), `transparent`
(alpha = 1, F_e = F_t + F_s: the hand feels what a plain needle would), `stage` (seed 000's
motorised stage: no force feedback; x_d advances at `stage_speed_mps` (3 mm/s) for
`stage_travel_m` from where the mode was entered and eq. 2 tracks it). On the simulated
plant with the `stage` operator policy the plant drives the carriage itself and ignores the
command; the controller's ramp is the same constant-velocity path, so x_d stays meaningful.

Units: k_if m/(N s), k_pf m/N, k_a N/m, forces N, positions m. The integral term is kept
as a position (`x_int_m = k_if * integral(e_f)` plus the start position), clamped to the
stroke, rate-limited to the velocity limit and held within the actuator's force reach
(anti-windup); `clamped` tells whether any clamp acted in the last step. Mode/alpha
switches shift the integral so x_d, and so F_a, stays continuous (bumpless).
"""

from __future__ import annotations

from backend.config import ControllerConfig, SafetyConfig
from backend.types import FeedbackMode

_TIP, _STAGE, _TRANSPARENT = FeedbackMode.TIP, FeedbackMode.STAGE, FeedbackMode.TRANSPARENT


class AdmittanceController:
    __slots__ = (
        "k_if", "k_pf", "k_a", "alpha", "mode", "max_force_n", "max_vel_mps",
        "stroke_min_m", "stroke_max_m", "x_int_m", "x_d_m", "e_f_n", "clamped",
        "stage_speed_mps", "stage_travel_m", "stage_end_m",
    )

    def __init__(self, cfg: ControllerConfig, limits: SafetyConfig) -> None:
        self.k_if = cfg.k_if_m_per_n_s
        self.k_pf = cfg.k_pf_m_per_n
        self.k_a = cfg.k_a_n_per_m
        self.mode = FeedbackMode.parse(cfg.mode)
        self.alpha = 1.0 if self.mode == _TRANSPARENT else cfg.alpha
        self.stage_speed_mps = cfg.stage_speed_mps
        self.stage_travel_m = cfg.stage_travel_m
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
        self.clamped = False
        self.stage_end_m = min(self.x_int_m + self.stage_travel_m, self.stroke_max_m)

    def set_gains(self, k_if_m_per_n_s: float, k_pf_m_per_n: float, k_a_n_per_m: float,
                  hand_force_n: float, tip_force_n: float, shaft_force_n: float, pos_m: float) -> None:
        """Change the gains bumplessly: x_d and F_a = k_a*(x_d - x_a) are kept at the switch."""
        f_old = self.k_a * (self.x_d_m - pos_m)
        e = self.error(hand_force_n, tip_force_n, shaft_force_n)
        self.k_if, self.k_pf, self.k_a = k_if_m_per_n_s, k_pf_m_per_n, k_a_n_per_m
        if f_old != f_old or e != e:
            return  # NaN reading (the safety supervisor has tripped): the state is reset on acknowledge
        x_d = pos_m + f_old / self.k_a
        self.x_d_m = x_d
        self.x_int_m = x_d - self.k_pf * e

    def error(self, hand_force_n: float, tip_force_n: float, shaft_force_n: float) -> float:
        """e_f = F_h - alpha*F_e for the current mode (0 in stage mode: no force feedback)."""
        mode = self.mode
        if mode == _STAGE:
            return 0.0
        if mode == _TIP:
            return hand_force_n - self.alpha * tip_force_n
        return hand_force_n - self.alpha * (tip_force_n + shaft_force_n)

    def set_params(self, mode: FeedbackMode, alpha: float, hand_force_n: float,
                   tip_force_n: float, shaft_force_n: float) -> None:
        """Switch mode/alpha bumplessly at the current sample (x_d unchanged across the switch).

        `transparent` forces alpha = 1; entering `stage` starts the ramp at the current x_d.
        """
        x_d = self.x_int_m + self.k_pf * self.error(hand_force_n, tip_force_n, shaft_force_n)
        self.mode = mode
        self.alpha = 1.0 if mode == _TRANSPARENT else alpha
        self.x_int_m = x_d - self.k_pf * self.error(hand_force_n, tip_force_n, shaft_force_n)
        if mode == _STAGE:
            self.stage_end_m = min(x_d + self.stage_travel_m, self.stroke_max_m)

    def update(self, hand_force_n: float, tip_force_n: float, shaft_force_n: float,
               pos_m: float, dt_s: float) -> float:
        """One control step; returns the actuator force command (N), within +-max_force_n."""
        e = self.error(hand_force_n, tip_force_n, shaft_force_n)
        if e != e or pos_m != pos_m:  # NaN reading: hold the state, command nothing (safety trips on it)
            self.clamped = True
            return 0.0
        lim = self.max_vel_mps * dt_s
        if self.mode == _STAGE:
            step = self.stage_speed_mps * dt_s
            if self.x_int_m + step > self.stage_end_m:
                step = max(self.stage_end_m - self.x_int_m, 0.0)
        else:
            step = self.k_if * e * dt_s
        clamped = False
        if step > lim or step < -lim:
            step = lim if step > 0.0 else -lim
            clamped = True
        reach = self.max_force_n / self.k_a
        x_int = self.x_int_m + step
        if x_int < pos_m - reach or x_int > pos_m + reach:
            x_int = pos_m - reach if x_int < pos_m - reach else pos_m + reach
            clamped = True
        if x_int < self.stroke_min_m or x_int > self.stroke_max_m:
            x_int = self.stroke_min_m if x_int < self.stroke_min_m else self.stroke_max_m
            clamped = True
        self.x_int_m = x_int
        x_d = x_int + self.k_pf * e
        if x_d < self.stroke_min_m or x_d > self.stroke_max_m:
            x_d = self.stroke_min_m if x_d < self.stroke_min_m else self.stroke_max_m
            clamped = True
        self.x_d_m = x_d
        self.e_f_n = e
        f = self.k_a * (x_d - pos_m)
        m = self.max_force_n
        if f > m or f < -m:
            f = m if f > 0.0 else -m
            clamped = True
        self.clamped = clamped
        return f
