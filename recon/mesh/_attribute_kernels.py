"""Numba kernels of the per-vertex attributes (``recon.mesh.attributes`` validates and orchestrates).

Contiguous typed arrays in, arrays out: no validation, no configuration, no I/O.  Every vertex is
computed alone from its own inputs, in a fixed order, so the results do not depend on the thread
count.

Samples are binned in *classes* of Gaussian width (class ``c`` holds the samples with
``sigma_i <= sigma_max[c]``, the classes' widths doubling), each class in its own dense grid of
cubic cells (flat cell ``(i * ny + j) * nz + k``; ``start[off + cell] .. start[off + cell + 1]``
are the cell's samples in the *binned order*: the samples sorted by class and cell, in increasing
id within a cell, and the kernels take the samples' arrays in that order, so that a cell's samples
lie together in memory).  Its cells are as wide as the
reach of its widest Gaussian, so a vertex visits 2-3 cells a side per class (those that meet the
ball searched: :func:`_class_rows`, the one cell walk), and wide samples (sparse rims, where
``adaptive_sigma`` widens them) do not make every vertex search far.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from recon.sdf._kernels import _WEIGHT_CUTOFF


@njit(cache=True, inline="always")
def _cell_range(x, r, o, c, n):
    a = int(math.floor((x - r - o) / c))
    b = int(math.floor((x + r - o) / c))
    if a < 0:
        a = 0
    if b > n - 1:
        b = n - 1
    return a, b


_CHUNK = 256
"""Vertices per parallel task (each task allocates its buffers once)."""

_CANDIDATES = 512
"""The blend weighs a cell row's samples in runs of at most this many (its candidate buffer)."""


@njit(cache=True, inline="always")
def _gap(x, o, c, i):
    """Distance from ``x`` to the interval of cell ``i`` (``[o + i c, o + (i + 1) c]``), 0 inside."""
    lo = o + i * c
    if x < lo:
        return lo - x
    hi = lo + c
    if x > hi:
        return x - hi
    return 0.0


def max_rows(band, cls_cell, cls_dims) -> int:
    """Rows :func:`_class_rows` can give for a radius up to ``band``: the size of its ``rows`` buffer."""
    return int(max(min((math.floor(2.0 * band / c) + 2) ** 2, int(d[0]) * int(d[1]))
                   for c, d in zip(cls_cell, cls_dims)))


@njit(cache=True, inline="always")
def _class_rows(x, y, z, r, k, cls_origin, cls_cell, cls_dims, cls_offset, start, rows):
    """The cell walk: the samples of class ``k`` in cells that meet the ball of radius ``r`` about
    (x, y, z), as ``n`` ranges ``rows[:n] = (first, end)`` of the binned order, one per non-empty
    row of cells along z (a row's cells are consecutive, so are their samples), rows in increasing
    i then j: the samples come in the binned order of the cells met.  Returns ``n``."""
    c = cls_cell[k]
    ox = cls_origin[k, 0]
    oy = cls_origin[k, 1]
    oz = cls_origin[k, 2]
    ny = cls_dims[k, 1]
    nz = cls_dims[k, 2]
    i0, i1 = _cell_range(x, r, ox, c, cls_dims[k, 0])
    j0, j1 = _cell_range(y, r, oy, c, ny)
    r2 = r * r
    n = 0
    for i in range(i0, i1 + 1):
        gx = _gap(x, ox, c, i)
        gx2 = gx * gx
        if gx2 > r2:
            continue
        for j in range(j0, j1 + 1):
            gy = _gap(y, oy, c, j)
            g2 = gx2 + gy * gy
            if g2 > r2:
                continue
            k0, k1 = _cell_range(z, math.sqrt(r2 - g2), oz, c, nz)  # the z cells within the ball
            if k1 < k0:  # the ball passes beside the grid
                continue
            base = cls_offset[k] + (i * ny + j) * nz
            a = start[base + k0]
            b = start[base + k1 + 1]
            if b > a:
                rows[n, 0] = a
                rows[n, 1] = b
                n += 1
    return n


@njit(cache=True, inline="always")
def _search(x, y, z, r, points, rho2, cls_origin, cls_cell, cls_dims, cls_offset, start, best, arg_best, rows):
    """The nearest sample in every class's cells within ``r`` (if nearer than ``best``), and how many lie
    within ``sqrt(rho2)`` (``rho2`` at most ``r**2``): ``(best, arg_best, count)``."""
    n_near = 0
    for k in range(cls_cell.shape[0]):
        n_rows = _class_rows(x, y, z, r, k, cls_origin, cls_cell, cls_dims, cls_offset, start, rows)
        for t in range(n_rows):
            for s in range(rows[t, 0], rows[t, 1]):
                dx = x - points[s, 0]
                dy = y - points[s, 1]
                dz = z - points[s, 2]
                d2 = dx * dx + dy * dy + dz * dz
                n_near += d2 <= rho2  # no branch: a sample is in or out at random
                if d2 < best or (d2 == best and s < arg_best):
                    best = d2
                    arg_best = s
    return best, arg_best, n_near


@njit(cache=True, parallel=True)
def nearest_and_count(vertices, points, band, reach, rho, cls_origin, cls_cell, cls_dims, cls_offset, start,
                      n_rows, nearest, nearest_d2, count):
    """Each vertex's nearest sample within ``band`` (-1 when none) and the samples within ``rho``.

    First the cells within ``max(reach, rho)`` of the vertex are searched; a nearest sample
    farther than that may have a nearer one beyond them, so then the cells within its distance (at
    most ``band``) are searched again.  Ties keep the sample first in the binned order.

    Parameters
    ----------
    vertices : (V, 3) float64
    points : (N, 3) float64, in the binned order
    band, reach, rho : float
        ``rho`` 0: no count.
    cls_origin, cls_cell, cls_dims, cls_offset, start
        The classes' cell grids (module docstring).
    n_rows : int
        :func:`max_rows` of ``band``.
    nearest : (V,) int64, out
        Place in the binned order, -1 where no sample lies within ``band``.
    nearest_d2 : (V,) float64, out
        Squared distance to it (inf where none).
    count : (V,) int64, out
    """
    band2 = band * band
    sure = min(max(reach, rho), band)
    nv = vertices.shape[0]
    for chunk in prange((nv + _CHUNK - 1) // _CHUNK):
        rows = np.empty((n_rows, 2), np.int64)
        for v in range(chunk * _CHUNK, min(nv, chunk * _CHUNK + _CHUNK)):
            x = vertices[v, 0]
            y = vertices[v, 1]
            z = vertices[v, 2]
            best, arg_best, n_near = _search(x, y, z, sure, points, rho * rho, cls_origin, cls_cell, cls_dims,
                                             cls_offset, start, np.inf, -1, rows)
            if not best <= sure * sure:  # the nearest may lie beyond the cells searched: search to it
                best, arg_best, _ = _search(x, y, z, min(math.sqrt(best), band), points, -1.0, cls_origin,
                                            cls_cell, cls_dims, cls_offset, start, best, arg_best, rows)
            if best > band2:
                best = np.inf
                arg_best = -1
            nearest[v] = arg_best
            nearest_d2[v] = best
            count[v] = n_near


@njit(cache=True, parallel=True)
def gaussian_blend(vertices, points, inv_sigma2, values, nearest, nearest_d2, band, rho,
                   cls_origin, cls_cell, cls_dims, cls_offset, cls_sigma, start, n_rows, out, count):
    """Gaussian-weighted mean of ``values`` over the samples around each vertex.

    The weights are the distance field's (``recon.sdf._kernels.evaluate_window``): sample ``i``
    at distance ``d`` weighs ``exp(-(d**2 / sigma_i**2 - ref))``, ``ref`` starting at the nearest
    sample's ``d**2 / sigma**2`` and lowered (the sums rescaled) when a wider sample outweighs it;
    samples farther than ``band`` or with ``arg > 12`` are left out.  A vertex farther than
    ``band`` from every sample (``nearest`` -1) is left as it is in ``out`` and ``count``.

    Each cell row's samples are screened first without branches (distance, count, a bound of the
    weight's exponent with the starting ``ref``, which only falls), and the few that pass are
    weighed in their order: the same sums, in the same order, as weighing every sample in turn.

    Parameters
    ----------
    vertices : (V, 3) float64
    points : (N, 3) float64
    inv_sigma2 : (N,) float64
        ``1 / sigma_i**2`` of each sample's Gaussian width.
    values : (N, C) float64
        All three in the binned order.
    nearest : (V,) int64, nearest_d2 : (V,) float64
        :func:`nearest_and_count`'s.
    band, rho : float
        ``count`` gets the samples within ``rho`` (at most ``band``).
    cls_origin : (K, 3) float64, cls_cell : (K,) float64, cls_dims : (K, 3) int64,
    cls_offset : (K,) int64, cls_sigma : (K,) float64
        Per class: the cell grid's origin, cell width, cells per axis, offset of its cells in
        ``start``, and its widest sample's width.
    start : (sum of cells + 1,) int64
    n_rows : int
        :func:`max_rows` of ``band``.
    out : (V, C) float64, out
    count : (V,) int64, out
    """
    n_c = values.shape[1]
    band2 = band * band
    rho2 = rho * rho
    nv = vertices.shape[0]
    for chunk in prange((nv + _CHUNK - 1) // _CHUNK):
        rows = np.empty((n_rows, 2), np.int64)
        picked = np.empty(_CANDIDATES, np.int64)
        acc = np.empty(n_c + 1, np.float64)
        for v in range(chunk * _CHUNK, min(nv, chunk * _CHUNK + _CHUNK)):
            s0 = nearest[v]
            if s0 < 0:
                continue
            x = vertices[v, 0]
            y = vertices[v, 1]
            z = vertices[v, 2]
            ref0 = nearest_d2[v] * inv_sigma2[s0]
            ref = ref0
            acc[:] = 0.0
            n_near = 0
            for k in range(cls_cell.shape[0]):
                r = min(max(math.sqrt(_WEIGHT_CUTOFF + ref0) * cls_sigma[k], rho), band)
                n_rows_k = _class_rows(x, y, z, r, k, cls_origin, cls_cell, cls_dims, cls_offset, start, rows)
                for t in range(n_rows_k):
                    a = rows[t, 0]
                    b = rows[t, 1]
                    while a < b:
                        e = min(b, a + _CANDIDATES)
                        m = 0
                        for s in range(a, e):  # screen: no branches
                            dx = x - points[s, 0]
                            dy = y - points[s, 1]
                            dz = z - points[s, 2]
                            d2 = dx * dx + dy * dy + dz * dz
                            n_near += d2 <= rho2
                            picked[m] = s
                            m += (d2 * inv_sigma2[s] - ref0 <= _WEIGHT_CUTOFF) & (d2 <= band2)
                        a = e
                        for q in range(m):  # weigh, in order, against the current ref
                            s = picked[q]
                            dx = x - points[s, 0]
                            dy = y - points[s, 1]
                            dz = z - points[s, 2]
                            arg = (dx * dx + dy * dy + dz * dz) * inv_sigma2[s] - ref
                            if arg > _WEIGHT_CUTOFF:
                                continue
                            if arg < 0.0:  # a wider sample outweighs the nearest: rescale to it
                                scale = math.exp(arg)
                                for c in range(n_c + 1):
                                    acc[c] *= scale
                                ref += arg
                                arg = 0.0
                            w = math.exp(-arg)
                            acc[n_c] += w
                            for c in range(n_c):
                                acc[c] += w * values[s, c]
            count[v] = n_near
            for c in range(n_c):
                out[v, c] = acc[c] / acc[n_c]


@njit(cache=True, parallel=True)
def sample_cells(points, cls, cls_origin, cls_cell, cls_dims, cls_offset, key):
    """Each sample's cell id, out: sample ``s`` of class ``cls[s]`` lies in that class's cell
    ``floor((p - origin) / cell)`` (clipped to the grid), numbered from the class's offset."""
    for s in prange(points.shape[0]):
        k = cls[s]
        lin = 0
        for a in range(3):
            q = int(math.floor((points[s, a] - cls_origin[k, a]) / cls_cell[k]))
            q = min(max(q, 0), cls_dims[k, a] - 1)
            lin = lin * cls_dims[k, a] + q
        key[s] = cls_offset[k] + lin


@njit(cache=True)
def cell_starts(key, start):
    """Each cell's first position in the samples sorted by cell, in place: ``start`` (cells + 1,),
    zeros on entry, becomes ``cumsum(bincount(key))`` behind a leading 0, in its own integer type
    (numpy's bincount held an int64 count of every cell beside it: 0.5 GB at 4M samples)."""
    for s in range(key.shape[0]):
        start[key[s] + 1] += 1
    for c in range(1, start.shape[0]):
        start[c] += start[c - 1]


@njit(cache=True, inline="always")
def _gradient_at(values, i, j, k, h, g):
    """Central-difference gradient at grid point (i, j, k) into ``g``; one-sided where a neighbour is
    undefined (NaN) or outside; False when the point itself or both neighbours of an axis are."""
    f0 = values[i, j, k]
    if not math.isfinite(f0):
        return False
    n = values.shape
    for a in range(3):
        lo = hi = np.nan
        if a == 0:
            if i > 0:
                lo = values[i - 1, j, k]
            if i < n[0] - 1:
                hi = values[i + 1, j, k]
        elif a == 1:
            if j > 0:
                lo = values[i, j - 1, k]
            if j < n[1] - 1:
                hi = values[i, j + 1, k]
        else:
            if k > 0:
                lo = values[i, j, k - 1]
            if k < n[2] - 1:
                hi = values[i, j, k + 1]
        if math.isfinite(lo) and math.isfinite(hi):
            g[a] = (hi - lo) / (2.0 * h)
        elif math.isfinite(hi):
            g[a] = (hi - f0) / h
        elif math.isfinite(lo):
            g[a] = (f0 - lo) / h
        else:
            return False
    return True


@njit(cache=True, parallel=True)
def grid_gradients(values, offset, shape, origin, h, vertices, out):
    """Gradient of the field at each vertex: the grid points' central differences, interpolated
    trilinearly over the vertex's cell (on a marching-cubes vertex: linearly along its edge).

    ``out[v]`` is NaN where a corner of non-zero weight has no gradient (an undefined corner).

    Parameters
    ----------
    values : (mx, my, mz) float32
        The grid's values, or a box of them from grid point ``offset`` (a tile of a tiled run:
        the vertices' cells, their corners and one layer beyond, wherever the grid has them).
    offset : (3,) int64
        Grid index of ``values[0, 0, 0]`` (zeros for the whole grid).
    shape : (3,) int64
        The whole grid's points per axis (``values.shape`` for the whole grid).
    origin : (3,) float64
        The whole grid's origin: positions are placed on the grid alike whatever the box.
    h : float
    vertices : (V, 3) float64
    out : (V, 3) float64, out
    """
    nx, ny, nz = shape[0], shape[1], shape[2]
    for v in prange(vertices.shape[0]):
        gx = (vertices[v, 0] - origin[0]) / h
        gy = (vertices[v, 1] - origin[1]) / h
        gz = (vertices[v, 2] - origin[2]) / h
        i = min(max(int(math.floor(gx)), 0), nx - 2)
        j = min(max(int(math.floor(gy)), 0), ny - 2)
        k = min(max(int(math.floor(gz)), 0), nz - 2)
        tx = min(max(gx - i, 0.0), 1.0)
        ty = min(max(gy - j, 0.0), 1.0)
        tz = min(max(gz - k, 0.0), 1.0)
        i -= offset[0]
        j -= offset[1]
        k -= offset[2]
        g = np.zeros(3, np.float64)
        s = np.zeros(3, np.float64)
        ok = True
        for corner in range(8):
            a = corner & 1
            b = (corner >> 1) & 1
            c = (corner >> 2) & 1
            w = (tx if a else 1.0 - tx) * (ty if b else 1.0 - ty) * (tz if c else 1.0 - tz)
            if w == 0.0:
                continue  # not needed: an undefined corner there does not matter
            if not _gradient_at(values, i + a, j + b, k + c, h, g):
                ok = False
                break
            for d in range(3):
                s[d] += w * g[d]
        for d in range(3):
            out[v, d] = s[d] if ok else np.nan
