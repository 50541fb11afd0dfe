"""Union-find's one shared kernel, for the stages that label components in numba
(the orientation's spanning forest, the signed distance's undefined regions)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def find_root(parent, x):
    """Root of ``x`` in the forest ``parent`` (int array, roots point to themselves), halving paths."""
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


@njit(cache=True, inline="always")
def _union(parent, x, y):
    """Join the trees of ``x`` and ``y``, the smaller root becoming the root."""
    a = find_root(parent, x)
    b = find_root(parent, y)
    if a != b:
        if a < b:
            parent[b] = a
        else:
            parent[a] = b


@njit(cache=True)
def _numbered(parent, keep):
    """``(count, labels)`` of the forest ``parent``: kept nodes numbered by their tree, in order of
    each tree's first kept node; the others -1."""
    n = parent.shape[0]
    # a tree's number is kept at its root's place in ``labels`` (no third array of n): a kept root
    # gets its own tree's number there anyway; an unkept root's place is set back to -1 at the end
    labels = np.full(n, -1, np.int64)
    count = 0
    for x in range(n):
        if keep[x]:
            r = find_root(parent, x)
            if labels[r] < 0:
                labels[r] = count
                count += 1
            labels[x] = labels[r]
    for x in range(n):
        if not keep[x]:
            labels[x] = -1
    return count, labels


@njit(cache=True)
def numbered_in_place(parent):
    """``(count, labels)`` of :func:`_numbered` with every node kept, the labels written over
    ``parent`` itself (no second array of n).  Valid for forests built by :func:`_union`, whose
    roots are the smallest node of their tree: after every node points straight at its root, a
    walk in node order meets each root before the rest of its tree, numbers it in its own place,
    and gives each later node the number found at its root's place."""
    n = parent.shape[0]
    for x in range(n):
        parent[x] = find_root(parent, x)
    count = 0
    for x in range(n):
        r = parent[x]
        if r == x:  # a root (the first node of its tree): its number goes in its own place
            parent[x] = count
            count += 1
        else:  # r < x has been numbered already
            parent[x] = parent[r]
    return count, parent


@njit(cache=True)
def label_components(n, i, j, keep):
    """Connected components of the graph on ``n`` nodes with edges ``(i[e], j[e])``.

    Returns ``(count, labels)``: nodes where ``keep`` is true are numbered ``0..count-1`` by
    their component, in order of the component's first kept node; other nodes get -1 (they
    still connect the components they join).  Deterministic: the union order is the edge
    order, and the numbering depends only on the partition.
    """
    parent = np.arange(n)
    for e in range(i.shape[0]):
        _union(parent, i[e], j[e])
    return _numbered(parent, keep)


@njit(cache=True)
def label_knn_components(neighbors):
    """Connected components of the (undirected) kNN graph whose rows are ``neighbors`` ((N, m)
    int, each row a point's neighbours; entries < 0 or >= N are no edge).

    Returns ``(count, labels)``, numbered like :func:`label_components` (by each component's
    first point), without building an edge list: the graph's N*m edges are read in place.
    """
    n, m = neighbors.shape
    parent = np.arange(n)
    for x in range(n):
        for c in range(m):
            y = neighbors[x, c]
            if 0 <= y < n and y != x:
                _union(parent, x, y)
    return _numbered(parent, np.ones(n, np.bool_))


@njit(cache=True)
def renumber_by_first(labels, order, count):
    """Labels ``0..count-1`` of the points ``order[i]`` (``labels[i]``), given back per point in
    its own place and renumbered by each component's first point there: what
    :func:`label_knn_components` numbers on the points themselves."""
    n = labels.shape[0]
    first = np.full(count, n, np.int64)
    for i in range(n):
        if order[i] < first[labels[i]]:
            first[labels[i]] = order[i]
    # rank the labels by their first points (distinct: each point has one label), by one pass
    at = np.full(n, -1, np.int64)
    for c in range(count):
        at[first[c]] = c
    rank = np.empty(count, np.int64)
    r = 0
    for v in range(n):
        if at[v] >= 0:
            rank[at[v]] = r
            r += 1
    out = np.empty(n, np.int64)
    for i in range(n):
        out[order[i]] = rank[labels[i]]
    return out


@njit(cache=True)
def component_boxes(points, labels, slot, n_slots):
    """Bounding boxes ``(lo, hi)``, each (n_slots, 3), of the points whose component ``labels[i]``
    has ``slot[labels[i]] >= 0``, one box per slot."""
    lo = np.full((n_slots, 3), np.inf)
    hi = np.full((n_slots, 3), -np.inf)
    for i in range(points.shape[0]):
        s = slot[labels[i]]
        if s < 0:
            continue
        for d in range(3):
            v = points[i, d]
            if v < lo[s, d]:
                lo[s, d] = v
            if v > hi[s, d]:
                hi[s, d] = v
    return lo, hi


@njit(cache=True)
def _root_parity(parent, parity, x):
    """Root of ``x`` in a union-find with parities (``parity[v]``: v's parity relative to
    ``parent[v]``) and x's parity relative to that root; the path is pointed at the root."""
    r = x
    p = np.int8(0)
    while parent[r] != r:
        p ^= parity[r]
        r = parent[r]
    acc = p
    u = x
    while u != r:
        nxt = parent[u]
        pu = parity[u]
        parent[u] = r
        parity[u] = acc
        acc ^= pu
        u = nxt
    return r, p


@njit(cache=True)
def kruskal_parities_in_order(a, b, rel, parent, parity):
    """Kruskal's forest over the edges ``a[q] - b[q]`` given in the forest's strict order, keeping
    each node's parity relative to its tree's root, where an edge in the forest says
    ``parity(b) = parity(a) ^ rel[q]``.  ``parent`` (every node its own root) and ``parity`` (zeros)
    are updated in place; then every node points straight at its root (``parent``) with its parity
    relative to it (``parity``).  The forest is the order's; the parities are those of any walk of
    it from the roots, flipped per tree when the walk starts from another node.  The trees are
    joined by rank (the root of the lower one goes under the other's), so that the finds stay
    short; which node ends as a tree's root is the joins' choice, nothing else depends on it.
    Returns the forest's edges."""
    rank = np.zeros(parent.shape[0], np.int8)
    joined = 0
    for q in range(a.shape[0]):
        ra, pa = _root_parity(parent, parity, a[q])
        rb, pb = _root_parity(parent, parity, b[q])
        if ra != rb:
            if rank[ra] < rank[rb]:
                ra, rb = rb, ra
            elif rank[ra] == rank[rb]:
                rank[ra] += 1
            parent[rb] = ra
            parity[rb] = pa ^ pb ^ rel[q]
            joined += 1
    for v in range(parent.shape[0]):
        _root_parity(parent, parity, v)
    return joined
