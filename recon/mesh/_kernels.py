"""Numba kernels of the mesh stages (orchestration stays in trim.py, stats.py)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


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


@njit(cache=True)
def interior_pairs(faces, n_vertices):
    """Opposite halfedge pairs ``(h1, h2)`` over the edges used by exactly two faces, consistently.

    Halfedge ``h = 3 f + i`` runs ``faces[f, i] -> faces[f, (i + 1) % 3]``.  An edge counts when
    exactly two halfedges lie on it and they run in opposite directions; ``h1 < h2``, pairs in
    increasing ``(min vertex, max vertex)`` order of their edge.  Linear time: halfedges are
    bucketed by their smaller vertex (a counting sort), then matched within each bucket.
    """
    n_h = faces.shape[0] * 3
    lo = np.empty(n_h, np.int64)
    hi = np.empty(n_h, np.int64)
    for f in range(faces.shape[0]):
        for i in range(3):
            a = faces[f, i]
            b = faces[f, (i + 1) % 3]
            h = 3 * f + i
            lo[h] = min(a, b)
            hi[h] = max(a, b)
    start = np.zeros(n_vertices + 1, np.int64)
    for h in range(n_h):
        start[lo[h] + 1] += 1
    for v in range(n_vertices):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    bucket = np.empty(n_h, np.int64)
    for h in range(n_h):  # increasing h within each bucket
        bucket[fill[lo[h]]] = h
        fill[lo[h]] += 1
    h1 = np.empty(n_h // 2, np.int64)
    h2 = np.empty(n_h // 2, np.int64)
    m = 0
    for v in range(n_vertices):
        s0, s1 = start[v], start[v + 1]
        # edges of this bucket in increasing order of their other vertex
        # (a stable insertion sort: buckets hold a vertex's few edges)
        for t in range(s0 + 1, s1):
            x = bucket[t]
            u = t - 1
            while u >= s0 and hi[bucket[u]] > hi[x]:
                bucket[u + 1] = bucket[u]
                u -= 1
            bucket[u + 1] = x
        t = s0
        while t < s1:
            u = t
            while u + 1 < s1 and hi[bucket[u + 1]] == hi[bucket[t]]:
                u += 1
            if u == t + 1:
                x = bucket[t]
                y = bucket[u]
                if faces[x // 3, x % 3] != faces[y // 3, y % 3]:  # opposite directions
                    h1[m] = min(x, y)
                    h2[m] = max(x, y)
                    m += 1
            t = u + 1
    return h1[:m], h2[:m]
