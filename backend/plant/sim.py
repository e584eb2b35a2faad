"""Simulated coaxial needle robot in tissue: carriage + hand + tissue + sensors, fixed dt.

The hand holds the handle rigidly (its inertia shows up in the measured hand force, as on
the real device); the carriage is driven by the actuator and resisted by tip force, shaft
friction and motor damping. Integration is linearly-implicit Euler: the velocity-dependent
tissue forces (tanh stick/slip, cutting damping) are stiff at dt = 0.2 ms, so their
velocity derivative goes on the left-hand side, which keeps every step stable.
"""

from __future__ import annotations

import math

import numpy as np

from backend.config import Settings
from backend.plant.operator import CyclingOperator
from backend.plant.tissue import LayeredTissue
from backend.types import Command, Reading

_NOISE_BLOCK = 8192


class SimPlant:
    """Plant protocol implementation for the simulated device (deterministic per seed)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.device = settings.device
        self.hand = settings.hand
        self.tissue = LayeredTissue(settings.tissue)
        self.operator = CyclingOperator(settings.operator)
        self.reading = Reading()
        self._rng = np.random.default_rng(settings.loop.seed)
        self._noise: list[float] = []
        self._noise_i = 0
        self.reset(seed=settings.loop.seed)

    def reset(self, *, seed: int | None = None) -> Reading:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._noise = []
        self._noise_i = 0
        self.tissue.reset()
        self.operator.reset()
        self.x_m = self.settings.operator.start_pos_m
        self.v_mps = 0.0
        self._enc_prev_m = self._quantise(self.x_m)
        self._vel_filt_mps = 0.0
        r = self.reading
        r.seq = 0
        r.t_s = 0.0
        self._fill(r, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        return r

    def close(self) -> None:
        pass

    def _quantise(self, x_m: float) -> float:
        q = self.device.encoder_resolution_m
        return math.floor(x_m / q + 0.5) * q

    def _gauss(self) -> float:
        if self._noise_i >= len(self._noise):
            self._noise = self._rng.standard_normal(_NOISE_BLOCK).tolist()
            self._noise_i = 0
        g = self._noise[self._noise_i]
        self._noise_i += 1
        return g

    def step(self, command: Command, dt_s: float) -> Reading:
        dev = self.device
        hand = self.hand
        xi, vi = self.operator.update(dt_s)
        fa = command.force_n
        if not math.isfinite(fa):
            fa = 0.0  # a non-finite command never reaches the motor
        fa = min(max(fa, -dev.max_force_n), dev.max_force_n)

        x, v = self.x_m, self.v_mps
        depth = x - self.settings.tissue.surface_pos_m
        ft, dft, fs, dfs = self.tissue.forces(depth, v)
        fm = hand.stiffness_n_per_m * (xi - x) + hand.damping_n_s_per_m * (vi - v)
        m_tot = hand.mass_kg + dev.carriage_mass_kg
        b_lin = dev.carriage_damping_n_s_per_m + hand.damping_n_s_per_m + dft + dfs
        k_lin = hand.stiffness_n_per_m
        net = fm + fa - ft - fs - dev.carriage_damping_n_s_per_m * v
        # Linearly-implicit Euler on velocity (damping and spring on the left-hand side).
        a = (net - k_lin * v * dt_s) / (m_tot + (b_lin + k_lin * dt_s) * dt_s)
        v_new = v + a * dt_s
        self.x_m = x + v_new * dt_s
        self.v_mps = v_new
        fh = fm - hand.mass_kg * a  # force through the handle sensor

        r = self.reading
        r.seq += 1
        r.t_s += dt_s
        self._fill(r, ft, fs, fh, fa, dt_s, depth)
        return r

    def _fill(self, r: Reading, ft: float, fs: float, fh: float, fa: float, dt_s: float, depth: float) -> None:
        dev = self.device
        g = self._gauss
        tip = ft + dev.tip_noise_n * g()
        shaft = fs + dev.shaft_noise_n * g()
        hand = fh + dev.hand_noise_n * g()
        act = fa + dev.actuator_noise_n * g()
        fs_t, fs_o = dev.tip_full_scale_n, dev.other_full_scale_n
        r.tip_force_n = min(max(tip, -fs_t), fs_t)
        r.shaft_force_n = min(max(shaft, -fs_o), fs_o)
        r.hand_force_n = min(max(hand, -fs_o), fs_o)
        r.actuator_force_n = min(max(act, -fs_o), fs_o)
        enc = self._quantise(self.x_m)
        if dt_s > 0.0:
            raw_v = (enc - self._enc_prev_m) / dt_s
            # 1st-order low-pass at 10 Hz: at 2 mm/s the 10 um quantum arrives every 5 ms,
            # so raw differences are 50 mm/s spikes; 10 Hz keeps the ripple below ~0.3 mm/s.
            alpha = dt_s / (dt_s + 1.0 / (2.0 * math.pi * 10.0))
            self._vel_filt_mps += alpha * (raw_v - self._vel_filt_mps)
        self._enc_prev_m = enc
        r.pos_m = enc
        r.vel_mps = self._vel_filt_mps
        r.tip_depth_m = enc - self.settings.tissue.surface_pos_m
        r.applied_force_n = fa
        r.true_tip_force_n = ft
        r.true_friction_n = fs
        r.true_layer = self.tissue.layer_at(depth)
        r.true_membrane_state = self.tissue.membrane_state()
