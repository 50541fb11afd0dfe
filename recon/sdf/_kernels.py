"""Numba kernels of the band-limited signed distance.

Contiguous typed arrays in, arrays out: no validation, no configuration, no I/O
(the public wrappers in ``grid.py`` and ``octree.py`` do that).  Every result is
independent of the thread count: the one parallel kernel (:func:`evaluate_grid`)
runs over disjoint windows of the grid, each evaluated alone in a fixed order
and written only to its own points.

Grid convention (shared with ``grid.py``): grid point ``(i, j, k)`` sits at
``origin + h * (i, j, k)``; its flat index is ``(i * ny + j) * nz + k`` (C order).

:func:`evaluate_window` is the one copy of the field's arithmetic: the dense
grid (:func:`evaluate_grid`) and the octree (``_octree_kernels.evaluate_bricks``)
both call it per window.  A grid point's value depends only on the samples
whose band ball holds it, visited in increasing sample index, with global
coordinates; so it is the same whichever window holds the point, bit for bit.
The work is ``n_samples * (band / h)**3``: it grows with the sampled surface,
not with the grid volume.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


# Weights below exp(-12) (6e-6 of the nearest sample's) are dropped: they change
# no value by more than rounding, and skipping them halves the work.
_WEIGHT_CUTOFF = 12.0


@njit(cache=True, inline="always")
def _ball_range(c, r, lo, hi):
    """Index range [a, b] of grid coordinates within ``r`` of continuous coordinate ``c``, clipped to [lo, hi]."""
    a = int(math.ceil(c - r))
    b = int(math.floor(c + r))
    if a < lo:
        a = lo
    if b > hi:
        b = hi
    return a, b


@njit(cache=True)
def evaluate_window(points, normals, origin, h, band, sigma, method, bx, by, bz, lx, ly, lz,
                    samples, d2, nearest, slot, val):
    """Field at the grid points of one window within ``band`` of a sample.

    The window is the box of ``lx * ly * lz`` grid points from global
    ``(bx, by, bz)``; local point ``(i, j, k)`` is entry ``(i * ly + j) * lz + k``
    of the scratch arrays.  Two passes over ``samples``, each visiting the
    window's points inside the sample's band ball:

    1. nearest sample and squared distance ``dmin**2`` (ties keep the earlier
       sample: replaced only on ``<``);
    2. (``method`` 1, 2) Gaussian-weighted sums of the tangent-plane terms, the
       weight of sample ``i`` at ``g`` being ``exp(-(|g - o_i|**2 - dmin**2) / sigma**2)``:
       relative to the nearest sample, so nothing underflows however wide the
       band is, and the constant factor cancels in every ratio taken.  Weights
       below ``exp(-12)`` are skipped.

    Then ``hoppe`` (0) is ``(g - o) . n`` of the nearest sample, ``imls`` (1)
    and ``simls`` (2) come from :func:`weighted_values`; clipped to
    ``[-band, band]`` and stored as float32.

    Parameters
    ----------
    points, normals : (N, 3) float64
        All samples; normals of unit length.
    origin : (3,) float64
    h, band, sigma : float
        Grid spacing, band and Gaussian width, world units.
    method : int
        0 hoppe, 1 imls, 2 simls.
    bx, by, bz, lx, ly, lz : int
        The window (inside the grid).
    samples : (S,) int64
        Indices of the samples whose band ball may meet the window, increasing
        (the order every grid point's sums are taken in; others are harmless).
    d2 : (lx * ly * lz,) float32, scratch
    nearest : (lx * ly * lz,) int32, scratch
    slot : (lx * ly * lz,) int32, out
        Compact index of each band point, -1 elsewhere.
    val : (lx * ly * lz,) float32, out
        The field; NaN outside the band.

    Returns
    -------
    int
        Band points in the window.
    """
    n_loc = lx * ly * lz
    for t in range(n_loc):
        d2[t] = np.inf
        nearest[t] = -1
        slot[t] = -1
        val[t] = np.nan
    rb = band / h
    rb2 = rb * rb
    for q in range(samples.shape[0]):
        s = samples[q]
        cx = (points[s, 0] - origin[0]) / h
        cy = (points[s, 1] - origin[1]) / h
        cz = (points[s, 2] - origin[2]) / h
        i0, i1 = _ball_range(cx, rb, bx, bx + lx - 1)
        for i in range(i0, i1 + 1):
            dx = i - cx
            rx = rb2 - dx * dx
            if rx < 0.0:
                continue
            j0, j1 = _ball_range(cy, math.sqrt(rx), by, by + ly - 1)
            for j in range(j0, j1 + 1):
                dy = j - cy
                ry = rx - dy * dy
                if ry < 0.0:
                    continue
                k0, k1 = _ball_range(cz, math.sqrt(ry), bz, bz + lz - 1)
                base = ((i - bx) * ly + (j - by)) * lz - bz
                for k in range(k0, k1 + 1):
                    dz = k - cz
                    dd = (dx * dx + dy * dy + dz * dz) * h * h
                    f = base + k
                    if dd < d2[f]:
                        d2[f] = dd
                        nearest[f] = s
    cut = np.float32(band * band)
    m = 0
    for t in range(n_loc):
        if d2[t] <= cut:
            slot[t] = m
            m += 1
    if m == 0:
        return 0
    hop = np.empty(m, np.float64)
    d2min = np.empty(m, np.float64)
    for t in range(n_loc):
        u = slot[t]
        if u >= 0:
            i = bx + t // (ly * lz)
            j = by + (t // lz) % ly
            k = bz + t % lz
            s = nearest[t]
            gx = origin[0] + h * i - points[s, 0]
            gy = origin[1] + h * j - points[s, 1]
            gz = origin[2] + h * k - points[s, 2]
            hop[u] = gx * normals[s, 0] + gy * normals[s, 1] + gz * normals[s, 2]
            d2min[u] = np.float64(d2[t])
    if method == 0:
        vals = hop
    else:
        acc = np.zeros((m, 8), np.float64)
        inv_s2 = 1.0 / (sigma * sigma)
        for q in range(samples.shape[0]):
            s = samples[q]
            px = points[s, 0]
            py = points[s, 1]
            pz = points[s, 2]
            n0 = normals[s, 0]
            n1 = normals[s, 1]
            n2 = normals[s, 2]
            cx = (px - origin[0]) / h
            cy = (py - origin[1]) / h
            cz = (pz - origin[2]) / h
            i0, i1 = _ball_range(cx, rb, bx, bx + lx - 1)
            for i in range(i0, i1 + 1):
                dxv = i - cx
                rx = rb2 - dxv * dxv
                if rx < 0.0:
                    continue
                j0, j1 = _ball_range(cy, math.sqrt(rx), by, by + ly - 1)
                for j in range(j0, j1 + 1):
                    dyv = j - cy
                    ry = rx - dyv * dyv
                    if ry < 0.0:
                        continue
                    k0, k1 = _ball_range(cz, math.sqrt(ry), bz, bz + lz - 1)
                    base = ((i - bx) * ly + (j - by)) * lz - bz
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
        vals = weighted_values(acc, method == 2, hop)
    for t in range(n_loc):
        u = slot[t]
        if u >= 0:
            v = vals[u]
            if v < -band:
                v = -band
            if v > band:
                v = band
            val[t] = np.float32(v)
    return m


@njit(cache=True)
def _any_in_box(mask, ny, nz, bx, by, bz, lx, ly, lz):
    for i in range(bx, bx + lx):
        for j in range(by, by + ly):
            base = (i * ny + j) * nz
            for k in range(bz, bz + lz):
                if mask[base + k]:
                    return True
    return False


@njit(cache=True, parallel=True)
def evaluate_grid(points, normals, origin, h, nx, ny, nz, band, sigma, method, bsize,
                  brick_lo, pair_start, pair_sample, mask, values, n_written):
    """Evaluate the dense grid brick by brick, in parallel; write the field into ``values``.

    Bricks are disjoint windows of ``bsize`` points a side (fewer at the grid's
    far faces), so each grid point is written by exactly one brick: no races,
    and the result does not depend on the thread count.  Scratch is per brick.

    Parameters
    ----------
    points, normals, origin, h, band, sigma, method
        As :func:`evaluate_window`.
    nx, ny, nz : int
        Grid points per axis.
    bsize : int
    brick_lo : (nb, 3) int64
        Lowest grid point of each brick.
    pair_start : (nb + 1,) int64, pair_sample : (P,) int64
        Samples meeting brick ``b``: ``pair_sample[pair_start[b]:pair_start[b + 1]]``, increasing.
    mask : (nx * ny * nz,) bool, or (0,) bool
        Write only where true (bricks without such a point are skipped); empty: everywhere.
    values : (nx * ny * nz,) float32, in/out
        Band points (where ``mask``) get the field; the others are not touched.
    n_written : (nb,) int64, out
        Points written per brick.

    Bricks differ widely in work: call with ``numba.set_parallel_chunksize(1)``
    so that they are handed out one at a time (the wrapper does).
    """
    nb = brick_lo.shape[0]
    masked = mask.shape[0] > 0
    for b in prange(nb):
        bx = brick_lo[b, 0]
        by = brick_lo[b, 1]
        bz = brick_lo[b, 2]
        lx = min(bsize, nx - bx)
        ly = min(bsize, ny - by)
        lz = min(bsize, nz - bz)
        n_written[b] = 0
        if masked and not _any_in_box(mask, ny, nz, bx, by, bz, lx, ly, lz):
            continue
        n_loc = lx * ly * lz
        d2 = np.empty(n_loc, np.float32)
        nearest = np.empty(n_loc, np.int32)
        slot = np.empty(n_loc, np.int32)
        val = np.empty(n_loc, np.float32)
        samples = pair_sample[pair_start[b]:pair_start[b + 1]]
        m = evaluate_window(points, normals, origin, h, band, sigma, method, bx, by, bz, lx, ly, lz,
                            samples, d2, nearest, slot, val)
        if m == 0:
            continue
        count = 0
        for t in range(n_loc):
            if slot[t] >= 0:
                g = ((bx + t // (ly * lz)) * ny + (by + (t // lz) % ly)) * nz + (bz + t % lz)
                if not masked or mask[g]:
                    values[g] = val[t]
                    count += 1
        n_written[b] = count


@njit(cache=True)
def weighted_values(acc, symmetric, fallback):
    """Field values from the weighted sums of :func:`evaluate_window` (its ``acc``).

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
