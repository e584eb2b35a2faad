"""One full plant step (device physics + instruments) as one compiled call, and many of them in one loop.

`plant_step` is what SimPlant.step calls once per sample: device.step (bodies, beams, tissue
force law) then sensors.measure (noise drawn from the plant generator `rng`, saturation, encoder).
`run_steps` loops it in compiled code over a precomputed operator path, so nothing crosses
into Python per sample (offline trials, benchmarks); SimPlant.run wraps it and gives the
same readings as n calls of SimPlant.step for the same seed. The path must not depend on
what is felt (see `operator_path`).
"""

from __future__ import annotations

import math

import numpy as np

from backend._jit import njit
from backend.plant import device, sensors
from backend.plant.operator import OS_POS, OS_VEL, path_operator_step
from backend.types import (
    RD_ACT, RD_APPLIED, RD_DEPTH, RD_HAND, RD_LINK_OK, RD_POS, RD_SEQ, RD_SHAFT, RD_T, RD_TIP, RD_TOTAL,
    RD_TRUE_FRICTION, RD_TRUE_LAYER, RD_TRUE_MEMBRANE, RD_TRUE_PUNCTURES, RD_TRUE_TIP, RD_VEL,
)

_step = device.step
_measure = sensors.measure
_X_C = device.X_C
_M_TIP, _M_SHAFT, _M_TOTAL, _M_HAND, _M_ACT, _M_POS, _M_VEL, _M_DEPTH = (
    sensors.M_TIP, sensors.M_SHAFT, sensors.M_TOTAL, sensors.M_HAND, sensors.M_ACT, sensors.M_POS,
    sensors.M_VEL, sensors.M_DEPTH)
_O_TRUE_TIP, _O_TRUE_FRIC, _O_APPLIED, _O_LAYER, _O_MEMB, _O_NPUNCT = (
    device.O_TRUE_TIP, device.O_TRUE_FRIC, device.O_APPLIED, device.O_LAYER, device.O_MEMB, device.O_NPUNCT)


@njit(inline=True)
def plant_step(dp, ds, tp, ts, out, sp, ss, rng, meas, force_cmd_n, path_pos_m, path_vel_mps, dt_s):
    """device.step then sensors.measure: `out` gets the beam forces and truth, `meas` the readings."""
    _step(dp, ds, tp, ts, out, force_cmd_n, path_pos_m, path_vel_mps, dt_s)
    _measure(sp, ss, rng, ds[_X_C], out, dt_s, meas)


@njit(inline=True)
def fill_rd(meas, out, rd):
    """The readings (`meas`) and truth (`out`) of the last plant step into the reading array `rd` (types.RD_*)."""
    rd[RD_TIP] = meas[_M_TIP]
    rd[RD_SHAFT] = meas[_M_SHAFT]
    rd[RD_TOTAL] = meas[_M_TOTAL]
    rd[RD_HAND] = meas[_M_HAND]
    rd[RD_ACT] = meas[_M_ACT]
    rd[RD_POS] = meas[_M_POS]
    rd[RD_VEL] = meas[_M_VEL]
    rd[RD_DEPTH] = meas[_M_DEPTH]
    rd[RD_APPLIED] = out[_O_APPLIED]
    rd[RD_TRUE_TIP] = out[_O_TRUE_TIP]
    rd[RD_TRUE_FRICTION] = out[_O_TRUE_FRIC]
    rd[RD_TRUE_LAYER] = out[_O_LAYER]
    rd[RD_TRUE_MEMBRANE] = out[_O_MEMB]
    rd[RD_TRUE_PUNCTURES] = out[_O_NPUNCT]
    rd[RD_LINK_OK] = 1.0


@njit(inline=True)
def sim_step(dp, ds, tp, ts, out, sp, ss, rng, meas, rd, force_cmd_n, path_pos_m, path_vel_mps, dt_s):
    """One simulated plant step into the reading array `rd`: sequence and time advance by one sample.

    A non-finite actuator command never reaches the motor (it is applied as 0 N).
    """
    fa = force_cmd_n if force_cmd_n - force_cmd_n == 0.0 else 0.0
    plant_step(dp, ds, tp, ts, out, sp, ss, rng, meas, fa, path_pos_m, path_vel_mps, dt_s)
    rd[RD_SEQ] += 1.0
    rd[RD_T] += dt_s
    fill_rd(meas, out, rd)


@njit
def run_steps(dp, ds, tp, ts, out, sp, ss, rng, meas, force_cmd_n, path_pos_m, path_vel_mps, dt_s,
              meas_trace, out_trace):
    """Advance len(path_pos_m) plant steps; row i of meas_trace (n x N_MEAS) / out_trace (n x N_OUT) after step i."""
    for i in range(path_pos_m.shape[0]):
        plant_step(dp, ds, tp, ts, out, sp, ss, rng, meas, force_cmd_n, path_pos_m[i], path_vel_mps[i], dt_s)
        for j in range(meas.shape[0]):
            meas_trace[i, j] = meas[j]
        for j in range(out.shape[0]):
            out_trace[i, j] = out[j]


FEEDBACK_FREE_POLICIES = ("cycle", "constant", "move-pause-move", "stage")


@njit
def _path(op_p, op_s, dt_s, pos, vel):
    for i in range(pos.shape[0]):
        path_operator_step(op_p, op_s, math.nan, 0.0, dt_s)
        pos[i] = op_s[OS_POS]
        vel[i] = op_s[OS_VEL]


def operator_path(operator, n: int, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The next n (position m, velocity m/s) of an operator policy that ignores what it feels.

    Steps the policy's own arrays (advancing it) with the function SimPlant.step uses, so
    the path is bit-identical to what it would ask for. Raises ValueError for policies that
    react to the plant (stop-after-puncture, virtual) and for manual.
    """
    policy = operator.cfg.policy
    if policy not in FEEDBACK_FREE_POLICIES:
        raise ValueError(f"operator.policy: {policy!r} reacts to the plant; run it step by step (SimPlant.step)")
    pos, vel = np.empty(n), np.empty(n)
    _path(operator.p, operator.s, dt_s, pos, vel)
    return pos, vel
