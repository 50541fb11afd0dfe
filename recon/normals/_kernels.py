"""numba kernels for normal estimation and orientation: contiguous typed arrays in, no validation.

The public wrappers in `estimate` and `orient` validate, convert and call these.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from recon._arrays import sort3
from recon._unionfind import find_root


@njit(cache=True, inline="always")
def _sym3_eigvals(a00, a01, a02, a11, a12, a22):
    """Eigenvalues of a symmetric 3x3 matrix, ascending (trigonometric closed form)."""
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    if p1 <= 1e-300:
        return sort3(a00, a11, a22)
    b00 = a00 - q
    b11 = a11 - q
    b22 = a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    # det(B / p) / 2
    c00 = b00 / p
    c11 = b11 / p
    c22 = b22 / p
    c01 = a01 / p
    c02 = a02 / p
    c12 = a12 / p
    r = 0.5 * (c00 * (c11 * c22 - c12 * c12) - c01 * (c01 * c22 - c12 * c02) + c02 * (c01 * c12 - c11 * c02))
    if r <= -1.0:
        phi = np.pi / 3.0
    elif r >= 1.0:
        phi = 0.0
    else:
        phi = np.arccos(r) / 3.0
    l2 = q + 2.0 * p * np.cos(phi)
    l0 = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    l1 = 3.0 * q - l0 - l2
    return l0, l1, l2


@njit(cache=True, inline="always")
def _null_vector(a00, a01, a02, a11, a12, a22, lam):
    """Unit vector spanning the null space of (A - lam I), by the largest cross product of its rows.

    Returns (x, y, z, norm2) with norm2 the squared length of that cross product before
    normalisation: tiny when lam is (nearly) a repeated eigenvalue.
    """
    r0x, r0y, r0z = a00 - lam, a01, a02
    r1x, r1y, r1z = a01, a11 - lam, a12
    r2x, r2y, r2z = a02, a12, a22 - lam
    c0x = r0y * r1z - r0z * r1y
    c0y = r0z * r1x - r0x * r1z
    c0z = r0x * r1y - r0y * r1x
    c1x = r0y * r2z - r0z * r2y
    c1y = r0z * r2x - r0x * r2z
    c1z = r0x * r2y - r0y * r2x
    c2x = r1y * r2z - r1z * r2y
    c2y = r1z * r2x - r1x * r2z
    c2z = r1x * r2y - r1y * r2x
    d0 = c0x * c0x + c0y * c0y + c0z * c0z
    d1 = c1x * c1x + c1y * c1y + c1z * c1z
    d2 = c2x * c2x + c2y * c2y + c2z * c2z
    if d0 >= d1 and d0 >= d2:
        x, y, z, d = c0x, c0y, c0z, d0
    elif d1 >= d2:
        x, y, z, d = c1x, c1y, c1z, d1
    else:
        x, y, z, d = c2x, c2y, c2z, d2
    if d > 0.0:
        s = 1.0 / np.sqrt(d)
        return x * s, y * s, z * s, d
    return 0.0, 0.0, 1.0, 0.0


@njit(cache=True, parallel=True)
def pca_normals(points, nbr, normals, planarity):
    """Normal = eigenvector of the smallest eigenvalue of each neighbourhood's covariance.

    points (N, 3) float64; nbr (M, K) int32 neighbour rows of points[offset..]; writes normals
    (M, 3) and planarity (M,) = (l1 - l0) / l1 = 1 - l0 / l1 in [0, 1] (1: flat;
    0: a line, a point or an isotropic blob: the normal is undefined there).
    Coordinates are taken relative to the neighbourhood's first point and the covariance scaled
    to unit trace, so the result does not depend on the cloud's offset or scale (1e12, 1e-12).
    A neighbourhood of identical points gets (0, 0, 1) and planarity 0; a collinear one gets a
    vector perpendicular to its line.
    """
    m, k = nbr.shape
    for i in prange(m):
        j0 = nbr[i, 0]
        ox = points[j0, 0]
        oy = points[j0, 1]
        oz = points[j0, 2]
        sx = sy = sz = 0.0
        sxx = sxy = sxz = syy = syz = szz = 0.0
        for t in range(k):
            j = nbr[i, t]
            dx = points[j, 0] - ox
            dy = points[j, 1] - oy
            dz = points[j, 2] - oz
            sx += dx
            sy += dy
            sz += dz
            sxx += dx * dx
            sxy += dx * dy
            sxz += dx * dz
            syy += dy * dy
            syz += dy * dz
            szz += dz * dz
        mx = sx / k
        my = sy / k
        mz = sz / k
        a00 = sxx / k - mx * mx
        a01 = sxy / k - mx * my
        a02 = sxz / k - mx * mz
        a11 = syy / k - my * my
        a12 = syz / k - my * mz
        a22 = szz / k - mz * mz
        tr = a00 + a11 + a22
        if not tr > 0.0:
            normals[i, 0] = 0.0
            normals[i, 1] = 0.0
            normals[i, 2] = 1.0
            planarity[i] = 0.0
            continue
        a00 /= tr
        a01 /= tr
        a02 /= tr
        a11 /= tr
        a12 /= tr
        a22 /= tr
        l0, l1, l2 = _sym3_eigvals(a00, a01, a02, a11, a12, a22)
        x, y, z, d = _null_vector(a00, a01, a02, a11, a12, a22, l0)
        if d < 1e-18:
            # l0 (nearly) repeated: a line (or a point).  Take the line's direction, from the
            # well-separated largest eigenvalue, and any unit vector perpendicular to it.
            ux, uy, uz, d2 = _null_vector(a00, a01, a02, a11, a12, a22, l2)
            if abs(ux) <= abs(uy) and abs(ux) <= abs(uz):
                x, y, z = 0.0, -uz, uy
            elif abs(uy) <= abs(uz):
                x, y, z = -uz, 0.0, ux
            else:
                x, y, z = -uy, ux, 0.0
            s = 1.0 / np.sqrt(x * x + y * y + z * z)
            x *= s
            y *= s
            z *= s
        normals[i, 0] = x
        normals[i, 1] = y
        normals[i, 2] = z
        p = (l1 - max(l0, 0.0)) / l1 if l1 > 1e-15 else 0.0
        planarity[i] = min(max(p, 0.0), 1.0)


@njit(cache=True)
def propagate_signs(normals, indptr, indices):
    """Walk each connected component of a tree breadth first, flipping children to agree with parents.

    normals (N, 3) float64 (modified in place); the tree as a symmetric CSR (indptr, indices).
    Roots are the lowest unvisited index, so the walk is deterministic.  Returns component labels
    (N,) int32 and the number of components.
    """
    n = normals.shape[0]
    label = np.full(n, -1, np.int32)
    queue = np.empty(n, np.int64)
    ncomp = 0
    for root in range(n):
        if label[root] >= 0:
            continue
        label[root] = ncomp
        head = 0
        tail = 1
        queue[0] = root
        while head < tail:
            u = queue[head]
            head += 1
            for e in range(indptr[u], indptr[u + 1]):
                v = indices[e]
                if label[v] >= 0:
                    continue
                label[v] = ncomp
                if normals[u, 0] * normals[v, 0] + normals[u, 1] * normals[v, 1] + normals[u, 2] * normals[v, 2] < 0.0:
                    normals[v, 0] = -normals[v, 0]
                    normals[v, 1] = -normals[v, 1]
                    normals[v, 2] = -normals[v, 2]
                queue[tail] = v
                tail += 1
        ncomp += 1
    return label, ncomp


@njit(cache=True)
def extreme_points(points, label, ncomp, directions):
    """Per component and direction d, the largest dot(p, d) of its points and the first point (in
    index order) that reaches it: ``(best, arg)``, each (ncomp, len(directions))."""
    n = points.shape[0]
    nd = directions.shape[0]
    best = np.full((ncomp, nd), -np.inf)
    arg = np.full((ncomp, nd), -1, np.int64)
    for i in range(n):
        c = label[i]
        for t in range(nd):
            h = points[i, 0] * directions[t, 0] + points[i, 1] * directions[t, 1] + points[i, 2] * directions[t, 2]
            if h > best[c, t]:
                best[c, t] = h
                arg[c, t] = i
    return best, arg


@njit(cache=True)
def direction_dots(normals, arg, directions):
    """dot(normals[arg[c, t]], directions[t]) for every (c, t) of :func:`extreme_points`' ``arg``."""
    nc, nd = arg.shape
    out = np.zeros((nc, nd))
    for c in range(nc):
        for t in range(nd):
            i = arg[c, t]
            out[c, t] = normals[i, 0] * directions[t, 0] + normals[i, 1] * directions[t, 1] + normals[i, 2] * directions[t, 2]
    return out


@njit(cache=True)
def extreme_votes(points, normals, label, ncomp, directions):
    """Per component, sum over directions d of dot(n, d) at the component's extreme point along d.

    For a closed surface the point farthest along d lies on the convex hull, where the outward
    normal is (close to) d; so a positive total means the component's normals point outward.
    Returns (ncomp,) float64: each component's dots summed in the directions' order.
    """
    _, arg = extreme_points(points, label, ncomp, directions)
    dots = direction_dots(normals, arg, directions)
    votes = np.zeros(ncomp)
    for c in range(ncomp):
        for t in range(directions.shape[0]):
            votes[c] += dots[c, t]
    return votes


@njit(cache=True, inline="always")
def _in_row(nbr, j, i):
    for t in range(nbr.shape[1]):
        if nbr[j, t] == i:
            return True
    return False


@njit(cache=True, parallel=True)
def knn_graph_keys(points, normals, nbr, dist_scale):
    """Undirected kNN graph as CSR rows: each edge once, with the :func:`edge_keys` of its weight
    ``1 - |n_i . n_j| + dist_scale * |p_i - p_j| + 1e-12`` (+1e-12: no weight is zero).

    nbr (N, K) int32 holds each point's nearest points (itself included).  An edge i-j found from
    both ends is kept in the row of the smaller index only; self entries are dropped.  The first
    pass marks each row's kept entries in a bit mask (K <= 64; else it checks again), so the
    second does not search the other rows again.  Returns (indptr int64, indices int32, keys
    uint32): 4 bytes an edge, where float weights took 8 before their keys were taken.
    """
    n, k = nbr.shape
    count = np.zeros(n + 1, np.int64)
    masked = k <= 64
    keep = np.zeros(n if masked else 0, np.uint64)
    for i in prange(n):
        c = 0
        bits = np.uint64(0)
        for t in range(k):
            j = nbr[i, t]
            if j != i and (i < j or not _in_row(nbr, j, i)):
                c += 1
                if masked:
                    bits |= np.uint64(1) << np.uint64(t)
        count[i + 1] = c
        if masked:
            keep[i] = bits
    indptr = np.cumsum(count)
    indices = np.empty(indptr[n], np.int32)
    keys = np.empty(indptr[n], np.uint32)
    for i in prange(n):
        e = indptr[i]
        for t in range(k):
            j = nbr[i, t]
            if masked:
                kept = (keep[i] >> np.uint64(t)) & np.uint64(1) != 0
            else:
                kept = j != i and (i < j or not _in_row(nbr, j, i))
            if kept:
                d = normals[i, 0] * normals[j, 0] + normals[i, 1] * normals[j, 1] + normals[i, 2] * normals[j, 2]
                dx = points[i, 0] - points[j, 0]
                dy = points[i, 1] - points[j, 1]
                dz = points[i, 2] - points[j, 2]
                w = 1.0 - abs(d) + dist_scale * np.sqrt(dx * dx + dy * dy + dz * dz) + 1e-12
                indices[e] = j
                keys[e] = _weight_key(w)
                e += 1
    return indptr, indices, keys


@njit(cache=True, parallel=True)
def count_conflicts(normals, nbr):
    """Undirected kNN edges (each counted once) whose normals disagree: n_i . n_j < 0."""
    n, k = nbr.shape
    total = 0
    for i in prange(n):
        c = 0
        for t in range(k):
            j = nbr[i, t]
            if j != i and (i < j or not _in_row(nbr, j, i)):
                if normals[i, 0] * normals[j, 0] + normals[i, 1] * normals[j, 1] + normals[i, 2] * normals[j, 2] < 0.0:
                    c += 1
        total += c
    return total


@njit(cache=True, parallel=True)
def dot_signs(normals, ea, eb):
    """The sign (-1, 0, 1, int8) of n_a . n_b for every edge ``ea[e] - eb[e]``: the same dot, term
    for term, as the propagation's walk and the conflict counts."""
    out = np.zeros(ea.shape[0], np.int8)
    for e in prange(ea.shape[0]):
        i = ea[e]
        j = eb[e]
        d = normals[i, 0] * normals[j, 0] + normals[i, 1] * normals[j, 1] + normals[i, 2] * normals[j, 2]
        if d < 0.0:
            out[e] = -1
        elif d > 0.0:
            out[e] = 1
    return out


@njit(cache=True, parallel=True)
def unsort_neighbors(nbr, order, out):
    """``out[order[i]] = order[nbr[i]]``: kNN rows of points taken in ``order`` back in the input's
    rows and indices."""
    for i in prange(nbr.shape[0]):
        r = order[i]
        for t in range(nbr.shape[1]):
            out[r, t] = order[nbr[i, t]]


@njit(cache=True, parallel=True)
def morton_codes(points, lo, scale):
    """63-bit Morton (z-order) codes of points quantised to 2^21 cells per axis from lo."""
    n = points.shape[0]
    out = np.empty(n, np.uint64)
    top = (1 << 21) - 1
    for i in prange(n):
        code = np.uint64(0)
        for a in range(3):
            q = np.int64((points[i, a] - lo[a]) * scale)
            q = min(max(q, 0), top)
            for b in range(21):
                code |= np.uint64((q >> b) & 1) << np.uint64(3 * b + a)
        out[i] = code
    return out


@njit(cache=True, parallel=True)
def count_conflicts_csr(normals, indptr, indices):
    """Edges of a CSR graph (each stored once) whose normals disagree: n_i . n_j < 0."""
    n = indptr.shape[0] - 1
    total = 0
    for i in prange(n):
        c = 0
        for e in range(indptr[i], indptr[i + 1]):
            j = indices[e]
            if normals[i, 0] * normals[j, 0] + normals[i, 1] * normals[j, 1] + normals[i, 2] * normals[j, 2] < 0.0:
                c += 1
        total += c
    return total


@njit(cache=True, inline="always")
def _lighter(keys, e, f):
    """Edge ``e`` before edge ``f`` in the forest's strict order: by key, then by index."""
    return keys[e] < keys[f] or (keys[e] == keys[f] and e < f)


@njit(cache=True, inline="always")
def _weight_key(w):
    """One weight (>= 0, < 2) quantised to the 32-bit key the forest orders edges by (steps of
    5e-10; clipped to [0, 2])."""
    return np.uint32(min(max(w, 0.0), 2.0) * (4294967295.0 / 2.0))


@njit(cache=True)
def edge_keys(weights):
    """:func:`_weight_key` of every weight: the keys :func:`kruskal_forest_keys` orders edges by."""
    keys = np.empty(weights.shape[0], np.uint32)
    for e in range(weights.shape[0]):
        keys[e] = _weight_key(weights[e])
    return keys


def kruskal_forest(n, indptr, indices, weights, chunks=1):
    """:func:`kruskal_forest_keys` of the weights' :func:`edge_keys`."""
    return kruskal_forest_keys(n, indptr, indices, edge_keys(weights), chunks)


@njit(cache=True, parallel=True)
def _lightest_in_rows(indptr, indices, keys, lab, c, chunks):
    """For each of ``c`` labels, the lightest edge of the CSR graph leaving it (-1: none) and the
    label at its other end.

    ``lab`` (n,) labels the points; edges inside one label are skipped.  The rows are cut into
    ``chunks`` runs, each with its own table, merged per label: the same result for any ``chunks``
    (the order is strict).
    """
    n = indptr.shape[0] - 1
    part = np.full((chunks, c), -1, np.int32)
    ends = np.empty((chunks, c), np.int32)
    step = (n + chunks - 1) // chunks
    for t in prange(chunks):
        best = part[t]
        end = ends[t]
        for i in range(t * step, min(n, (t + 1) * step)):
            a = lab[i]
            for e in range(indptr[i], indptr[i + 1]):
                b = lab[indices[e]]
                if a == b:
                    continue
                if best[a] < 0 or _lighter(keys, e, best[a]):
                    best[a] = e
                    end[a] = b
                if best[b] < 0 or _lighter(keys, e, best[b]):
                    best[b] = e
                    end[b] = a
    out = np.full(c, -1, np.int32)
    other = np.empty(c, np.int32)
    for v in prange(c):
        for t in range(chunks):
            f = part[t, v]
            if f >= 0 and (out[v] < 0 or _lighter(keys, f, out[v])):
                out[v] = f
                other[v] = ends[t, v]
    return out, other


@njit(cache=True, parallel=True)
def _lightest_in_list(ea, eb, eid, na, keys, c, chunks):
    """:func:`_lightest_in_rows` over a list of edges (labels ``ea``, ``eb``, edge numbers ``eid``);
    gives positions in the list."""
    part = np.full((chunks, c), -1, np.int32)
    step = (na + chunks - 1) // chunks
    for t in prange(chunks):
        best = part[t]
        for q in range(t * step, min(na, (t + 1) * step)):
            e = eid[q]
            a = ea[q]
            b = eb[q]
            f = best[a]
            if f < 0 or _lighter(keys, e, eid[f]):
                best[a] = q
            f = best[b]
            if f < 0 or _lighter(keys, e, eid[f]):
                best[b] = q
    out = np.full(c, -1, np.int32)
    for v in prange(c):
        for t in range(chunks):
            f = part[t, v]
            if f >= 0 and (out[v] < 0 or _lighter(keys, eid[f], eid[out[v]])):
                out[v] = f
    return out


@njit(cache=True)
def _compact_labels(parent):
    """Flatten a union-find whose roots are each tree's smallest member into labels 0..count-1
    (in the order of the roots): returns (labels int32, count)."""
    c = parent.shape[0]
    lab = np.empty(c, np.int32)
    nc = 0
    for v in range(c):
        r = find_root(parent, np.int64(v))
        if r == v:
            lab[v] = nc
            nc += 1
        else:
            lab[v] = lab[r]  # r < v: labelled already
    return lab, nc


@njit(cache=True, inline="always")
def _join(parent, a, b):
    """Union by the smaller root; False when a and b were joined already."""
    ra = find_root(parent, np.int64(a))
    rb = find_root(parent, np.int64(b))
    if ra == rb:
        return False
    if ra < rb:
        parent[rb] = ra
    else:
        parent[ra] = rb
    return True


@njit(cache=True, parallel=True)
def _relabel(lab, new):
    for i in prange(lab.shape[0]):
        lab[i] = new[lab[i]]


@njit(cache=True, parallel=True)
def _count_between(indptr, indices, lab, chunks):
    """Per run of rows (``chunks`` runs), the CSR edges whose ends carry different labels: (chunks + 1,)
    int64 with the counts from index 1 (their cumulative sum places each run's edges)."""
    n = indptr.shape[0] - 1
    step = (n + chunks - 1) // chunks
    count = np.zeros(chunks + 1, np.int64)
    for t in prange(chunks):
        c = 0
        for i in range(t * step, min(n, (t + 1) * step)):
            a = lab[i]
            for e in range(indptr[i], indptr[i + 1]):
                if lab[indices[e]] != a:
                    c += 1
        count[t + 1] = c
    return count


@njit(cache=True, parallel=True)
def _list_between(indptr, indices, lab, count):
    """The edges of the CSR graph whose ends carry different labels, in stored order: (labels ea,
    eb, edge numbers eid, their number); ``count`` is :func:`_count_between`'s."""
    n = indptr.shape[0] - 1
    chunks = count.shape[0] - 1
    step = (n + chunks - 1) // chunks
    off = np.cumsum(count)
    na = off[chunks]
    ea = np.empty(na, np.int32)
    eb = np.empty(na, np.int32)
    eid = np.empty(na, np.int32)
    for t in prange(chunks):
        q = off[t]
        for i in range(t * step, min(n, (t + 1) * step)):
            a = lab[i]
            for e in range(indptr[i], indptr[i + 1]):
                b = lab[indices[e]]
                if b != a:
                    ea[q] = a
                    eb[q] = b
                    eid[q] = e
                    q += 1
    return ea, eb, eid, na


@njit(cache=True, parallel=True)
def _relabel_list(ea, eb, eid, na, lab, chunks):
    """Relabel the listed edges by ``lab`` and drop those now inside one label, in place, in order;
    returns the new count.  Each chunk compacts its own run, then the runs are moved together."""
    step = (na + chunks - 1) // chunks
    kept = np.zeros(chunks, np.int64)
    for t in prange(chunks):
        w = t * step
        for q in range(t * step, min(na, (t + 1) * step)):
            a = lab[ea[q]]
            b = lab[eb[q]]
            if a != b:
                ea[w] = a
                eb[w] = b
                eid[w] = eid[q]
                w += 1
        kept[t] = w - t * step
    w = kept[0]
    for t in range(1, chunks):  # forward moves: the destination never passes the source
        src = t * step
        for s in range(kept[t]):
            ea[w] = ea[src + s]
            eb[w] = eb[src + s]
            eid[w] = eid[src + s]
            w += 1
    return w


def kruskal_forest_keys(n, indptr, indices, keys, chunks=1):
    """Minimum spanning forest of an undirected CSR graph (each edge stored once).

    Weights (>= 0, < 2) are quantised to 32-bit keys (steps of 5e-10); edges are ordered by key,
    then by their index, a strict order, so the forest is unique: the one Kruskal's algorithm
    with a stable sort gives (``tests/normals/test_orient.py`` checks it against one).  Found
    Boruvka's way, contracting: each round every component takes its lightest outgoing edge, the
    components are relabelled 0..c-1 and the edges between them kept (in their stored order, the
    points' spatial order: cache-friendly, where Kruskal's union-find in weight order jumps across
    the whole cloud) with their ends' labels, so later rounds read labels directly and shrink with
    the graph.  The rounds read the CSR itself (at least two) until at most ``1 / LIST_SHARE``
    of the edges lie between the components, so the list is never longer than that (12 bytes
    an edge).  The scans of the edges run in
    ``chunks`` parallel runs (any number gives the same forest; each needs 8 bytes a point).
    Returns the forest as a symmetric CSR (indptr int64 (n+1,), indices int32), the edges entered
    in their stored order (a breadth-first walk gives the same signs in any order of a row).
    ``keys``: :func:`edge_keys` of the weights (the caller can drop the float weights first).
    Edge numbers and labels are held as int32 (n and the number of edges below 2**31, which the
    caller checks).
    """
    return _forest_csr(n, indptr, indices, forest_edges(n, indptr, indices, keys, chunks))


def forest_edges(n, indptr, indices, keys, chunks=1):
    """The edges of :func:`kruskal_forest_keys`' forest, as a mask (m,) bool over the CSR's edges."""
    m = indices.shape[0]
    chunks = max(1, int(chunks))
    chosen = np.zeros(m, np.bool_)
    lab = np.arange(n, dtype=np.int32)
    c = n
    rounds = 0
    while c > 1:
        if rounds >= 2:  # the edge list once it is short (12 bytes an edge; 60% of them after two rounds)
            count = _count_between(indptr, indices, lab, chunks)
            if int(count.sum()) <= m // LIST_SHARE:
                _rounds_listed(indptr, indices, keys, lab, c, count, chosen, chunks)
                break
        best, other = _lightest_in_rows(indptr, indices, keys, lab, c, chunks)
        new, c_next = _compact_labels(_join_rowwise(best, other, chosen))
        if c_next == c:  # no edge left between the components
            break
        c = c_next
        _relabel(lab, new)
        rounds += 1
    return chosen


#: the forest's rounds read the CSR until at most 1 / LIST_SHARE of the edges lie between its
#: components, then go on over a list of those (ends' labels and edge numbers): at 4M points
#: (36.5M edges) the list after two rounds held 21.7M edges (261 MB), after four 6.6M
LIST_SHARE = 5


def _rounds_listed(indptr, indices, keys, lab, c, count, chosen, chunks):
    """:func:`kruskal_forest_keys`' rounds over the list of the edges between components (freed on return)."""
    ea, eb, eid, na = _list_between(indptr, indices, lab, count)
    while na > 0:
        best = _lightest_in_list(ea, eb, eid, na, keys, c, chunks)
        new, c = _compact_labels(_join_listed(best, ea, eb, eid, chosen))
        na = _relabel_list(ea, eb, eid, na, new, chunks)


@njit(cache=True)
def _join_rowwise(best, other, chosen):
    """Join each label ``r`` to ``other[r]`` along its lightest edge ``best[r]`` (-1: none), marking
    the edges that joined two trees in ``chosen``; returns the union-find."""
    parent = np.arange(best.shape[0]).astype(np.int64)
    for r in range(best.shape[0]):
        e = best[r]
        if e >= 0 and not chosen[e] and _join(parent, r, other[r]):
            chosen[e] = True
    return parent


@njit(cache=True)
def _join_listed(best, ea, eb, eid, chosen):
    """:func:`_join_rowwise` for picks given as positions in the edge list (ends ``ea``, ``eb``)."""
    parent = np.arange(best.shape[0]).astype(np.int64)
    for r in range(best.shape[0]):
        q = best[r]
        if q >= 0 and _join(parent, ea[q], eb[q]):
            chosen[eid[q]] = True
    return parent


@njit(cache=True)
def _forest_csr(n, indptr, indices, chosen):
    """The chosen edges as a symmetric CSR (indptr int64 (n+1,), indices int32), entered in their
    stored order (spatially coherent: the fill stays in cache, where Kruskal's order jumps)."""
    deg = np.zeros(n + 1, np.int64)
    t = 0
    for i in range(n):
        for e in range(indptr[i], indptr[i + 1]):
            if chosen[e]:
                deg[i + 1] += 1
                deg[indices[e] + 1] += 1
                t += 1
    tree_ptr = np.cumsum(deg)
    fill = tree_ptr[:-1].copy()
    tree_idx = np.empty(2 * t, np.int32)
    for i in range(n):
        for e in range(indptr[i], indptr[i + 1]):
            if chosen[e]:
                j = indices[e]
                tree_idx[fill[i]] = j
                fill[i] += 1
                tree_idx[fill[j]] = i
                fill[j] += 1
    return tree_ptr, tree_idx


# --- grid kNN over Morton-sorted points (estimation) -------------------------------------------
#
# Points sorted by their 63-bit Morton code (`morton_codes`) are also sorted by the code of the
# level-L cell holding them (the code's top 3L bits), so every cell is one contiguous run of the
# sorted array.  `cell_counts_by_level` picks L from one pass; `cell_runs` lists the runs;
# `grid_knn` searches the 3x3x3 block of cells around each point's cell (a larger block where
# that cannot prove the answer exact) and flags the few points it could not settle.


@njit(cache=True, inline="always")
def _spread3(v):
    """The low 21 bits of v spread to every third bit (bit b -> bit 3b)."""
    x = np.uint64(v) & np.uint64(0x1FFFFF)
    x = (x | (x << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x1249249249249249)
    return x


@njit(cache=True)
def cell_counts_by_level(codes):
    """(22,) int64: the number of distinct level-L cells among sorted Morton codes, L = 0..21.

    Consecutive codes fall in different level-L cells exactly when their highest differing bit
    is at or above 3 (21 - L); one pass histograms that bit.
    """
    hist = np.zeros(64, np.int64)
    for i in range(1, codes.shape[0]):
        x = codes[i] ^ codes[i - 1]
        if x == 0:
            continue
        b = 0
        while x > np.uint64(1):
            x >>= np.uint64(1)
            b += 1
        hist[b] += 1
    out = np.ones(22, np.int64)
    for lev in range(22):
        lowest = 3 * (21 - lev)
        for b in range(lowest, 64):
            out[lev] += hist[b]
    return out


@njit(cache=True)
def cell_runs(codes, shift):
    """Cells of sorted Morton codes at one level: keys (C,) uint64 = code >> shift, ascending, and
    starts (C + 1,) int64 so that cell c holds sorted points starts[c] .. starts[c + 1] - 1."""
    n = codes.shape[0]
    sh = np.uint64(shift)
    c = 1
    for i in range(1, n):
        if (codes[i] >> sh) != (codes[i - 1] >> sh):
            c += 1
    keys = np.empty(c, np.uint64)
    starts = np.empty(c + 1, np.int64)
    keys[0] = codes[0] >> sh
    starts[0] = 0
    c = 1
    for i in range(1, n):
        key = codes[i] >> sh
        if key != keys[c - 1]:
            keys[c] = key
            starts[c] = i
            c += 1
    starts[c] = n
    return keys, starts


_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing


@njit(cache=True)
def cell_table(keys):
    """Open-addressing hash table of the cell keys: (T,) uint64 slots of key + 1 (0 = empty) and
    (T,) int64 cell indices, T a power of two >= 2 C.  Built in key order: deterministic."""
    c = keys.shape[0]
    bits = 1
    while (1 << bits) < 2 * c:
        bits += 1
    size = 1 << bits
    slot_key = np.zeros(size, np.uint64)
    slot_val = np.empty(size, np.int64)
    mask = np.uint64(size - 1)
    sh = np.uint64(64 - bits)
    for i in range(c):
        h = (keys[i] * _HASH_MUL) >> sh
        while slot_key[h] != 0:
            h = (h + np.uint64(1)) & mask
        slot_key[h] = keys[i] + np.uint64(1)
        slot_val[h] = i
    return slot_key, slot_val


@njit(cache=True, inline="always")
def _find_cell(slot_key, slot_val, key, sh, mask):
    """Index of the cell with this key in a `cell_table` (sh = 64 - log2 size, mask = size - 1), or -1."""
    h = (key * _HASH_MUL) >> sh
    want = key + np.uint64(1)
    while True:
        k = slot_key[h]
        if k == want:
            return slot_val[h]
        if k == 0:
            return -1
        h = (h + np.uint64(1)) & mask


@njit(cache=True, inline="always")
def _cell_coord(key, axis):
    """One axis's coordinate from a cell's Morton key (the inverse of _spread3 on its bits)."""
    x = (key >> np.uint64(axis)) & np.uint64(0x1249249249249249)
    x = (x | (x >> np.uint64(2))) & np.uint64(0x10C30C30C30C30C3)
    x = (x | (x >> np.uint64(4))) & np.uint64(0x100F00F00F00F00F)
    x = (x | (x >> np.uint64(8))) & np.uint64(0x1F0000FF0000FF)
    x = (x | (x >> np.uint64(16))) & np.uint64(0x1F00000000FFFF)
    x = (x | (x >> np.uint64(32))) & np.uint64(0x1FFFFF)
    return np.int64(x)


@njit(cache=True, parallel=True)
def grid_knn(points, keys, starts, slot_key, slot_val, level, lo, cell_size, margin, kk, max_ring, nbr, unsettled):
    max_cell = 1
    for c in range(keys.shape[0]):
        max_cell = max(max_cell, starts[c + 1] - starts[c])
    """The kk nearest sorted points of every sorted point (itself first), searched cell by cell.

    points (N, 3) float64 in Morton order; keys/starts from `cell_runs` at ``level``; lo (3,)
    and cell_size: the world position of cell (0, 0, 0) and a cell's side; margin: a distance
    subtracted from the proven radius to absorb the rounding of the quantisation.  Writes nbr
    (N, kk) int32, nearest first, ties at equal distance to the lower index, and unsettled (N,)
    uint8 = 1 where the block of (2 max_ring + 1)^3 cells did not prove the kk found exact
    (those rows are to be redone by another search).  Rings grow one at a time: a point whose kk-th
    distance fits inside its 3x3x3 block never looks further.  The result of each point depends
    only on the input, not on the thread that computed it.
    """
    ncell = keys.shape[0]
    side = 1 << level
    bits = 0
    while (1 << bits) < slot_key.shape[0]:
        bits += 1
    hsh = np.uint64(64 - bits)
    hmask = np.uint64(slot_key.shape[0] - 1)
    nblock = (ncell + 63) // 64
    for blk in prange(nblock):
        bd = np.empty(kk, np.float64)
        bi = np.empty(kk, np.int64)
        width = 2 * max_ring + 1
        rs = np.empty(width * width * width, np.int64)
        re = np.empty(width * width * width, np.int64)
        rlo = np.empty((width * width * width, 3), np.float64)  # each run's cell, lower corner
        dbuf = np.empty(max_cell, np.float64)
        for c in range(blk * 64, min(ncell, blk * 64 + 64)):
            key = keys[c]
            cx = _cell_coord(key, 0)
            cy = _cell_coord(key, 1)
            cz = _cell_coord(key, 2)
            # the point's own cell first: its points are the likely neighbours, so the kk-th
            # distance shrinks early and most other cells are passed over by their box distance
            rs[0] = starts[c]
            re[0] = starts[c + 1]
            rlo[0, 0] = lo[0] + cx * cell_size
            rlo[0, 1] = lo[1] + cy * cell_size
            rlo[0, 2] = lo[2] + cz * cell_size
            nr = 1
            for ring in range(1, max_ring + 1):
                # add the runs of the cells on this ring: the shell max(|dx|, |dy|, |dz|) == ring (ring 1: all 27)
                for dz in range(-ring, ring + 1):
                    z = cz + dz
                    if z < 0 or z >= side:
                        continue
                    for dy in range(-ring, ring + 1):
                        y = cy + dy
                        if y < 0 or y >= side:
                            continue
                        on_shell = abs(dz) == ring or abs(dy) == ring
                        for dx in range(-ring, ring + 1):
                            if ring > 1 and not on_shell and abs(dx) != ring:
                                continue  # inside: added on an earlier ring
                            x = cx + dx
                            if x < 0 or x >= side or (dx == 0 and dy == 0 and dz == 0):
                                continue
                            q = _find_cell(slot_key, slot_val, _spread3(x) | (_spread3(y) << np.uint64(1))
                                           | (_spread3(z) << np.uint64(2)), hsh, hmask)
                            if q >= 0:
                                rs[nr] = starts[q]
                                re[nr] = starts[q + 1]
                                rlo[nr, 0] = lo[0] + x * cell_size
                                rlo[nr, 1] = lo[1] + y * cell_size
                                rlo[nr, 2] = lo[2] + z * cell_size
                                nr += 1
                # a ball around a point of cell c that stays inside the block misses no point
                blo_x = lo[0] + (cx - ring) * cell_size
                bhi_x = lo[0] + (cx + ring + 1) * cell_size
                blo_y = lo[1] + (cy - ring) * cell_size
                bhi_y = lo[1] + (cy + ring + 1) * cell_size
                blo_z = lo[2] + (cz - ring) * cell_size
                bhi_z = lo[2] + (cz + ring + 1) * cell_size
                pending = False
                for i in range(starts[c], starts[c + 1]):
                    if ring > 1 and unsettled[i] == 0:
                        continue
                    px = points[i, 0]
                    py = points[i, 1]
                    pz = points[i, 2]
                    for t in range(kk):
                        bd[t] = np.inf
                        bi[t] = -1
                    bd[0] = -1.0  # the point itself comes first, whatever its duplicates
                    bi[0] = i
                    found = 1
                    worst = np.inf  # bd[kk - 1], bi[kk - 1] kept in registers
                    worst_j = -1
                    for r in range(nr):
                        if found >= kk:
                            # the cell's box, widened by margin, is farther than the kk-th found
                            ex = max(rlo[r, 0] - margin - px, 0.0, px - rlo[r, 0] - cell_size - margin)
                            ey = max(rlo[r, 1] - margin - py, 0.0, py - rlo[r, 1] - cell_size - margin)
                            ez = max(rlo[r, 2] - margin - pz, 0.0, pz - rlo[r, 2] - cell_size - margin)
                            if ex * ex + ey * ey + ez * ez > worst:
                                continue
                        a = rs[r]
                        m = re[r] - a
                        for u in range(m):  # plain loop: vectorised
                            dx = points[a + u, 0] - px
                            dy = points[a + u, 1] - py
                            dz = points[a + u, 2] - pz
                            dbuf[u] = dx * dx + dy * dy + dz * dz
                        for u in range(m):
                            d2 = dbuf[u]
                            if d2 > worst:
                                continue
                            j = a + u
                            if j == i or (d2 == worst and j > worst_j):
                                continue
                            t = kk - 1
                            while t > 1 and (bd[t - 1] > d2 or (bd[t - 1] == d2 and bi[t - 1] > j)):
                                bd[t] = bd[t - 1]
                                bi[t] = bi[t - 1]
                                t -= 1
                            bd[t] = d2
                            bi[t] = j
                            found += 1
                            worst = bd[kk - 1]
                            worst_j = bi[kk - 1]
                    g = min(px - blo_x, bhi_x - px, py - blo_y, bhi_y - py, pz - blo_z, bhi_z - pz) - margin
                    if found >= kk and g > 0.0 and worst <= g * g:
                        unsettled[i] = 0
                    else:
                        unsettled[i] = 1
                        pending = True
                    for t in range(kk):
                        nbr[i, t] = bi[t]
                if not pending:
                    break


@njit(cache=True, parallel=True)
def brute_knn_rows(points, rows, kk, nbr):
    """For each point ``rows[r]``, its kk nearest points by a scan of all of them, written to
    ``nbr[rows[r]]``: itself first, then nearest first, ties at equal distance to the lower index
    (:func:`grid_knn`'s order).  For the few rows `grid_knn` leaves unsettled (isolated points):
    ``len(rows) * N`` distances, so the caller keeps that product small."""
    n = points.shape[0]
    for r in prange(rows.shape[0]):
        i = rows[r]
        px = points[i, 0]
        py = points[i, 1]
        pz = points[i, 2]
        bd = np.full(kk, np.inf)
        bi = np.full(kk, -1, np.int64)
        bd[0] = -1.0
        bi[0] = i
        worst = np.inf
        for j in range(n):
            dx = points[j, 0] - px
            dy = points[j, 1] - py
            dz = points[j, 2] - pz
            d2 = dx * dx + dy * dy + dz * dz
            if d2 >= worst or j == i:  # equal to the worst: a higher index, so it loses the tie
                continue
            t = kk - 1
            while t > 1 and bd[t - 1] > d2:
                bd[t] = bd[t - 1]
                bi[t] = bi[t - 1]
                t -= 1
            bd[t] = d2
            bi[t] = j
            worst = bd[kk - 1]
        for t in range(kk):
            nbr[i, t] = bi[t]


@njit(cache=True)
def split_part_edges(indptr, indices, keys, mine):
    """The edges stored in the rows of a part's points (``mine``), split in two: those to another of
    its points (as a CSR over all the rows: ``(ptr, their indices, their keys, their edge numbers)``)
    and those to a point outside it (their edge numbers); all ascending.  One pass for
    :func:`recon.normals.orient.forest_candidates`, without numpy's (m,) row and mask arrays."""
    n = indptr.shape[0] - 1
    ptr = np.zeros(n + 1, np.int64)
    n_out = 0
    for r in range(n):
        c = 0
        if mine[r]:
            for e in range(indptr[r], indptr[r + 1]):
                if mine[indices[e]]:
                    c += 1
                else:
                    n_out += 1
        ptr[r + 1] = ptr[r] + c
    m_in = ptr[n]
    in_idx = np.empty(m_in, indices.dtype)
    in_key = np.empty(m_in, keys.dtype)
    in_eid = np.empty(m_in, np.int64)
    out_eid = np.empty(n_out, np.int64)
    a = 0
    b = 0
    for r in range(n):
        if mine[r]:
            for e in range(indptr[r], indptr[r + 1]):
                if mine[indices[e]]:
                    in_idx[a] = indices[e]
                    in_key[a] = keys[e]
                    in_eid[a] = e
                    a += 1
                else:
                    out_eid[b] = e
                    b += 1
    return ptr, in_idx, in_key, in_eid, out_eid


@njit(cache=True)
def rows_of_edges(indptr, edges):
    """The row of each of ``edges`` (ascending edge numbers of the CSR ``indptr``): one walk, for
    ``np.searchsorted(indptr, edges, side="right") - 1``."""
    out = np.empty(edges.shape[0], np.int64)
    r = 0
    for q in range(edges.shape[0]):
        e = edges[q]
        while indptr[r + 1] <= e:
            r += 1
        out[q] = r
    return out
