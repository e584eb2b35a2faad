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

Flat form (backend/_jit.py convention): compiled `ctrl_update`, `ctrl_reset`, `ctrl_error`,
`ctrl_set_params`, `ctrl_set_gains` on params `p` (CP_*, `pack_controller`: limits, stage
ramp and the configured mode/alpha/gains; never changed after packing, so trials may share
one) and state `s` (CS_*, `new_controller_state`). Everything a command changes at run time
lives in `s`: mode (FeedbackMode value as float), alpha and the three gains. A fresh state
is "unconfigured" (CS_MODE = -1); the first `ctrl_reset` loads the configured mode, alpha and
gains from `p`; later resets keep them. `AdmittanceController` holds one p/s pair and
calls the same functions; its attributes are read from `s`.
"""

from __future__ import annotations

import numpy as np

from backend._jit import njit
from backend.config import ControllerConfig, SafetyConfig
from backend.control._views import view
from backend.types import FeedbackMode

# Params (p[...]); CP_*0 are the configured values a fresh state starts from.
CP_MAX_F, CP_MAX_V, CP_STROKE_MIN, CP_STROKE_MAX, CP_STAGE_SPEED, CP_STAGE_TRAVEL = 0, 1, 2, 3, 4, 5
CP_MODE0, CP_ALPHA0, CP_K_IF0, CP_K_PF0, CP_K_A0 = 6, 7, 8, 9, 10
N_CTRL_P = 11
# State (s[...]): x_d_m, x_int_m, e_f_n (N), clamped (1.0/0.0), stage_end_m, mode, alpha,
# k_if (m/(N s)), k_pf (m/N), k_a (N/m).
CS_X_D, CS_X_INT, CS_E_F, CS_CLAMPED, CS_STAGE_END = 0, 1, 2, 3, 4
CS_MODE, CS_ALPHA, CS_K_IF, CS_K_PF, CS_K_A = 5, 6, 7, 8, 9
N_CTRL_S = 10

_TIP, _STAGE, _TRANSPARENT = int(FeedbackMode.TIP), int(FeedbackMode.STAGE), int(FeedbackMode.TRANSPARENT)
_MODE_OF = {int(m): m for m in FeedbackMode}


def pack_controller(cfg: ControllerConfig, limits: SafetyConfig) -> np.ndarray:
    """The controller's params `p` (shape (N_CTRL_P,)) from its config and the safety limits."""
    p = np.zeros(N_CTRL_P)
    p[CP_MAX_F] = limits.max_force_n
    p[CP_MAX_V] = limits.max_vel_mps
    p[CP_STROKE_MIN] = limits.stroke_min_m
    p[CP_STROKE_MAX] = limits.stroke_max_m
    p[CP_STAGE_SPEED] = cfg.stage_speed_mps
    p[CP_STAGE_TRAVEL] = cfg.stage_travel_m
    mode = FeedbackMode.parse(cfg.mode)
    p[CP_MODE0] = int(mode)
    p[CP_ALPHA0] = 1.0 if mode == FeedbackMode.TRANSPARENT else cfg.alpha
    p[CP_K_IF0] = cfg.k_if_m_per_n_s
    p[CP_K_PF0] = cfg.k_pf_m_per_n
    p[CP_K_A0] = cfg.k_a_n_per_m
    return p


def new_controller_state() -> np.ndarray:
    """An unconfigured state (shape (N_CTRL_S,)): call ctrl_reset(p, s, pos_m) before the first update."""
    s = np.zeros(N_CTRL_S)
    s[CS_MODE] = -1.0
    return s


@njit(inline=True)
def ctrl_reset(p, s, pos_m):
    """Start (or restart after a stop) with x_d at pos_m (m, clamped to the stroke): no jump.

    Mode, alpha and gains are kept, except on a fresh state, which takes the configured ones from p.
    """
    if not (s[CS_MODE] >= 0.0):
        s[CS_MODE] = p[CP_MODE0]
        s[CS_ALPHA] = p[CP_ALPHA0]
        s[CS_K_IF] = p[CP_K_IF0]
        s[CS_K_PF] = p[CP_K_PF0]
        s[CS_K_A] = p[CP_K_A0]
    x = min(max(pos_m, p[CP_STROKE_MIN]), p[CP_STROKE_MAX])
    s[CS_X_INT] = x
    s[CS_X_D] = x
    s[CS_E_F] = 0.0
    s[CS_CLAMPED] = 0.0
    s[CS_STAGE_END] = min(x + p[CP_STAGE_TRAVEL], p[CP_STROKE_MAX])


@njit
def _error(mode, alpha, hand_force_n, tip_force_n, shaft_force_n):
    # Scalars only: numba reference-counts arrays passed to a call it does not inline.
    if mode == _STAGE:
        return 0.0
    if mode == _TIP:
        return hand_force_n - alpha * tip_force_n
    return hand_force_n - alpha * (tip_force_n + shaft_force_n)


@njit
def ctrl_error(s, hand_force_n, tip_force_n, shaft_force_n):
    """e_f = F_h - alpha*F_e (N) for the current mode (0 in stage mode: no force feedback)."""
    return _error(s[CS_MODE], s[CS_ALPHA], hand_force_n, tip_force_n, shaft_force_n)


@njit
def ctrl_set_params(p, s, mode, alpha, hand_force_n, tip_force_n, shaft_force_n):
    """Switch to FeedbackMode value `mode` and `alpha` bumplessly at the current sample (x_d unchanged).

    `transparent` forces alpha = 1; entering `stage` starts the ramp at the current x_d.
    """
    k_pf = s[CS_K_PF]
    x_d = s[CS_X_INT] + k_pf * ctrl_error(s, hand_force_n, tip_force_n, shaft_force_n)
    s[CS_MODE] = mode
    s[CS_ALPHA] = 1.0 if mode == _TRANSPARENT else alpha
    s[CS_X_INT] = x_d - k_pf * ctrl_error(s, hand_force_n, tip_force_n, shaft_force_n)
    if mode == _STAGE:
        s[CS_STAGE_END] = min(x_d + p[CP_STAGE_TRAVEL], p[CP_STROKE_MAX])


@njit
def ctrl_set_gains(s, k_if_m_per_n_s, k_pf_m_per_n, k_a_n_per_m, hand_force_n, tip_force_n, shaft_force_n, pos_m):
    """Change the gains bumplessly: x_d and F_a = k_a*(x_d - x_a) are kept at the switch (k_a > 0)."""
    f_old = s[CS_K_A] * (s[CS_X_D] - pos_m)
    e = ctrl_error(s, hand_force_n, tip_force_n, shaft_force_n)
    s[CS_K_IF] = k_if_m_per_n_s
    s[CS_K_PF] = k_pf_m_per_n
    s[CS_K_A] = k_a_n_per_m
    if f_old != f_old or e != e:
        return  # NaN reading (the safety supervisor has tripped): the state is reset on acknowledge
    x_d = pos_m + f_old / k_a_n_per_m
    s[CS_X_D] = x_d
    s[CS_X_INT] = x_d - k_pf_m_per_n * e


@njit(inline=True)
def ctrl_update(p, s, hand_force_n, tip_force_n, shaft_force_n, pos_m, dt_s):
    """One control step; returns the actuator force command (N), within +-max force."""
    e = _error(s[CS_MODE], s[CS_ALPHA], hand_force_n, tip_force_n, shaft_force_n)
    if e != e or pos_m != pos_m:  # NaN reading: hold the state, command nothing (safety trips on it)
        s[CS_CLAMPED] = 1.0
        return 0.0
    lim = p[CP_MAX_V] * dt_s
    x_int_m = s[CS_X_INT]
    if s[CS_MODE] == _STAGE:
        step = p[CP_STAGE_SPEED] * dt_s
        stage_end = s[CS_STAGE_END]
        if x_int_m + step > stage_end:
            step = max(stage_end - x_int_m, 0.0)
    else:
        step = s[CS_K_IF] * e * dt_s
    clamped = False
    if step > lim or step < -lim:
        step = lim if step > 0.0 else -lim
        clamped = True
    k_a, max_f = s[CS_K_A], p[CP_MAX_F]
    lo, hi = p[CP_STROKE_MIN], p[CP_STROKE_MAX]
    reach = max_f / k_a
    x_int = x_int_m + step
    if x_int < pos_m - reach or x_int > pos_m + reach:
        x_int = pos_m - reach if x_int < pos_m - reach else pos_m + reach
        clamped = True
    if x_int < lo or x_int > hi:
        x_int = lo if x_int < lo else hi
        clamped = True
    s[CS_X_INT] = x_int
    x_d = x_int + s[CS_K_PF] * e
    if x_d < lo or x_d > hi:
        x_d = lo if x_d < lo else hi
        clamped = True
    s[CS_X_D] = x_d
    s[CS_E_F] = e
    f = k_a * (x_d - pos_m)
    if f > max_f or f < -max_f:
        f = max_f if f > 0.0 else -max_f
        clamped = True
    s[CS_CLAMPED] = 1.0 if clamped else 0.0
    return f


class AdmittanceController:
    """One controller: params `p` and state `s`, driven by the flat functions above."""

    __slots__ = ("p", "s")

    def __init__(self, cfg: ControllerConfig, limits: SafetyConfig) -> None:
        self.p = pack_controller(cfg, limits)
        self.s = new_controller_state()
        self.reset(0.0)

    def reset(self, pos_m: float) -> None:
        """Start (or restart after a stop) with x_d at the current position: no jump."""
        ctrl_reset(self.p, self.s, pos_m)

    def set_gains(self, k_if_m_per_n_s: float, k_pf_m_per_n: float, k_a_n_per_m: float,
                  hand_force_n: float, tip_force_n: float, shaft_force_n: float, pos_m: float) -> None:
        """Change the gains bumplessly: x_d and F_a = k_a*(x_d - x_a) are kept at the switch."""
        ctrl_set_gains(self.s, k_if_m_per_n_s, k_pf_m_per_n, k_a_n_per_m, hand_force_n, tip_force_n,
                       shaft_force_n, pos_m)

    def error(self, hand_force_n: float, tip_force_n: float, shaft_force_n: float) -> float:
        """e_f = F_h - alpha*F_e for the current mode (0 in stage mode: no force feedback)."""
        return ctrl_error(self.s, hand_force_n, tip_force_n, shaft_force_n)

    def set_params(self, mode: FeedbackMode, alpha: float, hand_force_n: float,
                   tip_force_n: float, shaft_force_n: float) -> None:
        """Switch mode/alpha bumplessly at the current sample (x_d unchanged across the switch).

        `transparent` forces alpha = 1; entering `stage` starts the ramp at the current x_d.
        """
        ctrl_set_params(self.p, self.s, int(mode), float(alpha), hand_force_n, tip_force_n, shaft_force_n)

    def update(self, hand_force_n: float, tip_force_n: float, shaft_force_n: float,
               pos_m: float, dt_s: float) -> float:
        """One control step; returns the actuator force command (N), within +-max_force_n."""
        return ctrl_update(self.p, self.s, hand_force_n, tip_force_n, shaft_force_n, pos_m, dt_s)

    # -- state and params, views of s and p ----------------------------------------------------
    mode = view("s", CS_MODE, lambda x: _MODE_OF[int(x)])
    alpha = view("s", CS_ALPHA)
    k_if = view("s", CS_K_IF, doc="m/(N s)")
    k_pf = view("s", CS_K_PF, doc="m/N")
    k_a = view("s", CS_K_A, doc="N/m")
    x_d_m = view("s", CS_X_D)
    x_int_m = view("s", CS_X_INT, writable=True)
    e_f_n = view("s", CS_E_F)
    clamped = view("s", CS_CLAMPED, lambda x: bool(x != 0.0), "Whether any clamp acted in the last update.")
    stage_end_m = view("s", CS_STAGE_END)
    max_force_n = view("p", CP_MAX_F)
    max_vel_mps = view("p", CP_MAX_V)
    stroke_min_m = view("p", CP_STROKE_MIN)
    stroke_max_m = view("p", CP_STROKE_MAX)
