"""Numba kernels of the mesh stages (orchestration stays in trim.py, stats.py)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from recon._arrays import sort3
from recon._unionfind import _numbered, _union, numbered_in_place


@njit(cache=True, inline="always")
def _edge_cross(v, a, b, c):
    """``(v[b] - v[a]) x (v[c] - v[a])``, as three floats (twice the area vector of the triangle)."""
    ux = v[b, 0] - v[a, 0]
    uy = v[b, 1] - v[a, 1]
    uz = v[b, 2] - v[a, 2]
    wx = v[c, 0] - v[a, 0]
    wy = v[c, 1] - v[a, 1]
    wz = v[c, 2] - v[a, 2]
    return uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx


@njit(cache=True)
def triangle_area_sum(v, f):
    """Sum of the areas of triangles ``f`` (F, 3) int64 over vertices ``v`` (V, 3) float64, in face order."""
    total = 0.0
    for t in range(f.shape[0]):
        cx, cy, cz = _edge_cross(v, f[t, 0], f[t, 1], f[t, 2])
        total += 0.5 * math.sqrt(cx * cx + cy * cy + cz * cz)
    return total


@njit(cache=True)
def face_geometry(v, f, valid, centroid, zero_area):
    """Flag the ``valid`` faces of exactly zero area (``zero_area``, out); return the signed volume.

    The volume is ``sum (a - c) . ((b - c) x (d - c)) / 6`` over the valid faces ``(a, b, d)``, about
    ``centroid`` ``c`` (for accuracy), summed in face order.  A face has zero area when the cross
    product of its edges from the first corner is exactly zero.
    """
    total = 0.0
    for t in range(f.shape[0]):
        if not valid[t]:
            continue
        a, b, c = f[t, 0], f[t, 1], f[t, 2]
        nx, ny, nz = _edge_cross(v, a, b, c)
        if nx == 0.0 and ny == 0.0 and nz == 0.0:
            zero_area[t] = True
        ax = v[a, 0] - centroid[0]
        ay = v[a, 1] - centroid[1]
        az = v[a, 2] - centroid[2]
        bx = v[b, 0] - centroid[0]
        by = v[b, 1] - centroid[1]
        bz = v[b, 2] - centroid[2]
        cx = v[c, 0] - centroid[0]
        cy = v[c, 1] - centroid[1]
        cz = v[c, 2] - centroid[2]
        total += ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
    return total / 6.0


#: buckets longer than this (a vertex of that many edges: a fan, or a hostile file) are sorted by
#: merge sort; shorter ones by insertion, which is faster on a vertex's usual handful of edges
_INSERTION_MAX = 32


@njit(cache=True, inline="always")
def _near_end(faces, h):
    """The smaller vertex of halfedge ``h``'s two ends."""
    return min(faces[h // 3, h % 3], faces[h // 3, (h % 3 + 1) % 3])


@njit(cache=True)
def _buckets_by_low_end(faces, n_vertices, valid, order, far):
    """The halfedges of ``valid`` faces bucketed by their smaller end, in increasing ``h`` within a
    bucket (a counting sort), written into ``order`` (H,: three a valid face; int32 or int64, as
    the caller sizes it), each one's larger end into ``far`` (H,) beside it; returns ``start``
    (V + 1,), bucket ``v`` being ``order[start[v]:start[v + 1]]``."""
    start = np.zeros(n_vertices + 1, np.int64)
    for f in range(faces.shape[0]):
        if valid[f]:
            for i in range(3):
                start[_near_end(faces, 3 * f + i) + 1] += 1
    for v in range(n_vertices):
        start[v + 1] += start[v]
    if start[n_vertices] != order.shape[0]:
        raise ValueError("order must hold three halfedges a valid face")
    fill = start[:-1].copy()
    for f in range(faces.shape[0]):
        if valid[f]:
            for i in range(3):
                a = faces[f, i]
                b = faces[f, (i + 1) % 3]
                lo = min(a, b)
                order[fill[lo]] = 3 * f + i
                far[fill[lo]] = max(a, b)
                fill[lo] += 1
    return start


@njit(cache=True)
def _sort_buckets_by_far_end(start, order, far):
    """Each bucket of :func:`_buckets_by_low_end` sorted stably by the halfedges' larger end
    (``far``, moved with ``order``), in place: by insertion, or merge sort past ``_INSERTION_MAX``
    (a fan, or a hostile file).  The keys sit beside the halfedges: no reads of the faces."""
    for v in range(start.shape[0] - 1):
        s0, s1 = start[v], start[v + 1]
        if s1 - s0 > _INSERTION_MAX:
            srt = np.argsort(far[s0:s1], kind="mergesort")  # stable
            bucket = order[s0:s1].copy()
            keys = far[s0:s1].copy()
            for t in range(s1 - s0):
                order[s0 + t] = bucket[srt[t]]
                far[s0 + t] = keys[srt[t]]
            continue
        for t in range(s0 + 1, s1):
            x = order[t]
            hx = far[t]
            u = t - 1
            while u >= s0 and far[u] > hx:
                order[u + 1] = order[u]
                far[u + 1] = far[u]
                u -= 1
            order[u + 1] = x
            far[u + 1] = hx


@njit(cache=True)
def _sorted_halfedges(faces, n_vertices, valid, order, far):
    """:func:`halfedges_by_edge` into ``order`` and each sorted halfedge's larger end into ``far``
    (both (H,), the caller's): returns ``start``, the buckets by smaller end (the edge of ``t`` in
    bucket ``v`` is ``(v, far[t])``)."""
    start = _buckets_by_low_end(faces, n_vertices, valid, order, far)
    _sort_buckets_by_far_end(start, order, far)
    return start


@njit(cache=True)
def halfedges_by_edge(faces, n_vertices, valid):
    """The halfedges of ``valid`` faces sorted by undirected edge: ``order`` (H,).

    Halfedge ``h = 3 f + i`` runs ``faces[f, i] -> faces[f, (i + 1) % 3]``; its edge is
    ``(lo, hi) = (min, max)`` of its ends (``lo``: :func:`_near_end`).  ``order`` lists
    the halfedges of valid faces in increasing ``(lo, hi, h)``, the same as a stable sort by
    ``lo * n_vertices + hi``.  Linear time: a counting sort by ``lo``, then each vertex's bucket
    sorted stably by ``hi``.
    """
    n = 0
    for f in range(faces.shape[0]):
        if valid[f]:
            n += 3
    order = np.empty(n, np.int64)
    _sorted_halfedges(faces, n_vertices, valid, order, np.empty(n, np.int64))
    return order


@njit(cache=True)
def edge_table(faces, n_vertices, valid, far, with_he_edge):
    """The undirected edges of ``valid`` faces from one sort of their halfedges.

    Returns ``(edges (E, 2), count (E,), n_forward (E,), he_edge (3F,), order (H,))`` as
    :class:`recon.mesh.topology.EdgeTable` describes them; ``he_edge`` is -1 on halfedges of faces
    that are not valid.  ``far`` (H,: three a valid face; int32 where the vertex numbers fit it)
    is scratch: the sorted halfedges' larger ends, which the walks read in sequence (the smaller
    end is the bucket's), so the faces are read at random only for each halfedge's direction.
    ``with_he_edge=False`` leaves ``he_edge`` empty (0,): the topology check walks each edge's run
    of ``order`` instead.
    """
    n = far.shape[0]
    order = np.empty(n, np.int64)
    start = _sorted_halfedges(faces, n_vertices, valid, order, far)
    n_edges = 0
    for v in range(n_vertices):
        for t in range(start[v], start[v + 1]):
            if t == start[v] or far[t] != far[t - 1]:
                n_edges += 1
    edges = np.empty((n_edges, 2), np.int64)
    count = np.zeros(n_edges, np.int64)
    n_forward = np.zeros(n_edges, np.int64)
    he_edge = np.full(faces.shape[0] * 3 if with_he_edge else 0, -1, np.int64)
    g = -1
    for v in range(n_vertices):
        for t in range(start[v], start[v + 1]):
            if t == start[v] or far[t] != far[t - 1]:
                g += 1
                edges[g, 0] = v
                edges[g, 1] = far[t]
            h = order[t]
            count[g] += 1
            if faces[h // 3, h % 3] == v:  # runs lo -> hi
                n_forward[g] += 1
            if with_he_edge:
                he_edge[h] = g
    return edges, count, n_forward, he_edge, order


@njit(cache=True)
def interior_pairs_into(faces, n_vertices, order, far, h1, h2):
    """Opposite halfedge pairs ``(h1, h2)`` over the edges used by exactly two faces, consistently;
    their number ``m`` is returned, the pairs written into ``h1[:m]``, ``h2[:m]``.

    Halfedge ``h = 3 f + i`` runs ``faces[f, i] -> faces[f, (i + 1) % 3]``.  An edge counts when
    exactly two halfedges lie on it and they run in opposite directions; ``h1 < h2``, pairs in
    increasing ``(min vertex, max vertex)`` order of their edge.  The halfedges are sorted as
    :func:`halfedges_by_edge` sorts them (by ``lo``, then ``hi``, then ``h``), into ``order``
    (3F,), with each one's larger end in ``far`` (3F,) beside it.  The caller gives the arrays
    (``h1`` and ``h2`` of 3F // 2), in int32 where 3F (``far``: the vertex numbers) fits it.
    """
    start = _sorted_halfedges(faces, n_vertices, np.ones(faces.shape[0], np.bool_), order, far)
    m = 0
    for v in range(n_vertices):
        s0, s1 = start[v], start[v + 1]
        t = s0
        while t < s1:
            ht = far[t]
            u = t
            while u + 1 < s1 and far[u + 1] == ht:
                u += 1
            if u == t + 1:
                x = order[t]
                y = order[u]
                if faces[x // 3, x % 3] != faces[y // 3, y % 3]:  # opposite directions
                    h1[m] = min(x, y)
                    h2[m] = max(x, y)
                    m += 1
            t = u + 1
    return m


@njit(cache=True)
def face_areas(v, f):
    """(F,) area of each triangle, ``|(b - a) x (c - a)| / 2``, rounded as numpy's cross and norm
    round it (the same products and the same order of sums)."""
    out = np.empty(f.shape[0], np.float64)
    for t in range(f.shape[0]):
        cx, cy, cz = _edge_cross(v, f[t, 0], f[t, 1], f[t, 2])
        out[t] = 0.5 * math.sqrt(cx * cx + cy * cy + cz * cz)
    return out


@njit(cache=True)
def label_face_pieces(faces, n_vertices):
    """``(count, labels)``: the vertex-connected pieces of a face array, one label per vertex
    (``recon._unionfind.label_components`` over every halfedge, without the edge arrays)."""
    parent = np.arange(n_vertices)
    for t in range(faces.shape[0]):
        _union(parent, faces[t, 0], faces[t, 1])
        _union(parent, faces[t, 1], faces[t, 2])
    return numbered_in_place(parent)


@njit(cache=True)
def label_corner_fans(h1, h2, parent):
    """``(count, labels)`` of the fans of face corners: corner ``3 f + i`` (vertex ``faces[f, i]``)
    joined across each interior edge ``h1: a -> b`` / ``h2: b -> a`` to the corner of the same
    vertex on the other side (a: ``h1`` and ``next(h2)``; b: ``next(h1)`` and ``h2``).  ``parent``
    (3F,) starts as ``arange(3F)`` (of the caller's integer type) and is the labels' array."""
    for e in range(h1.shape[0]):
        x = h1[e]
        y = h2[e]
        nx = x - x % 3 + (x % 3 + 1) % 3
        ny = y - y % 3 + (y % 3 + 1) % 3
        _union(parent, x, ny)
        _union(parent, nx, y)
    return numbered_in_place(parent)


@njit(cache=True)
def faces_touching(faces, mark):
    """(F,) bool: the faces with at least one corner where ``mark`` (per vertex) is true."""
    out = np.zeros(faces.shape[0], np.bool_)
    for t in range(faces.shape[0]):
        out[t] = mark[faces[t, 0]] or mark[faces[t, 1]] or mark[faces[t, 2]]
    return out


@njit(cache=True)
def adjacency_labels(faces, valid, order, count, flips):
    """The three partitions :func:`recon.mesh.topology.check_mesh` reads off the sorted halfedges,
    from one walk over the pairs of consecutive halfedges of one edge (their faces are adjacent;
    edge ``g``'s halfedges are the next ``count[g]`` of ``order``, as :func:`edge_table` gives them):

    * faces joined through shared edges (``valid`` faces numbered, the others -1);
    * a face and its flipped copy as nodes ``f`` and ``f + F``: across an edge of exactly two
      faces with the same direction ``f`` joins ``flip(g)``, with opposite directions ``g``;
    * face corners (``3 f + i``) joined across each shared edge to the corner of the same vertex
      (valid faces' corners numbered, the others -1).

    Each is numbered as ``recon._unionfind.label_components`` numbers it (by the first kept node
    of each part): the same labels as unions over explicit edge lists.  Returns
    ``(n_comp, face_comp, flip_labels, n_fans, corner_fan)``; ``flip_labels`` is empty unless
    ``flips`` (the caller skips it where every edge of two faces has them in opposite directions:
    then no face meets its own flip, and each component is orientable as it stands).
    """
    nf = faces.shape[0]
    pf = np.arange(nf)
    po = np.arange(2 * nf if flips else 0)
    pc = np.arange(3 * nf)
    t0 = 0
    for e in range(count.shape[0]):
        for t in range(t0, t0 + count[e] - 1):
            h1 = order[t]
            h2 = order[t + 1]
            f1 = h1 // 3
            f2 = h2 // 3
            _union(pf, f1, f2)
            s1 = faces[f1, h1 % 3]
            s2 = faces[f2, h2 % 3]
            if flips and count[e] == 2:
                if s1 == s2:
                    _union(po, f1, f2 + nf)
                    _union(po, f1 + nf, f2)
                else:
                    _union(po, f1, f2)
                    _union(po, f1 + nf, f2 + nf)
            n1 = h1 - h1 % 3 + (h1 % 3 + 1) % 3
            n2 = h2 - h2 % 3 + (h2 % 3 + 1) % 3
            lo = _near_end(faces, h1)
            a1 = h1 if s1 == lo else n1
            b1 = n1 if s1 == lo else h1
            a2 = h2 if s2 == lo else n2
            b2 = n2 if s2 == lo else h2
            _union(pc, a1, a2)
            _union(pc, b1, b2)
        t0 += count[e]
    n_comp, face_comp = _numbered(pf, valid)
    _, flip_labels = numbered_in_place(po)
    keep_c = np.empty(3 * nf, np.bool_)
    for c in range(3 * nf):
        keep_c[c] = valid[c // 3]
    n_fans, corner_fan = _numbered(pc, keep_c)
    return n_comp, face_comp, flip_labels, n_fans, corner_fan


@njit(cache=True)
def longest_edge_squared(v, f):
    """The largest squared length of a triangle edge ``(0, 1)``, ``(1, 2)``, ``(2, 0)`` (0 for no faces)."""
    best = 0.0
    for t in range(f.shape[0]):
        for i in range(3):
            a = f[t, i]
            b = f[t, (i + 1) % 3]
            dx = v[a, 0] - v[b, 0]
            dy = v[a, 1] - v[b, 1]
            dz = v[a, 2] - v[b, 2]
            d = dx * dx + dy * dy + dz * dz
            if d > best:
                best = d
    return best


@njit(cache=True)
def used_vertices(faces, valid, n_vertices):
    """(V,) bool: the vertices a ``valid`` face uses."""
    used = np.zeros(n_vertices, np.bool_)
    for t in range(faces.shape[0]):
        if valid[t]:
            for i in range(3):
                used[faces[t, i]] = True
    return used


@njit(cache=True)
def compact_faces_in_place(faces, n_vertices):
    """The vertices ``faces`` (F, 3) use (``used``, returned), and the faces renumbered onto them in
    their order, written over ``faces`` (vertex ``v`` becomes the number of used vertices before it)."""
    used = used_vertices(faces, np.ones(faces.shape[0], np.bool_), n_vertices)
    remap = np.empty(n_vertices, np.int64)
    c = 0
    for v in range(n_vertices):
        remap[v] = c
        if used[v]:
            c += 1
    for t in range(faces.shape[0]):
        for i in range(3):
            faces[t, i] = remap[faces[t, i]]
    return used


@njit(cache=True)
def fan_vertices_and_components(faces, valid, corner_fan, face_comp, fan_vertex, fan_comp):
    """Each fan's vertex and component from its corners (valid faces' only):
    ``fan_vertex[corner_fan[c]] = faces.flat[c]``, ``fan_comp[corner_fan[c]] = face_comp[c // 3]``
    (every corner of a fan has the same vertex and component, so the order of the writes does not
    matter), without numpy's (3F,) index arrays."""
    for f in range(faces.shape[0]):
        if valid[f]:
            for i in range(3):
                fan = corner_fan[3 * f + i]
                fan_vertex[fan] = faces[f, i]
                fan_comp[fan] = face_comp[f]


@njit(cache=True)
def any_face_of_edges(order, count, edge_face):
    """``edge_face[he_edge[order]] = order // 3`` as numpy assigns it (in order: the last of each
    edge's halfedges in ``order`` wins): edge ``g``'s halfedges are the next ``count[g]`` of
    ``order`` (:func:`edge_table`), so the last of them."""
    t = 0
    for g in range(count.shape[0]):
        t += count[g]
        edge_face[g] = order[t - 1] // 3


@njit(cache=True, inline="always")
def _sorted_triple(faces, f):
    return sort3(faces[f, 0], faces[f, 1], faces[f, 2])


@njit(cache=True)
def later_copies(faces, order, count, duplicated):
    """Mark in ``duplicated`` (F,) bool every face with the vertex set of a face of lower index.

    Two such faces share their three edges, so they meet in each of those edges' runs of the
    sorted halfedges (``order`` and ``count`` of :func:`edge_table`: edge ``g``'s run is the next
    ``count[g]``): the faces of every run are compared pairwise (two in a manifold mesh), in place
    of sorting all the faces' triples."""
    u = 0
    for e in range(count.shape[0]):
        t = u
        u = t + count[e]
        for x in range(t, u):
            f = order[x] // 3
            fa, fb, fc = _sorted_triple(faces, f)
            for y in range(x + 1, u):
                g = order[y] // 3
                ga, gb, gc = _sorted_triple(faces, g)
                if fa == ga and fb == gb and fc == gc and f != g:
                    duplicated[max(f, g)] = True
