"""Standard normal draws inside the compiled step: xoshiro256** bits, Doornik's ZIGNOR ziggurat.

Why not numpy's Generator: the sensors need 3-4 normals per 0.2 ms step, and drawing them
in Python ahead of time (a pre-drawn stream) cost more than the whole compiled plant step
(about 50 ns per sample, plus a buffer the length of the trial). Here the generator state is
a uint64 array of shape (4,) that the plant owns, so the live step, the compiled multi-step
loops and a replay of the same seed draw the same numbers in the same order.

- Bits: xoshiro256** (Blackman & Vigna 2018), 64 bits per call, period 2^256 - 1.
- Normals: the ziggurat of Doornik (2005, "An improved ziggurat method to generate normal
  random samples"), 128 blocks: one 64-bit draw gives both the block index (low 7 bits) and
  the uniform (high 53 bits); 99 % of draws return after one multiply and compare. The
  tail beyond R uses Marsaglia's exponential method.

Pure functions on the state array: compiled by numba, plain Python under NUMBA_DISABLE_JIT=1
(the same integers; numpy uint64 arithmetic wraps like the compiled code's).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from backend._jit import COMPILED, njit

if not COMPILED:  # plain Python: numpy warns on the uint64 wrap-around xoshiro relies on (compiled code wraps silently)
    warnings.filterwarnings("ignore", r"overflow encountered in scalar (multiply|add|subtract)", RuntimeWarning,
                            __name__)

N_STATE = 4
_C = 128  # blocks
_R = 3.442619855899  # start of the tail
_V = 9.91256303526217e-3  # area of each block


def _tables() -> tuple[np.ndarray, np.ndarray]:
    """Block edges X (shape (C+1,)) and the ratios X[i+1]/X[i] (shape (C,)) of the ziggurat."""
    x = np.zeros(_C + 1)
    f = math.exp(-0.5 * _R * _R)
    x[0] = _V / f
    x[1] = _R
    for i in range(2, _C):
        x[i] = math.sqrt(-2.0 * math.log(_V / x[i - 1] + f))
        f = math.exp(-0.5 * x[i] * x[i])
    x[_C] = 0.0
    return x, x[1:] / x[:-1]


ZIG_X, ZIG_RATIO = _tables()

_M5, _M9 = np.uint64(5), np.uint64(9)
_S7, _S57, _S17, _S45, _S19, _S11 = (np.uint64(7), np.uint64(57), np.uint64(17), np.uint64(45), np.uint64(19),
                                     np.uint64(11))
_MASK7 = np.uint64(_C - 1)
_TWO_M53 = 1.0 / 9007199254740992.0  # 2^-53


def seed_state(seed: int) -> np.ndarray:
    """A generator state (uint64, shape (4,)) from an integer seed (never all zero)."""
    st = np.random.SeedSequence(int(seed)).generate_state(N_STATE, np.uint64)
    if not st.any():
        st[0] = np.uint64(1)
    return st


@njit(inline=True)
def next_u64(st):
    """xoshiro256**: the next 64 random bits (uint64), advancing `st` (uint64, shape (4,))."""
    s0, s1, s2, s3 = st[0], st[1], st[2], st[3]
    m = s1 * _M5
    result = ((m << _S7) | (m >> _S57)) * _M9
    t = s1 << _S17
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    s3 = (s3 << _S45) | (s3 >> _S19)
    st[0], st[1], st[2], st[3] = s0, s1, s2, s3
    return result


@njit
def uniform(st):
    """A uniform double in [0, 1) with 53 random bits."""
    return float(np.int64(next_u64(st) >> _S11)) * _TWO_M53  # < 2^53: a signed conversion is exact and one instruction


@njit
def _tail(st, negative):
    """A draw from the normal tail beyond R (Marsaglia 1964), with the sign asked for."""
    while True:
        x = math.log(1.0 - uniform(st)) / _R  # 1 - u in (0, 1]: the log is finite
        y = math.log(1.0 - uniform(st))
        if -2.0 * y >= x * x:
            return x - _R if negative else _R - x


@njit
def _slow(st, bits):
    """The rest of the ziggurat after a draw `bits` missed its rectangle: wedge, tail, or draw again."""
    while True:
        i = int(bits & _MASK7)
        u = 2.0 * (float(np.int64(bits >> _S11)) * _TWO_M53) - 1.0  # in [-1, 1)
        if abs(u) < ZIG_RATIO[i]:
            return u * ZIG_X[i]
        if i == 0:
            return _tail(st, u < 0.0)
        x = u * ZIG_X[i]
        f0 = math.exp(-0.5 * (ZIG_X[i] * ZIG_X[i] - x * x))
        f1 = math.exp(-0.5 * (ZIG_X[i + 1] * ZIG_X[i + 1] - x * x))
        if f1 + uniform(st) * (f0 - f1) < 1.0:
            return x
        bits = next_u64(st)


@njit
def standard_normal(st):
    """One standard normal draw (mean 0, variance 1), advancing `st`."""
    bits = next_u64(st)
    i = int(bits & _MASK7)
    u = 2.0 * (float(np.int64(bits >> _S11)) * _TWO_M53) - 1.0  # in [-1, 1)
    if abs(u) < ZIG_RATIO[i]:  # inside block i's rectangle: about 99 % of draws
        return u * ZIG_X[i]
    return _slow(st, bits)
