"""Simulated coaxial needle robot in tissue: operator + device + tissue + instruments, fixed dt.

Glue only: the physics is in plant/device.py (bodies, sensor beams, integration) and
plant/tissue.py (force law), the instruments (calibration noise, full-scale saturation, the
0.01 mm encoder and its 10 Hz low-passed velocity) in plant/sensors.py, all flat-array
functions (numba-compiled when available) joined in plant/batch.py; the operator policy in
plant/operator.py. This module keeps their arrays and the noise stream and fills the one
Reading. Deterministic for a given seed.
"""

from __future__ import annotations

import numpy as np

from backend.config import Settings
from backend.plant import batch, device, sensors, tissue
from backend.plant.operator import make_operator
from backend.types import Command, Reading

_plant_step = batch.plant_step
_X_C, _X_H, _V_H = device.X_C, device.X_H, device.V_H


class SimPlant:
    """Plant protocol implementation for the simulated device (deterministic per seed)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        dev = self.device = settings.device
        self.coaxial = dev.needle == "coaxial"
        self.tp = tissue.pack_tissue(settings.tissue, device.shaft_offset_m(dev))
        self.ts = tissue.new_state(self.tp)
        self.dp = device.pack_device(dev, settings.hand, settings.tissue, settings.operator)
        self.ds = device.new_state(settings.operator.start_pos_m)
        self.out = np.zeros(device.N_OUT)
        self.sp = sensors.pack_sensors(dev, settings.tissue)
        self.ss = np.zeros(sensors.N_SS)
        self.meas = np.zeros(sensors.N_MEAS)
        self._k = sensors.noise_per_sample(self.sp)
        self.operator = make_operator(settings.operator)
        self.reading = Reading()
        self._rng = np.random.default_rng(settings.loop.seed)
        self._noise = np.zeros(0)
        self._noise_left = 0
        self.reset(seed=settings.loop.seed)

    def reset(self, *, seed: int | None = None) -> Reading:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._noise = np.zeros(0)
        self._noise_left = 0
        self.ss[:] = 0.0
        tissue.reset_state(self.tp, self.ts)
        self.ds[:] = device.new_state(self.settings.operator.start_pos_m)
        self.out[:] = 0.0
        self.out[device.O_LAYER] = tissue.LAYER_AIR
        self.operator.reset()
        self._reserve(1)
        sensors.measure(self.sp, self.ss, self._noise, self.ds[_X_C], self.out, 0.0, self.meas)
        r = self.reading
        r.seq = 0
        r.t_s = 0.0
        self._fill(r)
        return r

    def close(self) -> None:
        pass

    def set_operator_velocity(self, vel_mps: float) -> None:
        """Manual policy: the intended hand velocity, live (m/s, clamped to +-10 mm/s)."""
        set_v = getattr(self.operator, "set_velocity", None)
        if set_v is None:
            raise ValueError(f"operator policy {self.settings.operator.policy!r} is not manual")
        set_v(vel_mps)

    @property
    def tip_pos_m(self) -> float:
        """Ground-truth tip position (m, carriage coordinates): encoder-free, for analysis."""
        return float(self.ds[device.X_T])

    def _reserve(self, samples: int) -> None:
        """Make the noise stream hold `samples` samples' worth ahead of the read index, then claim them."""
        need = self._k * samples
        if self._noise_left < need:
            rest = self._noise[int(self.ss[sensors.S_NOISE_I]):]
            self._noise = np.concatenate((rest, sensors.noise_stream(self._rng, need - rest.shape[0])))
            self.ss[sensors.S_NOISE_I] = 0.0
            self._noise_left = self._noise.shape[0]
        self._noise_left -= need

    def step(self, command: Command, dt_s: float) -> Reading:
        r = self.reading
        ds = self.ds
        # What the hand feels: the handle force, and (proprioception) where the hand is and how fast it moves.
        xi, vi = self.operator.update(dt_s, r.hand_force_n, ds.item(_X_H), ds.item(_V_H))
        fa = command.force_n
        if not (fa - fa == 0.0):
            fa = 0.0  # a non-finite command never reaches the motor
        if self._noise_left < self._k:
            self._reserve(1)
        else:
            self._noise_left -= self._k
        _plant_step(self.dp, ds, self.tp, self.ts, self.out, self.sp, self.ss, self._noise, self.meas,
                    fa, xi, vi, dt_s)
        r.seq += 1
        r.t_s += dt_s
        self._fill(r)
        return r

    def run(self, n: int, force_cmd_n: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """n steps at a constant actuator command in one compiled loop (the full plant, sensors included).

        The same readings as n calls of `step(Command(force_cmd_n), dt_s)` for the same seed,
        for operator policies that ignore what they feel (batch.operator_path). Returns
        (meas trace n x sensors.N_MEAS, out trace n x device.N_OUT); the Reading holds the last step.
        """
        path_pos, path_vel = batch.operator_path(self.operator, n, dt_s)
        fa = force_cmd_n if force_cmd_n - force_cmd_n == 0.0 else 0.0
        self._reserve(n)
        meas_trace, out_trace = np.empty((n, sensors.N_MEAS)), np.empty((n, device.N_OUT))
        batch.run_steps(self.dp, self.ds, self.tp, self.ts, self.out, self.sp, self.ss, self._noise, self.meas,
                        fa, path_pos, path_vel, dt_s, meas_trace, out_trace)
        r = self.reading
        r.seq += n
        r.t_s += n * dt_s
        self._fill(r)
        return meas_trace, out_trace

    def _fill(self, r: Reading) -> None:
        tip, shaft, total, hand, act, pos, vel, depth = self.meas.tolist()
        _, _, _, _, true_tip, true_fr, applied, layer, memb, npunct, _ = self.out.tolist()
        r.tip_force_n = tip
        r.shaft_force_n = shaft
        r.total_force_n = total
        r.hand_force_n = hand
        r.actuator_force_n = act
        r.pos_m = pos
        r.vel_mps = vel
        r.tip_depth_m = depth
        r.applied_force_n = applied
        r.true_tip_force_n = true_tip
        r.true_friction_n = true_fr
        r.true_layer = int(layer)
        r.true_membrane_state = int(memb)
        r.true_punctures = int(npunct)


TRACE_FIELDS = ("t_s", "pos_m", "tip_depth_m", "tip_force_n", "shaft_force_n", "total_force_n", "hand_force_n",
                "actuator_force_n", "true_tip_force_n", "true_friction_n", "true_layer", "true_membrane_state",
                "true_punctures")


def run_open_loop(settings: Settings, seconds: float, force_n: float = 0.0) -> dict[str, np.ndarray]:
    """Run the simulated plant alone (no controller: constant actuator command) for `seconds`.

    For offline analysis of a preset, e.g. `run_open_loop(Settings.build(env={}, preset="pork-ribs"), 14.0)`
    (stage mode ignores the command). Returns TRACE_FIELDS as arrays, one entry per step.
    """
    plant = SimPlant(settings)
    dt = settings.loop.dt_s
    n = int(round(seconds / dt))
    cmd = Command(force_n)
    cols = {k: np.empty(n) for k in TRACE_FIELDS}
    rows = [cols[k] for k in TRACE_FIELDS]
    for i in range(n):
        r = plant.step(cmd, dt)
        for col, key in zip(rows, TRACE_FIELDS):
            col[i] = getattr(r, key)
    return cols
