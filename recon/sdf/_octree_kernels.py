"""Numba kernels of the adaptive (octree) signed distance: no validation, no I/O.

The wrappers in ``octree.py`` validate and call these.  Every kernel's result
is independent of the thread count: parallel loops run over bricks, and each
brick writes only its own slots of the output buffers.

Bricks.  The finest grid (the dense grid of ``sample_sdf(..., resolution=2**depth)``,
grid point ``(i, j, k)`` at ``origin + h * (i, j, k)``) is cut into bricks of
``B`` cells a side; brick ``q`` holds the grid points ``[q * B, (q + 1) * B]``
along each axis (closed: neighbouring bricks share their faces).  A brick is
evaluated alone, from the samples whose band ball meets it, with local arrays
of ``(B + 1)**3`` entries, so no array ever spans the grid.

Each brick is evaluated by the dense grid's own kernel,
``recon.sdf._kernels.evaluate_window``: the same samples visit a point in the
same order with the same global coordinates, so every value equals the dense
grid's bit for bit.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from recon.sdf import _kernels as _sdf


@njit(cache=True, inline="always")
def pack_key(x, y, z, bits):
    """Integer key of finest-level grid point ``(x, y, z)``: ``bits`` bits per axis, x highest."""
    return (np.int64(x) << (2 * bits)) | (np.int64(y) << bits) | np.int64(z)


@njit(cache=True, parallel=True)
def evaluate_bricks(points, normals, origin, h, nx, ny, nz, band, sigma, method, bsize, bits,
                    brick_lo, pair_start, pair_sample,
                    n_band_owned, n_band_all, n_cross, n_par, n_corner,
                    par_key, cross_key, cross_corner, corner_key, corner_val, sign_count):
    """Evaluate a chunk of bricks; find the cells the surface crosses; emit their octree parts.

    A *crossing cell* is a finest cell whose 8 corners are all in the band
    (evaluated) with both signs among them (inside = ``v < 0``): exactly the
    cells the dense grid's marching cubes keeps and triangulates (see
    ``octree.py``).  Its parent at level ``depth - 1`` is a *refined parent*;
    the parent's 8 children are finest leaves and its 3 x 3 x 3 grid points are
    their corners.

    Parameters
    ----------
    brick_lo : (nb, 3) int64
        Lowest grid point of each brick of the chunk.
    pair_start : (nb + 1,) int64, pair_sample : (P,) int64
        Samples meeting brick ``b`` are ``pair_sample[pair_start[b]:pair_start[b + 1]]``,
        in increasing order (the dense grid's visiting order).
    n_band_owned, n_band_all, n_cross, n_par, n_corner : (nb,) int64, out
        Band points owned by the brick (half-open box), band points evaluated
        in its closed box, crossing cells, refined parents, emitted corners.
    par_key : (nb, (B/2)**3) int64, out
        Refined parents, as ``pack_key`` of their finest-level lowest corner.
    cross_key : (nb, B**3) int64, out; cross_corner : (nb, B**3, 8) int32, out
        Crossing cells (``pack_key`` of the lowest corner) and the positions of
        their 8 corners (corner order of ``recon.extract.tables``) in the
        brick's emitted corner list.
    corner_key : (nb, (B+1)**3) int64, out; corner_val : (nb, (B+1)**3) float32, out
        Corners of the finest leaves in the brick (NaN outside the band).
    sign_count : (nb, 2) int64, out
        Owned band points with value ``>= 0`` and ``< 0``.
    """
    nb = brick_lo.shape[0]
    for b in prange(nb):
        bx = brick_lo[b, 0]
        by = brick_lo[b, 1]
        bz = brick_lo[b, 2]
        lx = min(bsize, nx - 1 - bx) + 1
        ly = min(bsize, ny - 1 - by) + 1
        lz = min(bsize, nz - 1 - bz) + 1
        n_loc = lx * ly * lz
        d2 = np.empty(n_loc, np.float32)
        nearest = np.empty(n_loc, np.int32)
        slot = np.empty(n_loc, np.int32)
        val = np.empty(n_loc, np.float32)
        samples = pair_sample[pair_start[b]:pair_start[b + 1]]
        m = _sdf.evaluate_window(points, normals, origin, h, band, sigma, method, bx, by, bz, lx, ly, lz,
                                 samples, d2, nearest, slot, val)
        n_band_all[b] = m
        owned = 0
        pos = 0
        neg = 0
        for t in range(n_loc):
            if slot[t] >= 0:
                k = t % lz
                j = (t // lz) % ly
                i = t // (ly * lz)
                if i < bsize and j < bsize and k < bsize:
                    owned += 1
                    if val[t] < 0:
                        neg += 1
                    else:
                        pos += 1
        n_band_owned[b] = owned
        sign_count[b, 0] = pos
        sign_count[b, 1] = neg
        # crossing cells and their parents
        hb = bsize // 2
        pflag = np.zeros(hb * hb * hb, np.uint8)
        nc = 0
        for i in range(lx - 1):
            for j in range(ly - 1):
                for k in range(lz - 1):
                    inside = 0
                    ok = True
                    for c in range(8):
                        t = ((i + (c & 1)) * ly + (j + ((c >> 1) & 1))) * lz + (k + ((c >> 2) & 1))
                        if slot[t] < 0:
                            ok = False
                            break
                        if val[t] < 0:
                            inside += 1
                    if ok and inside != 0 and inside != 8:
                        cross_key[b, nc] = pack_key(bx + i, by + j, bz + k, bits)
                        nc += 1
                        pflag[((i >> 1) * hb + (j >> 1)) * hb + (k >> 1)] = 1
        n_cross[b] = nc
        # corners of the finest leaves: the 3 x 3 x 3 points of every refined parent
        cidx = np.full(n_loc, -1, np.int32)
        npar = 0
        ncor = 0
        for pi in range(hb):
            for pj in range(hb):
                for pk in range(hb):
                    if pflag[(pi * hb + pj) * hb + pk] == 0:
                        continue
                    par_key[b, npar] = pack_key(bx + 2 * pi, by + 2 * pj, bz + 2 * pk, bits)
                    npar += 1
                    for di in range(3):
                        for dj in range(3):
                            for dk in range(3):
                                i = 2 * pi + di
                                j = 2 * pj + dj
                                k = 2 * pk + dk
                                if i >= lx or j >= ly or k >= lz:
                                    continue
                                t = (i * ly + j) * lz + k
                                if cidx[t] < 0:
                                    cidx[t] = ncor
                                    corner_key[b, ncor] = pack_key(bx + i, by + j, bz + k, bits)
                                    corner_val[b, ncor] = val[t]
                                    ncor += 1
        n_par[b] = npar
        n_corner[b] = ncor
        for u in range(nc):
            key = cross_key[b, u]
            mask = (np.int64(1) << bits) - 1
            i = ((key >> (2 * bits)) & mask) - bx
            j = ((key >> bits) & mask) - by
            k = (key & mask) - bz
            for c in range(8):
                t = ((i + (c & 1)) * ly + (j + ((c >> 1) & 1))) * lz + (k + ((c >> 2) & 1))
                cross_corner[b, u, c] = cidx[t]


@njit(cache=True)
def morton_encode(coords, level):
    """Morton codes of (N, 3) integer cell coordinates at ``level``: bit ``3 b + a`` is bit ``b`` of axis ``a``
    (so the lowest three bits are the octant, x lowest, as the corner order of ``recon.extract.tables``)."""
    n = coords.shape[0]
    out = np.empty(n, np.int64)
    for t in range(n):
        code = np.int64(0)
        for bit in range(level):
            for a in range(3):
                code |= ((np.int64(coords[t, a]) >> bit) & 1) << (3 * bit + a)
        out[t] = code
    return out


@njit(cache=True)
def morton_decode(codes, level):
    """(N, 3) int32 cell coordinates of Morton ``codes`` at ``level``."""
    n = codes.shape[0]
    out = np.zeros((n, 3), np.int32)
    for t in range(n):
        c = codes[t]
        for bit in range(level):
            for a in range(3):
                out[t, a] |= np.int32(((c >> (3 * bit + a)) & 1) << bit)
    return out
