"""The sampler's row kernels give numpy's results bit for bit (the meshes rely on it)."""

import numpy as np
import pytest

from recon.sdf import _kernels


@pytest.mark.parametrize("k", [1, 4, 6, 7, 8, 9, 15, 16, 23, 64, 127])
def test_neighbour_means_are_numpys_means(k):
    rng = np.random.default_rng(k)
    n = 20_000
    vals = rng.uniform(0, 1, n) * 10.0 ** rng.integers(-4, 4, n)
    nbr = rng.integers(0, n, (n, k + 3)).astype(np.int32)
    np.testing.assert_array_equal(_kernels.neighbour_means(vals, nbr, k), vals[nbr[:, :k + 1]].mean(axis=1))


def test_neighbour_distances_block_keys_and_brick_ranges_are_numpys():
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(30_000, 3)) * 7.0
    nbr = rng.integers(0, len(pts), (len(pts), 9)).astype(np.int32)
    from recon._arrays import neighbour_distances

    for col in (1, 8):
        np.testing.assert_array_equal(neighbour_distances(pts, nbr, col),
                                      np.linalg.norm(pts[nbr[:, col]] - pts, axis=1))
    origin = pts.min(axis=0) - 0.37
    block = 0.73
    cell = np.floor((pts - origin) / block).astype(np.int64)
    np.testing.assert_array_equal(_kernels.block_keys(pts, origin, block, 41, 43),
                                  (cell[:, 0] * 41 + cell[:, 1]) * 43 + cell[:, 2])
    h, rb, bsize = 0.11, 2.7, 32
    nb_axes = np.array([5, 6, 7], np.int64)
    c = (pts - origin) / h
    for closed in (False, True):
        lo = np.empty((len(pts), 3), np.int64)
        hi = np.empty((len(pts), 3), np.int64)
        _kernels.brick_ranges(pts, origin, h, rb, bsize, closed, nb_axes, lo, hi)
        ref_lo = (np.ceil((c - rb) / bsize).astype(np.int64) - 1) if closed else \
            np.floor((c - rb) / bsize).astype(np.int64)
        np.testing.assert_array_equal(lo, np.clip(ref_lo, 0, nb_axes - 1))
        np.testing.assert_array_equal(hi, np.clip(np.floor((c + rb) / bsize).astype(np.int64), 0, nb_axes - 1))
