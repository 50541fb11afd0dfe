"""Union-find's one shared kernel, for the stages that label components in numba
(the orientation's spanning forest, the signed distance's undefined regions)."""

from __future__ import annotations

from numba import njit


@njit(cache=True, inline="always")
def find_root(parent, x):
    """Root of ``x`` in the forest ``parent`` (int array, roots point to themselves), halving paths."""
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x
