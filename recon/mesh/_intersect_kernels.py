"""Numba kernels of the self-intersection test (orchestration and the documented rules: intersect.py).

``tri_tri(A, B, tol)`` decides one pair of triangles given as (3, 3) float64 corner rows;
``bin_faces`` / ``grid_pairs`` are the broad phase: every face is put in the cells of a uniform grid
that its bounding box overlaps, the cells are bucketed by a hash (a counting sort), and each pair of
faces sharing a cell is decided once, in the cell holding the low corner of their boxes' overlap.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(cache=True, inline="always")
def _cross(ux, uy, uz, wx, wy, wz):
    return uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx


@njit(cache=True, inline="always")
def _side(nx, ny, nz, T, i, j, P, k):
    """Signed distance of ``P[k]`` from the line ``T[i] T[j]``, within the plane of unit normal ``n``."""
    ux = T[j, 0] - T[i, 0]
    uy = T[j, 1] - T[i, 1]
    uz = T[j, 2] - T[i, 2]
    cx, cy, cz = _cross(ux, uy, uz, P[k, 0] - T[i, 0], P[k, 1] - T[i, 1], P[k, 2] - T[i, 2])
    length = math.sqrt(ux * ux + uy * uy + uz * uz)
    if length == 0.0:
        return 0.0
    return (nx * cx + ny * cy + nz * cz) / length


@njit(cache=True, inline="always")
def _snap(d, tol):
    return 0.0 if abs(d) <= tol else d


@njit(cache=True)
def _strictly_inside(nx, ny, nz, T, P, k, tol):
    """``P[k]`` inside triangle ``T`` (coplanar, unit normal ``n`` of ``T``'s winding) by more than ``tol``."""
    for e in range(3):
        if _side(nx, ny, nz, T, e, (e + 1) % 3, P, k) <= tol:
            return False
    return True


@njit(cache=True)
def _coplanar_overlap(nx, ny, nz, A, B, tol):
    """Interiors of coplanar ``A`` and ``B`` overlap by more than ``tol``; ``n`` is ``A``'s unit normal.

    True on a proper crossing of two edges (each endpoint farther than ``tol`` from the other's line),
    on a corner of one strictly inside the other, or on a centroid strictly inside the other (which
    catches coincident triangles and one inscribed in the other, corners on its edges).
    """
    # B's winding relative to A's normal: flip n for the tests inside B
    bx, by, bz = _cross(B[1, 0] - B[0, 0], B[1, 1] - B[0, 1], B[1, 2] - B[0, 2],
                        B[2, 0] - B[0, 0], B[2, 1] - B[0, 1], B[2, 2] - B[0, 2])
    sb = 1.0 if nx * bx + ny * by + nz * bz >= 0.0 else -1.0
    for i in range(3):
        i2 = (i + 1) % 3
        for k in range(3):
            k2 = (k + 1) % 3
            o1 = _side(nx, ny, nz, A, i, i2, B, k)
            o2 = _side(nx, ny, nz, A, i, i2, B, k2)
            if not ((o1 > tol and o2 < -tol) or (o1 < -tol and o2 > tol)):
                continue
            o3 = _side(nx, ny, nz, B, k, k2, A, i)
            o4 = _side(nx, ny, nz, B, k, k2, A, i2)
            if (o3 > tol and o4 < -tol) or (o3 < -tol and o4 > tol):
                return True
    for k in range(3):
        if _strictly_inside(nx, ny, nz, A, B, k, tol):
            return True
        if _strictly_inside(sb * nx, sb * ny, sb * nz, B, A, k, tol):
            return True
    C = np.empty((1, 3))
    for c in range(3):
        C[0, c] = (B[0, c] + B[1, c] + B[2, c]) / 3.0
    if _strictly_inside(nx, ny, nz, A, C, 0, tol):
        return True
    for c in range(3):
        C[0, c] = (A[0, c] + A[1, c] + A[2, c]) / 3.0
    return _strictly_inside(sb * nx, sb * ny, sb * nz, B, C, 0, tol)


@njit(cache=True, inline="always")
def _lerp(T, i, j, di, dj):
    s = di / (di - dj)
    return (T[i, 0] + (T[j, 0] - T[i, 0]) * s, T[i, 1] + (T[j, 1] - T[i, 1]) * s,
            T[i, 2] + (T[j, 2] - T[i, 2]) * s)


@njit(cache=True)
def _plane_section(T, d0, d1, d2):
    """The segment where triangle ``T`` meets the plane its signed distances ``d`` refer to (6 floats).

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
            x, y, z = T[i, 0], T[i, 1], T[i, 2]
        elif (di > 0.0 and dj < 0.0) or (di < 0.0 and dj > 0.0):
            x, y, z = _lerp(T, i, j, di, dj)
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


@njit(cache=True)
def tri_tri(A, B, tol):
    """Whether triangles ``A`` and ``B`` ((3, 3) float64 corner rows) intersect beyond what they share.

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
            if ((sb >> j) & 1) == 0 and A[i, 0] == B[j, 0] and A[i, 1] == B[j, 1] and A[i, 2] == B[j, 2]:
                sa |= 1 << i
                sb |= 1 << j
                ns += 1
                break
    if ns == 3:
        return False
    ax, ay, az = _cross(A[1, 0] - A[0, 0], A[1, 1] - A[0, 1], A[1, 2] - A[0, 2],
                        A[2, 0] - A[0, 0], A[2, 1] - A[0, 1], A[2, 2] - A[0, 2])
    bx, by, bz = _cross(B[1, 0] - B[0, 0], B[1, 1] - B[0, 1], B[1, 2] - B[0, 2],
                        B[2, 0] - B[0, 0], B[2, 1] - B[0, 1], B[2, 2] - B[0, 2])
    la = math.sqrt(ax * ax + ay * ay + az * az)
    lb = math.sqrt(bx * bx + by * by + bz * bz)
    ea = 0.0
    eb = 0.0
    for i in range(3):
        j = (i + 1) % 3
        ea = max(ea, (A[j, 0] - A[i, 0]) ** 2 + (A[j, 1] - A[i, 1]) ** 2 + (A[j, 2] - A[i, 2]) ** 2)
        eb = max(eb, (B[j, 0] - B[i, 0]) ** 2 + (B[j, 1] - B[i, 1]) ** 2 + (B[j, 2] - B[i, 2]) ** 2)
    # height = 2 area / longest edge
    if la <= tol * math.sqrt(ea) or lb <= tol * math.sqrt(eb):
        return False
    ax /= la
    ay /= la
    az /= la
    bx /= lb
    by /= lb
    bz /= lb
    # signed distances of B's corners from A's plane (shared corners: 0), snapped to 0 within tol
    b0 = 0.0 if sb & 1 else _snap(ax * (B[0, 0] - A[0, 0]) + ay * (B[0, 1] - A[0, 1]) + az * (B[0, 2] - A[0, 2]), tol)
    b1 = 0.0 if sb & 2 else _snap(ax * (B[1, 0] - A[0, 0]) + ay * (B[1, 1] - A[0, 1]) + az * (B[1, 2] - A[0, 2]), tol)
    b2 = 0.0 if sb & 4 else _snap(ax * (B[2, 0] - A[0, 0]) + ay * (B[2, 1] - A[0, 1]) + az * (B[2, 2] - A[0, 2]), tol)
    if (b0 > 0.0 and b1 > 0.0 and b2 > 0.0) or (b0 < 0.0 and b1 < 0.0 and b2 < 0.0):
        return False
    a0 = 0.0 if sa & 1 else _snap(bx * (A[0, 0] - B[0, 0]) + by * (A[0, 1] - B[0, 1]) + bz * (A[0, 2] - B[0, 2]), tol)
    a1 = 0.0 if sa & 2 else _snap(bx * (A[1, 0] - B[0, 0]) + by * (A[1, 1] - B[0, 1]) + bz * (A[1, 2] - B[0, 2]), tol)
    a2 = 0.0 if sa & 4 else _snap(bx * (A[2, 0] - B[0, 0]) + by * (A[2, 1] - B[0, 1]) + bz * (A[2, 2] - B[0, 2]), tol)
    if (a0 > 0.0 and a1 > 0.0 and a2 > 0.0) or (a0 < 0.0 and a1 < 0.0 and a2 < 0.0):
        return False
    copl_a = b0 == 0.0 and b1 == 0.0 and b2 == 0.0  # B in A's plane
    copl_b = a0 == 0.0 and a1 == 0.0 and a2 == 0.0
    coplanar = copl_a or copl_b

    if ns == 2:
        if not coplanar:
            return False  # two planes through one edge meet only along it
        r = 0
        while (sa >> r) & 1:
            r += 1
        s = 0
        while (sb >> s) & 1:
            s += 1
        p = (r + 1) % 3
        q = (r + 2) % 3
        hr = _side(ax, ay, az, A, p, q, A, r)  # > 0: A's own winding
        hs = _side(ax, ay, az, A, p, q, B, s)
        return hr > tol and hs > tol  # folded over: B's third corner on A's side of the edge

    if coplanar:
        if copl_a:
            return _coplanar_overlap(ax, ay, az, A, B, tol)
        return _coplanar_overlap(bx, by, bz, B, A, tol)

    if (a0 == 0.0) + (a1 == 0.0) + (a2 == 0.0) == 2 and (b0 == 0.0) + (b1 == 0.0) + (b2 == 0.0) == 2:
        return False  # each meets the other's plane along one of its edges: boundary on boundary
    pax, pay, paz, qax, qay, qaz = _plane_section(A, a0, a1, a2)
    pbx, pby, pbz, qbx, qby, qbz = _plane_section(B, b0, b1, b2)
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
    t0 = 0.0
    t1 = ux * (qax - pax) + uy * (qay - pay) + uz * (qaz - paz)
    s0 = ux * (pbx - pax) + uy * (pby - pay) + uz * (pbz - paz)
    s1 = ux * (qbx - pax) + uy * (qby - pay) + uz * (qbz - paz)
    lo = max(min(t0, t1), min(s0, s1))
    hi = min(max(t0, t1), max(s0, s1))
    return hi - lo > tol


@njit(cache=True, inline="always")
def _hash(key, shift):
    """Fibonacci hashing: the top ``64 - shift`` bits of ``key * 2**64 / golden ratio``."""
    return np.int64((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(shift))


@njit(cache=True)
def bin_faces(lo, hi, origin, h, dims, nbits):
    """Bucket (face, cell) entries by a hash of the cell: ``(start, cell_key, face)``.

    ``lo``, ``hi`` (F, 3) are the faces' boxes; a cell is ``floor((x - origin) / h)`` per axis,
    keyed ``(ix * dims[1] + iy) * dims[2] + iz``; ``2**nbits`` buckets, ``start`` (nb + 1,) their
    offsets into ``cell_key`` / ``face``, faces in increasing order within a bucket.
    """
    nb = 1 << nbits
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
                    count[_hash((i * dims[1] + j) * dims[2] + k, shift) + 1] += 1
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
                    key = (i * dims[1] + j) * dims[2] + k
                    b = _hash(key, shift)
                    cell_key[count[b]] = key
                    face[count[b]] = t
                    count[b] += 1
    return start, cell_key, face


@njit(cache=True)
def _bucket(b, start, cell_key, face, tri, lo, hi, origin, h, dims, tol, out, n_out):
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
            overlap = True
            for c in range(3):
                if lo[i, c] > hi[j, c] or lo[j, c] > hi[i, c]:
                    overlap = False
                    break
            if not overlap:
                continue
            # decide the pair once: in the cell of the low corner of the boxes' overlap
            ci = int(math.floor((max(lo[i, 0], lo[j, 0]) - origin[0]) / h))
            cj = int(math.floor((max(lo[i, 1], lo[j, 1]) - origin[1]) / h))
            ck = int(math.floor((max(lo[i, 2], lo[j, 2]) - origin[2]) / h))
            if (ci * dims[1] + cj) * dims[2] + ck != key:
                continue
            if tri_tri(tri[i], tri[j], tol):
                if hits < n_out:
                    out[hits, 0] = min(i, j)
                    out[hits, 1] = max(i, j)
                hits += 1
    return hits


@njit(cache=True, parallel=True)
def grid_pairs(start, cell_key, face, tri, lo, hi, origin, h, dims, tol):
    """The intersecting face pairs ``(P, 2)`` int64 (``i < j``), in bucket order (the caller sorts)."""
    nb = start.shape[0] - 1
    counts = np.zeros(nb, dtype=np.int64)
    dummy = np.empty((0, 2), dtype=np.int64)
    for b in prange(nb):
        counts[b] = _bucket(b, start, cell_key, face, tri, lo, hi, origin, h, dims, tol, dummy, 0)
    offs = np.zeros(nb + 1, dtype=np.int64)
    for b in range(nb):
        offs[b + 1] = offs[b] + counts[b]
    pairs = np.empty((offs[nb], 2), dtype=np.int64)
    hit = np.flatnonzero(counts)
    for q in prange(hit.shape[0]):
        b = hit[q]
        _bucket(b, start, cell_key, face, tri, lo, hi, origin, h, dims, tol, pairs[offs[b]:offs[b + 1]], counts[b])
    return pairs
