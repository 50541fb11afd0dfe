"""PCA normals against analytic shapes and Open3D."""

from __future__ import annotations

import numba
import numpy as np
import open3d as o3d
import pytest

from recon.errors import InvalidInputError
from recon.normals import complete_normals, estimate_normals
from tests.normals.shapes import sphere, torus


def _abs_dot(a, b):
    return np.abs(np.einsum("ij,ij->i", a, b))


@pytest.mark.parametrize("shape", [sphere, torus])
def test_matches_analytic_normals_up_to_sign(shape):
    rng = np.random.default_rng(0)
    p, true = shape(20_000, rng)
    p += rng.normal(scale=1e-3, size=p.shape)
    n, planarity = estimate_normals(p, k=16, return_planarity=True)
    assert n.shape == (len(p), 3) and n.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    assert np.median(_abs_dot(n, true)) > 0.998
    assert np.all((planarity >= 0) & (planarity <= 1))
    assert np.median(planarity) > 0.9


def test_agrees_with_open3d_same_neighbourhood():
    rng = np.random.default_rng(1)
    p, _ = torus(10_000, rng)
    p += rng.normal(scale=2e-3, size=p.shape)
    ours = estimate_normals(p, k=16)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(17))  # the point + its 16 neighbours
    theirs = np.asarray(pc.normals)
    assert np.quantile(_abs_dot(ours, theirs), 0.001) > 1 - 1e-6


def test_plane_exact_and_planarity_one():
    rng = np.random.default_rng(2)
    p = np.c_[rng.uniform(-1, 1, (2000, 2)), np.zeros(2000)]
    n, pl = estimate_normals(p, k=8, return_planarity=True)
    np.testing.assert_allclose(np.abs(n[:, 2]), 1.0, atol=1e-12)
    np.testing.assert_allclose(pl, 1.0, atol=1e-9)


def test_isotropic_blob_low_planarity():
    rng = np.random.default_rng(3)
    _, pl = estimate_normals(rng.normal(size=(3000, 3)), k=30, return_planarity=True)
    assert np.median(pl) < 0.5


@pytest.mark.parametrize("scale,offset", [(1e12, 0.0), (1e-12, 0.0), (1.0, 1e6), (1e-3, 1e4)])
def test_scale_and_offset_invariant(scale, offset):
    rng = np.random.default_rng(4)
    p, true = sphere(5000, rng)
    ref = estimate_normals(p, k=12)
    got = estimate_normals(p * scale + offset, k=12)
    assert np.all(np.isfinite(got))
    assert np.quantile(_abs_dot(ref, got), 0.001) > 1 - 1e-6
    assert np.median(_abs_dot(got, true)) > 0.999


def test_locally_collinear_neighbourhoods_get_a_perpendicular_unit_normal():
    # scan lines far apart: each neighbourhood is a segment of one line
    t = np.linspace(0, 1, 200)
    lines = [np.c_[t, np.full_like(t, y), np.zeros_like(t)] for y in (0.0, 10.0, 20.0)]
    p = np.concatenate(lines)
    n, pl = estimate_normals(p, k=5, return_planarity=True)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(n[:, 0], 0.0, atol=1e-9)  # perpendicular to the x lines
    assert np.all(pl < 1e-6)


def test_deterministic_across_thread_counts():
    rng = np.random.default_rng(5)
    p, _ = torus(20_000, rng)
    a = estimate_normals(p)
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        b = estimate_normals(p)
    finally:
        numba.set_num_threads(before)
    assert np.array_equal(a, b)


def _collinear():
    t = np.linspace(0, 1, 50)
    return np.c_[t, 2 * t, -t]


@pytest.mark.parametrize("points,k,match", [
    (np.zeros((10, 3)) + np.arange(10)[:, None] * 0 + 1.0, 4, "identical"),
    (_collinear(), 8, "collinear"),
    (np.random.default_rng(0).normal(size=(16, 3)), 16, "at least k \\+ 1 = 17"),
    (np.full((40, 3), np.nan), 8, "40 of 40 points are NaN"),
    (np.random.default_rng(0).normal(size=(40, 2)), 8, "\\(N, 3\\)"),
    (np.random.default_rng(0).normal(size=(40, 3)), 1, "k must be an integer >= 2"),
])
def test_bad_input(points, k, match):
    with pytest.raises(InvalidInputError, match=match):
        estimate_normals(points, k=k)


def test_complete_normals_keeps_given_and_fills_zero_and_nan():
    rng = np.random.default_rng(6)
    p, true = sphere(5000, rng)
    given = true * 3.0  # outward, not unit
    given[10] = 0.0
    given[20] = np.nan
    given[30:40] = 0.0
    out, count = complete_normals(p, given, k=16)
    assert count == 12
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-12)
    kept = np.ones(len(p), bool)
    kept[[10, 20, *range(30, 40)]] = False
    np.testing.assert_allclose(out[kept], true[kept], atol=1e-12)
    # re-estimated ones take the sign of their kept neighbours: outward
    assert np.all(np.einsum("ij,ij->i", out[~kept], true[~kept]) > 0.99)
    again, count2 = complete_normals(p, given, k=16, reestimate=True)
    assert count2 == len(p) and np.median(_abs_dot(again, true)) > 0.999


# --- the kNN search against scipy's cKDTree ------------------------------------------------------

def _assert_exact_knn(p, nbr, k):
    """Same k + 1 distances as cKDTree (ties may pick other points), the point itself first."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(p).query(p, k=k + 1)
    assert nbr.shape == (len(p), k + 1) and nbr.dtype == np.int32
    np.testing.assert_array_equal(nbr[:, 0], np.arange(len(p)))
    assert np.all(np.sort(nbr, axis=1)[:, 1:] != np.sort(nbr, axis=1)[:, :-1])  # no point twice
    got = np.sqrt(((p[nbr] - p[:, None]) ** 2).sum(-1))
    assert np.all(np.diff(got, axis=1) >= -1e-15 * max(1.0, float(np.abs(p).max())))  # nearest first
    np.testing.assert_allclose(got, d, rtol=1e-12, atol=1e-15 * float(np.abs(p).max()))


def _clusters_and_outliers(rng):
    # dense blobs, a sparse scatter (far beyond any 5x5x5 block: the cKDTree path) and a plane
    blobs = np.concatenate([rng.normal(c, 0.01, (3000, 3)) for c in ((0, 0, 0), (1, 1, 1), (0, 1, 0))])
    scatter = rng.uniform(-5, 5, (300, 3))
    plane = np.c_[rng.uniform(2, 3, (4000, 2)), np.full(4000, 2.5)]
    return np.concatenate([blobs, scatter, plane])


@pytest.mark.parametrize("make", [
    lambda rng: torus(20_000, rng)[0] + rng.normal(scale=2e-3, size=(20_000, 3)),
    lambda rng: rng.uniform(size=(15_000, 3)),  # a volume, not a surface
    _clusters_and_outliers,
    lambda rng: np.repeat(rng.uniform(size=(2000, 3)), 5, axis=0),  # every point five times
    lambda rng: np.round(rng.uniform(0, 30, (12_000, 3))),  # an integer lattice: ties everywhere
    lambda rng: np.concatenate([np.zeros((5000, 3)), rng.uniform(size=(2000, 3))]),  # a pile: cKDTree path
], ids=["torus", "volume", "clusters+outliers", "duplicates", "lattice", "pile"])
def test_knn_exact_against_ckdtree(make):
    from recon.normals.estimate import knn

    p = make(np.random.default_rng(20))
    for k in (4, 16):
        _assert_exact_knn(p, knn(p, k), k)


@pytest.mark.parametrize("pairs", [0, None], ids=["tree", "scan"])
def test_knn_isolated_points_by_tree_or_scan(monkeypatch, pairs):
    # the rows the 5x5x5 block cannot settle go to cKDTree (many) or to a scan of all the points
    # (few): both exact; the scan's ties go to the lower index, as the grid's do
    from recon.normals import _kernels, estimate

    if pairs is not None:
        monkeypatch.setattr(estimate, "BRUTE_PAIRS", pairs)
    called, scan = [], _kernels.brute_knn_rows
    monkeypatch.setattr(_kernels, "brute_knn_rows", lambda *a: called.append(1) or scan(*a))
    rng = np.random.default_rng(24)
    p = _clusters_and_outliers(rng)
    p = np.concatenate([p, p[-50:]])  # isolated duplicates: ties
    for k in (4, 16):
        _assert_exact_knn(p, estimate.knn(p, k), k)
    assert bool(called) == (pairs is None)


def test_brute_knn_rows_orders_ties_by_index():
    from recon.normals._kernels import brute_knn_rows

    rng = np.random.default_rng(25)
    p = np.round(rng.uniform(0, 6, (3000, 3)))  # an integer lattice: many equal distances
    rows = rng.choice(len(p), 200, replace=False).astype(np.int64)
    kk = 9
    nbr = np.full((len(p), kk), -7, np.int32)
    brute_knn_rows(p, rows, kk, nbr)
    untouched = np.setdiff1d(np.arange(len(p)), rows)
    assert np.all(nbr[untouched] == -7)
    for i in rows:
        d2 = ((p - p[i]) ** 2).sum(axis=1)
        d2[i] = -1.0  # itself first
        want = np.lexsort((np.arange(len(p)), d2))[:kk]  # by distance, then by index
        np.testing.assert_array_equal(nbr[i], want)


def test_knn_exact_on_real_bunny_scans(data_file):
    from recon.io.points import read_points
    from recon.normals.estimate import knn

    p = read_points(data_file("stanford_bunny/scans/bun3.conf")).points
    _assert_exact_knn(p, knn(p, 16), 16)


def test_knn_same_neighbours_in_any_input_order():
    from recon.normals.estimate import knn

    rng = np.random.default_rng(21)
    p = _clusters_and_outliers(rng)
    perm = rng.permutation(len(p))
    a = knn(p, 12)
    b = knn(p[perm], 12)
    inv = np.argsort(perm)
    # map b back to p's numbering: identical sets (the data has no ties)
    np.testing.assert_array_equal(np.sort(a, axis=1), np.sort(perm[b[inv]], axis=1))


def test_knn_deterministic_across_thread_counts():
    from recon.normals.estimate import knn

    p = _clusters_and_outliers(np.random.default_rng(22))
    p = np.concatenate([p, np.round(p * 20) / 20])  # and ties
    a = knn(p, 16)
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        b = knn(p, 16)
    finally:
        numba.set_num_threads(before)
    assert np.array_equal(a, b)


def test_normals_equal_pca_over_ckdtree_neighbours():
    # the grid search changes how neighbours are found, not the normals: same sets, same PCA
    from scipy.spatial import cKDTree

    from recon.normals import _kernels

    rng = np.random.default_rng(23)
    p, _ = torus(20_000, rng)
    p += rng.normal(scale=2e-3, size=p.shape)
    _, idx = cKDTree(p).query(p, k=17)
    ref = np.empty((len(p), 3))
    _kernels.pca_normals(p, np.ascontiguousarray(idx, dtype=np.int32), ref, np.empty(len(p)))
    got = estimate_normals(p, k=16)
    assert np.max(1 - _abs_dot(got, ref)) < 1e-9
