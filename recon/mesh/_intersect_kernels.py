"""Numba kernels of the self-intersection test (orchestration and the documented rules: intersect.py).

``tri_tri(W, tol)`` decides one pair of triangles given as a (2, 3, 3) float64 array;
``bin_faces`` / ``grid_pairs`` are the broad phase: every face is put in the cells of a uniform grid
that its bounding box overlaps, the cells are bucketed by a hash of their 4x4x4 block (a counting
sort), and each pair of faces sharing a cell is decided once, in the cell holding the low corner of
their boxes' overlap.  The faces come in spatial (Morton) order, so a bucket's faces sit together
in memory.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(cache=True, inline="always")
def _cross(ux, uy, uz, wx, wy, wz):
    return uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx


# The pair kernels read the two triangles from one (2, 3, 3) work array ``W``: ``W[t, k]`` is corner
# ``k`` of triangle ``t`` (0: A, 1: B).  Indexing it, rather than slicing views, keeps the inner loop
# free of reference counting (atomic, and contended when the threads share an array).


@njit(cache=True, inline="always")
def _side(nx, ny, nz, W, t, i, j, px, py, pz):
    """Signed distance of point ``p`` from the line ``W[t, i] W[t, j]``, within the plane of unit normal ``n``."""
    ux = W[t, j, 0] - W[t, i, 0]
    uy = W[t, j, 1] - W[t, i, 1]
    uz = W[t, j, 2] - W[t, i, 2]
    cx, cy, cz = _cross(ux, uy, uz, px - W[t, i, 0], py - W[t, i, 1], pz - W[t, i, 2])
    length = math.sqrt(ux * ux + uy * uy + uz * uz)
    if length == 0.0:
        return 0.0
    return (nx * cx + ny * cy + nz * cz) / length


@njit(cache=True, inline="always")
def _snap(d, tol):
    return 0.0 if abs(d) <= tol else d


@njit(cache=True)
def _strictly_inside(nx, ny, nz, W, t, px, py, pz, tol):
    """Point ``p`` inside triangle ``W[t]`` (coplanar; ``n`` its unit normal by winding) by more than ``tol``."""
    for e in range(3):
        if _side(nx, ny, nz, W, t, e, (e + 1) % 3, px, py, pz) <= tol:
            return False
    return True


@njit(cache=True)
def _coplanar_overlap(nx, ny, nz, W, ta, tol):
    """Interiors of the coplanar triangles ``W[ta]`` and ``W[1 - ta]`` overlap by more than ``tol``.

    ``n`` is ``W[ta]``'s unit normal.  True on a proper crossing of two edges (each endpoint farther
    than ``tol`` from the other's line), on a corner of one strictly inside the other, or on a
    centroid strictly inside the other (which catches coincident triangles and one inscribed in the
    other, corners on its edges).
    """
    tb = 1 - ta
    bx, by, bz = _cross(W[tb, 1, 0] - W[tb, 0, 0], W[tb, 1, 1] - W[tb, 0, 1], W[tb, 1, 2] - W[tb, 0, 2],
                        W[tb, 2, 0] - W[tb, 0, 0], W[tb, 2, 1] - W[tb, 0, 1], W[tb, 2, 2] - W[tb, 0, 2])
    sb = 1.0 if nx * bx + ny * by + nz * bz >= 0.0 else -1.0  # B's winding against n
    mx = sb * nx
    my = sb * ny
    mz = sb * nz
    for i in range(3):
        i2 = (i + 1) % 3
        for k in range(3):
            k2 = (k + 1) % 3
            o1 = _side(nx, ny, nz, W, ta, i, i2, W[tb, k, 0], W[tb, k, 1], W[tb, k, 2])
            o2 = _side(nx, ny, nz, W, ta, i, i2, W[tb, k2, 0], W[tb, k2, 1], W[tb, k2, 2])
            if not ((o1 > tol and o2 < -tol) or (o1 < -tol and o2 > tol)):
                continue
            o3 = _side(nx, ny, nz, W, tb, k, k2, W[ta, i, 0], W[ta, i, 1], W[ta, i, 2])
            o4 = _side(nx, ny, nz, W, tb, k, k2, W[ta, i2, 0], W[ta, i2, 1], W[ta, i2, 2])
            if (o3 > tol and o4 < -tol) or (o3 < -tol and o4 > tol):
                return True
    for k in range(3):
        if _strictly_inside(nx, ny, nz, W, ta, W[tb, k, 0], W[tb, k, 1], W[tb, k, 2], tol):
            return True
        if _strictly_inside(mx, my, mz, W, tb, W[ta, k, 0], W[ta, k, 1], W[ta, k, 2], tol):
            return True
    cx = (W[tb, 0, 0] + W[tb, 1, 0] + W[tb, 2, 0]) / 3.0
    cy = (W[tb, 0, 1] + W[tb, 1, 1] + W[tb, 2, 1]) / 3.0
    cz = (W[tb, 0, 2] + W[tb, 1, 2] + W[tb, 2, 2]) / 3.0
    if _strictly_inside(nx, ny, nz, W, ta, cx, cy, cz, tol):
        return True
    cx = (W[ta, 0, 0] + W[ta, 1, 0] + W[ta, 2, 0]) / 3.0
    cy = (W[ta, 0, 1] + W[ta, 1, 1] + W[ta, 2, 1]) / 3.0
    cz = (W[ta, 0, 2] + W[ta, 1, 2] + W[ta, 2, 2]) / 3.0
    return _strictly_inside(mx, my, mz, W, tb, cx, cy, cz, tol)


@njit(cache=True, inline="always")
def _lerp(W, t, i, j, di, dj):
    s = di / (di - dj)
    return (W[t, i, 0] + (W[t, j, 0] - W[t, i, 0]) * s, W[t, i, 1] + (W[t, j, 1] - W[t, i, 1]) * s,
            W[t, i, 2] + (W[t, j, 2] - W[t, i, 2]) * s)


@njit(cache=True)
def _plane_section(W, t, d0, d1, d2):
    """The segment where triangle ``W[t]`` meets the plane its signed distances ``d`` refer to (6 floats).

    Its ends are corners with ``d == 0`` (snapped) and crossings of edges whose ends lie on opposite
    sides: at most 2 unless every ``d`` is 0 (the coplanar case, handled before); one point is
    returned twice.
    """
    px = py = pz = qx = qy = qz = 0.0
    m = 0
    for i in range(3):
        di = d0 if i == 0 else (d1 if i == 1 else d2)
        j = (i + 1) % 3
        dj = d0 if j == 0 else (d1 if j == 1 else d2)
        if di == 0.0:
            x, y, z = W[t, i, 0], W[t, i, 1], W[t, i, 2]
        elif (di > 0.0 and dj < 0.0) or (di < 0.0 and dj > 0.0):
            x, y, z = _lerp(W, t, i, j, di, dj)
        else:
            continue
        if m == 0:
            px, py, pz = x, y, z
        else:
            qx, qy, qz = x, y, z
        m += 1
        if m == 2:
            break
    if m == 1:
        qx, qy, qz = px, py, pz
    return px, py, pz, qx, qy, qz


@njit(cache=True, inline="always")
def _dist(nx, ny, nz, W, t, k, o):
    """Signed distance of corner ``W[t, k]`` from the plane of unit normal ``n`` through ``W[o, 0]``."""
    return (nx * (W[t, k, 0] - W[o, 0, 0]) + ny * (W[t, k, 1] - W[o, 0, 1])
            + nz * (W[t, k, 2] - W[o, 0, 2]))


@njit(cache=True)
def tri_tri(W, tol):
    """Whether triangles ``W[0]`` and ``W[1]`` ((2, 3, 3) float64) intersect beyond what they share.

    Corners are shared when their coordinates are equal.  Rules (intersect.py documents them):
    3 shared corners: False (a duplicated face).  A triangle thinner than ``tol`` (degenerate): False.
    2 shared (an edge): True only when coplanar within ``tol`` and folded over (the third corners on
    the same side of the edge by more than ``tol``).  Otherwise the two plane sections, or the 2D
    overlap when coplanar within ``tol``, must overlap by more than ``tol``, and not only along an
    edge of each (boundary on boundary, like a T-junction): touching at a point does not count;
    1 shared corner is thus tested beyond that corner.
    """
    sa = 0
    sb = 0
    ns = 0
    for i in range(3):
        for j in range(3):
            if ((sb >> j) & 1) == 0 and W[0, i, 0] == W[1, j, 0] and W[0, i, 1] == W[1, j, 1] \
                    and W[0, i, 2] == W[1, j, 2]:
                sa |= 1 << i
                sb |= 1 << j
                ns += 1
                break
    if ns == 3:
        return False
    ax, ay, az = _cross(W[0, 1, 0] - W[0, 0, 0], W[0, 1, 1] - W[0, 0, 1], W[0, 1, 2] - W[0, 0, 2],
                        W[0, 2, 0] - W[0, 0, 0], W[0, 2, 1] - W[0, 0, 1], W[0, 2, 2] - W[0, 0, 2])
    la = math.sqrt(ax * ax + ay * ay + az * az)
    ea = 0.0
    for i in range(3):
        j = (i + 1) % 3
        ea = max(ea, (W[0, j, 0] - W[0, i, 0]) ** 2 + (W[0, j, 1] - W[0, i, 1]) ** 2
                 + (W[0, j, 2] - W[0, i, 2]) ** 2)
    if la <= tol * math.sqrt(ea):  # thinner than tol (height = 2 area / longest edge)
        return False
    ax /= la
    ay /= la
    az /= la
    if ns == 2:
        # two planes through one edge meet only along it, unless coplanar and folded over: B's third
        # corner in A's plane and on A's side of the edge
        r = 0
        while (sa >> r) & 1:
            r += 1
        s = 0
        while (sb >> s) & 1:
            s += 1
        if abs(_dist(ax, ay, az, W, 1, s, 0)) > tol:
            return False
        p = (r + 1) % 3
        q = (r + 2) % 3
        hr = _side(ax, ay, az, W, 0, p, q, W[0, r, 0], W[0, r, 1], W[0, r, 2])  # > 0: A's own winding
        hs = _side(ax, ay, az, W, 0, p, q, W[1, s, 0], W[1, s, 1], W[1, s, 2])
        return hr > tol and hs > tol
    # signed distances of B's corners from A's plane (shared corners: 0), snapped to 0 within tol
    b0 = 0.0 if sb & 1 else _snap(_dist(ax, ay, az, W, 1, 0, 0), tol)
    b1 = 0.0 if sb & 2 else _snap(_dist(ax, ay, az, W, 1, 1, 0), tol)
    b2 = 0.0 if sb & 4 else _snap(_dist(ax, ay, az, W, 1, 2, 0), tol)
    if (b0 > 0.0 and b1 > 0.0 and b2 > 0.0) or (b0 < 0.0 and b1 < 0.0 and b2 < 0.0):
        return False
    bx, by, bz = _cross(W[1, 1, 0] - W[1, 0, 0], W[1, 1, 1] - W[1, 0, 1], W[1, 1, 2] - W[1, 0, 2],
                        W[1, 2, 0] - W[1, 0, 0], W[1, 2, 1] - W[1, 0, 1], W[1, 2, 2] - W[1, 0, 2])
    lb = math.sqrt(bx * bx + by * by + bz * bz)
    eb = 0.0
    for i in range(3):
        j = (i + 1) % 3
        eb = max(eb, (W[1, j, 0] - W[1, i, 0]) ** 2 + (W[1, j, 1] - W[1, i, 1]) ** 2
                 + (W[1, j, 2] - W[1, i, 2]) ** 2)
    if lb <= tol * math.sqrt(eb):
        return False
    bx /= lb
    by /= lb
    bz /= lb
    a0 = 0.0 if sa & 1 else _snap(_dist(bx, by, bz, W, 0, 0, 1), tol)
    a1 = 0.0 if sa & 2 else _snap(_dist(bx, by, bz, W, 0, 1, 1), tol)
    a2 = 0.0 if sa & 4 else _snap(_dist(bx, by, bz, W, 0, 2, 1), tol)
    if (a0 > 0.0 and a1 > 0.0 and a2 > 0.0) or (a0 < 0.0 and a1 < 0.0 and a2 < 0.0):
        return False
    if b0 == 0.0 and b1 == 0.0 and b2 == 0.0:  # B in A's plane
        return _coplanar_overlap(ax, ay, az, W, 0, tol)
    if a0 == 0.0 and a1 == 0.0 and a2 == 0.0:
        return _coplanar_overlap(bx, by, bz, W, 1, tol)
    if (a0 == 0.0) + (a1 == 0.0) + (a2 == 0.0) == 2 and (b0 == 0.0) + (b1 == 0.0) + (b2 == 0.0) == 2:
        return False  # each meets the other's plane along one of its edges: boundary on boundary
    pax, pay, paz, qax, qay, qaz = _plane_section(W, 0, a0, a1, a2)
    pbx, pby, pbz, qbx, qby, qbz = _plane_section(W, 1, b0, b1, b2)
    # both sections lie on the planes' common line: its direction from the longer one (no cross
    # product of nearly parallel normals)
    ux = qax - pax
    uy = qay - pay
    uz = qaz - paz
    wx = qbx - pbx
    wy = qby - pby
    wz = qbz - pbz
    lu = ux * ux + uy * uy + uz * uz
    lw = wx * wx + wy * wy + wz * wz
    if lw > lu:
        ux, uy, uz, lu = wx, wy, wz, lw
    lu = math.sqrt(lu)
    if lu <= tol:
        return False
    ux /= lu
    uy /= lu
    uz /= lu
    t1 = ux * (qax - pax) + uy * (qay - pay) + uz * (qaz - paz)
    s0 = ux * (pbx - pax) + uy * (pby - pay) + uz * (pbz - paz)
    s1 = ux * (qbx - pax) + uy * (qby - pay) + uz * (qbz - paz)
    lo = max(min(0.0, t1), min(s0, s1))
    hi = min(max(0.0, t1), max(s0, s1))
    return hi - lo > tol


@njit(cache=True, parallel=True)
def face_boxes(tri):
    """Bounding boxes ``lo``, ``hi`` (F, 3) of triangles ``tri`` (F, 3, 3)."""
    F = tri.shape[0]
    lo = np.empty((F, 3))
    hi = np.empty((F, 3))
    for t in prange(F):
        for c in range(3):
            x0 = tri[t, 0, c]
            x1 = tri[t, 1, c]
            x2 = tri[t, 2, c]
            lo[t, c] = min(x0, min(x1, x2))
            hi[t, c] = max(x0, max(x1, x2))
    return lo, hi


@njit(cache=True)
def count_cells(lo, hi, origin, h):
    """Total (face, cell) entries of a grid of cell ``h`` from ``origin``."""
    n = 0
    for t in range(lo.shape[0]):
        m = 1
        for c in range(3):
            m *= int(math.floor((hi[t, c] - origin[c]) / h)) - int(math.floor((lo[t, c] - origin[c]) / h)) + 1
        n += m
    return n


@njit(cache=True, inline="always")
def _bucket_of(i, j, k, shift):
    """Bucket of cell ``(i, j, k)``: a hash of its 4x4x4 block (Fibonacci hashing: the top bits of
    ``key * 2**64 / golden ratio``), then its place in the block, so that the cells of a block, and
    the (spatially sorted) faces in them, are consecutive in memory."""
    blk = ((i >> 2) * np.int64(0x1F1F1F1F) + (j >> 2)) * np.int64(0x3B9ACA07) + (k >> 2)
    hb = np.int64((np.uint64(blk) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(shift))
    loc = (i & 1) | ((j & 1) << 1) | ((k & 1) << 2) | ((i & 2) << 2) | ((j & 2) << 3) | ((k & 2) << 4)
    return (hb << 6) | loc


@njit(cache=True)
def bin_faces(lo, hi, origin, h, dims, nbits):
    """Bucket (face, cell) entries by their cell: ``(start, cell_key, face)``.

    ``lo``, ``hi`` (F, 3) are the faces' boxes; a cell is ``floor((x - origin) / h)`` per axis,
    keyed ``(ix * dims[1] + iy) * dims[2] + iz``; ``2**(nbits + 6)`` buckets (``2**nbits`` hashed
    blocks of 64 cells), ``start`` (nb + 1,) their offsets into ``cell_key`` / ``face``, faces in
    increasing order within a bucket.
    """
    nb = 1 << (nbits + 6)
    shift = 64 - nbits
    F = lo.shape[0]
    count = np.zeros(nb + 1, dtype=np.int64)
    for t in range(F):
        i0 = int(math.floor((lo[t, 0] - origin[0]) / h))
        i1 = int(math.floor((hi[t, 0] - origin[0]) / h))
        j0 = int(math.floor((lo[t, 1] - origin[1]) / h))
        j1 = int(math.floor((hi[t, 1] - origin[1]) / h))
        k0 = int(math.floor((lo[t, 2] - origin[2]) / h))
        k1 = int(math.floor((hi[t, 2] - origin[2]) / h))
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                for k in range(k0, k1 + 1):
                    count[_bucket_of(i, j, k, shift) + 1] += 1
    for b in range(nb):
        count[b + 1] += count[b]
    start = count.copy()
    n = count[nb]
    cell_key = np.empty(n, dtype=np.int64)
    face = np.empty(n, dtype=np.int32)
    for t in range(F):
        i0 = int(math.floor((lo[t, 0] - origin[0]) / h))
        i1 = int(math.floor((hi[t, 0] - origin[0]) / h))
        j0 = int(math.floor((lo[t, 1] - origin[1]) / h))
        j1 = int(math.floor((hi[t, 1] - origin[1]) / h))
        k0 = int(math.floor((lo[t, 2] - origin[2]) / h))
        k1 = int(math.floor((hi[t, 2] - origin[2]) / h))
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                for k in range(k0, k1 + 1):
                    b = _bucket_of(i, j, k, shift)
                    cell_key[count[b]] = (i * dims[1] + j) * dims[2] + k
                    face[count[b]] = t
                    count[b] += 1
    return start, cell_key, face


@njit(cache=True)
def _bucket(b, start, cell_key, face, tri, lo, hi, cell0, dims, tol, W, out, n_out):
    """Decide the pairs of bucket ``b``; write the first ``n_out`` hits into ``out``; return the hit count."""
    hits = 0
    for x in range(start[b], start[b + 1]):
        key = cell_key[x]
        i = face[x]
        for y in range(x + 1, start[b + 1]):
            if cell_key[y] != key:
                continue
            j = face[y]
            if i == j:
                continue
            if (lo[i, 0] > hi[j, 0] or lo[j, 0] > hi[i, 0] or lo[i, 1] > hi[j, 1] or lo[j, 1] > hi[i, 1]
                    or lo[i, 2] > hi[j, 2] or lo[j, 2] > hi[i, 2]):
                continue
            # decide the pair once: in the cell of the low corner of the boxes' overlap
            ci = max(cell0[i, 0], cell0[j, 0])
            cj = max(cell0[i, 1], cell0[j, 1])
            ck = max(cell0[i, 2], cell0[j, 2])
            if (ci * dims[1] + cj) * dims[2] + ck != key:
                continue
            for k in range(3):
                for c in range(3):
                    W[0, k, c] = tri[i, k, c]
                    W[1, k, c] = tri[j, k, c]
            if tri_tri(W, tol):
                if hits < n_out:
                    out[hits, 0] = min(i, j)
                    out[hits, 1] = max(i, j)
                hits += 1
    return hits


_CHUNK = 4096  # buckets per parallel task (one work array each)


@njit(cache=True, parallel=True)
def grid_pairs(start, cell_key, face, tri, lo, hi, origin, h, dims, tol):
    """The intersecting face pairs ``(P, 2)`` int64 (``i < j``), in bucket order (the caller sorts)."""
    nb = start.shape[0] - 1
    F = lo.shape[0]
    cell0 = np.empty((F, 3), dtype=np.int64)  # each box's low cell
    for t in prange(F):
        for c in range(3):
            cell0[t, c] = int(math.floor((lo[t, c] - origin[c]) / h))
    counts = np.zeros(nb, dtype=np.int64)
    dummy = np.empty((0, 2), dtype=np.int64)
    n_chunks = (nb + _CHUNK - 1) // _CHUNK
    for c in prange(n_chunks):
        W = np.empty((2, 3, 3))
        for b in range(c * _CHUNK, min(nb, (c + 1) * _CHUNK)):
            counts[b] = _bucket(b, start, cell_key, face, tri, lo, hi, cell0, dims, tol, W, dummy, 0)
    offs = np.zeros(nb + 1, dtype=np.int64)
    for b in range(nb):
        offs[b + 1] = offs[b] + counts[b]
    pairs = np.empty((offs[nb], 2), dtype=np.int64)
    hit = np.flatnonzero(counts)
    for q in prange(hit.shape[0]):
        b = hit[q]
        W = np.empty((2, 3, 3))
        _bucket(b, start, cell_key, face, tri, lo, hi, cell0, dims, tol, W, pairs[offs[b]:offs[b + 1]],
                counts[b])
    return pairs
