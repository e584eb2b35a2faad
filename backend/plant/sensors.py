"""What the instruments make of the beam forces: calibration noise, full-scale saturation, the 0.01 mm encoder and its velocity.

One flat-array function (numba-compiled when available, plain Python otherwise) used both by
the live SimPlant.step and by the compiled multi-step loop in plant/batch.py, so both give
the same readings for the same seed. Noise: standard normals drawn in the step from the
plant's generator state (plant/noise.py), in a fixed order per sample: tip, shaft, hand,
actuator (coaxial) or total, hand, actuator (conventional needle: one base sensor, tip/shaft NaN).
"""

from __future__ import annotations

import math

import numpy as np

from backend.config import DeviceConfig, TissueConfig
from backend.plant import device
from backend.plant.noise import standard_normal
from backend._jit import njit

# Sensor parameters (sp[...]): RMSE noise N, full scales N, encoder quantum m, flags.
P_TIP_NOISE, P_SHAFT_NOISE, P_HAND_NOISE, P_ACT_NOISE, P_FS_TIP, P_FS_OTHER, P_Q, P_COAX, P_SURF, P_VEL_FC = range(10)
N_SP = 10
# Sensor state (ss[...]): previous encoder position m, filtered velocity m/s.
S_ENC_PREV, S_VEL = 0, 1
N_SS = 2
# Measurements (meas[...]), what the Reading reports.
M_TIP, M_SHAFT, M_TOTAL, M_HAND, M_ACT, M_POS, M_VEL, M_DEPTH = range(8)
N_MEAS = 8
# Velocity low-pass corner (Hz): at 2 mm/s the 10 um quantum arrives every 5 ms, so raw
# differences are 50 mm/s spikes; 10 Hz keeps the ripple below ~0.3 mm/s.
VEL_FILTER_HZ = 10.0


def pack_sensors(dev: DeviceConfig, tissue: TissueConfig) -> np.ndarray:
    """Flatten the sensors' noise, full scales and encoder into `sp` (SI units)."""
    sp = np.zeros(N_SP)
    sp[P_TIP_NOISE], sp[P_SHAFT_NOISE] = dev.tip_noise_n, dev.shaft_noise_n
    sp[P_HAND_NOISE], sp[P_ACT_NOISE] = dev.hand_noise_n, dev.actuator_noise_n
    sp[P_FS_TIP], sp[P_FS_OTHER] = dev.tip_full_scale_n, dev.other_full_scale_n
    sp[P_Q] = dev.encoder_resolution_m
    sp[P_COAX] = 1.0 if dev.needle == "coaxial" else 0.0
    sp[P_SURF] = tissue.surface_pos_m
    sp[P_VEL_FC] = VEL_FILTER_HZ
    return sp


@njit
def quantise(x_m, q_m):
    """The encoder's reading of position x_m (m) with quantum q_m (m): nearest step."""
    return math.floor(x_m / q_m + 0.5) * q_m


@njit
def _clip(x, lim):
    return min(max(x, -lim), lim)


@njit
def measure(sp, ss, rng, carriage_pos_m, out, dt_s, meas):
    """Fill `meas` from the beam forces in `out` (plant/device.py) and the carriage position (m).

    Draws 4 standard normals (coaxial) or 3 (conventional) from the generator state `rng` (plant/noise.py).
    dt_s = 0 (a reset) restarts the encoder velocity instead of updating it.
    """
    fs_t, fs_o = sp[P_FS_TIP], sp[P_FS_OTHER]
    tip = out[device.O_TIP]
    if sp[P_COAX] > 0.5:
        t = _clip(tip + sp[P_TIP_NOISE] * standard_normal(rng), fs_t)
        s = _clip(out[device.O_SHAFT] + sp[P_SHAFT_NOISE] * standard_normal(rng), fs_o)
        meas[M_TIP], meas[M_SHAFT], meas[M_TOTAL] = t, s, t + s
    else:  # one base sensor (a shaft-class beam) measures the total force
        meas[M_TIP], meas[M_SHAFT] = math.nan, math.nan
        meas[M_TOTAL] = _clip(tip + sp[P_SHAFT_NOISE] * standard_normal(rng), fs_o)
    meas[M_HAND] = _clip(out[device.O_HAND] + sp[P_HAND_NOISE] * standard_normal(rng), fs_o)
    meas[M_ACT] = _clip(out[device.O_ACT] + sp[P_ACT_NOISE] * standard_normal(rng), fs_o)
    enc = quantise(carriage_pos_m, sp[P_Q])
    if dt_s > 0.0:
        raw_v = (enc - ss[S_ENC_PREV]) / dt_s
        a = dt_s / (dt_s + 1.0 / (2.0 * math.pi * sp[P_VEL_FC]))  # 1st-order low-pass
        ss[S_VEL] += a * (raw_v - ss[S_VEL])
    else:
        ss[S_VEL] = 0.0
    ss[S_ENC_PREV] = enc
    meas[M_POS] = enc
    meas[M_VEL] = ss[S_VEL]
    meas[M_DEPTH] = enc - sp[P_SURF]
