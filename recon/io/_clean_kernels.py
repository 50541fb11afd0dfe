"""Kernels of the cleaning stage (:func:`recon.io.points.clean_points`)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, inline="always")
def _mix(x):
    """splitmix64's finaliser: a bijection of uint64 that spreads every input bit."""
    x ^= x >> np.uint64(30)
    x *= np.uint64(0xBF58476D1CE4E5B9)
    x ^= x >> np.uint64(27)
    x *= np.uint64(0x94D049BB133111EB)
    x ^= x >> np.uint64(31)
    return x


@njit(cache=True)
def first_of_equal_rows(bits):
    """``keep[i]``: row ``i`` of ``bits`` ((N, d) uint64, e.g. float64 coordinates viewed as
    integers) equals no earlier row.  One pass with an open-addressing hash table of rows seen,
    so linear in N, and the first of each set of equal rows is the one kept."""
    n, d = bits.shape
    size = 1
    while size < 2 * n:
        size *= 2
    mask = np.uint64(size - 1)
    table = np.full(size, -1, np.int64)
    keep = np.zeros(n, np.bool_)
    for i in range(n):
        h = np.uint64(0x9E3779B97F4A7C15)
        for c in range(d):
            h = _mix(h ^ bits[i, c])
        slot = h & mask
        while True:
            j = table[slot]
            if j < 0:
                table[slot] = i
                keep[i] = True
                break
            same = True
            for c in range(d):
                if bits[j, c] != bits[i, c]:
                    same = False
                    break
            if same:
                break
            slot = (slot + np.uint64(1)) & mask
    return keep


def first_of_equal_points(points) -> np.ndarray:
    """``keep[i]``: point ``i`` ((N, 3) finite float64) equals no earlier point exactly (``-0.0``
    equals ``0.0``, as numpy's comparison has it): :func:`first_of_equal_rows` of their bits."""
    bits = np.ascontiguousarray(np.asarray(points, dtype=np.float64) + 0.0).view(np.uint64)  # + 0.0: -0.0 -> 0.0
    return first_of_equal_rows(bits)


def box_distances(points, lo, hi) -> np.ndarray:
    """Each point's distance to the box [lo, hi] (0 inside), as ``np.linalg.norm(np.maximum(lo -
    points, 0) + np.maximum(points - hi, 0), axis=1)`` gives it, bit for bit (the squares summed in
    x, y, z order), without its three (N, 3) temporaries."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    out = np.empty(len(pts))
    _box_distances(pts, np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64), out)
    return out


@njit(cache=True, parallel=True)
def _box_distances(pts, lo, hi, out):
    for i in prange(pts.shape[0]):
        acc = 0.0
        for c in range(3):
            d = max(lo[c] - pts[i, c], 0.0) + max(pts[i, c] - hi[c], 0.0)
            acc += d * d
        out[i] = np.sqrt(acc)
