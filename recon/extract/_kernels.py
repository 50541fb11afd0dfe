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

One driver over packed bits serves every grid (:func:`classify_signs`,
:func:`keep_cells`, :func:`count_signs`, :func:`emit_signs`; see the comment
above them): without a keep flag (no mask, every value finite) an edge has a
vertex when it crosses; with one (a mask was given or the volume has
non-finite values) an edge gets a vertex only if a kept cell uses it, and an
edge whose kept neighbours are two diagonally opposite cells gets two vertices
(one per cell) so the two fans do not pinch into a non-manifold vertex.
Inside means ``value < level``.

The cell kernel :func:`cell_case` / :func:`emit_cell` is shared with other
drivers (an octree's leaf cells): given a cell's 8 corner values and its 12
edges' vertex ids it writes the cell's triangles.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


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


# ----------------------------------------------------------- the passes, over packed bits
#
# Pass 1 (:func:`classify_signs`) reads every value once and packs its sign
# into ``signs`` (n0, n1, W) uint64, ``W = n2 // 64 + 1``: bit ``k % 64`` of
# word ``k // 64`` of row (i, j) is set when point (i, j, k) is inside; the
# bits past ``n2 - 1`` repeat the last point, so "the next point" of the last
# one is itself.  In the same read it packs ``finite`` alike (bit set: the
# value is finite; bits past ``n2 - 1`` clear).  That is n2 / 8 bytes a row
# each, an eighth of a float32 volume.  Passes 2 and 4 (:func:`count_signs`,
# :func:`emit_signs`) read only bits -- 64 points per word of each of a cell
# row's 4 rows -- plus, in pass 4, the two values of each crossing edge.
# Within a word, the *marked* points (a vertex lies on an edge leaving them,
# or the cell starting there has triangles) are found by a few bit operations
# and visited in increasing order; the cell's case is rebuilt from the 4 rows'
# bits at k and k + 1 in the corner order of ``tables``.  ``thr`` is a
# threshold of the volume's dtype with ``v < thr`` exactly when ``v < level``
# (NaN is never below it: outside, like the kept path's comparison).
#
# With a keep flag (a mask or non-finite values; ``use_kept``) the cells are
# bits too: ``kept`` (n0 - 1, n1 - 1, W), bit k of cell row (i, j) set when
# cell (i, j, k) has 8 kept corners (:func:`keep_cells`).  An edge then has as
# many vertices as :func:`_vertex_bits` says from the 4 cells around it, one
# bit word ``one`` (at least one vertex) and ``two`` (a second one, the pinch)
# per (point row, axis) stream; rows and words without kept cells cost a few
# bit operations, so a band-limited grid runs at the speed of a full one.
# Without the flag ``one`` is the crossing and ``two`` is empty: one driver,
# one numbering for both.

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
def classify_signs(vol, thr, signs, finite, snonfinite):
    """Pass 1: the sign bits ``signs`` and finite bits ``finite`` (each
    (n0, n1, n2 // 64 + 1) uint64) of every point, and per slice the number of
    non-finite values ``snonfinite`` (n0,)."""
    n0, n1, n2 = vol.shape
    for ip in prange(n0):
        i = np.int64(ip)
        bad = 0
        for j in range(n1):
            row = vol[i, j]
            for w in range(n2 // 64):
                word = np.uint64(0)
                fin = np.uint64(0)
                for q in range(64):  # branch-free: vectorises
                    v = row[64 * w + q]
                    fin |= np.uint64(v - v == 0) << np.uint64(q)
                    word |= np.uint64(v < thr) << np.uint64(q)
                signs[i, j, w] = word
                finite[i, j, w] = fin
                bad += 64 - _popcount(fin)
            w = n2 // 64
            word = _ONES if row[n2 - 1] < thr else np.uint64(0)  # padding: the last point's sign
            fin = np.uint64(0)
            for q in range(n2 - 64 * w):
                v = row[64 * w + q]
                fin |= np.uint64(v - v == 0) << np.uint64(q)
                word = (word & ~(np.uint64(1) << np.uint64(q))) | (np.uint64(v < thr) << np.uint64(q))
            signs[i, j, w] = word
            finite[i, j, w] = fin
            bad += n2 - 64 * w - _popcount(fin)
        snonfinite[i] = bad


@njit(cache=True, parallel=True)
def mask_finite(mask, finite):
    """``finite`` &= the packed bits of ``mask`` (n0, n1, n2) bool (True = keep)."""
    n0, n1, n2 = mask.shape
    for ip in prange(n0):
        i = np.int64(ip)
        for j in range(n1):
            row = mask[i, j]
            for w in range((n2 + 63) // 64):
                word = np.uint64(0)
                for q in range(min(64, n2 - 64 * w)):
                    word |= np.uint64(row[64 * w + q]) << np.uint64(q)
                finite[i, j, w] &= word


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
def keep_cells(finite, kept, active):
    """The cells' keep bits: bit k of ``kept[i + 1, j + 1, w + 1]`` is cell
    (i, j, 64 w + k), set when its 8 corners are kept (their ``finite`` bits,
    masked); ``active[i + 1, j + 1]`` = 1 when cell row (i, j) keeps any cell.

    Both get a ring of empty cell rows around the grid's (``kept``
    (n0 + 2, n1 + 2, W + 1), ``active`` (n0 + 2, n1 + 2)) and an empty word
    before each row, so neighbours need no bounds checks."""
    n0, n1, nw = finite.shape
    for ip in prange(n0 + 2):
        i = np.int64(ip) - 1
        for jp in range(n1 + 2):
            j = np.int64(jp) - 1
            kept[i + 1, j + 1, 0] = 0
            if i < 0 or j < 0 or i >= n0 - 1 or j >= n1 - 1:
                for w in range(nw):
                    kept[i + 1, j + 1, w + 1] = 0
                active[i + 1, j + 1] = 0
                continue
            r00 = finite[i, j]
            r10 = finite[i + 1, j]
            r01 = finite[i, j + 1]
            r11 = finite[i + 1, j + 1]
            any_kept = np.uint64(0)
            for w in range(nw):
                lo = r00[w] & r10[w] & r01[w] & r11[w]
                hi = _next(r00, w, nw) & _next(r10, w, nw) & _next(r01, w, nw) & _next(r11, w, nw)
                word = lo & hi  # finite bits past n2 - 1 are clear: no cell at n2 - 1
                kept[i + 1, j + 1, w + 1] = word
                any_kept |= word
            active[i + 1, j + 1] = any_kept != 0


@njit(cache=True, inline="always")
def _kw(kept, p, q, w):
    """Word ``w`` of cell row (p, q) (-1 <= p <= n0, -1 <= q <= n1; empty off the grid's cells)."""
    return kept[p + 1, q + 1, w + 1]


@njit(cache=True, inline="always")
def _kprev(kept, p, q, w):
    """Word ``w`` of cell row (p, q) shifted up one cell: bit t is cell t - 1's."""
    return (kept[p + 1, q + 1, w + 1] << np.uint64(1)) | (kept[p + 1, q + 1, w] >> np.uint64(63))


@njit(cache=True, inline="always")
def _near(active, i, j):
    """Any kept cell in the 3 x 3 cell rows around (i, j): the ones point row (i, j)'s and
    cell row (i, j)'s edges touch."""
    return (active[i, j] | active[i, j + 1] | active[i, j + 2] | active[i + 1, j] | active[i + 1, j + 1]
            | active[i + 1, j + 2] | active[i + 2, j] | active[i + 2, j + 1] | active[i + 2, j + 2]) != 0


@njit(cache=True, inline="always")
def _vertex_bits(cross, mm, pm, mp, pp):
    """Vertices of a stream's edges from the 4 kept-cell words around them (offsets
    -1/0 along the two other axes): ``one`` where at least one kept cell uses a
    crossing edge, ``two`` where the kept ones are exactly two diagonally opposite
    cells (a vertex each, so their fans do not pinch)."""
    one = cross & (mm | pm | mp | pp)
    two = cross & ((mm & pp & ~(pm | mp)) | (pm & mp & ~(mm | pp)))
    return one, two


@njit(cache=True, inline="always")
def _nbit(one, two, t, pinch):
    """Vertices (0, 1, 2) of a stream's edge at bit ``t`` (``two`` read only if ``pinch``)."""
    s = np.uint64(t)
    n = np.int64((one >> s) & np.uint64(1))
    if pinch:
        n += np.int64((two >> s) & np.uint64(1))
    return n


@njit(cache=True, parallel=True)
def count_signs(signs, kept, active, use_kept, n2, case_ntri, vcount, tcount):
    """Pass 2: vertices per (point row, axis) into ``vcount`` (n0, n1, 3) and
    triangles per cell row into ``tcount`` (n0 - 1, n1 - 1)."""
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
            for w in range(nw if not use_kept or _near(active, i, j) else 0):
                points = _below(n2 - 64 * w)
                a = r00[w]
                b = r10[w]
                c = r01[w]
                d = r11[w]
                na = _next(r00, w, nw)
                if cells:
                    nb = _next(r10, w, nw)
                    nc = _next(r01, w, nw)
                    nd = _next(r11, w, nw)
                else:
                    nb = b
                    nc = c
                    nd = d
                # every edge of the word's cells (and of a border row's points) that crosses
                x = (a ^ b) | (a ^ c) | (a ^ d) | (a ^ na) | (b ^ nb) | (c ^ nc) | (d ^ nd)
                if (x & points) == 0:
                    continue
                if use_kept:
                    kij = _kw(kept, i, j, w)
                    kim = _kw(kept, i - 1, j, w)
                    kjm = _kw(kept, i, j - 1, w)
                    pij = _kprev(kept, i, j, w)
                    one, two = _vertex_bits(a ^ b, _kprev(kept, i, j - 1, w), pij, kjm, kij)
                    c0 += _popcount(one) + _popcount(two)
                    one, two = _vertex_bits(a ^ c, _kprev(kept, i - 1, j, w), pij, kim, kij)
                    c1 += _popcount(one) + _popcount(two)
                    one, two = _vertex_bits(a ^ na, _kw(kept, i - 1, j - 1, w), kjm, kim, kij)
                    c2 += _popcount(one) + _popcount(two)
                    live = kij
                else:
                    c0 += _popcount((a ^ b) & points)
                    c1 += _popcount((a ^ c) & points)
                    c2 += _popcount((a ^ na) & points)  # the last point's next is itself
                    live = _below(n2 - 1 - 64 * w)
                if cells:
                    m = x & live
                    while m:
                        t, m = _lowest(m)
                        nt += case_ntri[_bits4(a, b, c, d, t) | (_bits4(na, nb, nc, nd, t) << 4)]
            vcount[i, j, 0] = c0
            vcount[i, j, 1] = c1
            vcount[i, j, 2] = c2
            if cells:
                tcount[i, j] = nt


@njit(cache=True, parallel=True, error_model="numpy")
def emit_signs(vol, signs, kept, active, use_kept, level, case_ntri, case_tris, vstart, tstart, spacing, origin, verts, faces):
    """Pass 4: every vertex (world coordinates, float64) and every triangle.

    ``vstart`` (n0, n1, 3) and ``tstart`` (n0 - 1, n1 - 1) are exclusive prefix
    sums of :func:`count_signs`'s counts; ``verts`` has ``n0`` scratch rows
    after the vertices, one per slab.  An edge with two vertices (a pinch)
    writes both (same position) and gives its second to the cell on its +q
    side."""
    n0, n1, n2 = vol.shape
    nw = signs.shape[2]
    n_vertices = verts.shape[0] - n0
    s0, s1, s2 = spacing[0], spacing[1], spacing[2]
    o0, o1, o2 = origin[0], origin[1], origin[2]
    zero = np.uint64(0)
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
            for w in range(nw if not use_kept or _near(active, i, j) else 0):
                a = r00[w]
                b = r10[w]
                c = r01[w]
                d = r11[w]
                na = _next(r00, w, nw)
                if cells:
                    nb = _next(r10, w, nw)
                    nc = _next(r01, w, nw)
                    nd = _next(r11, w, nw)
                else:
                    nb = b
                    nc = c
                    nd = d
                if cells:
                    m = (a ^ b) | (a ^ c) | (a ^ d) | (a ^ na) | (b ^ nb) | (c ^ nc) | (d ^ nd)
                else:
                    m = (a ^ b) | (a ^ c) | (a ^ na)
                m &= _below(n2 - 64 * w)
                if m == zero:
                    continue
                # per stream: ``o`` an edge has a vertex, ``t`` a second one
                if use_kept:
                    kij = _kw(kept, i, j, w)
                    kim = _kw(kept, i - 1, j, w)
                    kjm = _kw(kept, i, j - 1, w)
                    ki1 = _kw(kept, i + 1, j, w)
                    kj1 = _kw(kept, i, j + 1, w)
                    pij = _kprev(kept, i, j, w)
                    o0s, t0s = _vertex_bits(a ^ b, _kprev(kept, i, j - 1, w), pij, kjm, kij)  # (i, j) axis 0
                    o2s, t2s = _vertex_bits(a ^ c, _kprev(kept, i - 1, j, w), pij, kim, kij)  # (i, j) axis 1
                    o4s, t4s = _vertex_bits(a ^ na, _kw(kept, i - 1, j - 1, w), kjm, kim, kij)  # (i, j) axis 2
                    mk = o0s | o2s | o4s
                    if cells:
                        o1s, t1s = _vertex_bits(c ^ d, pij, _kprev(kept, i, j + 1, w), kij, kj1)  # (i, j1) axis 0
                        o3s, t3s = _vertex_bits(b ^ d, pij, _kprev(kept, i + 1, j, w), kij, ki1)  # (i1, j) axis 1
                        o5s, t5s = _vertex_bits(b ^ nb, kjm, _kw(kept, i + 1, j - 1, w), kij, ki1)  # (i1, j) axis 2
                        o6s, t6s = _vertex_bits(c ^ nc, kim, kij, _kw(kept, i - 1, j + 1, w), kj1)  # (i, j1) axis 2
                        o7s, t7s = _vertex_bits(d ^ nd, kij, ki1, kj1, _kw(kept, i + 1, j + 1, w))  # (i1, j1) axis 2
                        live = kij & m  # kept cells with triangles
                        mk |= o1s | o3s | o5s | o6s | o7s | live
                    else:
                        o1s = o3s = o5s = o6s = o7s = t1s = t3s = t5s = t6s = t7s = live = zero
                    m &= mk
                else:
                    o0s = a ^ b
                    o1s = c ^ d
                    o2s = a ^ c
                    o3s = b ^ d
                    o4s = a ^ na
                    o5s = b ^ nb
                    o6s = c ^ nc
                    o7s = d ^ nd
                    t0s = t1s = t2s = t3s = t4s = t5s = t6s = t7s = zero
                    live = _ONES
                state = (p0, p1, p2, q0, q1, q2, q3, q4, q5, q6, q7, pos)
                words = (a, b, c, d, na, nb, nc, nd)
                ones = (o0s, o1s, o2s, o3s, o4s, o5s, o6s, o7s)
                twos = (t0s, t1s, t2s, t3s, t4s, t5s, t6s, t7s)
                where = (i, j, w, n2, scratch, x_i, y_j)
                if not use_kept:
                    state = _march_word(m, words, ones, twos, live, False, False, cells, where, v00, v10, v01,
                                        level, origin, spacing, verts, ids, case_ntri, case_tris, faces, state)
                elif (t0s | t1s | t2s | t3s | t4s | t5s | t6s | t7s) == zero:
                    state = _march_word(m, words, ones, twos, live, False, True, cells, where, v00, v10, v01,
                                        level, origin, spacing, verts, ids, case_ntri, case_tris, faces, state)
                else:
                    state = _march_word(m, words, ones, twos, live, True, True, cells, where, v00, v10, v01,
                                        level, origin, spacing, verts, ids, case_ntri, case_tris, faces, state)
                p0, p1, p2, q0, q1, q2, q3, q4, q5, q6, q7, pos = state


@njit(cache=True, inline="always")
def _put_vertex(verts, e, n, pinch, x, y, z):
    """Row ``e`` of ``verts`` (and ``e + 1`` for a pinched edge's second vertex) = (x, y, z)."""
    verts[e, 0] = x
    verts[e, 1] = y
    verts[e, 2] = z
    if pinch and n == 2:
        verts[e + 1, 0] = x
        verts[e + 1, 1] = y
        verts[e + 1, 2] = z


@njit(cache=True, inline="always")
def _march_word(m, words, ones, twos, live, pinch, gated, cells, where, v00, v10, v01,
                level, origin, spacing, verts, ids, case_ntri, case_tris, faces, state):
    """The marked points ``m`` of one word of :func:`emit_signs`, in increasing order:
    their vertices and their cells' triangles; returns the streams' next ids.

    ``pinch``: some edge of the word has two vertices (``twos``); ``gated``: a cell
    makes triangles only where ``live`` (kept) is set.  Both are constants at each
    call site, so each compiles to its own loop."""
    a, b, c, d, na, nb, nc, nd = words
    o0s, o1s, o2s, o3s, o4s, o5s, o6s, o7s = ones
    t0s, t1s, t2s, t3s, t4s, t5s, t6s, t7s = twos
    i, j, w, n2, scratch, x_i, y_j = where
    p0, p1, p2, q0, q1, q2, q3, q4, q5, q6, q7, pos = state
    s0, s1, s2 = spacing[0], spacing[1], spacing[2]
    o0, o1, o2 = origin[0], origin[1], origin[2]
    while m:
        t, m = _lowest(m)
        k = 64 * w + t
        z_k = o2 + k * s2
        n0s = _nbit(o0s, t0s, t, pinch)
        n2s = _nbit(o2s, t2s, t, pinch)
        n4s = _nbit(o4s, t4s, t, pinch)
        # branch-free: an edge without vertex writes to this slab's
        # scratch row (its value there, maybe NaN, is never read)
        e = p0 if n0s else scratch
        _put_vertex(verts, e, n0s, pinch, o0 + (i + _t(v00[k], v10[k], level)) * s0, y_j, z_k)
        p0 += n0s
        e = p1 if n2s else scratch
        _put_vertex(verts, e, n2s, pinch, x_i, o1 + (j + _t(v00[k], v01[k], level)) * s1, z_k)
        p1 += n2s
        e = p2 if n4s else scratch
        _put_vertex(verts, e, n4s, pinch, x_i, y_j, o2 + (k + _t(v00[k], v00[min(k + 1, n2 - 1)], level)) * s2)
        p2 += n4s
        if cells and k < n2 - 1:
            n1s = _nbit(o1s, t1s, t, pinch)
            n3s = _nbit(o3s, t3s, t, pinch)
            n5s = _nbit(o5s, t5s, t, pinch)
            n6s = _nbit(o6s, t6s, t, pinch)
            n7s = _nbit(o7s, t7s, t, pinch)
            if not gated or (live >> np.uint64(t)) & np.uint64(1):
                ids[0] = q0 + (n0s >> 1)
                ids[1] = q1 + (n1s >> 1)
                ids[2] = q0 + n0s
                ids[3] = q1 + n1s
                ids[4] = q2 + (n2s >> 1)
                ids[5] = q3 + (n3s >> 1)
                ids[6] = q2 + n2s
                ids[7] = q3 + n3s
                ids[8] = q4 + (n4s >> 1)
                ids[9] = q5 + (n5s >> 1)
                ids[10] = q6
                ids[11] = q7
                case = _bits4(a, b, c, d, t) | (_bits4(na, nb, nc, nd, t) << 4)
                pos = emit_cell(case, ids, case_ntri, case_tris, faces, pos)
            q0 += n0s
            q1 += n1s
            q2 += n2s
            q3 += n3s
            q4 += n4s
            q5 += n5s
            q6 += n6s
            q7 += n7s
    return p0, p1, p2, q0, q1, q2, q3, q4, q5, q6, q7, pos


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
