"""Numba kernels of the band-limited signed distance.

Contiguous typed arrays in, arrays out: no validation, no configuration, no I/O
(the public wrappers in ``grid.py`` do that).  Every kernel is serial and walks
its inputs in a fixed order, so the result does not depend on the thread count.

Grid convention (shared with ``grid.py``): grid point ``(i, j, k)`` sits at
``origin + h * (i, j, k)``; its flat index is ``(i * ny + j) * nz + k`` (C order).

All scatter kernels visit, for every sample ``p``, the grid points inside the
ball of radius ``band`` around ``p``: the work is ``n_samples * (band / h)**3``,
i.e. it grows with the sampled surface, not with the grid volume.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


# Weights below exp(-12) (6e-6 of the nearest sample's) are dropped: they change
# no value by more than rounding, and skipping them halves the work.
_WEIGHT_CUTOFF = 12.0


@njit(cache=True)
def _ball_range(c, r, n):
    """Index range [lo, hi] of grid coordinates within ``r`` of continuous coordinate ``c``."""
    lo = int(math.ceil(c - r))
    hi = int(math.floor(c + r))
    if lo < 0:
        lo = 0
    if hi > n - 1:
        hi = n - 1
    return lo, hi


@njit(cache=True)
def scatter_nearest(points, origin, h, nx, ny, nz, band, d2, nearest):
    """Nearest sample of every grid point within ``band`` of a sample.

    Parameters
    ----------
    points : (N, 3) float64
    origin : (3,) float64
    h : float
    nx, ny, nz : int
    band : float
        World units.
    d2 : (nx * ny * nz,) float32, in/out
        Squared distance to the nearest sample; must come in as +inf.
    nearest : (nx * ny * nz,) int32, in/out
        Index of the nearest sample; must come in as -1.  Ties keep the lower
        sample index (samples are visited in order and replaced only on ``<``).
    """
    rb = band / h
    rb2 = rb * rb
    for s in range(points.shape[0]):
        cx = (points[s, 0] - origin[0]) / h
        cy = (points[s, 1] - origin[1]) / h
        cz = (points[s, 2] - origin[2]) / h
        i0, i1 = _ball_range(cx, rb, nx)
        for i in range(i0, i1 + 1):
            dx = i - cx
            rx = rb2 - dx * dx
            if rx < 0.0:
                continue
            j0, j1 = _ball_range(cy, math.sqrt(rx), ny)
            for j in range(j0, j1 + 1):
                dy = j - cy
                ry = rx - dy * dy
                if ry < 0.0:
                    continue
                k0, k1 = _ball_range(cz, math.sqrt(ry), nz)
                base = (i * ny + j) * nz
                for k in range(k0, k1 + 1):
                    dz = k - cz
                    dd = (dx * dx + dy * dy + dz * dz) * h * h
                    f = base + k
                    if dd < d2[f]:
                        d2[f] = dd
                        nearest[f] = s


@njit(cache=True)
def hoppe_values(points, normals, origin, h, ny, nz, flat, nearest_of):
    """Tangent-plane distance ``(g - o_i) . n_i`` of each listed grid point to its nearest sample.

    Parameters
    ----------
    flat : (M,) int64
        Flat grid indices.
    nearest_of : (M,) int32
        Nearest sample of each.

    Returns
    -------
    (M,) float64
    """
    m = flat.shape[0]
    out = np.empty(m, np.float64)
    for t in range(m):
        f = flat[t]
        k = f % nz
        j = (f // nz) % ny
        i = f // (ny * nz)
        s = nearest_of[t]
        gx = origin[0] + h * i - points[s, 0]
        gy = origin[1] + h * j - points[s, 1]
        gz = origin[2] + h * k - points[s, 2]
        out[t] = gx * normals[s, 0] + gy * normals[s, 1] + gz * normals[s, 2]
    return out


@njit(cache=True)
def scatter_weighted(points, normals, origin, h, nx, ny, nz, band, sigma, slot, d2min, acc):
    """Accumulate Gaussian-weighted tangent-plane terms of every sample within ``band``.

    The weight of sample ``i`` at grid point ``g`` is
    ``exp(-(|g - o_i|**2 - dmin(g)**2) / sigma**2)``: relative to the nearest
    sample, so nothing underflows however wide the band is, and the constant
    factor cancels in every ratio taken later.  Weights below ``exp(-12)`` are
    skipped.

    Parameters
    ----------
    slot : (nx * ny * nz,) int32
        Compact index of each grid point in the band, -1 elsewhere.
    d2min : (M,) float64
        Squared distance of each slot to its nearest sample.
    acc : (M, 8) float64, in/out, zeros on entry
        Per slot: ``sum w``, ``sum w (g - o_i) . n_i``, ``sum w n_i`` (3),
        ``sum w (g - o_i)`` (3).
    """
    rb = band / h
    rb2 = rb * rb
    inv_s2 = 1.0 / (sigma * sigma)
    for s in range(points.shape[0]):
        px = points[s, 0]
        py = points[s, 1]
        pz = points[s, 2]
        n0 = normals[s, 0]
        n1 = normals[s, 1]
        n2 = normals[s, 2]
        cx = (px - origin[0]) / h
        cy = (py - origin[1]) / h
        cz = (pz - origin[2]) / h
        i0, i1 = _ball_range(cx, rb, nx)
        for i in range(i0, i1 + 1):
            dxv = i - cx
            rx = rb2 - dxv * dxv
            if rx < 0.0:
                continue
            j0, j1 = _ball_range(cy, math.sqrt(rx), ny)
            for j in range(j0, j1 + 1):
                dyv = j - cy
                ry = rx - dyv * dyv
                if ry < 0.0:
                    continue
                k0, k1 = _ball_range(cz, math.sqrt(ry), nz)
                base = (i * ny + j) * nz
                for k in range(k0, k1 + 1):
                    t = slot[base + k]
                    if t < 0:
                        continue
                    gx = origin[0] + h * i - px
                    gy = origin[1] + h * j - py
                    gz = origin[2] + h * k - pz
                    arg = (gx * gx + gy * gy + gz * gz - d2min[t]) * inv_s2
                    if arg > _WEIGHT_CUTOFF:
                        continue
                    w = math.exp(-arg)
                    acc[t, 0] += w
                    acc[t, 1] += w * (gx * n0 + gy * n1 + gz * n2)
                    acc[t, 2] += w * n0
                    acc[t, 3] += w * n1
                    acc[t, 4] += w * n2
                    acc[t, 5] += w * gx
                    acc[t, 6] += w * gy
                    acc[t, 7] += w * gz


@njit(cache=True)
def weighted_values(acc, symmetric, fallback):
    """Field values from the accumulated sums of ``scatter_weighted``.

    ``symmetric=False``: Kolluri's IMLS, ``sum w (g - o_i) . n_i / sum w``.
    ``symmetric=True``: the mean of that and ``(g - o_bar) . n_bar`` with
    ``o_bar`` the weighted mean sample and ``n_bar`` the normalised weighted mean
    normal; equal to ``sum w (g - o_i) . (n_i + n_bar) / 2 / sum w``.  On a smooth
    surface ``(p - o) . (n_p + n_o) / 2`` vanishes to second order in ``|p - o|``,
    so the curvature bias of plain IMLS (``H sigma**2 / 2`` for mean curvature
    ``H``) cancels.  Where the normals cancel (``|sum w n_i|`` below 1e-3 of
    ``sum w``, e.g. between two sheets) the slot takes ``fallback``.
    """
    m = acc.shape[0]
    out = np.empty(m, np.float64)
    for t in range(m):
        sw = acc[t, 0]
        f_imls = acc[t, 1] / sw
        if not symmetric:
            out[t] = f_imls
            continue
        nx = acc[t, 2]
        ny = acc[t, 3]
        nz = acc[t, 4]
        nn = math.sqrt(nx * nx + ny * ny + nz * nz)
        if nn < 1e-3 * sw:
            out[t] = fallback[t]
            continue
        f_plane = (acc[t, 5] * nx + acc[t, 6] * ny + acc[t, 7] * nz) / (nn * sw)
        out[t] = 0.5 * (f_imls + f_plane)
    return out


@njit(cache=True)
def count_votes(values, labels, flat, ny, nz, nx, n_labels):
    """Count, per undefined component, the defined face-neighbours of each sign.

    Parameters
    ----------
    values : (nx * ny * nz,) float32
        Field; defined where finite.
    labels : (nx * ny * nz,) int32
        Component label of undefined points (0 on defined points).
    flat : (M,) int64
        Flat indices of the defined points.

    Returns
    -------
    votes : (n_labels + 1, 2) int64
        ``votes[c, 0]`` positive neighbours, ``votes[c, 1]`` negative ones.
    """
    votes = np.zeros((n_labels + 1, 2), np.int64)
    sy = nz
    sx = ny * nz
    for t in range(flat.shape[0]):
        f = flat[t]
        v = values[f]
        col = 0 if v >= 0.0 else 1
        k = f % nz
        j = (f // nz) % ny
        i = f // sx
        if i > 0 and labels[f - sx] > 0:
            votes[labels[f - sx], col] += 1
        if i < nx - 1 and labels[f + sx] > 0:
            votes[labels[f + sx], col] += 1
        if j > 0 and labels[f - sy] > 0:
            votes[labels[f - sy], col] += 1
        if j < ny - 1 and labels[f + sy] > 0:
            votes[labels[f + sy], col] += 1
        if k > 0 and labels[f - 1] > 0:
            votes[labels[f - 1], col] += 1
        if k < nz - 1 and labels[f + 1] > 0:
            votes[labels[f + 1], col] += 1
    return votes


@njit(cache=True)
def drop_contradicting_fill(values, is_fill, flat, nx, ny, nz):
    """Set to NaN every filled point that shares a cell with a defined point of the other sign.

    A filled value (``+-band``, away from the data) next to an evaluated value
    of the other sign would put a zero crossing where no sample is: a phantom
    piece of surface.  Removing the fill point excludes those cells instead.

    Returns
    -------
    int
        Number of points set to NaN.
    """
    dropped = 0
    for t in range(flat.shape[0]):
        f = flat[t]
        v = values[f]
        if not (v == v):
            continue
        k = f % nz
        j = (f // nz) % ny
        i = f // (ny * nz)
        for di in range(-1, 2):
            ii = i + di
            if ii < 0 or ii >= nx:
                continue
            for dj in range(-1, 2):
                jj = j + dj
                if jj < 0 or jj >= ny:
                    continue
                for dk in range(-1, 2):
                    kk = k + dk
                    if kk < 0 or kk >= nz:
                        continue
                    g = (ii * ny + jj) * nz + kk
                    if is_fill[g]:
                        w = values[g]
                        if w == w and (w >= 0.0) != (v >= 0.0):
                            values[g] = np.nan
                            dropped += 1
    return dropped
