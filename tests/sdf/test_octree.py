"""Adaptive octree: the same field and the same mesh as the dense grid at resolution 2**depth."""

from __future__ import annotations

import numpy as np
import pytest

from recon import marching_cubes, synthetic
from recon.errors import InvalidInputError, NoSurfaceError
from recon.extract.octree import marching_cubes_octree
from recon.mesh.topology import analyze_mesh
from recon.sdf.grid import sample_sdf
from recon.sdf.octree import OctreeSDF, corner_key, sample_sdf_octree, unpack_keys


def dense_mesh(g):
    h = g.voxel_size
    return marching_cubes(g.values, 0.0, spacing=(h, h, h), origin=g.origin)


def sorted_rows(a):
    return a[np.lexsort(a.T[::-1])]


def triangle_set(mesh):
    """Triangles as sorted triples of vertex coordinates, the triangles then sorted: order-free.

    Each vertex is replaced by the rank of its coordinates among the distinct
    vertex positions, so two meshes with equal vertex sets compare exactly."""
    uniq, rank = np.unique(mesh.vertices, axis=0, return_inverse=True)
    tri = np.sort(rank.reshape(-1)[mesh.faces], axis=1)
    tri = tri[np.lexsort(tri.T[::-1])]
    return uniq[tri].reshape(len(tri), 9)


def assert_same_mesh(mo, md):
    assert mo.n_vertices == md.n_vertices
    assert mo.n_faces == md.n_faces
    np.testing.assert_array_equal(sorted_rows(mo.vertices), sorted_rows(md.vertices))
    np.testing.assert_array_equal(triangle_set(mo), triangle_set(md))


def check_structure(o):
    tree = o.octree
    d = tree.depth
    assert tree.offsets[0] == 0 and tree.offsets[-1] == tree.n_nodes and len(tree.offsets) == d + 2
    assert np.all(np.diff(tree.level.astype(np.int64)) >= 0)  # sorted by level
    for lv in range(d + 1):
        assert np.all(tree.level[tree.offsets[lv]:tree.offsets[lv + 1]] == lv)
    internal = np.flatnonzero(~tree.is_leaf)
    ch = tree.children[internal]
    assert np.all(ch >= 0)  # all eight or none
    assert np.all(tree.children[tree.is_leaf] == -1)
    assert np.all(tree.level[ch] == tree.level[internal][:, None] + 1)
    octant = np.array([[(o_ >> 0) & 1, (o_ >> 1) & 1, (o_ >> 2) & 1] for o_ in range(8)])
    np.testing.assert_array_equal(tree.coords[ch], 2 * tree.coords[internal][:, None, :] + octant[None])
    # every node but the root has exactly one parent
    counts = np.bincount(ch.ravel(), minlength=tree.n_nodes)
    assert counts[0] == 0 and np.all(counts[1:] == 1)
    assert np.all(tree.level[o.crossing] == d) and np.all(tree.is_leaf[o.crossing])
    assert np.all(np.diff(o.corner_keys) > 0)


def check_against_dense(o, g):
    """Octree values are the dense grid's values bit for bit wherever evaluated."""
    assert o.shape == g.shape
    np.testing.assert_array_equal(o.origin, g.origin)
    assert o.voxel_size == g.voxel_size
    assert o.info["band"] == g.info["band"]
    assert o.info["points_evaluated"] == g.info["points_evaluated"]
    c = o.corner_coords()
    dv = g.values[c[:, 0], c[:, 1], c[:, 2]]
    fin = np.isfinite(o.corner_values)
    np.testing.assert_array_equal(o.corner_values[fin], dv[fin])
    # outside the band the dense grid has a fill (+-band) or NaN, never an evaluated value
    assert np.all(np.isnan(dv[~fin]) | (np.abs(dv[~fin]) == np.float32(g.info["band"])))


@pytest.fixture(scope="module")
def sphere():
    return synthetic.sample_surface(synthetic.Sphere(radius=1.0), 20000, seed=3)


@pytest.fixture(scope="module")
def torus():
    return synthetic.sample_surface(synthetic.Torus(1.0, 0.4), 30000, seed=5)


@pytest.fixture(scope="module")
def bunny(data_dir):
    import recon

    cloud = recon.read_points(data_dir / "stanford_bunny" / "scans" / "bun3.conf")
    n = recon.estimate_normals(cloud.points)
    n, _ = recon.orient_normals(cloud.points, n)
    return cloud.points, n


@pytest.mark.parametrize("depth", [5, 6, 7])
@pytest.mark.parametrize("shape", ["sphere", "torus"])
def test_same_mesh_as_dense_analytic(request, shape, depth):
    p, n = request.getfixturevalue(shape)
    o = sample_sdf_octree(p, n, depth=depth)
    g = sample_sdf(p, n, resolution=2**depth)
    check_structure(o)
    check_against_dense(o, g)
    mo, md = marching_cubes_octree(o), dense_mesh(g)
    assert_same_mesh(mo, md)
    ro, rd = analyze_mesh(mo), analyze_mesh(md)
    assert rd["watertight"] and ro["watertight"]
    assert ro["nonmanifold_edges"] == 0 and ro["nonmanifold_vertices"] == 0 and ro["oriented"]
    assert ro["genus"] == (0 if shape == "sphere" else 1)


@pytest.mark.parametrize("method", ["hoppe", "imls"])
def test_same_mesh_other_methods(sphere, method):
    p, n = sphere
    o = sample_sdf_octree(p, n, depth=6, method=method)
    g = sample_sdf(p, n, resolution=64, method=method)
    check_against_dense(o, g)
    assert_same_mesh(marching_cubes_octree(o), dense_mesh(g))


@pytest.mark.parametrize("depth", [5, 6, 7, 8])
def test_same_mesh_as_dense_bunny(bunny, depth):
    p, n = bunny
    o = sample_sdf_octree(p, n, depth=depth)
    g = sample_sdf(p, n, resolution=2**depth)
    check_structure(o)
    check_against_dense(o, g)
    mo, md = marching_cubes_octree(o), dense_mesh(g)
    assert_same_mesh(mo, md)
    ro, rd = analyze_mesh(mo), analyze_mesh(md)
    for key in ("watertight", "nonmanifold_edges", "nonmanifold_vertices", "components", "boundary_edges", "genus"):
        assert ro[key] == rd[key], key


def test_cost_follows_the_surface(sphere):
    """Nodes per level grow about 4x (the surface), never the 8x of a full subdivision."""
    p, n = sphere
    o = sample_sdf_octree(p, n, depth=7)
    per = o.info["nodes_per_level"]
    ratios = [per[lv + 1] / per[lv] for lv in range(3, 7)]
    assert all(2.5 < r < 6.0 for r in ratios), ratios
    # crossing cells per unit area (in voxels) of a smooth surface: between 1 and sqrt(3)... 3
    area = 4 * np.pi / o.voxel_size**2
    assert area < o.info["crossing_leaves"] < 3 * area


def test_keys_round_trip():
    rng = np.random.default_rng(0)
    c = rng.integers(0, 2**11 + 1, size=(1000, 3))
    np.testing.assert_array_equal(unpack_keys(corner_key(c, 12), 12), c)


def test_leaf_signs_outside_and_inside(sphere):
    p, n = sphere
    o = sample_sdf_octree(p, n, depth=7)
    tree = o.octree
    leaf = tree.is_leaf & (tree.level < tree.depth)
    size = 2.0 ** (tree.depth - tree.level[leaf].astype(np.float64))
    centre = o.origin + o.voxel_size * (tree.coords[leaf] + 0.5) * size[:, None]
    r = np.linalg.norm(centre, axis=1)
    s = o.leaf_sign[leaf]
    assert np.all(s[r < 0.5] <= 0) and np.any(s[r < 0.5] == -1)
    assert np.all(s[r > 1.5] >= 0) and np.any(s[r > 1.5] == 1)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"depth": 2}, "depth must be between"),
        ({"depth": 12}, "depth must be between"),
        ({"depth": 6.0}, "depth must be an integer"),
        ({"depth": 6, "method": "poisson"}, "method must be one of"),
        ({"depth": 6, "band": -1.0}, "band must be a positive"),
        ({"depth": 6, "k": 0}, "k must be a positive integer"),
    ],
)
def test_bad_input(sphere, kwargs, match):
    p, n = sphere
    with pytest.raises(InvalidInputError, match=match):
        sample_sdf_octree(p, n, **kwargs)


def test_bad_extract_input():
    with pytest.raises(InvalidInputError, match="must be an OctreeSDF"):
        marching_cubes_octree(np.zeros((4, 4, 4)))


def test_no_surface(sphere):
    p, n = sphere
    o = sample_sdf_octree(p, n, depth=5)
    empty = OctreeSDF(o.octree, o.corner_keys, o.corner_values, o.key_bits, o.origin, o.voxel_size, o.shape,
                      o.crossing[:0], o.crossing_corners[:0], o.leaf_sign, o.info)
    with pytest.raises(NoSurfaceError, match="no surface"):
        marching_cubes_octree(empty)


# --- hierarchical evaluation: coarse levels first, the finest level only where the surface passes ---


def same_octree(a, b):
    """Same crossing leaves with the same corner values, bit for bit."""
    np.testing.assert_array_equal(a.corner_keys[a.crossing_corners], b.corner_keys[b.crossing_corners])
    np.testing.assert_array_equal(a.corner_values[a.crossing_corners], b.corner_values[b.crossing_corners])
    assert a.octree.nodes_per_level() == b.octree.nodes_per_level()


@pytest.mark.parametrize("start", [4, 5, 6])
def test_hierarchy_same_mesh_bunny(bunny, start):
    """Starting 1-3 levels above the finest on the real scans (noisy: small bubbles at the surface)
    gives the dense grid's mesh, and the octree of the whole band evaluated at the finest level."""
    p, n = bunny
    o = sample_sdf_octree(p, n, depth=7, coarsest_level=start)
    assert o.info["coarsest_level"] == start and len(o.info["evaluated_per_level"]) == 8 - start
    g = sample_sdf(p, n, resolution=128)
    check_structure(o)
    check_against_dense(o, g)
    assert_same_mesh(marching_cubes_octree(o), dense_mesh(g))
    same_octree(o, sample_sdf_octree(p, n, depth=7, coarsest_level=7))


@pytest.mark.parametrize("shape", ["sphere", "torus"])
def test_hierarchy_same_mesh_analytic(request, shape):
    p, n = request.getfixturevalue(shape)
    o = sample_sdf_octree(p, n, depth=8, coarsest_level=5)
    g = sample_sdf(p, n, resolution=256)
    check_against_dense(o, g)
    assert_same_mesh(marching_cubes_octree(o), dense_mesh(g))


def test_finest_evaluation_follows_the_surface(sphere):
    """Points evaluated at the finest level grow towards 4x per level (the surface), while the band's
    points grow towards 8x (it is thicker in voxels at every level).

    Depths 5-8 (depth 9 alone took 29 s of this test's 45): the finest level's growth per level was
    7.0, 5.5, 4.5 (then 4.2 at 9), the band's 7.4, 6.9, 7.1, and finest / band fell 1.8, 1.7, 1.4, 0.87
    (0.49 at 9)."""
    p, n = sphere
    ev, band = [], []
    for d in (5, 6, 7, 8):
        o = sample_sdf_octree(p, n, depth=d, coarsest_level=d - 3)
        ev.append(o.info["finest_evaluated"])
        band.append(o.info["points_evaluated"])
        assert o.info["evaluated_per_level"][-1] == o.info["finest_evaluated"]
    ratios = [ev[i + 1] / ev[i] for i in range(3)]
    band_ratios = [band[i + 1] / band[i] for i in range(3)]
    # coarse depths are too coarse for 4-cell blocks to hug the surface; the growth falls towards 4x
    assert ratios[0] > ratios[1] > ratios[2] > 3.5, ratios
    assert ratios[-1] < 5.0, ratios
    assert all(b > 6.0 for b in band_ratios), band_ratios
    share = [e / b for e, b in zip(ev, band)]
    assert all(x > y for x, y in zip(share, share[1:])) and share[-1] < 1.0, share


@pytest.mark.parametrize("bad", [0, 8, 2.0, True])
def test_bad_coarsest_level(sphere, bad):
    p, n = sphere
    with pytest.raises(InvalidInputError, match="coarsest_level must be an integer"):
        sample_sdf_octree(p, n, depth=7, coarsest_level=bad)
