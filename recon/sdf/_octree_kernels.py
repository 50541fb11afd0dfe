"""Numba kernels of the adaptive (octree) signed distance: no validation, no I/O.

The wrappers in ``octree.py`` validate and call these.  Every kernel's result
is independent of the thread count: parallel loops run over blocks (or
bricks), and each writes only its own slots of the output buffers.

Levels and blocks.  Level ``l`` of a depth-``D`` octree samples the finest grid
(the dense grid of ``sample_sdf(..., resolution=2**D)``) every ``s = 2**(D - l)``
points: its grid point ``p`` is the finest point ``s * p``, at ``origin + (s * h) * p``.
A *block* of level ``l`` holds ``B`` cells a side: block ``q`` holds the level's
grid points ``[q * B, (q + 1) * B]`` along each axis (closed: neighbouring
blocks share their faces), clipped to the grid.  A block is evaluated alone,
from the samples whose band ball meets it, into ``(B + 1)**3`` local entries
(local point ``(i, j, k)`` is entry ``(i * (B + 1) + j) * (B + 1) + k``; NaN
outside the band and outside the grid), so no array ever spans the grid.

Every block is evaluated by the dense grid's own kernel,
``recon.sdf._kernels.evaluate_window``.  At the finest level (``s = 1``, the
spacing ``h`` itself) the same samples visit a point in the same order with
the same global coordinates, so every value equals the dense grid's bit for
bit; coarser levels use the spacing ``s * h`` and only guide the refinement.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from recon.sdf import _kernels as _sdf


@njit(cache=True, inline="always")
def pack_key(x, y, z, bits):
    """Integer key of finest-level grid point ``(x, y, z)``: ``bits`` bits per axis, x highest."""
    return (np.int64(x) << (2 * bits)) | (np.int64(y) << bits) | np.int64(z)


@njit(cache=True, parallel=True)
def evaluate_blocks(points, normals, origin, h, nx, ny, nz, band, sigma, method, bsize,
                    blk_lo, pair_first, pair_end, pair_sample, vals, n_band):
    """Evaluate a chunk of blocks of one level.

    Parameters
    ----------
    points, normals, origin, band, sigma, method
        As ``_kernels.evaluate_window``.
    h : float
        The level's spacing (``s * h``; the finest ``h`` at the finest level).
    nx, ny, nz : int
        The level's grid points per axis.
    bsize : int
        Cells per block side ``B``.
    blk_lo : (m, 3) int64
        Lowest grid point of each block (inside the grid).
    pair_first, pair_end : (m,) int64; pair_sample : (P,) int64
        Samples whose band ball may meet block ``b``:
        ``pair_sample[pair_first[b]:pair_end[b]]``, increasing.
    vals : (m, (B + 1)**3) float32, out
        The field at the block's points, NaN outside the band or the grid.
    n_band : (m,) int64, out
        Band points per block.
    """
    m = blk_lo.shape[0]
    w = bsize + 1
    for b in prange(m):
        bx = blk_lo[b, 0]
        by = blk_lo[b, 1]
        bz = blk_lo[b, 2]
        lx = min(bsize, nx - 1 - bx) + 1
        ly = min(bsize, ny - 1 - by) + 1
        lz = min(bsize, nz - 1 - bz) + 1
        n_loc = lx * ly * lz
        d2 = np.empty(n_loc, np.float32)
        nearest = np.empty(n_loc, np.int32)
        slot = np.empty(n_loc, np.int32)
        val = np.empty(n_loc, np.float32)
        samples = pair_sample[pair_first[b]:pair_end[b]]
        n_band[b] = _sdf.evaluate_window(points, normals, origin, h, band, sigma, method, bx, by, bz,
                                         lx, ly, lz, samples, d2, nearest, slot, val)
        for t in range(w * w * w):
            vals[b, t] = np.nan
        for i in range(lx):
            for j in range(ly):
                for k in range(lz):
                    vals[b, (i * w + j) * w + k] = val[(i * ly + j) * lz + k]


@njit(cache=True, parallel=True)
def classify_blocks(vals, bsize, near, child_mask, face_mask):
    """Where the surface may pass in each evaluated block: which octants to refine, which faces to cross.

    A cell is *mixed* when its corners in the band carry both signs (inside =
    ``v < 0``).  Every crossing cell (8 corners in the band, both signs) is
    mixed, and so is its neighbour across any face whose 4 corners carry both
    signs: following such faces from one crossing cell reaches every crossing
    cell of its piece of mesh.  A cell (or face) is *near* when it is mixed or
    one of its band corners has ``|v| <= near``: the surface may pass through
    it between its corners.

    Parameters
    ----------
    vals : (m, (B + 1)**3) float32
        From :func:`evaluate_blocks`.
    bsize : int
        ``B``, even.
    near : float
        See above (0: mixed cells and faces only).
    child_mask : (m,) uint8, out
        Bit ``o`` set when octant ``o`` of the block (``B / 2`` cells a side,
        octant bit order of ``octree.py``) holds a near cell: the next level's
        block ``2 q + (o & 1, (o >> 1) & 1, (o >> 2) & 1)`` must be evaluated.
    face_mask : (m,) uint8, out
        Bit ``2 a`` (``2 a + 1``) set when a near face of a cell lies on the
        block's low (high) face along axis ``a``: the neighbouring block across
        it must be evaluated too.
    """
    m = vals.shape[0]
    w = bsize + 1
    hb = bsize // 2
    for b in prange(m):
        cm = 0
        fm = 0
        for i in range(bsize):
            for j in range(bsize):
                for k in range(bsize):
                    pos = 0
                    neg = 0
                    low = 0
                    for c in range(8):
                        v = vals[b, ((i + (c & 1)) * w + (j + ((c >> 1) & 1))) * w + (k + ((c >> 2) & 1))]
                        if v == v:
                            if v < 0:
                                neg |= 1 << c
                            else:
                                pos |= 1 << c
                            if abs(v) <= near:
                                low |= 1 << c
                    if (pos == 0 or neg == 0) and low == 0:
                        continue
                    cm |= 1 << ((i >= hb) + 2 * (j >= hb) + 4 * (k >= hb))
                    # faces of the cell on the block's faces: corners with bit a equal to 0 (low) or 1 (high)
                    for a in range(3):
                        coord = i if a == 0 else (j if a == 1 else k)
                        if coord == 0 or coord == bsize - 1:
                            side = 0 if coord == 0 else 1
                            sel = 0
                            for c in range(8):
                                if ((c >> a) & 1) == side:
                                    sel |= 1 << c
                            if ((pos & sel) != 0 and (neg & sel) != 0) or (low & sel) != 0:
                                fm |= 1 << (2 * a + side)
        child_mask[b] = cm
        face_mask[b] = fm


@njit(cache=True, parallel=True)
def emit_finest(vals, blk_lo, bsize, bits, n_cross, n_par, n_corner, par_key, cross_key, cross_corner,
                corner_key, corner_val):
    """The octree parts in a chunk of finest-level blocks.

    A *crossing cell* is a finest cell whose 8 corners are all in the band
    with both signs among them: exactly the cells the dense grid's marching
    cubes keeps and triangulates (see ``octree.py``).  Its parent at level
    ``depth - 1`` is a *refined parent* (``B`` is even, so parents never
    straddle blocks); the parent's 8 children are finest leaves and its
    3 x 3 x 3 grid points are their corners.

    Parameters
    ----------
    vals : (m, (B + 1)**3) float32
        Finest-level values from :func:`evaluate_blocks`.
    blk_lo : (m, 3) int64
    bsize, bits : int
        ``B`` and bits per axis of the keys.
    n_cross, n_par, n_corner : (m,) int64, out
        Crossing cells, refined parents, emitted corners per block.
    par_key : (m, (B/2)**3) int64, out
        Refined parents, as ``pack_key`` of their finest-level lowest corner.
    cross_key : (m, B**3) int64, out; cross_corner : (m, B**3, 8) int32, out
        Crossing cells (``pack_key`` of the lowest corner) and the positions of
        their 8 corners (corner order of ``recon.extract.tables``) in the
        block's emitted corner list.
    corner_key : (m, (B+1)**3) int64, out; corner_val : (m, (B+1)**3) float32, out
        Corners of the finest leaves in the block (NaN outside the band).
    """
    m = vals.shape[0]
    w = bsize + 1
    hb = bsize // 2
    for b in prange(m):
        bx = blk_lo[b, 0]
        by = blk_lo[b, 1]
        bz = blk_lo[b, 2]
        pflag = np.zeros(hb * hb * hb, np.uint8)
        nc = 0
        for i in range(bsize):
            for j in range(bsize):
                for k in range(bsize):
                    inside = 0
                    ok = True
                    for c in range(8):
                        v = vals[b, ((i + (c & 1)) * w + (j + ((c >> 1) & 1))) * w + (k + ((c >> 2) & 1))]
                        if not (v == v):
                            ok = False
                            break
                        if v < 0:
                            inside += 1
                    if ok and inside != 0 and inside != 8:
                        cross_key[b, nc] = pack_key(bx + i, by + j, bz + k, bits)
                        nc += 1
                        pflag[((i >> 1) * hb + (j >> 1)) * hb + (k >> 1)] = 1
        n_cross[b] = nc
        cidx = np.full(w * w * w, -1, np.int32)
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
                                t = (i * w + j) * w + k
                                if cidx[t] < 0:
                                    cidx[t] = ncor
                                    corner_key[b, ncor] = pack_key(bx + i, by + j, bz + k, bits)
                                    corner_val[b, ncor] = vals[b, t]
                                    ncor += 1
        n_par[b] = npar
        n_corner[b] = ncor
        mask = (np.int64(1) << bits) - 1
        for u in range(nc):
            key = cross_key[b, u]
            i = ((key >> (2 * bits)) & mask) - bx
            j = ((key >> bits) & mask) - by
            k = (key & mask) - bz
            for c in range(8):
                t = ((i + (c & 1)) * w + (j + ((c >> 1) & 1))) * w + (k + ((c >> 2) & 1))
                cross_corner[b, u, c] = cidx[t]


@njit(cache=True)
def sign_votes(vals, blk_lo, bsize, stride, brick, nb_y, nb_z, counts):
    """Add the band points each block owns (its half-open box) to the sign counts of their finest bricks.

    Parameters
    ----------
    vals : (m, (B + 1)**3) float32
    blk_lo : (m, 3) int64
        At the level of ``vals``.
    bsize, stride, brick : int
        ``B``, the level's stride ``s`` and the finest brick's cells.
    nb_y, nb_z : int
        Finest bricks along y and z.
    counts : (n_bricks, 2) int64, in/out
        Per finest brick (C order), points with value ``>= 0`` and ``< 0``.
    """
    w = bsize + 1
    for b in range(vals.shape[0]):
        for i in range(bsize):
            for j in range(bsize):
                for k in range(bsize):
                    v = vals[b, (i * w + j) * w + k]
                    if not (v == v):
                        continue
                    qx = (blk_lo[b, 0] + i) * stride // brick
                    qy = (blk_lo[b, 1] + j) * stride // brick
                    qz = (blk_lo[b, 2] + k) * stride // brick
                    counts[(qx * nb_y + qy) * nb_z + qz, 0 if v >= 0 else 1] += 1


@njit(cache=True, parallel=True)
def count_band_points(points, origin, h, nx, ny, nz, band, bsize, brick_lo, pair_start, pair_sample, counts):
    """Grid points within ``band`` of a sample, per brick: the dense grid's ``points_evaluated``, not evaluated.

    A point is in the band when ``float32(min dd) <= float32(band**2)`` over
    the samples whose ball loop (``_kernels.evaluate_window``'s pass 1, same
    ranges, same arithmetic) visits it.  Along a row of the ball that test
    holds on an interval (``dd`` falls then rises along the row, and rounding
    is monotone), so each sample marks an interval of bits of the row's mask
    after trimming its ends: the work is per row of the ball, not per point.

    Parameters
    ----------
    brick_lo : (nb, 3) int64; pair_start : (nb + 1,) int64; pair_sample : (P,) int64
        Bricks of ``bsize <= 64`` cells and their samples (``grid.brick_pairs``);
        brick ``b`` counts the points of its half-open box ``[lo, lo + bsize)``.
    counts : (nb,) int64, out
    """
    nb = brick_lo.shape[0]
    rb = band / h
    rb2 = rb * rb
    cut = np.float32(band * band)
    for b in prange(nb):
        bx = brick_lo[b, 0]
        by = brick_lo[b, 1]
        bz = brick_lo[b, 2]
        ex = min(bx + bsize, nx) - 1
        ey = min(by + bsize, ny) - 1
        ez = min(bz + bsize, nz) - 1
        lyy = ey - by + 1
        rows = np.zeros((ex - bx + 1) * lyy, np.uint64)
        for q in range(pair_start[b], pair_start[b + 1]):
            s = pair_sample[q]
            cx = (points[s, 0] - origin[0]) / h
            cy = (points[s, 1] - origin[1]) / h
            cz = (points[s, 2] - origin[2]) / h
            i0, i1 = _sdf._ball_range(cx, rb, bx, ex)
            for i in range(i0, i1 + 1):
                dx = i - cx
                rx = rb2 - dx * dx
                if rx < 0.0:
                    continue
                j0, j1 = _sdf._ball_range(cy, math.sqrt(rx), by, ey)
                for j in range(j0, j1 + 1):
                    dy = j - cy
                    ry = rx - dy * dy
                    if ry < 0.0:
                        continue
                    k0, k1 = _sdf._ball_range(cz, math.sqrt(ry), bz, ez)
                    while k0 <= k1:
                        dz = k0 - cz
                        if np.float32((dx * dx + dy * dy + dz * dz) * h * h) <= cut:
                            break
                        k0 += 1
                    while k1 >= k0:
                        dz = k1 - cz
                        if np.float32((dx * dx + dy * dy + dz * dz) * h * h) <= cut:
                            break
                        k1 -= 1
                    if k0 > k1:
                        continue
                    n = k1 - k0 + 1
                    bits = np.uint64(0xFFFFFFFFFFFFFFFF) if n == 64 else (np.uint64(1) << np.uint64(n)) - np.uint64(1)
                    rows[(i - bx) * lyy + (j - by)] |= bits << np.uint64(k0 - bz)
        total = 0
        for r in range(rows.shape[0]):
            x = rows[r]
            while x:
                x &= x - np.uint64(1)
                total += 1
        counts[b] = total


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
