"""Virtual operator: the intended hand trajectory for the live simulated demo (pure, takes dt_s)."""

from __future__ import annotations

from backend.config import OperatorConfig

ADVANCE, PAUSE_IN, RETRACT, PAUSE_OUT = 0, 1, 2, 3


class CyclingOperator:
    """Advance at constant speed to a target, pause, retract, pause, repeat.

    Produces the intended hand position (m) and velocity (m/s) that the hand model tracks.
    """

    __slots__ = ("cfg", "pos_m", "vel_mps", "state", "timer_s")

    def __init__(self, cfg: OperatorConfig) -> None:
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.pos_m = self.cfg.start_pos_m
        self.vel_mps = 0.0
        self.state = ADVANCE
        self.timer_s = 0.0

    def update(self, dt_s: float) -> tuple[float, float]:
        cfg = self.cfg
        st = self.state
        if st == ADVANCE:
            self.vel_mps = cfg.speed_mps
            self.pos_m += cfg.speed_mps * dt_s
            if self.pos_m >= cfg.target_pos_m:
                self.pos_m = cfg.target_pos_m
                self.state, self.timer_s = PAUSE_IN, 0.0
        elif st == RETRACT:
            self.vel_mps = -cfg.retract_speed_mps
            self.pos_m -= cfg.retract_speed_mps * dt_s
            if self.pos_m <= cfg.start_pos_m:
                self.pos_m = cfg.start_pos_m
                self.state, self.timer_s = PAUSE_OUT, 0.0
        else:
            self.vel_mps = 0.0
            self.timer_s += dt_s
            if self.timer_s >= cfg.pause_s:
                self.state = RETRACT if st == PAUSE_IN else ADVANCE
        return self.pos_m, self.vel_mps
