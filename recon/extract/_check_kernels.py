"""numba kernels of the scikit-image self-check (``recon.pipeline.compare_with_skimage``).

Each gives what the numpy expression in its docstring gives, bit for bit, in one pass and without
the temporaries (``tests/extract/test_check_kernels.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(cache=True)
def skimage_block(values, x0, y0, z0, filled, cell_ok):
    """scikit-image's inputs for the block ``sub = values[x0:, y0:, z0:]`` of ``filled.shape``
    (float32, NaN outside the band).

    ``filled = where(isfinite(sub), sub, 0)``; ``cell_ok[i + 1, j + 1, k + 1]`` is True where the
    cell from grid point ``(i, j, k)`` has 8 finite corners (scikit-image reads a cell's mask at
    its far corner), False elsewhere.  Returns ``(any finite, any cell ok)``.  (The grid and the
    block's corner rather than a view: one compiled layout for every block.)
    """
    sx, sy, sz = filled.shape
    any_finite = False
    for i in range(sx):
        for j in range(sy):
            for k in range(sz):
                v = values[x0 + i, y0 + j, z0 + k]
                if np.isfinite(v):
                    filled[i, j, k] = v
                    any_finite = True
                else:
                    filled[i, j, k] = np.float32(0.0)
                cell_ok[i, j, k] = False
    any_ok = False
    if not any_finite:
        return False, False
    for i in range(sx - 1):
        for j in range(sy - 1):
            for k in range(sz - 1):
                ok = True
                for a in range(2):
                    for b in range(2):
                        for c in range(2):
                            if not np.isfinite(values[x0 + i + a, y0 + j + b, z0 + k + c]):
                                ok = False
                if ok:
                    cell_ok[i + 1, j + 1, k + 1] = True
                    any_ok = True
    return any_finite, any_ok


@njit(cache=True, parallel=True)
def grid_edge_keys(vertices, origin, h, ny, nz, out):
    """``recon.pipeline.grid_edge_keys``: the grid edge each vertex lies on, or -1.

    ``g = (v - origin) / h``; a coordinate is on the lattice where ``|g - rint(g)| < 1e-3`` (never
    at a half, so any rounding of halves gives the same); two on the lattice make the key
    ``((i * ny + j) * nz + k) * 3 + axis``, the third axis the one off it, floored.
    """
    for t in prange(vertices.shape[0]):
        n_on = 0
        axis = 0
        i, n_on, axis = _lattice_index(vertices[t, 0] - origin[0], h, 0, n_on, axis)
        j, n_on, axis = _lattice_index(vertices[t, 1] - origin[1], h, 1, n_on, axis)
        k, n_on, axis = _lattice_index(vertices[t, 2] - origin[2], h, 2, n_on, axis)
        out[t] = ((i * ny + j) * nz + k) * 3 + axis if n_on == 2 else -1


@njit(cache=True, inline="always")
def _lattice_index(d, h, a, n_on, axis):
    g = d / h
    r = math.floor(g + 0.5)
    if abs(g - r) < 1e-3:
        return np.int64(r), n_on + 1, axis
    return np.int64(math.floor(g)), n_on, a


@njit(cache=True, parallel=True)
def first_corner_cells(v, f, origin, h, lo, d1, d2, out):
    """``recon.pipeline._distance_to_faces_near``'s key of the cell holding each face's first corner:
    ``c = floor((v[f[:, 0]] - origin) / h) - lo``, ``(c0 * d1 + c1) * d2 + c2``."""
    for t in prange(f.shape[0]):
        p = f[t, 0]
        c0 = np.int64(math.floor((v[p, 0] - origin[0]) / h)) - lo[0]
        c1 = np.int64(math.floor((v[p, 1] - origin[1]) / h)) - lo[1]
        c2 = np.int64(math.floor((v[p, 2] - origin[2]) / h)) - lo[2]
        out[t] = (c0 * d1 + c1) * d2 + c2
