"""Needle-tissue force law along the insertion axis: tip force, shaft friction, membranes.

Pure code: no clock, no I/O. Forces are positive when they resist insertion (+x). Each
force comes with its derivative with respect to needle velocity so the integrator can
treat the stiff velocity terms implicitly (see plant/sim.py).
"""

from __future__ import annotations

import math

from backend.config import TissueConfig

INTACT, TENTING, RUPTURED = 0, 1, 2


class LayeredTissue:
    """Homogeneous parenchyma with thin membranes (seed 001 brain phantom, simplified).

    Tip force while advancing at the cutting front (seed 000 eq. 2, plus a constant):
    `(f_cut + s*v) * g(v)` with `g = tanh(v / v_slip)` clipped at 0, so a stopped needle
    relaxes to zero tip force. A membrane tents elastically (`k * (depth - D)`) until the
    rupture force, then tears; the torn membrane grips the outer needle (`shaft_grip_n`).
    Shaft friction (seed 000 eq. 2, `f = mu P d pi x` written as friction per contact
    length): `c * L * tanh(v / v_slip)`, with L the outer shaft length inside tissue.
    """

    __slots__ = ("cfg", "state", "cut_depth_m", "_mem")

    def __init__(self, cfg: TissueConfig) -> None:
        self.cfg = cfg
        self._mem = tuple(sorted(cfg.membranes, key=lambda m: m.depth_m))
        self.state = [INTACT] * len(self._mem)
        self.cut_depth_m = 0.0

    def reset(self) -> None:
        self.state = [INTACT] * len(self._mem)
        self.cut_depth_m = 0.0

    def layer_at(self, depth_m: float) -> int:
        """-1 in air, 0 parenchyma, 1 + i inside membrane i, -2 beyond the block."""
        if depth_m <= 0.0:
            return -1
        if depth_m > self.cfg.thickness_m:
            return -2
        for i, m in enumerate(self._mem):
            if m.depth_m <= depth_m < m.depth_m + m.thickness_m:
                return 1 + i
        return 0

    def forces(self, depth_m: float, vel_mps: float) -> tuple[float, float, float, float]:
        """Return (tip_force_n, d tip/d v, friction_n, d friction/d v) and advance tear state.

        depth_m: tip depth below the surface (negative in air); vel_mps: needle velocity.
        """
        cfg = self.cfg
        vs = cfg.friction_slip_vel_mps
        if depth_m <= 0.0:
            if any(self.state):  # needle withdrawn: next insertion meets an intact phantom
                self.reset()
            return 0.0, 0.0, 0.0, 0.0
        th = math.tanh(vel_mps / vs)
        dth = (1.0 - th * th) / vs

        tip = 0.0
        dtip = 0.0
        grip = 0.0
        tenting = False
        for i, m in enumerate(self._mem):
            st = self.state[i]
            if st == RUPTURED:
                grip += m.shaft_grip_n
                continue
            pen = depth_m - m.depth_m
            if pen > 0.0:
                f = m.stiffness_n_per_m * pen
                if f >= m.rupture_force_n:
                    self.state[i] = RUPTURED
                    grip += m.shaft_grip_n
                else:
                    self.state[i] = TENTING
                    tip += f
                    tenting = True
            elif st == TENTING:
                self.state[i] = INTACT
        if depth_m > self.cut_depth_m and not tenting:
            self.cut_depth_m = depth_m
        at_front = depth_m >= self.cut_depth_m - 1e-6 and not tenting
        if at_front and vel_mps > 0.0:
            s = cfg.cutting_damping_n_s_per_m
            base = cfg.cutting_force_n + s * vel_mps
            tip += base * th
            dtip += s * th + base * dth

        contact_m = min(max(depth_m - cfg.tip_to_shaft_m, 0.0), cfg.thickness_m)
        c = cfg.friction_n_per_m * contact_m + grip
        return tip, dtip, c * th, c * dth

    def membrane_state(self) -> int:
        """Largest state over membranes: 0 intact, 1 tenting, 2 ruptured."""
        return max(self.state) if self.state else 0
