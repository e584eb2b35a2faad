"""The seed 001 device as bodies and springs: carriage, four sensor beams, needle(s), hand, motor.

Topology (a star around the carriage, seed 001 Fig. 4): each force sensor is a flexure
beam, i.e. a spring `k` with light damping between the carriage and a small moving body:
  tip sensor      -> inner needle (tip force acts here; the only needle if conventional)
  shaft sensor    -> outer needle (shaft friction acts here)
  hand sensor     -> handle + operator hand (hand mass-spring-damper to the intended path)
  actuator sensor -> cable/motor output (motor force with a torque-speed line, back-EMF)
A sensor reads `k * deflection`. In stage mode (seed 000's motorised stage) the carriage
follows the operator's path exactly and the actuator command is not applied.

Integration at fixed dt (5 kHz), `step` below: symplectic (semi-implicit) Euler — velocities
from the forces at the current positions, then positions from the new velocities — with
every body's own velocity-dependent terms (sensor damping, motor back-EMF, cutting,
the hand damper and spring, sticking friction) on the left-hand side. Why it is stable:
for the undamped linear part symplectic Euler is stable iff every mode has
`omega*dt < 2` (it conserves a modified energy); the stiffest mode here (shaft sensor +
sticking tissue on a 10 g needle) has omega*dt ~ 0.7 at dt = 0.2 ms. Implicit
non-negative damping only removes energy. `tests/unit/test_plant_device.py` checks the
spectral radius of the step's Jacobian is <= 1 for every preset, in air and sticking in tissue.
"""

from __future__ import annotations

import math

import numpy as np

from backend.config import DeviceConfig, HandConfig, OperatorConfig, TissueConfig
from backend._jit import njit
from backend.plant.tissue import friction_step, layer_at, membrane_state, tip_force, update_state
from backend.plant.tissue import S_NFIB, S_NPUNCT



# Device parameters (dp[...]).
D_MC, D_BC, D_MT, D_KT, D_CT, D_MS, D_KS, D_CS, D_MH, D_KH, D_CH = 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10
D_MA, D_KA, D_CA, D_BM, D_FMAX, D_VNL, D_STROKE, D_HK, D_HB, D_COAX, D_SURF, D_STAGE = (
    11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22)
N_DP = 23
# Body state (ds[...]): positions and velocities, m and m/s.
X_C, V_C, X_T, V_T, X_S, V_S, X_H, V_H, X_A, V_A = 0, 1, 2, 3, 4, 5, 6, 7, 8, 9
N_DS = 10
# Outputs (out[...]).
O_TIP, O_SHAFT, O_HAND, O_ACT, O_TRUE_TIP, O_TRUE_FRIC, O_APPLIED, O_LAYER, O_MEMB, O_NPUNCT, O_NFIB = range(11)
N_OUT = 11


def pack_device(dev: DeviceConfig, hand: HandConfig, tissue: TissueConfig, op: OperatorConfig) -> np.ndarray:
    """Flatten the device, hand and mode into `dp` (SI units)."""
    dp = np.zeros(N_DP)
    z = dev.sensor_damping_ratio
    stage = op.policy == "stage"

    def beam(k: float, m: float) -> tuple[float, float, float]:
        return m, k, 2.0 * z * math.sqrt(k * m)

    dp[D_MC], dp[D_BC] = dev.carriage_mass_kg, dev.carriage_damping_n_s_per_m
    dp[D_MT], dp[D_KT], dp[D_CT] = beam(dev.tip_sensor_stiffness_n_per_m, dev.tip_sensor_mass_kg)
    dp[D_MS], dp[D_KS], dp[D_CS] = beam(dev.shaft_sensor_stiffness_n_per_m, dev.shaft_sensor_mass_kg)
    m_h = dev.handle_mass_kg + (0.0 if stage else hand.mass_kg)
    dp[D_MH], dp[D_KH], dp[D_CH] = beam(dev.hand_sensor_stiffness_n_per_m, m_h)
    dp[D_MA], dp[D_KA], dp[D_CA] = beam(dev.actuator_sensor_stiffness_n_per_m, dev.actuator_mass_kg)
    dp[D_BM], dp[D_FMAX], dp[D_VNL] = dev.motor_damping_n_s_per_m, dev.max_force_n, dev.motor_no_load_vel_mps
    dp[D_STROKE] = dev.stroke_m
    dp[D_HK] = 0.0 if stage else hand.stiffness_n_per_m
    dp[D_HB] = 0.0 if stage else hand.damping_n_s_per_m
    dp[D_COAX] = 1.0 if dev.needle == "coaxial" else 0.0
    dp[D_SURF] = tissue.surface_pos_m
    dp[D_STAGE] = 1.0 if stage else 0.0
    return dp


def new_state(pos_m: float) -> np.ndarray:
    """Every body at `pos_m`, at rest, springs relaxed."""
    ds = np.zeros(N_DS)
    ds[X_C] = ds[X_T] = ds[X_S] = ds[X_H] = ds[X_A] = pos_m
    return ds


@njit
def step(dp, ds, tp, ts, out, force_cmd_n, path_pos_m, path_vel_mps, dt_s):
    """Advance the device + tissue by dt_s under an actuator command (N) and the operator's path.

    path_pos_m / path_vel_mps: the intended hand position/velocity (hand modes) or the stage's
    carriage position/velocity (stage mode). Writes sensor-beam forces and ground truth to `out`.
    """
    xc, vc, xt, vt, xs, vs = ds[X_C], ds[V_C], ds[X_T], ds[V_T], ds[X_S], ds[V_S]
    xh, vh, xa, va = ds[X_H], ds[V_H], ds[X_A], ds[V_A]
    dt = dt_s
    coax = dp[D_COAX] > 0.5
    depth = xt - dp[D_SURF]

    # Inner needle (tip sensor beam): tissue tip force, cutting damping implicit.
    f_el, f_cut, dcut = tip_force(tp, ts, depth, vt)
    kt, ct, mt = dp[D_KT], dp[D_CT], dp[D_MT]
    mom = mt * vt + dt * (kt * (xc - xt) + ct * vc - f_el - f_cut + dcut * vt)
    inert = mt + dt * (ct + dcut)
    ks, cs, ms = dp[D_KS], dp[D_CS], dp[D_MS]
    if coax:
        vt_n = mom / inert
        vs_n, f_fr = friction_step(tp, ts, depth, ms * vs + dt * (ks * (xc - xs) + cs * vc), ms + dt * cs, dt)
    else:  # one needle carries tip force and friction through one base sensor
        vt_n, f_fr = friction_step(tp, ts, depth, mom, inert, dt)  # packed with tip_to_shaft 0
        vs_n = vc
    # Handle + hand: hand spring and damper towards the intended path, implicit.
    kh, ch, mh, hk, hb = dp[D_KH], dp[D_CH], dp[D_MH], dp[D_HK], dp[D_HB]
    vh_n = (mh * vh + dt * (kh * (xc - xh) + ch * vc + hk * (path_pos_m - xh) + hb * path_vel_mps)) / (
        mh + dt * (ch + hb + hk * dt))
    # Motor: +-F_max, no drive force beyond the no-load speed (torque-speed line), back-EMF.
    fa = force_cmd_n
    fmax = dp[D_FMAX]
    if fa > fmax:
        fa = fmax
    elif fa < -fmax:
        fa = -fmax
    if fa * va > 0.0:
        lim = fmax * max(0.0, 1.0 - abs(va) / dp[D_VNL])
        if abs(fa) > lim:
            fa = math.copysign(lim, fa)
    stage = dp[D_STAGE] > 0.5
    if stage:
        fa = 0.0
    ka, ca, ma = dp[D_KA], dp[D_CA], dp[D_MA]
    va_n = (ma * va + dt * (ka * (xc - xa) + ca * vc + fa)) / (ma + dt * (ca + dp[D_BM]))
    # Carriage: the beams' reactions (equal and opposite to what the bodies just received).
    if stage:
        vc_n = path_vel_mps
        xc_n = path_pos_m
    else:
        pull = (kt * (xt - xc) + ct * (vt_n - vc) + kh * (xh - xc) + ch * (vh_n - vc)
                + ka * (xa - xc) + ca * (va_n - vc))
        if coax:
            pull += ks * (xs - xc) + cs * (vs_n - vc)
        vc_n = (dp[D_MC] * vc + dt * pull) / (dp[D_MC] + dt * dp[D_BC])
        xc_n = xc + dt * vc_n
        if xc_n > dp[D_STROKE]:  # inelastic end stops
            xc_n, vc_n = dp[D_STROKE], min(vc_n, 0.0)
        elif xc_n < 0.0:
            xc_n, vc_n = 0.0, max(vc_n, 0.0)
    xt_n = xt + dt * vt_n
    xh_n = xh + dt * vh_n
    xa_n = xa + dt * va_n
    if coax:
        xs_n = xs + dt * vs_n
    else:
        xs_n, vs_n = xc_n, vc_n
    ds[X_C], ds[V_C], ds[X_T], ds[V_T], ds[X_S], ds[V_S] = xc_n, vc_n, xt_n, vt_n, xs_n, vs_n
    ds[X_H], ds[V_H], ds[X_A], ds[V_A] = xh_n, vh_n, xa_n, va_n

    out[O_TIP] = kt * (xc_n - xt_n)
    out[O_SHAFT] = ks * (xc_n - xs_n) if coax else 0.0
    out[O_HAND] = kh * (xh_n - xc_n)
    out[O_ACT] = ka * (xa_n - xc_n)
    out[O_TRUE_TIP] = f_el + f_cut + dcut * (vt_n - vt)
    out[O_TRUE_FRIC] = f_fr
    out[O_APPLIED] = fa
    new_depth = xt_n - dp[D_SURF]
    update_state(tp, ts, new_depth, dt)
    out[O_LAYER] = layer_at(tp, new_depth)
    out[O_MEMB] = membrane_state(tp, ts)
    out[O_NPUNCT] = ts[S_NPUNCT]
    out[O_NFIB] = ts[S_NFIB]


def shaft_offset_m(dev: DeviceConfig) -> float:
    """Tip-to-friction distance: the outer shaft starts 5 mm behind a coaxial tip; a conventional needle's at the tip."""
    return dev.tip_to_shaft_m if dev.needle == "coaxial" else 0.0
