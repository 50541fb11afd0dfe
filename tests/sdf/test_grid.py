"""Band-limited signed distance: analytic references, sparsity, sign resolution, holes, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from recon import marching_cubes, synthetic
from recon.errors import InvalidInputError, ResourceLimitError
from recon.mesh.topology import analyze_mesh
from recon.sdf.grid import METHODS, estimate_spacing, grid_geometry, sample_sdf


def grid_points(g):
    idx = np.indices(g.values.shape).reshape(3, -1).T
    return g.origin + g.voxel_size * idx


def mesh_of(g):
    return marching_cubes(g.values, 0.0, spacing=(g.voxel_size,) * 3, origin=g.origin)


@pytest.fixture(scope="module")
def sphere_samples():
    return synthetic.sample_surface(synthetic.Sphere(radius=1.0), 20000, seed=3)


@pytest.fixture(scope="module")
def torus_scan():
    torus = synthetic.Torus(1.0, 0.4)
    p, n, _ = synthetic.scan(torus, synthetic.viewpoints(torus, 14, seed=1), rays=64)
    return torus, p, n


@pytest.mark.parametrize("method", METHODS)
def test_values_match_analytic_sphere(sphere_samples, method):
    p, n = sphere_samples
    g = sample_sdf(p, n, resolution=48, method=method)
    x = grid_points(g).reshape(g.values.shape + (3,))
    exact = np.linalg.norm(x, axis=-1) - 1.0
    near = np.abs(exact) < 1.5 * g.voxel_size
    assert np.isfinite(g.values[near]).all()
    err = np.abs(g.values[near] - exact[near])
    # Fractions of a voxel (h = 0.05 here); simls is the accurate one.
    limit = {"hoppe": 0.1, "imls": 0.1, "simls": 0.02}[method]
    assert err.mean() < limit * g.voxel_size, err.mean() / g.voxel_size
    assert err.max() < 0.5 * g.voxel_size
    # Signs: inside negative, outside positive, wherever defined.
    finite = np.isfinite(g.values)
    far = np.abs(exact) > 0.5 * g.voxel_size
    assert (np.sign(g.values[finite & far]) == np.sign(exact[finite & far])).all()


def test_error_falls_when_the_grid_is_refined():
    # Mesh-to-surface error of simls, with the samples dense enough not to limit it.
    torus = synthetic.Torus(1.0, 0.4)
    p, n = synthetic.sample_surface(torus, 60000, seed=5)
    errs = []
    for res in (40, 80):
        m = mesh_of(sample_sdf(p, n, resolution=res))
        errs.append(np.abs(torus.sdf(m.vertices)).mean())
    assert errs[1] < errs[0] / 2.5, errs


def test_flat_patch_defines_values_only_near_the_patch():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, (5000, 2))
    p = np.column_stack([xy, 0.3 * np.ones(len(xy))])
    p = np.vstack([p, [[-1, -1, -1.0], [1, 1, 1.0]]])  # stretch the box so the patch is far from most of it
    n = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    g = sample_sdf(p, n, resolution=40)
    x = grid_points(g).reshape(g.values.shape + (3,))
    finite = np.isfinite(g.values)
    # Undefined away from the data: the open sheet's sides meet around its rim.
    assert g.info["open_regions"] >= 1
    dist_to_plane = np.abs(x[..., 2] - 0.3)
    dist_to_corners = np.minimum(np.linalg.norm(x - p[-2], axis=-1), np.linalg.norm(x - p[-1], axis=-1))
    far = (dist_to_plane > g.info["band"] + 1e-9) & (dist_to_corners > g.info["band"] + 1e-9)
    assert not finite[far].any()
    assert finite[dist_to_plane < 0.5 * g.info["band"]].mean() > 0.5
    m = mesh_of(g)
    # Each lone corner sample gives a small disc of its own plane; the rest is the patch itself.
    v = m.vertices
    v = v[np.minimum(np.linalg.norm(v - p[-2], axis=1), np.linalg.norm(v - p[-1], axis=1)) > g.info["band"]]
    assert len(v) > 100
    assert np.abs(v[:, 2] - 0.3).max() < 1e-6
    assert (np.abs(v[:, :2]).max(axis=1) <= 1 + g.info["band"] + 1e-9).all()
    assert not analyze_mesh(m)["watertight"]


def test_points_evaluated_grow_with_area_not_volume():
    p, n = synthetic.sample_surface(synthetic.Sphere(), 100000, seed=1)
    # Halving the voxel size (the padding would skew a resolution ratio at coarse grids).
    a = sample_sdf(p, n, voxel_size=0.08)
    b = sample_sdf(p, n, voxel_size=0.04)
    ratio = b.info["points_evaluated"] / a.info["points_evaluated"]
    assert 3.0 < ratio < 5.5, ratio
    # and far below the grid volume
    assert b.info["points_evaluated"] < 0.25 * b.values.size


def test_closed_scan_resolves_every_undefined_region(torus_scan):
    _, p, n = torus_scan
    g = sample_sdf(p, n, resolution=64)
    assert g.info["open_regions"] == 0
    assert g.info["inside_regions"] >= 1 and g.info["outside_regions"] >= 1
    assert np.isfinite(g.values).all()
    assert g.info["defined"] == g.values.size
    r = analyze_mesh(mesh_of(g))
    assert r["watertight"] and r["components"] == 1 and r["genus"] == 1


def test_hole_stays_open_and_close_holes_seals_it():
    torus = synthetic.Torus(1.0, 0.4)
    p, n, _ = synthetic.scan(torus, synthetic.viewpoints(torus, 14, seed=1), rays=64, hole=((1.4, 0, 0), 0.25))
    g = sample_sdf(p, n, resolution=64)
    assert g.info["open_regions"] == 1 and g.info["open_region_points"] > 0
    assert np.isnan(g.values).any()
    r = analyze_mesh(mesh_of(g))
    assert not r["watertight"] and r["boundary_loops"] == 1
    # The boundary sits at the hole, not elsewhere.
    m = mesh_of(g)
    sealed = sample_sdf(p, n, resolution=64, close_holes=True)
    assert sealed.info["holes_closed"] and np.isfinite(sealed.values).all() and sealed.info["filled_points"] > 0
    ms = mesh_of(sealed)
    rs = analyze_mesh(ms)
    assert rs["watertight"] and rs["genus"] == 1
    # Away from the hole the two meshes agree (same evaluated values there).
    far = np.linalg.norm(m.vertices - [1.4, 0, 0], axis=1) > 0.25 + 2 * g.info["band"]
    assert np.abs(torus.sdf(m.vertices[far])).max() < 0.1 * g.voxel_size
    patch = np.linalg.norm(ms.vertices - [1.4, 0, 0], axis=1) < 0.25
    # The lid is a membrane over the hole: closer to the tube than a flat lid over it would be
    # (sagitta 0.4 - sqrt(0.4**2 - 0.25**2) = 0.088).
    assert patch.any() and np.abs(torus.sdf(ms.vertices[patch])).max() < 0.08


def test_deterministic_and_independent_of_input_order(torus_scan):
    """The same input gives the same field bit for bit; the input in another order gives the same
    band and the same values up to rounding (each point's sums are taken in the samples' order)."""
    _, p, n = torus_scan
    a = sample_sdf(p, n, resolution=48)
    b = sample_sdf(p, n, resolution=48)
    assert np.array_equal(a.values, b.values, equal_nan=True)
    # the predicted peak adds what the process holds at the time (resident memory): not the field's
    ia, ib = dict(a.info), dict(b.info)
    assert ia.pop("predicted_memory_mb") > 0 and ib.pop("predicted_memory_mb") > 0
    assert ia == ib
    perm = np.random.default_rng(0).permutation(len(p))
    c = sample_sdf(p[perm], n[perm], resolution=48)
    assert np.array_equal(np.isnan(a.values), np.isnan(c.values))
    band = np.isfinite(a.values)
    assert np.abs(a.values[band] - c.values[band]).max() <= 1e-5 * a.info["band"]


def test_grid_geometry_padding_and_resolution():
    p = np.array([[0, 0, 0], [2.0, 1.0, 0.5]])
    origin, h, shape = grid_geometry(p, resolution=20, padding=3)
    assert max(shape) == 21 and shape[0] == 21
    assert np.isclose(h, 2.0 / 14)
    assert (origin <= p.min(0) - 3 * h + 1e-12).all()
    top = origin + h * (np.array(shape) - 1)
    assert (top >= p.max(0) + 3 * h - 1e-12).all()
    o2, h2, s2 = grid_geometry(p, voxel_size=0.1, padding=2)
    assert h2 == 0.1 and s2[0] == 25


def test_border_is_beyond_the_band(sphere_samples):
    p, n = sphere_samples
    g = sample_sdf(p, n, resolution=32)
    x = grid_points(g).reshape(g.values.shape + (3,))
    dist = np.abs(np.linalg.norm(x, axis=-1) - 1)
    border = np.zeros(g.values.shape, bool)
    border[[0, -1]] = border[:, [0, -1]] = border[:, :, [0, -1]] = True
    assert dist[border].min() > g.info["band"] + 1.5 * g.voxel_size
    assert (g.values[border] > 0).all()


def test_spacing_estimate_is_the_inverse_root_density():
    p, _ = synthetic.sample_surface(synthetic.Sphere(), 40000, seed=2)
    s = estimate_spacing(p)
    expected = np.sqrt(4 * np.pi / 40000)
    assert 0.85 * expected < s < 1.15 * expected


def test_max_memory_refuses_large_grid(sphere_samples):
    p, n = sphere_samples
    with pytest.raises(ResourceLimitError, match="max_memory"):
        sample_sdf(p, n, resolution=512, max_memory=100 * 2**20)


P = np.random.default_rng(0).normal(size=(50, 3))
N = P / np.linalg.norm(P, axis=1, keepdims=True)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(points=P[:, :2], normals=N), "points must have shape"),
        (dict(points=P, normals=N[:10]), "normals must match"),
        (dict(points=np.where(np.arange(150).reshape(50, 3) == 7, np.nan, P), normals=N), "points must be finite; row 2"),
        (dict(points=P, normals=np.where(np.arange(50)[:, None] == 4, 0.0, N)), "normals must be non-zero; row 4"),
        (dict(points=P, normals=N, resolution=4), "resolution must be between 8"),
        (dict(points=P, normals=N, resolution=10**5), "resolution must be between"),
        (dict(points=P, normals=N, resolution=64.0), "resolution must be an integer"),
        (dict(points=P, normals=N, method="poisson"), "method must be one of"),
        (dict(points=P, normals=N, k=0), "k must be a positive integer"),
        (dict(points=P, normals=N, band=-1.0), "band must be a positive"),
        (dict(points=P, normals=N, band=1e-6), "band must be at least a cell diagonal"),
        (dict(points=P, normals=N, sigma_factor=0), "sigma_factor must be"),
        (dict(points=P, normals=N, sign_tolerance=0.7), "sign_tolerance"),
        (dict(points=P[:5], normals=N[:5]), "need more than k=8 points"),
        (dict(points=np.zeros((20, 3)), normals=N[:20]), "duplicates"),
        (dict(points="abc", normals=N), "points must"),
    ],
)
def test_bad_input(kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        sample_sdf(**kwargs)


def test_grid_geometry_bad_input():
    p = np.array([[0, 0, 0], [1.0, 1, 1]])
    with pytest.raises(InvalidInputError, match="exactly one of resolution and voxel_size"):
        grid_geometry(p)
    with pytest.raises(InvalidInputError, match="voxel_size must be a positive"):
        grid_geometry(p, voxel_size=-1)
    with pytest.raises(InvalidInputError, match="exceed twice the padding"):
        grid_geometry(p, resolution=8, padding=4)
    with pytest.raises(InvalidInputError, match="all coincide"):
        grid_geometry(np.zeros((3, 3)), resolution=16)


@pytest.mark.parametrize("method", ["hoppe", "simls"])
def test_same_field_whatever_the_thread_count(method):
    import numba

    p, n = synthetic.sample_surface(synthetic.Torus(1.0, 0.4), 20000, seed=4)
    before = numba.get_num_threads()
    try:
        grids = []
        for threads in (1, before):
            numba.set_num_threads(threads)
            grids.append(sample_sdf(p, n, resolution=96, method=method))
    finally:
        numba.set_num_threads(before)
    a, b = grids
    assert np.array_equal(a.values, b.values, equal_nan=True)
    assert a.info["points_evaluated"] == b.info["points_evaluated"]


def _labels_from_runs(shape, row_start, run_k0, run_k1, run_label):
    nx, ny, nz = shape
    labels = np.zeros(nx * ny * nz, dtype=np.int64)
    for r in range(nx * ny):
        for t in range(row_start[r], row_start[r + 1]):
            labels[r * nz + run_k0[t]:r * nz + run_k1[t]] = run_label[t]
    return labels.reshape(shape)


@pytest.mark.parametrize("seed", range(6))
def test_run_labelling_is_ndimage_labels_partition(seed):
    # Random masks around the percolation threshold give many components of every shape:
    # the runs' union-find must split the NaN points exactly as scipy.ndimage.label does.
    from scipy import ndimage

    from recon.sdf import _kernels

    rng = np.random.default_rng(seed)
    shape = tuple(int(s) for s in rng.integers(1, 24, size=3))
    undefined = rng.random(shape) < rng.uniform(0.2, 0.8)
    values = np.where(undefined, np.nan, rng.normal(size=shape)).astype(np.float32)
    row_start, k0, k1 = _kernels.nan_runs(values.reshape(-1), *shape)
    run_label, n = _kernels.label_runs(row_start, k0, k1, shape[0], shape[1])
    ours = _labels_from_runs(shape, row_start, k0, k1, run_label)
    ref, n_ref = ndimage.label(undefined)
    assert n == n_ref
    assert ((ours > 0) == undefined).all()
    # the same partition: label pairs are one to one
    pairs = np.unique(np.stack([ours[undefined], ref[undefined]]), axis=1)
    assert pairs.shape[1] == n
    sizes, border = _kernels.component_sizes(row_start, k0, k1, run_label, *shape, n)
    assert (sizes[1:] == np.bincount(ours.reshape(-1), minlength=n + 1)[1:]).all()
    faces = np.zeros(shape, dtype=bool)
    faces[[0, -1]] = faces[:, [0, -1]] = faces[:, :, [0, -1]] = True
    assert (border[1:] == np.isin(np.arange(1, n + 1), ours[faces & undefined])).all()
    assert (_kernels.defined_indices(values.reshape(-1)) == np.flatnonzero(~undefined)).all()


def _resolve_sign_by_labels(values, band, tolerance):
    """resolve_sign written plainly over ndimage labels: the reference for the run kernels."""
    from scipy import ndimage

    nx, ny, nz = values.shape
    undefined = np.isnan(values)
    labels, n = ndimage.label(undefined)
    defined = np.flatnonzero(~undefined.reshape(-1))
    pos = np.zeros(n + 1)
    neg = np.zeros(n + 1)
    idx = np.stack(np.unravel_index(defined, values.shape), axis=1)
    negative = values.reshape(-1)[defined] < 0
    for axis in range(3):
        for step in (-1, 1):
            nb = idx.copy()
            nb[:, axis] += step
            ok = (nb[:, axis] >= 0) & (nb[:, axis] < values.shape[axis])
            lab = labels[tuple(nb[ok].T)]
            np.add.at(neg, lab, negative[ok])
            np.add.at(pos, lab, ~negative[ok])
    faces = np.zeros(values.shape, dtype=bool)
    faces[[0, -1]] = faces[:, [0, -1]] = faces[:, :, [0, -1]] = True
    border = np.isin(np.arange(n + 1), labels[faces])
    frac = neg / np.maximum(pos + neg, 1)
    inside = ~border & (frac >= 1 - tolerance) & (neg > 0)
    outside = frac <= tolerance
    fill = np.where(inside, -band, np.where(outside, band, np.nan)).astype(np.float32)
    fill[0] = np.nan
    out = values.copy()
    out[undefined] = fill[labels[undefined]]
    # a fill point is dropped when a defined 26-neighbour has the other sign
    pad = np.pad(values, 1, constant_values=np.nan)
    drop = np.zeros(values.shape, dtype=bool)
    for d in np.ndindex(3, 3, 3):
        nb = pad[d[0]:d[0] + nx, d[1]:d[1] + ny, d[2]:d[2] + nz]
        drop |= ~np.isnan(nb) & ((nb >= 0) != (out >= 0))
    drop &= undefined & ~np.isnan(out)
    out[drop] = np.nan
    return out, int(drop.sum()), (~(inside | outside))[1:].sum()


@pytest.mark.parametrize("seed", range(4))
def test_resolve_sign_equals_a_plain_labels_reference(seed):
    # Blobs of both signs in a NaN sea, some touching the border, with stray other-sign
    # points: every decision (inside, outside, open, dropped) occurs.
    from recon.sdf.grid import resolve_sign

    rng = np.random.default_rng(seed)
    shape = (17, 13, 19)
    x = np.indices(shape).transpose(1, 2, 3, 0)
    values = np.full(shape, np.nan, dtype=np.float32)
    for _ in range(6):
        c = rng.uniform(0, shape)
        r = rng.uniform(2, 6)
        d = np.linalg.norm(x - c, axis=-1) - r
        shell = np.abs(d) < 1.2
        values[shell] = d[shell] * (1 if rng.random() < 0.7 else -1)
    stray = rng.random(shape) < 0.01
    values[stray] = rng.normal(size=int(stray.sum()))
    expected, dropped, n_open = _resolve_sign_by_labels(values, 2.0, 0.05)
    flat = np.flatnonzero(~np.isnan(values.reshape(-1)))
    got = values.copy()
    info = resolve_sign(got, 2.0, flat, tolerance=0.05)
    assert np.array_equal(got, expected, equal_nan=True)
    assert info["fill_dropped"] == dropped and info["open_regions"] == n_open
    assert np.array_equal(info["evaluated"], values.reshape(-1)[flat])
    # the open mask is the points left NaN that were not dropped fills
    assert info["open_mask"].sum() == info["open_region_points"]
    assert np.isnan(got[info["open_mask"]]).all()


def test_taxicab_distance_equals_ndimage():
    from scipy import ndimage

    from recon.sdf._kernels import taxicab_distance

    rng = np.random.default_rng(3)
    for _ in range(3):
        shape = tuple(int(s) for s in rng.integers(5, 25, size=3))
        sources = rng.random(shape) < 0.02
        sources[tuple(rng.integers(0, s) for s in shape)] = True
        dist = np.where(sources, 0, 65535).astype(np.uint16).reshape(-1)
        taxicab_distance(dist, *shape)
        ref = ndimage.distance_transform_cdt(~sources, metric="taxicab")
        assert np.array_equal(dist.reshape(shape).astype(np.int64), ref)


def _two_density_plane(seed=0, noise=0.004):
    """Samples of the plane z = 0: dense for x < 0, 16x sparser for x > 0, with normal noise in z."""
    rng = np.random.default_rng(seed)
    dense = np.column_stack([rng.uniform(-1, 0, 32000), rng.uniform(-1, 1, 32000)])
    sparse = np.column_stack([rng.uniform(0, 1, 2000), rng.uniform(-1, 1, 2000)])
    xy = np.concatenate([dense, sparse])
    p = np.column_stack([xy, rng.normal(0.0, noise, len(xy))])
    n = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    return p, n


def test_local_spacing_follows_the_density():
    p, _ = _two_density_plane(noise=0.0)
    spacing, local = estimate_spacing(p, local=True)
    assert spacing == estimate_spacing(p)  # the same global figure either way
    dense, sparse = local[p[:, 0] < -0.1], local[p[:, 0] > 0.1]
    # 1 / sqrt(density): 16x sparser is 4x the spacing
    assert np.median(dense) == pytest.approx(1 / np.sqrt(16000), rel=0.15)
    assert np.median(sparse) == pytest.approx(4 / np.sqrt(16000), rel=0.15)


def test_adaptive_sigma_averages_the_noise_of_sparse_samples():
    p, n = _two_density_plane()
    errs = {}
    for adaptive in (False, True):
        g = sample_sdf(p, n, resolution=96, adaptive_sigma=adaptive)
        m = mesh_of(g)
        v = m.vertices[(m.vertices[:, 0] > 0.2) & (m.vertices[:, 0] < 0.8) & (np.abs(m.vertices[:, 1]) < 0.8)]
        errs[adaptive] = np.sqrt(np.mean(v[:, 2] ** 2))
        assert g.info["sigma_adaptive"] is adaptive
    # the plane is z = 0: where the samples are sparse the wider average is closer to it
    assert errs[True] < 0.7 * errs[False], errs


def test_adaptive_sigma_keeps_uniform_sampling_as_it_was(sphere_samples):
    p, n = sphere_samples
    a = sample_sdf(p, n, resolution=48, adaptive_sigma=True)
    b = sample_sdf(p, n, resolution=48, adaptive_sigma=False)
    assert a.info["sigma_p99"] < 1.3 * a.info["sigma"]
    both = np.isfinite(a.values) & np.isfinite(b.values)
    assert np.array_equal(np.isfinite(a.values), np.isfinite(b.values))
    diff = np.abs(a.values[both] - b.values[both]) / a.voxel_size
    assert diff.max() < 0.15 and diff.mean() < 0.005  # widened only where the random sampling thins
    ra, rb = (np.abs(np.linalg.norm(mesh_of(g).vertices, axis=1) - 1.0).mean() for g in (a, b))
    assert ra < 1.05 * rb  # and the mesh as accurate


def test_spacing_from_given_neighbors_equals_its_own_search(torus_scan):
    from recon.normals.estimate import knn

    _, p, n = torus_scan
    nbr = knn(p, 16)
    s0, l0 = estimate_spacing(p, local=True)
    s1, l1 = estimate_spacing(p, local=True, neighbors=nbr)
    assert s1 == pytest.approx(s0, rel=1e-12)
    np.testing.assert_allclose(l1, l0, rtol=1e-9)
    assert estimate_spacing(p, neighbors=nbr) == pytest.approx(estimate_spacing(p), rel=1e-12)
    a = sample_sdf(p, n, resolution=48)
    b = sample_sdf(p, n, resolution=48, neighbors=nbr)
    np.testing.assert_allclose(np.nan_to_num(b.values, nan=9.0), np.nan_to_num(a.values, nan=9.0), atol=1e-6)
    with pytest.raises(InvalidInputError, match="neighbors"):
        sample_sdf(p, n, resolution=48, neighbors=nbr[:, :5])


@pytest.mark.parametrize("closed", [False, True])
def test_brick_pairs_list_each_bricks_samples_in_order(closed):
    """The bricks' sample lists (a counting sort) against a direct enumeration sorted by (brick, sample)."""
    from collections import Counter

    from recon.sdf.grid import brick_pairs

    rng = np.random.default_rng(8 + closed)
    pts = np.concatenate([rng.random((3000, 3)) * [2.0, 1.0, 0.5], rng.random((50, 3)) * 0.01 + 1.9])
    origin, h, band, bsize, shape = np.array([-0.1, -0.1, -0.1]), 0.02, 0.05, 8, (116, 66, 41)
    ids, lo_pts, start, smp, nb_axes = brick_pairs(pts, origin, h, band, bsize, shape, closed=closed)
    c = (pts - origin) / h
    rb = band / h
    lo = (np.ceil((c - rb) / bsize) - 1 if closed else np.floor((c - rb) / bsize)).astype(np.int64)
    lo = np.clip(lo, 0, nb_axes - 1)
    hi = np.clip(np.floor((c + rb) / bsize).astype(np.int64), 0, nb_axes - 1)
    pairs = sorted(((qx * nb_axes[1] + qy) * nb_axes[2] + qz, s)
                   for s in range(len(pts))
                   for qx in range(lo[s, 0], hi[s, 0] + 1)
                   for qy in range(lo[s, 1], hi[s, 1] + 1)
                   for qz in range(lo[s, 2], hi[s, 2] + 1))
    want_ids = sorted({b for b, _ in pairs})
    np.testing.assert_array_equal(ids, want_ids)
    np.testing.assert_array_equal(smp, [s for _, s in pairs])
    per_brick = Counter(b for b, _ in pairs)
    np.testing.assert_array_equal(np.diff(start), [per_brick[q] for q in want_ids])
    assert start[0] == 0 and start[-1] == len(pairs)
    q = np.stack([ids // (nb_axes[1] * nb_axes[2]), (ids // nb_axes[2]) % nb_axes[1], ids % nb_axes[2]], axis=1)
    np.testing.assert_array_equal(lo_pts, q * bsize)
