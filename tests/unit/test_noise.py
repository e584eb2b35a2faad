"""Sensor noise generator (backend/plant/noise.py): xoshiro256** bits and the ziggurat normals."""

from __future__ import annotations

import numpy as np
from numba import njit  # uncached on purpose: numba's cache would miss edits to the callees
from scipy import stats

from backend.plant import noise


@njit
def _normals(st, out):
    for i in range(out.shape[0]):
        out[i] = noise.standard_normal(st)


@njit
def _bits(st, out):
    for i in range(out.shape[0]):
        out[i] = noise.next_u64(st)


def _xoshiro_reference(state: list[int], n: int) -> list[int]:
    """xoshiro256** in Python integers (Blackman & Vigna's reference C, transcribed)."""
    mask = (1 << 64) - 1

    def rotl(x: int, k: int) -> int:
        return ((x << k) | (x >> (64 - k))) & mask

    s = list(state)
    out = []
    for _ in range(n):
        out.append(rotl((s[1] * 5) & mask, 7) * 9 & mask)
        t = (s[1] << 17) & mask
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = rotl(s[3], 45)
    return out


def test_bits_match_the_reference_algorithm():
    st = noise.seed_state(11)
    ref = _xoshiro_reference([int(v) for v in st], 1000)
    out = np.empty(1000, dtype=np.uint64)
    _bits(st, out)
    assert [int(v) for v in out] == ref


def test_normals_are_standard_normal():
    out = np.empty(2_000_000)
    _normals(noise.seed_state(1), out)
    assert abs(out.mean()) < 0.003 and abs(out.std() - 1.0) < 0.003
    assert abs(stats.skew(out)) < 0.01 and abs(stats.kurtosis(out)) < 0.02
    assert stats.kstest(out, "norm").pvalue > 1e-3
    # the tail beyond R = 3.44 (the ziggurat's separate branch) has the right mass
    tail = np.mean(np.abs(out) > 3.5)
    assert abs(tail - 2 * stats.norm.sf(3.5)) < 0.15 * 2 * stats.norm.sf(3.5)


def test_same_seed_same_stream_and_seeds_differ():
    a, b, c = np.empty(64), np.empty(64), np.empty(64)
    _normals(noise.seed_state(5), a)
    _normals(noise.seed_state(5), b)
    _normals(noise.seed_state(6), c)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)

