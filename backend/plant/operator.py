"""Operator policies: the intended hand path (or the motorised stage's path) for the simulated plant.

Pure, take dt_s. Each policy gives (position m, velocity m/s) per step from what a person
can feel: the measured hand force (N) and, by proprioception, the hand's own position (m)
and velocity (m/s). The hand model (plant/device.py) tracks the path; in `stage` mode the
carriage follows it exactly (seed 000's motorised stage).
"""

from __future__ import annotations

from backend.config import OperatorConfig

ADVANCE, PAUSE_IN, RETRACT, PAUSE_OUT = 0, 1, 2, 3
_NAN = float("nan")
# After one felt puncture the next can be felt only this much later: the surge that follows a
# rupture rings for ~0.1 s (the hand and carriage settle), and is one event, not several.
PUNCTURE_REFRACTORY_S = 0.5


class CyclingOperator:
    """Advance at constant speed to a target, pause, retract, pause, repeat (the live demo)."""

    __slots__ = ("cfg", "pos_m", "vel_mps", "state", "timer_s")

    def __init__(self, cfg: OperatorConfig) -> None:
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.pos_m = self.cfg.start_pos_m
        self.vel_mps = 0.0
        self.state = ADVANCE
        self.timer_s = 0.0

    def update(self, dt_s: float, felt_force_n: float = 0.0, hand_pos_m: float = _NAN,
               hand_vel_mps: float = 0.0) -> tuple[float, float]:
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


class ConstantOperator:
    """Advance at `speed_mps` from `start_pos_m` to `target_pos_m`, then hold.

    `move-pause-move` (seed 001: "repeated nearly constant velocity movements") moves for
    `move_s`, pauses `pause_s`, and repeats. `stop-after-puncture`: a felt puncture is the
    sudden forward jump when the tissue gives way -- the hand, pushing against the
    resistance through the spring of its own arm, is carried ahead of where it means to go:
    the hand velocity minus the intended velocity, low-passed over `puncture_surge_s`,
    exceeds `puncture_surge_mps`. `reaction_s` after the `stop_after_punctures`-th one the
    operator stops advancing and holds the hand where it is (intended velocity 0, intended
    position = the hand's position then). Why not the force drop: under admittance control
    the felt force falls only 14-63 % at a membrane rupture (alpha 3-9, both modes) while
    noise and the hand's own dynamics give drops of up to 46 % elsewhere; the surge is
    >= 9 mm/s at every rupture and <= 3 mm/s elsewhere (tests/unit/test_plant_operator.py).
    `stage` is the constant path driven by seed 000's motorised stage for `travel_m`.
    """

    __slots__ = ("cfg", "policy", "pos_m", "vel_mps", "t_s", "end_m", "surge_mps", "refractory_s", "stop_in_s",
                 "stopped", "felt_punctures")

    def __init__(self, cfg: OperatorConfig) -> None:
        self.cfg = cfg
        self.policy = cfg.policy
        self.end_m = cfg.start_pos_m + cfg.travel_m if cfg.policy == "stage" else cfg.target_pos_m
        self.reset()

    def reset(self) -> None:
        self.pos_m = self.cfg.start_pos_m
        self.vel_mps = 0.0
        self.t_s = 0.0
        self.surge_mps = 0.0
        self.refractory_s = 0.0
        self.stop_in_s = -1.0
        self.stopped = False
        self.felt_punctures = 0

    def update(self, dt_s: float, felt_force_n: float = 0.0, hand_pos_m: float = _NAN,
               hand_vel_mps: float = 0.0) -> tuple[float, float]:
        cfg = self.cfg
        self.t_s += dt_s
        moving = not self.stopped
        if self.policy == "move-pause-move":
            moving = (self.t_s % (cfg.move_s + cfg.pause_s)) < cfg.move_s
        elif self.policy == "stop-after-puncture" and not self.stopped:
            a = dt_s / cfg.puncture_surge_s if dt_s < cfg.puncture_surge_s else 1.0
            self.surge_mps += a * (hand_vel_mps - self.vel_mps - self.surge_mps)
            self.refractory_s -= dt_s
            if self.stop_in_s < 0.0 and self.refractory_s <= 0.0 and self.surge_mps > cfg.puncture_surge_mps:
                self.felt_punctures += 1
                self.refractory_s = PUNCTURE_REFRACTORY_S
                if self.felt_punctures >= cfg.stop_after_punctures:
                    self.stop_in_s = cfg.reaction_s
            if self.stop_in_s >= 0.0:
                self.stop_in_s -= dt_s
                if self.stop_in_s <= 0.0:
                    self.stopped = True
                    moving = False
                    if hand_pos_m == hand_pos_m:  # hold the hand where it is
                        self.pos_m = hand_pos_m
        if moving and self.pos_m < self.end_m:
            self.vel_mps = cfg.speed_mps
            self.pos_m = min(self.pos_m + cfg.speed_mps * dt_s, self.end_m)
        else:
            self.vel_mps = 0.0
        return self.pos_m, self.vel_mps


class ManualOperator:
    """The intended velocity comes live from a person (`set_velocity`), clamped to +-speed limit."""

    __slots__ = ("cfg", "pos_m", "vel_mps", "target_vel_mps")

    def __init__(self, cfg: OperatorConfig) -> None:
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.pos_m = self.cfg.start_pos_m
        self.vel_mps = 0.0
        self.target_vel_mps = 0.0

    def set_velocity(self, vel_mps: float) -> None:
        lim = 0.010
        self.target_vel_mps = min(max(float(vel_mps), -lim), lim) if vel_mps == vel_mps else 0.0

    def update(self, dt_s: float, felt_force_n: float = 0.0, hand_pos_m: float = _NAN,
               hand_vel_mps: float = 0.0) -> tuple[float, float]:
        self.vel_mps = self.target_vel_mps
        self.pos_m = min(max(self.pos_m + self.vel_mps * dt_s, 0.0), 0.130)
        if self.pos_m in (0.0, 0.130):
            self.vel_mps = 0.0
        return self.pos_m, self.vel_mps


def make_operator(cfg: OperatorConfig):
    """The policy object for `cfg.policy` (validated)."""
    if cfg.policy == "cycle":
        return CyclingOperator(cfg)
    if cfg.policy == "manual":
        return ManualOperator(cfg)
    if cfg.policy == "virtual":
        from backend.plant.virtual_operator import VirtualOperator

        return VirtualOperator.from_operator_config(cfg)
    return ConstantOperator(cfg)
