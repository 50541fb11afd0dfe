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
        a = find_root(parent, i[e])
        b = find_root(parent, j[e])
        if a != b:
            if a < b:
                parent[b] = a
            else:
                parent[a] = b
    rank = np.full(n, -1, np.int64)
    labels = np.full(n, -1, np.int64)
    count = 0
    for x in range(n):
        if keep[x]:
            r = find_root(parent, x)
            if rank[r] < 0:
                rank[r] = count
                count += 1
            labels[x] = rank[r]
    return count, labels
