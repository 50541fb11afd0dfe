"""Exact triangle-pair predicates, to test a peer's claim that two faces intersect.

Signs of the orientation determinants are exact: each is evaluated in floating
point with Shewchuk's static error bound (``orient3d``: ``7.77e-16`` times the
permanent, ``orient2d``: ``3.33e-16``), and only where the float value is within
that bound is it recomputed exactly in rational arithmetic (every float is a
rational).  The verdict of :func:`triangle_pairs_intersect` therefore has no
tolerance: two faces 1e-12 apart do not intersect, two that touch do.

Faces are closed sets.  A pair sharing an edge is not tested (it always touches
along that edge); a pair sharing one vertex intersects only if the faces meet
somewhere other than that vertex.  A pair with a face of zero area (collinear
corners) is not tested either: :func:`triangle_pairs_intersect` says so.

The pair distance of :func:`triangle_pair_distance` is in floating point (for
the report: "1e-8 to 4e-5 apart"), 0 for pairs that intersect.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np

_O3D_ERRBOUND = 7.771561172376103e-16  # (7 + 56 eps) eps, Shewchuk's o3derrboundA
_O2D_ERRBOUND = 3.3306690738754716e-16  # (3 + 16 eps) eps, ccwerrboundA

#: status of each pair in :func:`triangle_pairs_intersect`
APART, INTERSECT, SHARE_EDGE, DEGENERATE = 0, 1, 2, 3


def _exact_orient3d(a, b, c, d) -> int:
    a, b, c, d = ([Fraction(float(x)) for x in p] for p in (a, b, c, d))
    ad = [a[i] - d[i] for i in range(3)]
    bd = [b[i] - d[i] for i in range(3)]
    cd = [c[i] - d[i] for i in range(3)]
    det = (
        ad[0] * (bd[1] * cd[2] - bd[2] * cd[1])
        + bd[0] * (cd[1] * ad[2] - cd[2] * ad[1])
        + cd[0] * (ad[1] * bd[2] - ad[2] * bd[1])
    )
    return (det > 0) - (det < 0)


def _exact_orient2d(a, b, c) -> int:
    a, b, c = ([Fraction(float(x)) for x in p] for p in (a, b, c))
    det = (a[0] - c[0]) * (b[1] - c[1]) - (a[1] - c[1]) * (b[0] - c[0])
    return (det > 0) - (det < 0)


def orient3d(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Exact sign of ``det[a - d, b - d, c - d]`` per row, (n,) int8; inputs (n, 3) float64."""
    ad, bd, cd = a - d, b - d, c - d
    m1 = bd[:, 1] * cd[:, 2], bd[:, 2] * cd[:, 1]
    m2 = cd[:, 1] * ad[:, 2], cd[:, 2] * ad[:, 1]
    m3 = ad[:, 1] * bd[:, 2], ad[:, 2] * bd[:, 1]
    det = ad[:, 0] * (m1[0] - m1[1]) + bd[:, 0] * (m2[0] - m2[1]) + cd[:, 0] * (m3[0] - m3[1])
    perm = (
        np.abs(ad[:, 0]) * (np.abs(m1[0]) + np.abs(m1[1]))
        + np.abs(bd[:, 0]) * (np.abs(m2[0]) + np.abs(m2[1]))
        + np.abs(cd[:, 0]) * (np.abs(m3[0]) + np.abs(m3[1]))
    )
    sign = np.sign(det).astype(np.int8)
    unsure = ~(np.abs(det) > _O3D_ERRBOUND * perm)  # also catches NaN
    for i in np.flatnonzero(unsure):
        sign[i] = _exact_orient3d(a[i], b[i], c[i], d[i])
    return sign


def orient2d(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Exact sign of ``det[a - c, b - c]`` per row, (n,) int8; inputs (n, 2) float64."""
    l = (a[:, 0] - c[:, 0]) * (b[:, 1] - c[:, 1])
    r = (a[:, 1] - c[:, 1]) * (b[:, 0] - c[:, 0])
    det = l - r
    sign = np.sign(det).astype(np.int8)
    unsure = ~(np.abs(det) > _O2D_ERRBOUND * (np.abs(l) + np.abs(r)))
    for i in np.flatnonzero(unsure):
        sign[i] = _exact_orient2d(a[i], b[i], c[i])
    return sign


def _drop_axis(p, q, r) -> np.ndarray:
    """Per row, the axis along which the triangle's normal is largest (projecting it away keeps the area)."""
    n = np.cross(q - p, r - p)
    return np.argmax(np.abs(n), axis=1)


def _project(x: np.ndarray, axis: np.ndarray) -> np.ndarray:
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    return np.take_along_axis(x, keep, axis=1)


def _on_segment_2d(a, b, x) -> np.ndarray:
    """``x`` (collinear with ``a b``) within the bounding box of segment ``a b``."""
    return (
        (np.minimum(a[:, 0], b[:, 0]) <= x[:, 0]) & (x[:, 0] <= np.maximum(a[:, 0], b[:, 0]))
        & (np.minimum(a[:, 1], b[:, 1]) <= x[:, 1]) & (x[:, 1] <= np.maximum(a[:, 1], b[:, 1]))
    )


def _segments_meet_2d(a, b, c, d) -> np.ndarray:
    d1, d2 = orient2d(c, d, a), orient2d(c, d, b)
    d3, d4 = orient2d(a, b, c), orient2d(a, b, d)
    hit = (d1.astype(np.int16) * d2 < 0) & (d3.astype(np.int16) * d4 < 0)
    hit |= (d1 == 0) & _on_segment_2d(c, d, a)
    hit |= (d2 == 0) & _on_segment_2d(c, d, b)
    hit |= (d3 == 0) & _on_segment_2d(a, b, c)
    hit |= (d4 == 0) & _on_segment_2d(a, b, d)
    return hit


def _inside_2d(p, q, r, x) -> np.ndarray:
    s = orient2d(p, q, r).astype(np.int16)
    return (orient2d(p, q, x) * s >= 0) & (orient2d(q, r, x) * s >= 0) & (orient2d(r, p, x) * s >= 0)


def segment_meets_triangle(a, b, p, q, r) -> np.ndarray:
    """Closed segment ``a b`` meets closed triangle ``p q r`` (non-degenerate), exactly; rows of (n, 3)."""
    n = a.shape[0]
    out = np.zeros(n, dtype=bool)
    if n == 0:
        return out
    sa, sb = orient3d(p, q, r, a), orient3d(p, q, r, b)
    cross = sa.astype(np.int16) * sb <= 0
    flat = cross & (sa == 0) & (sb == 0)
    pierce = cross & ~flat
    i = np.flatnonzero(pierce)
    if i.size:
        s1 = orient3d(a[i], b[i], p[i], q[i])
        s2 = orient3d(a[i], b[i], q[i], r[i])
        s3 = orient3d(a[i], b[i], r[i], p[i])
        out[i] = ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))
    j = np.flatnonzero(flat)
    if j.size:
        ax = _drop_axis(p[j], q[j], r[j])
        A, B, P, Q, R = (_project(x[j], ax) for x in (a, b, p, q, r))
        hit = _inside_2d(P, Q, R, A) | _inside_2d(P, Q, R, B)
        hit |= _segments_meet_2d(A, B, P, Q) | _segments_meet_2d(A, B, Q, R) | _segments_meet_2d(A, B, R, P)
        out[j] = hit
    return out


def _enters_from_vertex(v, a, c, d) -> np.ndarray:
    """Edge ``v a`` goes from the corner ``v`` of triangle ``v c d`` into it (beyond ``v``), exactly."""
    out = np.zeros(v.shape[0], dtype=bool)
    j = np.flatnonzero(orient3d(v, c, d, a) == 0)
    if j.size:
        ax = _drop_axis(v[j], c[j], d[j])
        V, A, C, D = (_project(x[j], ax) for x in (v, a, c, d))
        s = orient2d(V, C, D).astype(np.int16)
        out[j] = (orient2d(V, C, A) * s >= 0) & (orient2d(V, D, A) * -s >= 0)
    return out


def _collinear(p, q, r) -> np.ndarray:
    return (orient2d(p[:, [1, 2]], q[:, [1, 2]], r[:, [1, 2]]) == 0) & (
        orient2d(p[:, [0, 2]], q[:, [0, 2]], r[:, [0, 2]]) == 0
    ) & (orient2d(p[:, [0, 1]], q[:, [0, 1]], r[:, [0, 1]]) == 0)


def triangle_pairs_intersect(vertices: np.ndarray, faces: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Exactly, whether each pair of faces intersects, (k,) int8 status.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    pairs : (k, 2) int
        Face indices.

    Returns
    -------
    (k,) int8
        :data:`INTERSECT` (the closed faces meet; for a pair sharing one vertex:
        somewhere else too), :data:`APART`, :data:`SHARE_EDGE` (not tested) or
        :data:`DEGENERATE` (a face has collinear corners or repeats one; not tested).
    """
    v = np.asarray(vertices, dtype=np.float64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    k = pairs.shape[0]
    status = np.full(k, APART, dtype=np.int8)
    if k == 0:
        return status
    f1 = np.asarray(faces, dtype=np.int64)[pairs[:, 0]]
    f2 = np.asarray(faces, dtype=np.int64)[pairs[:, 1]]
    shared = (f1[:, :, None] == f2[:, None, :]).any(axis=2)  # (k, 3): corner of f1 also in f2
    n_shared = shared.sum(axis=1)
    status[n_shared >= 2] = SHARE_EDGE
    dg = np.zeros(k, dtype=bool)
    for f in (f1, f2):
        rep = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
        dg |= rep | _collinear(v[f[:, 0]], v[f[:, 1]], v[f[:, 2]])
    status[dg & (n_shared < 2)] = DEGENERATE

    # vertex-disjoint pairs: some edge of one face meets the other face
    i = np.flatnonzero((status == APART) & (n_shared == 0))
    if i.size:
        hit = np.zeros(i.size, dtype=bool)
        for fa, fb in ((f1[i], f2[i]), (f2[i], f1[i])):
            p, q, r = v[fb[:, 0]], v[fb[:, 1]], v[fb[:, 2]]
            for e0, e1 in ((0, 1), (1, 2), (2, 0)):
                todo = ~hit
                if todo.any():
                    t = np.flatnonzero(todo)
                    hit[t] = segment_meets_triangle(v[fa[t, e0]], v[fa[t, e1]], p[t], q[t], r[t])
        status[i[hit]] = INTERSECT

    # pairs sharing one vertex: rotate both so that it comes first, then (v, a, b) and (v, c, d) meet
    # beyond v iff a b meets the other face, c d meets the first, or an edge from v runs into the other
    i = np.flatnonzero((status == APART) & (n_shared == 1))
    if i.size:
        a1, b1 = f1[i], f2[i]
        k1 = np.argmax(shared[i], axis=1)
        k2 = np.argmax(a1[np.arange(i.size), k1][:, None] == b1, axis=1)
        rot = lambda f, s: f[np.arange(f.shape[0])[:, None], (s[:, None] + np.arange(3)) % 3]  # noqa: E731
        t1, t2 = rot(a1, k1), rot(b1, k2)
        V, A, B = (v[t1[:, j]] for j in range(3))
        C, D = v[t2[:, 1]], v[t2[:, 2]]
        hit = segment_meets_triangle(A, B, V, C, D) | segment_meets_triangle(C, D, V, A, B)
        hit |= _enters_from_vertex(V, A, C, D) | _enters_from_vertex(V, B, C, D)
        hit |= _enters_from_vertex(V, C, A, B) | _enters_from_vertex(V, D, A, B)
        status[i[hit]] = INTERSECT
    return status


def _segment_distance(p1, q1, p2, q2) -> np.ndarray:
    """Distance between segments ``p1 q1`` and ``p2 q2`` per row (non-degenerate segments)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.einsum("ij,ij->i", d1, d1)
    e = np.einsum("ij,ij->i", d2, d2)
    f = np.einsum("ij,ij->i", d2, r)
    c = np.einsum("ij,ij->i", d1, r)
    b = np.einsum("ij,ij->i", d1, d2)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 0, np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
        t = (b * s + f) / e
        lo, hi = t < 0, t > 1
        s = np.where(lo, np.clip(-c / a, 0.0, 1.0), np.where(hi, np.clip((b - c) / a, 0.0, 1.0), s))
        t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(p1 + d1 * s[:, None] - (p2 + d2 * t[:, None]), axis=1)


def _point_over_triangle(x, p, q, r) -> np.ndarray:
    """Distance from ``x`` to the plane of ``p q r`` where ``x`` projects inside the triangle, else inf."""
    n = np.cross(q - p, r - p)
    nn = np.einsum("ij,ij->i", n, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = np.einsum("ij,ij->i", x - p, n) / nn
        y = x - h[:, None] * n
        inside = np.ones(x.shape[0], dtype=bool)
        for s, t in ((p, q), (q, r), (r, p)):
            inside &= np.einsum("ij,ij->i", np.cross(t - s, y - s), n) >= 0
        d = np.abs(h) * np.sqrt(nn)
    return np.where(inside & (nn > 0), d, np.inf)


def triangle_pair_distance(vertices: np.ndarray, faces: np.ndarray, pairs: np.ndarray,
                           status: np.ndarray | None = None) -> np.ndarray:
    """Euclidean distance between the two closed faces of each pair, (k,) float64 (floating point).

    For faces that do not meet: the minimum over the 9 edge-edge distances and the 6
    corner-to-face distances (where the corner projects inside the other face).  0
    where :func:`triangle_pairs_intersect` (or the given ``status``) says INTERSECT.
    """
    v = np.asarray(vertices, dtype=np.float64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    f1 = np.asarray(faces, dtype=np.int64)[pairs[:, 0]]
    f2 = np.asarray(faces, dtype=np.int64)[pairs[:, 1]]
    best = np.full(pairs.shape[0], np.inf)
    for i in range(3):
        for j in range(3):
            best = np.minimum(best, _segment_distance(v[f1[:, i]], v[f1[:, (i + 1) % 3]], v[f2[:, j]], v[f2[:, (j + 1) % 3]]))
    for fa, fb in ((f1, f2), (f2, f1)):
        for i in range(3):
            best = np.minimum(best, _point_over_triangle(v[fa[:, i]], v[fb[:, 0]], v[fb[:, 1]], v[fb[:, 2]]))
    if status is None:
        status = triangle_pairs_intersect(v, faces, pairs)
    best[np.asarray(status) == INTERSECT] = 0.0
    return best
