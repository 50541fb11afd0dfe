"""The self-check's kernels give what the numpy they replace gave, bit for bit."""

import numpy as np

from recon.extract import _check_kernels as K
from recon.pipeline import grid_edge_keys


def _edge_keys_numpy(vertices, origin, h, shape):
    g = (vertices - origin) / h
    r = np.rint(g)
    on = np.abs(g - r) < 1e-3
    ok = on.sum(axis=1) == 2
    axis = np.argmin(on, axis=1)
    low = np.where(on, r, np.floor(g)).astype(np.int64)
    _, ny, nz = shape
    key = ((low[:, 0] * ny + low[:, 1]) * nz + low[:, 2]) * 3 + axis
    return np.where(ok, key, -1)


def test_grid_edge_keys_match_numpy_on_and_off_the_lattice():
    rng = np.random.default_rng(1)
    shape, h, origin = (40, 50, 60), 0.37, np.array([-3.1, 2.2, 0.4])
    n = 30_000
    ijk = rng.integers(0, 39, (n, 3)).astype(np.float64)
    axis = rng.integers(0, 3, n)
    ijk[np.arange(n), axis] += rng.uniform(0, 1, n)  # on an edge
    ijk[:1000] += rng.uniform(-0.4, 0.4, (1000, 3))  # off the lattice
    ijk[1000:1100] = np.rint(ijk[1000:1100])  # on grid points
    ijk[1100:1200] += 5e-4  # within the tolerance
    v = origin + h * ijk
    got = grid_edge_keys(v, origin, h, shape)
    ref = _edge_keys_numpy(v, origin, h, shape)
    np.testing.assert_array_equal(got, ref)
    assert (ref >= 0).sum() > 25_000 and (ref < 0).sum() > 900


def test_skimage_block_inputs_match_numpy():
    rng = np.random.default_rng(2)
    vals = rng.normal(size=(23, 17, 19)).astype(np.float32)
    vals[rng.uniform(size=vals.shape) < 0.1] = np.nan
    sub = vals[2:20, 1:15, 3:19]  # the block the kernel reads from the grid
    f = np.isfinite(sub)
    cell_ok = np.zeros_like(f)
    ok = cell_ok[1:, 1:, 1:]
    np.copyto(ok, f[:-1, :-1, :-1])
    for a, b, c in ((1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1), (1, 1, 1)):
        ok &= f[a:f.shape[0] - 1 + a, b:f.shape[1] - 1 + b, c:f.shape[2] - 1 + c]
    filled = np.empty(sub.shape, np.float32)
    got_ok = np.empty(sub.shape, bool)
    any_finite, any_ok = K.skimage_block(vals, 2, 1, 3, filled, got_ok)
    np.testing.assert_array_equal(filled, np.where(f, sub, np.float32(0)))
    np.testing.assert_array_equal(got_ok, cell_ok)
    assert any_finite and any_ok == bool(ok.any()) and ok.any()
    empty = np.full((5, 5, 5), np.nan, np.float32)
    assert K.skimage_block(empty, 0, 0, 0, np.empty_like(empty), np.empty(empty.shape, bool)) == (False, False)


def test_first_corner_cells_match_numpy():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(5000, 3))
    f = rng.integers(0, 5000, (9000, 3))
    origin, h = np.array([-4.0, -4.5, -3.9]), 0.21
    lo = np.floor((v - origin) / h).astype(np.int64).min(axis=0) - 3
    dims = np.floor((v - origin) / h).astype(np.int64).max(axis=0) - lo + 4
    c = np.floor((v[f[:, 0]] - origin) / h).astype(np.int64) - lo
    out = np.empty(len(f), np.int64)
    K.first_corner_cells(v, f, origin, h, lo, int(dims[1]), int(dims[2]), out)
    np.testing.assert_array_equal(out, (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2])
