"""One full plant step (device physics + instruments) as one compiled call, and many of them in one loop.

`plant_step` is what SimPlant.step calls once per sample: device.step (bodies, beams, tissue
force law) then sensors.measure (noise from the pre-drawn stream, saturation, encoder).
`run_steps` loops it in compiled code over a precomputed operator path, so nothing crosses
into Python per sample (offline trials, benchmarks); SimPlant.run wraps it and gives the
same readings as n calls of SimPlant.step for the same seed. The path must not depend on
what is felt (see `operator_path`).
"""

from __future__ import annotations

import numpy as np

from backend.plant import device, sensors
from backend.plant._jit import njit

_step = device.step
_measure = sensors.measure
_X_C = device.X_C


@njit
def plant_step(dp, ds, tp, ts, out, sp, ss, noise, meas, force_cmd_n, path_pos_m, path_vel_mps, dt_s):
    """device.step then sensors.measure: `out` gets the beam forces and truth, `meas` the readings."""
    _step(dp, ds, tp, ts, out, force_cmd_n, path_pos_m, path_vel_mps, dt_s)
    _measure(sp, ss, noise, ds[_X_C], out, dt_s, meas)


@njit
def run_steps(dp, ds, tp, ts, out, sp, ss, noise, meas, force_cmd_n, path_pos_m, path_vel_mps, dt_s,
              meas_trace, out_trace):
    """Advance len(path_pos_m) plant steps; row i of meas_trace (n x N_MEAS) / out_trace (n x N_OUT) after step i."""
    for i in range(path_pos_m.shape[0]):
        plant_step(dp, ds, tp, ts, out, sp, ss, noise, meas, force_cmd_n, path_pos_m[i], path_vel_mps[i], dt_s)
        meas_trace[i, :] = meas
        out_trace[i, :] = out


FEEDBACK_FREE_POLICIES = ("cycle", "constant", "move-pause-move", "stage")


def operator_path(operator, n: int, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The next n (position m, velocity m/s) of an operator policy that ignores what it feels.

    Runs the policy object itself (advancing it), so the path is bit-identical to what
    SimPlant.step would ask for. Raises ValueError for stop-after-puncture and manual.
    """
    policy = operator.cfg.policy
    if policy not in FEEDBACK_FREE_POLICIES:
        raise ValueError(f"operator.policy: {policy!r} reacts to the plant; run it step by step (SimPlant.step)")
    pos, vel = np.empty(n), np.empty(n)
    update = operator.update
    for i in range(n):
        pos[i], vel[i] = update(dt_s)
    return pos, vel
