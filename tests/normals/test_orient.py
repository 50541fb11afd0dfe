"""Orientation: outward on virtual scans of closed shapes, agreement with the scanner on real scans."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from recon.errors import InvalidInputError
from recon.normals import estimate_normals, orient_normals
from tests.normals.shapes import box_union, sphere, star_blob, torus


def _outward_fraction(oriented, true):
    return float(np.mean(np.einsum("ij,ij->i", oriented, true) > 0))


@pytest.mark.parametrize("shape,n,noise", [
    (sphere, 20_000, 2e-3),
    (torus, 30_000, 2e-3),
    (box_union, 40_000, 2e-3),
    (star_blob, 30_000, 2e-3),
])
def test_virtual_scans_point_outward(shape, n, noise):
    rng = np.random.default_rng(10)
    p, true = shape(n, rng)
    p = p + rng.normal(scale=noise, size=p.shape)
    normals = estimate_normals(p, k=16)
    out, info = orient_normals(p, normals, k=16)
    assert info["method"] == "mst" and info["components"] == 1
    assert _outward_fraction(out, true) >= 0.999
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-12)
    # flips counts exactly the rows whose sign changed
    assert info["flips"] == int(np.sum(np.einsum("ij,ij->i", out, normals) < 0))


def test_inward_input_is_turned_outward():
    rng = np.random.default_rng(11)
    p, true = sphere(5000, rng)
    out, info = orient_normals(p, -true)
    assert _outward_fraction(out, true) == 1.0
    assert info["flips"] == len(p) and info["component_flips"] == 1 and info["conflicting_edges"] == 0


def test_each_component_signed_on_its_own():
    rng = np.random.default_rng(12)
    a, ta = sphere(4000, rng)
    b, tb = torus(6000, rng)
    p = np.concatenate([a, b + [10.0, 0, 0]])
    true = np.concatenate([ta, tb])
    normals = estimate_normals(p)
    signs = np.where(rng.uniform(size=len(p)) < 0.5, -1.0, 1.0)[:, None]
    out, info = orient_normals(p, normals * signs)
    assert info["components"] == 2
    assert _outward_fraction(out, true) >= 0.999


def test_coplanar_grid_terminates_and_is_consistent():
    # a regular grid: every edge weight ties (the Open3D #4983 / #6482 trap)
    g = np.stack(np.meshgrid(np.arange(150.0), np.arange(150.0), indexing="ij"), -1).reshape(-1, 2)
    p = np.c_[g, np.zeros(len(g))]
    n = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    n[::3] *= -1
    out, info = orient_normals(p, n, k=8)
    assert info["conflicting_edges"] == 0
    assert np.all(out[:, 2] == out[0, 2])


@pytest.mark.parametrize("scale,offset", [(1e12, 0.0), (1e-12, 0.0), (1.0, 1e6)])
def test_outward_at_extreme_scales(scale, offset):
    rng = np.random.default_rng(15)
    p, true = torus(8000, rng)
    p = p * scale + offset
    out, info = orient_normals(p, estimate_normals(p))
    assert _outward_fraction(out, true) >= 0.999 and info["components"] == 1


def test_viewpoint_and_view_direction():
    rng = np.random.default_rng(13)
    p = np.c_[rng.uniform(-1, 1, (3000, 2)), rng.normal(scale=1e-3, size=3000)]
    n = estimate_normals(p)
    out, info = orient_normals(p, n, viewpoints=[0.0, 0.0, 5.0])
    assert info["method"] == "viewpoint" and np.all(out[:, 2] > 0)
    out, info = orient_normals(p, n, viewpoints=np.tile([0.0, 0.0, -5.0], (len(p), 1)))
    assert np.all(out[:, 2] < 0)
    out, info = orient_normals(p, n, view_directions=np.tile([0.0, 0.0, 1.0], (len(p), 1)))
    assert info["method"] == "view_direction" and np.all(out[:, 2] > 0)
    assert info["conflicting_edges"] == 0


def test_deterministic_across_thread_counts():
    rng = np.random.default_rng(14)
    p, _ = torus(20_000, rng)
    n = estimate_normals(p)
    a, ia = orient_normals(p, n)
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        b, ib = orient_normals(p, n)
    finally:
        numba.set_num_threads(before)
    assert np.array_equal(a, b) and ia == ib


@pytest.mark.parametrize("kwargs,match", [
    ({"normals": np.zeros((50, 3))}, "50 normals are zero or non-finite"),
    ({"normals": np.ones((49, 3))}, "normals must be \\(50, 3\\)"),
    ({"viewpoints": np.ones((7, 3))}, "viewpoints must be"),
    ({"view_directions": np.ones(3)}, "view_directions must be"),
    ({"viewpoints": [np.nan, 0, 0]}, "NaN"),
])
def test_bad_input(kwargs, match):
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 3))
    args = {"normals": np.ones((50, 3)), **kwargs}
    with pytest.raises(InvalidInputError, match=match):
        orient_normals(p, k=8, **args)


def test_real_bunny_scans_mst_agrees_with_scanner(data_file):
    """Each of the three Cyberware scans, and all three aligned: >= 99.5% agreement with the view direction."""
    from recon.io.points import read_points

    cloud = read_points(data_file("stanford_bunny/scans/bun3.conf"))
    parts = [cloud.scan_index == s for s in range(3)] + [np.ones(cloud.n_points, bool)]
    for m in parts:
        p = cloud.points[m]
        n = estimate_normals(p, k=16)
        by_view, _ = orient_normals(p, n, k=16, view_directions=cloud.view_directions[m])
        by_mst, info = orient_normals(p, n, k=16)
        agree = np.mean(np.einsum("ij,ij->i", by_view, by_mst) > 0)
        assert agree >= 0.995, (int(m.sum()), agree, info)


def test_kruskal_forest_matches_scipy_minimum_spanning_tree():
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components, minimum_spanning_tree

    from recon.normals import _kernels

    rng = np.random.default_rng(16)
    n = 3000
    rows = rng.integers(0, n, 12_000)
    cols = rng.integers(0, n, 12_000)
    keep = rows < cols
    rows, cols = rows[keep], cols[keep]
    pair, first = np.unique(rows * n + cols, return_index=True)
    rows, cols = rows[first], cols[first]
    w = rng.uniform(0.01, 1.9, len(rows))
    g = sp.csr_matrix((w, (rows, cols)), shape=(n, n))
    g.sort_indices()
    ptr, idx = _kernels.kruskal_forest(n, g.indptr.astype(np.int64), g.indices.astype(np.int32), g.data)
    ours = sp.csr_matrix((np.ones(len(idx)), idx, ptr), shape=(n, n))
    sym = g.maximum(g.T)
    total = sym.multiply(ours).sum() / 2
    ref = minimum_spanning_tree(g)
    assert np.isclose(total, ref.sum(), rtol=1e-8)
    assert len(idx) // 2 == ref.nnz
    assert connected_components(ours)[0] == connected_components(g, directed=False)[0]


def _kruskal_reference(n, indptr, indices, weights):
    """Kruskal's forest with a stable sort of the quantised keys (ties: the edge stored first),
    as a symmetric CSR with the edges entered in the order Kruskal adds them."""
    keys = (np.clip(weights, 0.0, 2.0) * (4294967295.0 / 2.0)).astype(np.uint32)
    rows = np.repeat(np.arange(n), np.diff(indptr))
    parent = list(range(n))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    tu, tv = [], []
    for e in np.argsort(keys, kind="stable"):
        a, b = find(int(rows[e])), find(int(indices[e]))
        if a != b:
            parent[max(a, b)] = min(a, b)
            tu.append(int(rows[e]))
            tv.append(int(indices[e]))
    deg = np.bincount(np.array(tu + tv, dtype=np.int64), minlength=n)
    ptr = np.concatenate([[0], np.cumsum(deg)])
    fill = ptr[:-1].copy()
    idx = np.empty(2 * len(tu), np.int64)
    for u, v in zip(tu, tv):
        idx[fill[u]] = v
        fill[u] += 1
        idx[fill[v]] = u
        fill[v] += 1
    return ptr, idx


@pytest.mark.parametrize("list_share", [1, 5, 10**9])
@pytest.mark.parametrize("ties", [False, True])
def test_kruskal_forest_is_kruskals_forest_array_for_array(ties, list_share, monkeypatch):
    """The Boruvka rounds give Kruskal's forest itself (the strict order by key, then index, makes
    it unique): the same rows, each with the same entries, ties included, whatever the number
    of parallel chunks, and whenever the rounds go over to the list of the edges between
    components (after two rounds; the default; never)."""
    import scipy.sparse as sp

    from recon.normals import _kernels

    monkeypatch.setattr(_kernels, "LIST_SHARE", list_share)

    rng = np.random.default_rng(5)
    n = 2000
    rows, cols = rng.integers(0, n, 9000), rng.integers(0, n, 9000)
    keep = rows < cols
    rows, cols = rows[keep], cols[keep]
    _, first = np.unique(rows * n + cols, return_index=True)
    rows, cols = rows[first], cols[first]
    w = rng.choice([0.25, 0.5, 1.0], len(rows)) if ties else rng.uniform(0.01, 1.9, len(rows))
    g = sp.csr_matrix((w, (rows, cols)), shape=(n, n))
    g.sort_indices()
    args = (n, g.indptr.astype(np.int64), g.indices.astype(np.int32), g.data)
    ref_ptr, ref_idx = _kruskal_reference(*args)
    rows = np.repeat(np.arange(n), np.diff(ref_ptr))
    for chunks in (1, 2, 3, 8):
        ptr, idx = _kernels.kruskal_forest(*args, chunks=chunks)
        np.testing.assert_array_equal(ptr, ref_ptr)
        # a row's entries in any order: the breadth-first walk's signs do not depend on it
        np.testing.assert_array_equal(idx[np.lexsort((idx, rows))], ref_idx[np.lexsort((ref_idx, rows))])


def test_propagated_signs_do_not_depend_on_the_order_within_rows():
    """The forest's rows come in edge order, not Kruskal's: the walk gives the same signs and labels
    for any order of each row's entries (a tree fixes every point's parent)."""
    import scipy.sparse as sp

    from recon.normals import _kernels

    rng = np.random.default_rng(9)
    n = 3000
    rows, cols = rng.integers(0, n, 12_000), rng.integers(0, n, 12_000)
    keep = rows < cols
    g = sp.csr_matrix((rng.uniform(0.01, 1.9, keep.sum()), (rows[keep], cols[keep])), shape=(n, n))
    g.sum_duplicates()
    g.sort_indices()
    ptr, idx = _kernels.kruskal_forest(n, g.indptr.astype(np.int64), g.indices.astype(np.int32), g.data)
    shuffled = idx.copy()
    for r in range(n):
        rng.shuffle(shuffled[ptr[r]:ptr[r + 1]])
    assert not np.array_equal(shuffled, idx)
    normals = rng.normal(size=(n, 3))
    a, b = normals.copy(), normals.copy()
    la, ca = _kernels.propagate_signs(a, ptr, idx)
    lb, cb = _kernels.propagate_signs(b, ptr, shuffled)
    assert ca == cb and ca > 1
    np.testing.assert_array_equal(la, lb)
    np.testing.assert_array_equal(a, b)
    assert (a != normals).any()  # some signs were flipped


def test_neighbors_from_the_estimation_give_the_same_orientation():
    from recon.normals.estimate import complete_normals, knn

    rng = np.random.default_rng(21)
    p, true = torus(20_000, rng)
    p = p + rng.normal(scale=2e-3, size=p.shape)
    p = p[rng.permutation(len(p))]  # not in Morton order
    normals, nbr = estimate_normals(p, k=16, return_neighbors=True)
    np.testing.assert_array_equal(nbr, knn(p, 16))
    # zero normals in a file are all re-estimated the same way, with the same neighbours
    again, n_fixed, nbr2 = complete_normals(p, np.zeros_like(p), k=16, return_neighbors=True)
    assert n_fixed == len(p)
    np.testing.assert_array_equal(again, normals)
    np.testing.assert_array_equal(nbr2, nbr)
    for kwargs in ({}, {"view_directions": true}):
        a, ia = orient_normals(p, normals, k=16, **kwargs)
        b, ib = orient_normals(p, normals, k=16, neighbors=nbr, **kwargs)
        np.testing.assert_array_equal(a, b)
        assert ia == ib
    # the estimation's own Morton order and sorted kNN: the propagation skips its sort, same result
    _, _, morton = estimate_normals(p, k=16, return_neighbors=True, return_morton=True)
    from recon.normals.estimate import spatial_order

    np.testing.assert_array_equal(morton[0], spatial_order(p))
    c, ic = orient_normals(p, normals, k=16, neighbors=nbr, morton=morton)
    a, ia = orient_normals(p, normals, k=16)
    np.testing.assert_array_equal(c, a)
    assert ic == ia
    with pytest.raises(InvalidInputError, match="morton"):
        orient_normals(p, normals, k=16, morton=(morton[0][:-1], morton[1]))


@pytest.mark.parametrize("bad", [np.zeros((10, 17), np.int32), np.full((100, 17), 100), np.zeros((100, 17)),
                                 np.full((100, 17), -1)])
def test_bad_neighbors_are_refused(bad):
    rng = np.random.default_rng(22)
    p, true = sphere(100, rng)
    with pytest.raises(InvalidInputError, match="neighbors"):
        orient_normals(p, true, k=16, neighbors=bad)


def test_grazing_normals_take_their_confident_neighbours_sign():
    from recon.normals.orient import GRAZING_COS

    rng = np.random.default_rng(23)
    p, true = sphere(20_000, rng)
    # one scanner far along +z sees the upper half; near the silhouette the view is grazing
    up = p[:, 2] > 0.0
    p, true = p[up], true[up]
    view = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    # grazing normals with confidently seen neighbours (closer to the rim, all neighbours are grazing)
    grazing = (true[:, 2] > 0.12) & (true[:, 2] < GRAZING_COS)
    # noise there can tip a normal across the perpendicular to the view: the plain sign test
    # then turns it inward
    tipped = true.copy()
    tipped[grazing, 2] *= -1
    out, info = orient_normals(p, tipped, k=16, view_directions=view)
    assert info["method"] == "view_direction"
    assert info["grazing"] >= grazing.sum() and info["grazing_resigned"] >= 0.95 * grazing.sum()
    assert np.mean(np.einsum("ij,ij->i", out[grazing], true[grazing]) > 0) >= 0.95
    # and normals seen head-on keep the viewpoint's sign whatever their neighbours say
    confident = np.abs(true[:, 2]) > 2 * GRAZING_COS
    np.testing.assert_array_equal(np.sign(out[confident, 2]), np.sign(true[confident, 2]))


@pytest.mark.parametrize("ties", [False, True])
@pytest.mark.parametrize("parts", [1, 3, 7])
def test_forest_from_parts_gives_the_walks_signs(ties, parts):
    """The tiled run's propagation: each part's forest candidates (its inner forest and every edge
    to another part), joined by Kruskal's algorithm in the forest's strict order with each point's
    parity relative to its tree's root, give every point the sign the walk over the whole graph's
    forest gives it (relative to the walk's root, the tree's lowest point), ties of the keys
    included, for any partition."""
    import scipy.sparse as sp

    from recon._arrays import argsort_stable, merge_sorted_runs
    from recon._unionfind import kruskal_parities_in_order
    from recon.normals import _kernels
    from recon.normals.orient import forest_candidates

    rng = np.random.default_rng(21)
    n = 2500
    rows, cols = rng.integers(0, n, 7000), rng.integers(0, n, 7000)
    keep = rows != cols
    g = sp.csr_matrix((np.ones(keep.sum()), (rows[keep], cols[keep])), shape=(n, n))
    g.sum_duplicates()
    g.sort_indices()
    indptr, indices = g.indptr.astype(np.int64), g.indices.astype(np.int32)
    w = rng.choice([0.25, 0.5, 1.0], len(indices)) if ties else rng.uniform(0.01, 1.9, len(indices))
    keys = _kernels.edge_keys(w)
    normals = rng.normal(size=(n, 3))
    walked = normals.copy()
    tree_ptr, tree_idx = _kernels.kruskal_forest_keys(n, indptr, indices, keys)
    label, ncomp = _kernels.propagate_signs(walked, tree_ptr, tree_idx)
    want = np.signbit(walked[:, 0]) != np.signbit(normals[:, 0])
    assert ncomp > 1 and want.any()

    part = rng.integers(0, parts, n)
    cand = np.concatenate([forest_candidates(indptr, indices, keys, part == p) for p in range(parts)])
    assert len(cand) < len(indices) or parts == n
    row = np.searchsorted(indptr, cand, side="right") - 1
    order = np.lexsort((cand, keys[cand]))  # the strict order: key, then edge number
    # as the tiled run joins them: each part's candidates stably by key, the parts' runs merged
    runs = [c[argsort_stable(keys[c])] for c in
            (forest_candidates(indptr, indices, keys, part == p) for p in range(parts))]
    flat = np.concatenate(runs)
    starts = np.cumsum([0] + [len(r) for r in runs])
    merged = merge_sorted_runs(keys[flat], np.zeros(len(flat), np.uint64), flat, starts)
    np.testing.assert_array_equal(flat[merged], cand[order])
    rel = (_kernels.dot_signs(normals, row, indices[cand].astype(np.int64)) < 0).astype(np.int8)
    parent, parity = np.arange(n), np.zeros(n, np.int8)
    other = indices[cand].astype(np.int64)
    # gathered into the forest's order, as the tiled run's join reads them
    joined = kruskal_parities_in_order(row[order], other[order], rel[order], parent, parity)
    assert joined == n - ncomp
    first = np.full(n, n)
    np.minimum.at(first, parent, np.arange(n))  # each tree's lowest point: the walk's root
    got = (parity ^ parity[first[parent]]).astype(bool)
    np.testing.assert_array_equal(got, want)
    # the trees are the walk's components
    assert len(np.unique(parent)) == ncomp
    np.testing.assert_array_equal(np.unique(label[first[parent]] - label), [0])


def test_forest_candidates_are_the_inner_forest_and_the_outer_edges():
    """The one-pass split (``split_part_edges``) gives the candidates numpy's masks give: the forest
    of the edges between two of the part's points and every edge from one of them to a point
    outside, ascending; and ``rows_of_edges`` the rows ``searchsorted`` finds (empty rows included)."""
    import scipy.sparse as sp

    from recon.normals import _kernels
    from recon.normals.orient import forest_candidates

    rng = np.random.default_rng(9)
    n = 4000
    rows, cols = rng.integers(0, n, 26000), rng.integers(0, n // 2, 26000)  # the upper half: empty rows too
    keep = rows != cols
    g = sp.csr_matrix((np.ones(keep.sum()), (rows[keep], cols[keep])), shape=(n, n))
    g.sum_duplicates()
    g.sort_indices()
    indptr, indices = g.indptr.astype(np.int64), g.indices.astype(np.int32)
    keys = _kernels.edge_keys(rng.choice([0.25, 0.5, 1.0], len(indices)))
    mine = rng.random(n) < 0.6
    row = np.repeat(np.arange(n), np.diff(indptr))
    inner = np.flatnonzero(mine[row] & mine[indices])
    ptr = np.concatenate([[0], np.cumsum(np.bincount(row[inner], minlength=n))]).astype(np.int64)
    chosen = _kernels.forest_edges(n, ptr, np.ascontiguousarray(indices[inner]), np.ascontiguousarray(keys[inner]))
    want = np.sort(np.concatenate([inner[chosen], np.flatnonzero(mine[row] & ~mine[indices])]))
    got = forest_candidates(indptr, indices, keys, mine, 2)
    np.testing.assert_array_equal(got, want)
    assert len(inner[chosen]) and (~mine[indices[got]]).any()
    np.testing.assert_array_equal(_kernels.rows_of_edges(indptr, got), np.searchsorted(indptr, got, side="right") - 1)
    assert (np.diff(indptr) == 0).any()
