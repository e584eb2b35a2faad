"""Needle-tissue force law along the insertion axis: layer fronts, cutting, shaft friction, fibres.

Pure code over flat float64 arrays (`tp` parameters from `pack_tissue`, `ts` state from
`new_state`) so the same functions run compiled by numba or as plain Python. No clock, no
I/O; every function takes `dt_s`. Forces are positive when they resist insertion (+x).

- Fronts (a layer's near face): indentation `u` ahead of the tip gives `k1*u + k2*u**2`
  (phase I of seed 000: force grows faster than linearly while the surface deforms) until
  the rupture force; fronts rupture in order. After a rupture the tip travels the layer's
  `rupture_gap_m` through the tear before cutting resumes (the tip-force drop at puncture).
- Cutting (seed 000 eq. 2, `f_tip = s*xdot`, plus a constant): `(f_c + s*v)*tanh(v/v_slip)`
  at the cutting front while advancing, with its velocity derivative for the implicit step.
- Shaft friction (seed 000 eq. 2, `f = mu*P*d*pi*x`): per layer, `friction_n_per_m` times the
  outer-shaft length in contact with that (cut) layer. Each layer's friction is an
  elasto-plastic element: while sticking the tissue deforms elastically with the shaft
  (stiffness = sliding force / `presliding_m`) and relaxes (Maxwell, `friction_relax_s`);
  it slips at the Karnopp/Stribeck limit `F_c*(1 + (r_s - 1)*exp(-|v|/v_str))`, so a stopped
  needle keeps (and slowly loses) its friction, and breakaway exceeds sliding friction.
- A torn membrane grips the outer needle (`shaft_grip_n`, seed 001 Fig. 7b) through its own
  stiffer element that relaxes quickly when the needle stops.
- Fibre bundles (seed 000 Fig. 5, phase II peaks): stretched by the passing needle and
  dragged along the shaft, `k_f*(depth - pos)` until they rupture.
- Phase III (seed 000 Fig. 6): after the tip exits the far side the friction limit falls
  by `exit_fall_fraction` then recovers `exit_rise_fraction` (tissue relaxation).
"""

from __future__ import annotations

import math

import numpy as np

from backend.config import TissueConfig
from backend._jit import njit

INTACT, TENTING, RUPTURED = 0, 1, 2
LAYER_AIR, LAYER_BEYOND = -1, -2  # true_layer codes in front of / behind the block

# Global tissue parameters (tp[...]).
T_TIP_TO_SHAFT, T_VSLIP, T_STATIC, T_VSTRIB, T_ZPRE, T_ZGRIP = 0, 1, 2, 3, 4, 5
T_EXF, T_EXF_S, T_EXR, T_EXR_S, T_NL, T_NF, T_THICK = 6, 7, 8, 9, 10, 11, 12
T_LAYERS = 16
# Layer table columns.
L_START, L_END, L_K1, L_K2, L_RUP, L_GAP, L_FCUT, L_S = 0, 1, 2, 3, 4, 5, 6, 7
L_FRIC, L_RELAX, L_GRIP, L_GRIP_RELAX, L_MEMB, L_FDAMP = 8, 9, 10, 11, 12, 13
LW = 14
FW = 3  # fibre table: position, stiffness, rupture force
F_POS, F_K, F_RUP = 0, 1, 2

# State (ts[...]).
S_FRONT, S_TENT, S_CUT, S_GAP_END, S_EXIT_T, S_NPUNCT, S_NFIB, S_DECAY_DT = 0, 1, 2, 3, 4, 5, 6, 7
S_ELEM = 8  # then per layer: bulk friction (N), grip friction (N); then per fibre: state;
# then the friction step's working values (see `_work`), one column each per element: its
# relaxation factor exp(-dt/tau) for dt = ts[S_DECAY_DT] (0: not computed yet), and this step's
# sliding force before the Stribeck factor (N), sticking stiffness (N/m) and relaxed force (N).
W_DECAY, W_FC, W_KG, W_F0 = 0, 1, 2, 3  # work columns


def pack_tissue(cfg: TissueConfig, tip_to_shaft_m: float) -> np.ndarray:
    """Flatten a validated TissueConfig (and the needle's tip-to-shaft distance, m) into `tp`."""
    layers = cfg.stack()
    fibres: list[tuple[float, float, float]] = []
    top = 0.0
    rows = []
    for lay in layers:
        start, end = top, top + lay.thickness_m
        rows.append((start, end, lay.front_stiffness_n_per_m, lay.front_stiffening_n_per_m2, lay.rupture_force_n,
                     lay.rupture_gap_m, lay.cutting_force_n, lay.cutting_damping_n_s_per_m, lay.friction_n_per_m,
                     lay.friction_relax_s, lay.shaft_grip_n, lay.grip_relax_s, 1.0 if lay.membrane else 0.0,
                     lay.front_damping_n_s_per_m))
        if lay.fibre_spacing_m > 0.0:
            pos = start + 0.5 * lay.fibre_spacing_m
            while pos < end:
                fibres.append((pos, lay.fibre_stiffness_n_per_m, lay.fibre_rupture_force_n))
                pos += lay.fibre_spacing_m
        top = end
    tp = np.zeros(T_LAYERS + LW * len(rows) + FW * len(fibres))
    tp[T_TIP_TO_SHAFT] = tip_to_shaft_m
    tp[T_VSLIP] = cfg.cutting_slip_vel_mps
    tp[T_STATIC] = cfg.static_friction_ratio
    tp[T_VSTRIB] = cfg.stribeck_vel_mps
    tp[T_ZPRE] = cfg.presliding_m
    tp[T_ZGRIP] = cfg.grip_presliding_m
    tp[T_EXF], tp[T_EXF_S] = cfg.exit_fall_fraction, cfg.exit_fall_s
    tp[T_EXR], tp[T_EXR_S] = cfg.exit_rise_fraction, cfg.exit_rise_s
    tp[T_NL], tp[T_NF], tp[T_THICK] = len(rows), len(fibres), top
    if rows:
        tp[T_LAYERS:T_LAYERS + LW * len(rows)] = np.asarray(rows, dtype=np.float64).ravel()
    if fibres:
        tp[T_LAYERS + LW * len(rows):] = np.asarray(fibres, dtype=np.float64).ravel()
    return tp


def new_state(tp: np.ndarray) -> np.ndarray:
    ne = 2 * int(tp[T_NL])
    ts = np.zeros(S_ELEM + ne + int(tp[T_NF]) + 4 * ne)
    reset_state(tp, ts)
    return ts


@njit
def _work(tp, col):
    """Index in ts of the friction step's working column `col` (W_*) for element 0."""
    ne = 2 * int(tp[T_NL])
    return S_ELEM + ne + int(tp[T_NF]) + col * ne


@njit
def reset_state(tp, ts):
    """An intact phantom: no front ruptured, nothing cut, no friction held."""
    ts[:] = 0.0
    ts[S_CUT] = -1.0
    ts[S_EXIT_T] = -1.0


@njit
def _lay(tp, j, col):
    return tp[T_LAYERS + LW * j + col]


@njit
def layer_at(tp, depth_m):
    """Index of the layer holding `depth_m` (undeformed coordinates); -1 in air, -2 behind the block."""
    if depth_m <= 0.0:
        return LAYER_AIR
    nl = int(tp[T_NL])
    for j in range(nl):
        if depth_m < _lay(tp, j, L_END):
            return j
    return LAYER_BEYOND


@njit
def tip_force(tp, ts, depth_m, vel_mps):
    """Tissue force on the inner needle tip: (elastic front force N, rate-dependent force N — cutting,
    plus a tenting front's damping — and its d/d v, N s/m).

    depth_m: tip below the undeformed surface (negative in air); vel_mps: tip velocity. Pure read.
    """
    if depth_m <= 0.0:
        return 0.0, 0.0, 0.0
    nl = int(tp[T_NL])
    k = int(ts[S_FRONT])
    f_el = 0.0
    c_front = 0.0  # Kelvin-Voigt damping of a tenting front (N s/m), advancing only
    if k < nl:
        u = depth_m - _lay(tp, k, L_START)
        if u > 0.0 and _lay(tp, k, L_RUP) > 0.0:
            f_el = (_lay(tp, k, L_K1) + _lay(tp, k, L_K2) * u) * u
            if vel_mps > 0.0:
                c_front = _lay(tp, k, L_FDAMP)
    if k == 0 or vel_mps <= 0.0 or depth_m >= tp[T_THICK]:
        return f_el, c_front * vel_mps, c_front
    if f_el > 0.0:  # tenting an inner front: the tissue around the tip still resists cutting
        cut, dcut = _cutting(tp, k - 1, vel_mps)
        return f_el, cut + c_front * vel_mps, dcut + c_front
    if depth_m < ts[S_CUT] - 1e-6 or depth_m < ts[S_GAP_END]:
        return f_el, 0.0, 0.0  # inside the cut channel or crossing the tear: nothing to cut
    j = layer_at(tp, depth_m)
    if j < 0 or j >= k:
        j = k - 1
    cut, dcut = _cutting(tp, j, vel_mps)
    return f_el, cut, dcut


@njit
def _tanh(x):
    """tanh(x) within a few ulp. From |x| = 0.5 on from one exp (no cancellation there): libm's
    tanh, via expm1, cost a tenth of the whole plant step while the needle cuts."""
    a = abs(x)
    if a < 0.5:
        return math.tanh(x)
    e = math.exp(-2.0 * a)
    return math.copysign((1.0 - e) / (1.0 + e), x)


@njit
def _cutting(tp, j, vel_mps):
    """Layer j's cutting force `(f_c + s*v)*tanh(v/v_slip)` (N) and its derivative in v (N s/m)."""
    vs = tp[T_VSLIP]
    th = _tanh(vel_mps / vs)
    s = _lay(tp, j, L_S)
    base = _lay(tp, j, L_FCUT) + s * vel_mps
    return base * th, s * th + base * (1.0 - th * th) / vs


@njit
def _exit_factor(tp, ts):
    t = ts[S_EXIT_T]
    if t < 0.0:
        return 1.0
    return (1.0 - tp[T_EXF] * (1.0 - math.exp(-t / tp[T_EXF_S]))
            + tp[T_EXR] * (1.0 - math.exp(-t / tp[T_EXR_S])))


@njit
def _element(tp, ts, e, depth_m, shaft_m, exit_f):
    """(sliding limit before the Stribeck factor N, sticking stiffness N/m, in contact) of friction element e."""
    j = e // 2
    start = _lay(tp, j, L_START)
    if e % 2 == 0:
        contact = min(shaft_m, _lay(tp, j, L_END)) - start
        if contact <= 0.0:
            return 0.0, 0.0, False
        fc = _lay(tp, j, L_FRIC) * contact * exit_f
        return fc, fc / tp[T_ZPRE], True
    grip = _lay(tp, j, L_GRIP)
    if grip <= 0.0 or depth_m <= start:
        return 0.0, 0.0, False
    return grip, grip / tp[T_ZGRIP], True


@njit
def _decays(tp, ts, dt_s):
    """Fill the relaxation factors exp(-dt/tau) of every element for this dt (once per dt, not per step)."""
    nl = int(tp[T_NL])
    w = _work(tp, W_DECAY)
    for j in range(nl):
        ts[w + 2 * j] = math.exp(-dt_s / _lay(tp, j, L_RELAX))
        ts[w + 2 * j + 1] = math.exp(-dt_s / _lay(tp, j, L_GRIP_RELAX))
    ts[S_DECAY_DT] = dt_s


@njit
def _stribeck(tp, v_mps):
    """Karnopp/Stribeck factor on the sliding force at shaft velocity v (1 when sliding fast, r_s at rest)."""
    ex = 1.0 if v_mps == 0.0 else math.exp(-abs(v_mps) / tp[T_VSTRIB])
    return 1.0 + (tp[T_STATIC] - 1.0) * ex


@njit
def fibre_force(tp, ts, depth_m):
    """Pull of the intact fibre bundles the tip has passed (N, resists insertion)."""
    nl, nf = int(tp[T_NL]), int(tp[T_NF])
    base = T_LAYERS + LW * nl
    f = 0.0
    for i in range(nf):
        if ts[S_ELEM + 2 * nl + i] == 0.0:
            stretch = depth_m - tp[base + FW * i + F_POS]
            if stretch > 0.0:
                f += tp[base + FW * i + F_K] * stretch
    return f


@njit
def friction_step(tp, ts, depth_m, momentum, inertia, dt_s):
    """Advance the shaft friction elements and return (new shaft velocity m/s, friction N).

    The outer shaft obeys `inertia*v' = momentum - dt*F_friction(v')` where `momentum` and
    `inertia` carry its mass, sensor spring and damping (plant/device.py). Sticking
    elements are implicit in v' (their stiffness appears as dt^2*k on the left-hand side);
    elements whose trial force exceeds the slip limit slide at the limit (Karnopp).
    Only the layers whose front has ruptured hold friction; the others' elements are zero.
    """
    nl = int(tp[T_NL])
    if ts[S_DECAY_DT] != dt_s:
        _decays(tp, ts, dt_s)
    shaft_m = depth_m - tp[T_TIP_TO_SHAFT]
    exit_f = _exit_factor(tp, ts)
    f_fib = fibre_force(tp, ts, depth_m)
    ne = 2 * min(int(ts[S_FRONT]), nl)
    wd, wfc, wkg, wf0 = _work(tp, W_DECAY), _work(tp, W_FC), _work(tp, W_KG), _work(tp, W_F0)
    for e in range(ne):  # this step's limits, stiffnesses and relaxed forces, the same in every pass
        fc, kg, on = _element(tp, ts, e, depth_m, shaft_m, exit_f)
        ts[wfc + e] = fc
        ts[wkg + e] = kg
        ts[wf0 + e] = ts[S_ELEM + e] * ts[wd + e] if on else 0.0  # out of contact: no force held
    # Pass 1: every element sticks.
    v_guess = 0.0
    for it in range(3):
        strib = _stribeck(tp, v_guess)
        rhs = momentum - dt_s * f_fib
        lhs = inertia
        for e in range(ne):
            lim, kg, f0 = ts[wfc + e] * strib, ts[wkg + e], ts[wf0 + e]
            if it > 0 and abs(f0 + kg * dt_s * v_guess) > lim:
                rhs -= dt_s * math.copysign(lim, f0 + kg * dt_s * v_guess)  # slipping at the limit
            else:
                rhs -= dt_s * f0
                lhs += dt_s * dt_s * kg
        v_new = rhs / lhs
        if it > 0 and abs(v_new - v_guess) <= 1e-12:
            break
        v_guess = v_new
    strib = _stribeck(tp, v_new)
    total = f_fib
    for e in range(ne):
        lim = ts[wfc + e] * strib
        f = ts[wf0 + e] + ts[wkg + e] * dt_s * v_new
        if f > lim:
            f = lim
        elif f < -lim:
            f = -lim
        ts[S_ELEM + e] = f
        total += f
    return v_new, total


@njit
def update_state(tp, ts, depth_m, dt_s):
    """After the bodies moved: rupture fronts and fibres, advance the cutting front and the exit clock."""
    nl, nf = int(tp[T_NL]), int(tp[T_NF])
    k = int(ts[S_FRONT])
    if depth_m < 0.0 and (k > 0 or ts[S_TENT] > 0.0) and depth_m - tp[T_TIP_TO_SHAFT] < 0.0:
        reset_state(tp, ts)  # withdrawn: the next insertion meets an intact phantom
        return
    tent = 0.0
    while k < nl:
        u = depth_m - _lay(tp, k, L_START)
        if u <= 0.0:
            break
        rup = _lay(tp, k, L_RUP)
        if rup > 0.0:
            if (_lay(tp, k, L_K1) + _lay(tp, k, L_K2) * u) * u < rup:
                tent = 1.0
                break
            ts[S_NPUNCT] += 1.0
            ts[S_GAP_END] = depth_m + _lay(tp, k, L_GAP)
            ts[S_CUT] = depth_m
        k += 1
    ts[S_FRONT] = k
    ts[S_TENT] = tent
    if tent == 0.0 and k > 0 and depth_m > ts[S_CUT]:
        ts[S_CUT] = depth_m
    if ts[S_EXIT_T] >= 0.0:
        ts[S_EXIT_T] += dt_s
    elif k >= nl and depth_m >= tp[T_THICK]:
        ts[S_EXIT_T] = 0.0
    base = T_LAYERS + LW * nl
    for i in range(nf):
        if ts[S_ELEM + 2 * nl + i] == 0.0:
            stretch = depth_m - tp[base + FW * i + F_POS]
            if stretch > 0.0 and tp[base + FW * i + F_K] * stretch >= tp[base + FW * i + F_RUP]:
                ts[S_ELEM + 2 * nl + i] = 1.0
                ts[S_NFIB] += 1.0


@njit
def membrane_state(tp, ts):
    """Largest state over membrane layers: 0 intact/not reached, 1 tenting, 2 ruptured."""
    nl = int(tp[T_NL])
    k = int(ts[S_FRONT])
    best = 0
    for j in range(nl):
        if _lay(tp, j, L_MEMB) > 0.0:
            if j < k:
                return RUPTURED
            if j == k and ts[S_TENT] > 0.0:
                best = TENTING
    return best
