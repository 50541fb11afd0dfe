"""numba kernels of marching cubes: no validation, no I/O.

Layout.  The volume is C-contiguous ``(n0, n1, n2)``.  A *point row* ``(i, j)``
is the line of grid points ``(i, j, 0..n2-1)``; it owns the grid edges leaving
its points toward +axis 0, +axis 1 and +axis 2.  Vertex ids are numbered by
point row, then axis, then position along the row: ``vstart[i, j, a]`` is the
first id of the crossings of axis ``a`` owned by row ``(i, j)``.  A *cell row*
``(i, j)`` is the line of cells whose lowest corner lies on point row
``(i, j)``; ``tstart[i, j]`` is its first triangle.  Both tables are prefix sums
of per-row counts, so the output is the same for any number of threads (each
thread takes whole slabs ``i``), and every vertex is computed once, by the
thread owning its edge, from the edge's two values in a fixed order (lower
index first).

Each cell walks along axis 2 keeping, for the 8 (point row, axis) streams its
12 edges belong to, the number of vertex ids used so far; an edge's id is its
stream's start plus that count, never a coordinate lookup.

Two drivers share that numbering, so they give the same mesh:

* the fast path (no mask, every value finite): :func:`classify_signs`,
  :func:`count_signs`, :func:`emit_signs` over packed sign bits (see the
  comment above them);
* the kept path: :func:`row_states`, :func:`keep_cells`, :func:`count_rows`,
  :func:`emit_rows`, reading values.

Inside means ``value < level``.  ``kept`` (uint8, one per cell) is used only
on the kept path (a mask was given or the volume has non-finite values); then
an edge gets a vertex only if a kept cell uses it, and an edge whose kept
neighbours are two diagonally opposite cells gets two vertices (one per cell)
so the two fans do not pinch into a non-manifold vertex.

The cell kernel :func:`cell_case` / :func:`emit_cell` is shared with other
drivers (an octree's leaf cells): given a cell's 8 corner values and its 12
edges' vertex ids it writes the cell's triangles.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, inline="always")
def _inside(v, level):
    return 1 if v < level else 0


@njit(cache=True)
def cell_case(values, level):
    """Configuration (0..255) of one cell from its 8 corner values, corner order of ``tables``."""
    case = 0
    for c in range(8):
        if values[c] < level:
            case |= 1 << c
    return case


@njit(cache=True, inline="always")
def emit_cell(case, ids, case_ntri, case_tris, faces, pos):
    """Write the triangles of ``case`` into ``faces[pos:]``; ``ids`` (12,) are the
    vertex ids of the cell's edges.  Returns the next free row."""
    nt = case_ntri[case]
    for t in range(nt):
        faces[pos, 0] = ids[case_tris[case, 3 * t]]
        faces[pos, 1] = ids[case_tris[case, 3 * t + 1]]
        faces[pos, 2] = ids[case_tris[case, 3 * t + 2]]
        pos += 1
    return pos


@njit(cache=True, inline="always")
def _kept_at(kept, i, j, k):
    if i < 0 or j < 0 or k < 0 or i >= kept.shape[0] or j >= kept.shape[1] or k >= kept.shape[2]:
        return 0
    return kept[i, j, k]


@njit(cache=True)
def _nv_masked(kept, i, j, k, axis):
    """Vertices of the crossing edge from point (i, j, k) along ``axis`` when cells may be dropped."""
    # the four cells around the edge, indexed by their offset -1/0 along the two other axes
    if axis == 0:
        mm = _kept_at(kept, i, j - 1, k - 1)
        pm = _kept_at(kept, i, j, k - 1)
        mp = _kept_at(kept, i, j - 1, k)
        pp = _kept_at(kept, i, j, k)
    elif axis == 1:
        mm = _kept_at(kept, i - 1, j, k - 1)
        pm = _kept_at(kept, i, j, k - 1)
        mp = _kept_at(kept, i - 1, j, k)
        pp = _kept_at(kept, i, j, k)
    else:
        mm = _kept_at(kept, i - 1, j - 1, k)
        pm = _kept_at(kept, i, j - 1, k)
        mp = _kept_at(kept, i - 1, j, k)
        pp = _kept_at(kept, i, j, k)
    n = mm + pm + mp + pp
    if n == 2 and ((mm and pp) or (pm and mp)):
        return 2
    return 1 if n > 0 else 0


@njit(cache=True, inline="always")
def _nv(cross, kept, use_kept, i, j, k, axis):
    if cross == 0:
        return 0
    if not use_kept:
        return 1
    return _nv_masked(kept, i, j, k, axis)


@njit(cache=True, parallel=True)
def row_states(vol, level, nlt, sgt, snonfinite):
    """Kept path, pass 0: per point row the number of inside points ``nlt`` (n0, n1);
    per slice the number of values above the level ``sgt`` and of non-finite
    values ``snonfinite`` (each (n0,)).  Branch-free so it vectorises."""
    n0, n1, n2 = vol.shape
    for ip in prange(n0):
        i = np.int64(ip)
        gt = 0
        bad = 0
        for j in range(n1):
            lt = 0
            for k in range(n2):
                v = vol[i, j, k]
                lt += v < level
                gt += v > level
                bad += not (v - v == 0)
            nlt[i, j] = lt
        sgt[i] = gt
        snonfinite[i] = bad


@njit(cache=True, inline="always")
def _uniform(nlt, i, j, n2):
    """0: row all outside, 1: all inside, 2: mixed."""
    c = nlt[i, j]
    return 0 if c == 0 else (1 if c == n2 else 2)


@njit(cache=True, parallel=True)
def count_rows(vol, level, kept, use_kept, case_ntri, nlt, vcount, tcount):
    """Pass 1: vertices per (point row, axis) into ``vcount`` (n0, n1, 3) and
    triangles per cell row into ``tcount`` (n0 - 1, n1 - 1).  Rows whose
    neighbourhood :func:`row_states` found all inside or all outside are skipped."""
    n0, n1, n2 = vol.shape
    for ip in prange(n0):
        i = np.int64(ip)
        i1 = i + 1 if i + 1 < n0 else i
        for j in range(n1):
            j1 = j + 1 if j + 1 < n1 else j
            cells = i + 1 < n0 and j + 1 < n1
            st = _uniform(nlt, i, j, n2)
            if (
                st != 2
                and _uniform(nlt, i1, j, n2) == st
                and _uniform(nlt, i, j1, n2) == st
                and _uniform(nlt, i1, j1, n2) == st
            ):
                vcount[i, j, 0] = 0
                vcount[i, j, 1] = 0
                vcount[i, j, 2] = 0
                if cells:
                    tcount[i, j] = 0
                continue
            c0 = 0
            c1 = 0
            c2 = 0
            nt = 0
            prev_col = 0
            prev_b = 0
            for k in range(n2):
                b00 = _inside(vol[i, j, k], level)
                b10 = _inside(vol[i1, j, k], level)
                b01 = _inside(vol[i, j1, k], level)
                b11 = _inside(vol[i1, j1, k], level)
                c0 += _nv(b00 ^ b10, kept, use_kept, i, j, k, 0)
                c1 += _nv(b00 ^ b01, kept, use_kept, i, j, k, 1)
                col = b00 | (b10 << 1) | (b01 << 2) | (b11 << 3)
                if k > 0:
                    c2 += _nv(b00 ^ prev_b, kept, use_kept, i, j, k - 1, 2)
                    if cells:
                        case = prev_col | (col << 4)
                        if case != 0 and case != 255:
                            if not use_kept or kept[i, j, k - 1]:
                                nt += case_ntri[case]
                prev_col = col
                prev_b = b00
            vcount[i, j, 0] = c0
            vcount[i, j, 1] = c1
            vcount[i, j, 2] = c2
            if cells:
                tcount[i, j] = nt


@njit(cache=True, inline="always")
def _t(a, b, level):
    """Crossing parameter from value ``a`` (t = 0) to ``b`` (t = 1), in float64."""
    a = np.float64(a)
    b = np.float64(b)
    d = b - a
    if np.isfinite(d):
        t = (level - a) / d
    else:  # huge magnitudes of opposite sign: halve to stay finite
        t = (0.5 * level - 0.5 * a) / (0.5 * b - 0.5 * a)
    return min(max(t, 0.0), 1.0)


@njit(cache=True, inline="always")
def _put(verts, vid, nv, x, y, z):
    for r in range(nv):
        verts[vid + r, 0] = x
        verts[vid + r, 1] = y
        verts[vid + r, 2] = z


@njit(cache=True, parallel=True)
def emit_rows(vol, level, kept, use_kept, case_ntri, case_tris, vstart, tstart, spacing, origin, verts, faces):
    """Pass 2: write every vertex (world coordinates, float64) and every triangle.

    ``vstart`` (n0, n1, 3) and ``tstart`` (n0 - 1, n1 - 1) are exclusive prefix
    sums of :func:`count_rows`'s counts."""
    n0, n1, n2 = vol.shape
    s0, s1, s2 = spacing[0], spacing[1], spacing[2]
    o0, o1, o2 = origin[0], origin[1], origin[2]
    vflat = vstart.ravel()
    tflat = tstart.ravel()
    n_vertices = verts.shape[0]
    n_faces = faces.shape[0]
    for ip in prange(n0):
        i = np.int64(ip)
        i1 = i + 1 if i + 1 < n0 else i
        ids = np.empty(12, dtype=np.int64)
        x_i = o0 + i * s0
        for j in range(n1):
            j1 = j + 1 if j + 1 < n1 else j
            y_j = o1 + j * s1
            # vertices owned by point row (i, j)
            p0 = vstart[i, j, 0]
            p1 = vstart[i, j, 1]
            p2 = vstart[i, j, 2]
            r = (i * n1 + j) * 3 + 3
            row_end = vflat[r] if r < vflat.size else n_vertices
            for k in range(n2 if row_end > p0 else 0):  # rows without vertices are skipped
                a = vol[i, j, k]
                ba = _inside(a, level)
                z_k = o2 + k * s2
                if i1 != i:
                    b = vol[i1, j, k]
                    nv = _nv(ba ^ _inside(b, level), kept, use_kept, i, j, k, 0)
                    if nv:
                        _put(verts, p0, nv, o0 + (i + _t(a, b, level)) * s0, y_j, z_k)
                        p0 += nv
                if j1 != j:
                    b = vol[i, j1, k]
                    nv = _nv(ba ^ _inside(b, level), kept, use_kept, i, j, k, 1)
                    if nv:
                        _put(verts, p1, nv, x_i, o1 + (j + _t(a, b, level)) * s1, z_k)
                        p1 += nv
                if k + 1 < n2:
                    b = vol[i, j, k + 1]
                    nv = _nv(ba ^ _inside(b, level), kept, use_kept, i, j, k, 2)
                    if nv:
                        _put(verts, p2, nv, x_i, y_j, o2 + (k + _t(a, b, level)) * s2)
                        p2 += nv
            if i1 == i or j1 == j:
                continue
            r = i * (n1 - 1) + j + 1
            if (tflat[r] if r < tflat.size else n_faces) == tstart[i, j]:
                continue  # no triangle in this cell row
            # triangles of cell row (i, j): 8 id streams, (point row, axis)
            q0 = vstart[i, j, 0]  # edges 0, 2
            q1 = vstart[i, j1, 0]  # edges 1, 3
            q2 = vstart[i, j, 1]  # edges 4, 6
            q3 = vstart[i1, j, 1]  # edges 5, 7
            q4 = vstart[i, j, 2]  # edge 8
            q5 = vstart[i1, j, 2]  # edge 9
            q6 = vstart[i, j1, 2]  # edge 10
            q7 = vstart[i1, j1, 2]  # edge 11
            pos = tstart[i, j]
            b00 = _inside(vol[i, j, 0], level)
            b10 = _inside(vol[i1, j, 0], level)
            b01 = _inside(vol[i, j1, 0], level)
            b11 = _inside(vol[i1, j1, 0], level)
            for k in range(1, n2):
                c00 = _inside(vol[i, j, k], level)
                c10 = _inside(vol[i1, j, k], level)
                c01 = _inside(vol[i, j1, k], level)
                c11 = _inside(vol[i1, j1, k], level)
                # vertices on this cell's edges at k - 1, per stream
                n0s = _nv(b00 ^ b10, kept, use_kept, i, j, k - 1, 0)
                n1s = _nv(b01 ^ b11, kept, use_kept, i, j1, k - 1, 0)
                n2s = _nv(b00 ^ b01, kept, use_kept, i, j, k - 1, 1)
                n3s = _nv(b10 ^ b11, kept, use_kept, i1, j, k - 1, 1)
                n4s = _nv(b00 ^ c00, kept, use_kept, i, j, k - 1, 2)
                n5s = _nv(b10 ^ c10, kept, use_kept, i1, j, k - 1, 2)
                n6s = _nv(b01 ^ c01, kept, use_kept, i, j1, k - 1, 2)
                n7s = _nv(b11 ^ c11, kept, use_kept, i1, j1, k - 1, 2)
                case = b00 | (b10 << 1) | (b01 << 2) | (b11 << 3) | (c00 << 4) | (c10 << 5) | (c01 << 6) | (c11 << 7)
                if case != 0 and case != 255 and (not use_kept or kept[i, j, k - 1]):
                    # an edge with two vertices (a pinch) gives its second to the cell on its +q side
                    ids[0] = q0 + (1 if n0s == 2 else 0)
                    ids[1] = q1 + (1 if n1s == 2 else 0)
                    ids[4] = q2 + (1 if n2s == 2 else 0)
                    ids[5] = q3 + (1 if n3s == 2 else 0)
                    ids[8] = q4 + (1 if n4s == 2 else 0)
                    ids[9] = q5 + (1 if n5s == 2 else 0)
                    ids[10] = q6
                    ids[11] = q7
                    ids[2] = q0 + n0s
                    ids[3] = q1 + n1s
                    ids[6] = q2 + n2s
                    ids[7] = q3 + n3s
                    pos = emit_cell(case, ids, case_ntri, case_tris, faces, pos)
                q0 += n0s
                q1 += n1s
                q2 += n2s
                q3 += n3s
                q4 += n4s
                q5 += n5s
                q6 += n6s
                q7 += n7s
                b00, b10, b01, b11 = c00, c10, c01, c11


# ----------------------------------------------------------- fast path: every value finite, no mask
#
# Pass 1 (:func:`classify_signs`) reads every value once and packs its sign
# into ``signs`` (n0, n1, W) uint64, ``W = n2 // 64 + 1``: bit ``k % 64`` of
# word ``k // 64`` of row (i, j) is set when point (i, j, k) is inside; the
# bits past ``n2 - 1`` repeat the last point, so "the next point" of the last
# one is itself.  That is n2 / 8 bytes a row, an eighth of a float32 volume,
# and passes 2 and 4 (:func:`count_signs`, :func:`emit_signs`) read only these
# bits -- 64 points per word of each of a cell row's 4 rows -- plus, in pass 4,
# the two values of each crossing edge.  Within a word, the *marked* points
# (a crossing edge leaves them, or the cell starting there has triangles) are
# found by a few bit operations and visited in increasing order; the cell's
# case is rebuilt from the 4 rows' bits at k and k + 1 in the corner order of
# ``tables``.  ``thr`` is a threshold of the volume's dtype with ``v < thr``
# exactly when ``v < level``.

_ONES = np.uint64(0xFFFFFFFFFFFFFFFF)
_TOP = np.uint64(1 << 63)
_DEBRUIJN = np.uint64(0x03F79D71B4CB0A89)


def _lowest_bit_table():
    # de Bruijn multiply: (lowest set bit * _DEBRUIJN) >> 58 is distinct for each bit
    table = np.zeros(64, dtype=np.int64)
    for bit in range(64):
        table[((1 << bit) * 0x03F79D71B4CB0A89 % 2**64) >> 58] = bit
    return table


_BIT_OF = _lowest_bit_table()  # frozen into the kernels as a constant


@njit(cache=True, parallel=True)
def classify_signs(vol, thr, signs, snonfinite):
    """Pass 1: the sign bits ``signs`` (n0, n1, n2 // 64 + 1) uint64 of every
    point, and per slice the number of non-finite values ``snonfinite`` (n0,)."""
    n0, n1, n2 = vol.shape
    for ip in prange(n0):
        i = np.int64(ip)
        bad = 0
        for j in range(n1):
            row = vol[i, j]
            for w in range(n2 // 64):
                word = np.uint64(0)
                for q in range(64):  # branch-free: vectorises
                    v = row[64 * w + q]
                    bad += not (v - v == 0)
                    word |= np.uint64(v < thr) << np.uint64(q)
                signs[i, j, w] = word
            w = n2 // 64
            word = _ONES if row[n2 - 1] < thr else np.uint64(0)  # padding: the last point's sign
            for q in range(n2 - 64 * w):
                v = row[64 * w + q]
                bad += not (v - v == 0)
                word = (word & ~(np.uint64(1) << np.uint64(q))) | (np.uint64(v < thr) << np.uint64(q))
            signs[i, j, w] = word
        snonfinite[i] = bad


@njit(cache=True, inline="always")
def _next(r, w, nw):
    """Word ``w`` of bit row ``r`` shifted down one point: bit t is point t + 1's."""
    up = r[w + 1] << np.uint64(63) if w + 1 < nw else r[w] & _TOP
    return (r[w] >> np.uint64(1)) | up


@njit(cache=True, inline="always")
def _below(n):
    """Mask of the bits 0..n-1 of a word (n clipped to 0..64)."""
    if n >= 64:
        return _ONES
    if n <= 0:
        return np.uint64(0)
    return (np.uint64(1) << np.uint64(n)) - np.uint64(1)


@njit(cache=True, inline="always")
def _popcount(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return np.int64((x * np.uint64(0x0101010101010101)) >> np.uint64(56))


@njit(cache=True, inline="always")
def _lowest(m):
    """Index of the lowest set bit of ``m`` (non-zero), and ``m`` without it."""
    low = m & (~m + np.uint64(1))
    return _BIT_OF[(low * _DEBRUIJN) >> np.uint64(58)], m ^ low


@njit(cache=True, inline="always")
def _bits4(a, b, c, d, t):
    """The 4 rows' bits at bit ``t``, packed as a cell's low (or high) 4 corners."""
    s = np.uint64(t)
    one = np.uint64(1)
    bits = ((a >> s) & one) | (((b >> s) & one) << one)
    bits |= (((c >> s) & one) << np.uint64(2)) | (((d >> s) & one) << np.uint64(3))
    return np.int64(bits)


@njit(cache=True, parallel=True)
def count_signs(signs, n2, case_ntri, vcount, tcount):
    """Pass 2: crossing edges per (point row, axis) into ``vcount`` (n0, n1, 3)
    and triangles per cell row into ``tcount`` (n0 - 1, n1 - 1)."""
    n0, n1, nw = signs.shape
    for ip in prange(n0):
        i = np.int64(ip)
        i1 = min(i + 1, n0 - 1)
        for j in range(n1):
            j1 = min(j + 1, n1 - 1)
            cells = i1 != i and j1 != j
            r00 = signs[i, j]
            r10 = signs[i1, j]
            r01 = signs[i, j1]
            r11 = signs[i1, j1]
            c0 = 0
            c1 = 0
            c2 = 0
            nt = 0
            for w in range(nw):
                points = _below(n2 - 64 * w)
                a = r00[w]
                b = r10[w]
                c = r01[w]
                d = r11[w]
                na = _next(r00, w, nw)
                c0 += _popcount((a ^ b) & points)
                c1 += _popcount((a ^ c) & points)
                c2 += _popcount((a ^ na) & points)  # the last point's next is itself
                if cells:
                    nb = _next(r10, w, nw)
                    nc = _next(r01, w, nw)
                    nd = _next(r11, w, nw)
                    m = ((a ^ b) | (a ^ c) | (a ^ d) | (a ^ na) | (b ^ nb) | (c ^ nc) | (d ^ nd)) & _below(
                        n2 - 1 - 64 * w
                    )
                    while m:
                        t, m = _lowest(m)
                        nt += case_ntri[_bits4(a, b, c, d, t) | (_bits4(na, nb, nc, nd, t) << 4)]
            vcount[i, j, 0] = c0
            vcount[i, j, 1] = c1
            vcount[i, j, 2] = c2
            if cells:
                tcount[i, j] = nt


@njit(cache=True, parallel=True, error_model="numpy")
def emit_signs(vol, signs, level, case_ntri, case_tris, vstart, tstart, spacing, origin, verts, faces):
    """Pass 4: every vertex (world coordinates, float64) and every triangle, in
    the order of :func:`emit_rows` (so both paths number alike).

    ``vstart`` (n0, n1, 3) and ``tstart`` (n0 - 1, n1 - 1) are exclusive prefix
    sums of :func:`count_signs`'s counts; ``verts`` has ``n0`` scratch rows
    after the vertices, one per slab."""
    n0, n1, n2 = vol.shape
    nw = signs.shape[2]
    n_vertices = verts.shape[0] - n0
    s0, s1, s2 = spacing[0], spacing[1], spacing[2]
    o0, o1, o2 = origin[0], origin[1], origin[2]
    for ip in prange(n0):
        i = np.int64(ip)
        i1 = min(i + 1, n0 - 1)
        ids = np.empty(12, dtype=np.int64)
        scratch = n_vertices + i
        x_i = o0 + i * s0
        for j in range(n1):
            j1 = min(j + 1, n1 - 1)
            cells = i1 != i and j1 != j
            r00 = signs[i, j]
            r10 = signs[i1, j]
            r01 = signs[i, j1]
            r11 = signs[i1, j1]
            v00 = vol[i, j]
            v10 = vol[i1, j]
            v01 = vol[i, j1]
            y_j = o1 + j * s1
            # vertices owned by point row (i, j), 3 streams; a border row's
            # missing neighbour is the row itself, so its bits never differ
            p0 = vstart[i, j, 0]
            p1 = vstart[i, j, 1]
            p2 = vstart[i, j, 2]
            # triangles of cell row (i, j): 8 id streams, (point row, axis)
            q0 = p0  # edges 0, 2
            q1 = vstart[i, j1, 0]  # edges 1, 3
            q2 = p1  # edges 4, 6
            q3 = vstart[i1, j, 1]  # edges 5, 7
            q4 = p2  # edge 8
            q5 = vstart[i1, j, 2]  # edge 9
            q6 = vstart[i, j1, 2]  # edge 10
            q7 = vstart[i1, j1, 2]  # edge 11
            pos = tstart[i, j] if cells else 0
            for w in range(nw):
                a = r00[w]
                b = r10[w]
                c = r01[w]
                d = r11[w]
                na = _next(r00, w, nw)
                if cells:
                    nb = _next(r10, w, nw)
                    nc = _next(r01, w, nw)
                    nd = _next(r11, w, nw)
                    m = (a ^ b) | (a ^ c) | (a ^ d) | (a ^ na) | (b ^ nb) | (c ^ nc) | (d ^ nd)
                else:
                    nb = b
                    nc = c
                    nd = d
                    m = (a ^ b) | (a ^ c) | (a ^ na)
                m &= _below(n2 - 64 * w)
                while m:  # the marked points of the word, in increasing order
                    t, m = _lowest(m)
                    k = 64 * w + t
                    lo = _bits4(a, b, c, d, t)
                    hi = _bits4(na, nb, nc, nd, t)
                    z_k = o2 + k * s2
                    n0s = (lo ^ (lo >> 1)) & 1
                    n2s = (lo ^ (lo >> 2)) & 1
                    x = lo ^ hi
                    # branch-free: an edge without crossing writes to this slab's
                    # scratch row (its value there, maybe NaN, is never read)
                    e = p0 if n0s else scratch
                    verts[e, 0] = o0 + (i + _t(v00[k], v10[k], level)) * s0
                    verts[e, 1] = y_j
                    verts[e, 2] = z_k
                    p0 += n0s
                    e = p1 if n2s else scratch
                    verts[e, 0] = x_i
                    verts[e, 1] = o1 + (j + _t(v00[k], v01[k], level)) * s1
                    verts[e, 2] = z_k
                    p1 += n2s
                    e = p2 if x & 1 else scratch
                    verts[e, 0] = x_i
                    verts[e, 1] = y_j
                    verts[e, 2] = o2 + (k + _t(v00[k], v00[min(k + 1, n2 - 1)], level)) * s2
                    p2 += x & 1
                    if cells and k < n2 - 1:
                        n1s = ((lo >> 2) ^ (lo >> 3)) & 1
                        n3s = ((lo >> 1) ^ (lo >> 3)) & 1
                        ids[0] = q0
                        ids[1] = q1
                        ids[2] = q0 + n0s
                        ids[3] = q1 + n1s
                        ids[4] = q2
                        ids[5] = q3
                        ids[6] = q2 + n2s
                        ids[7] = q3 + n3s
                        ids[8] = q4
                        ids[9] = q5
                        ids[10] = q6
                        ids[11] = q7
                        pos = emit_cell(lo | (hi << 4), ids, case_ntri, case_tris, faces, pos)
                        q0 += n0s
                        q1 += n1s
                        q2 += n2s
                        q3 += n3s
                        q4 += x & 1
                        q5 += (x >> 1) & 1
                        q6 += (x >> 2) & 1
                        q7 += (x >> 3) & 1


@njit(cache=True, parallel=True)
def keep_cells(vol, mask, use_mask, kept):
    """``kept[i, j, k]`` = 1 when all 8 corners of cell (i, j, k) are finite and
    (if ``use_mask``) unmasked."""
    n0, n1, n2 = vol.shape
    for ip in prange(n0 - 1):
        i = np.int64(ip)
        for j in range(n1 - 1):
            for k in range(n2 - 1):
                ok = 1
                for c in range(8):
                    ii = i + (c & 1)
                    jj = j + ((c >> 1) & 1)
                    kk = k + ((c >> 2) & 1)
                    v = vol[ii, jj, kk]
                    if not (v - v == 0) or (use_mask and not mask[ii, jj, kk]):
                        ok = 0
                        break
                kept[i, j, k] = ok


@njit(cache=True)
def exclusive_cumsum(a):
    """In place: ``a.ravel()`` becomes its exclusive prefix sum; returns the total."""
    flat = a.ravel()
    total = 0
    for n in range(flat.size):
        c = flat[n]
        flat[n] = total
        total += c
    return total
