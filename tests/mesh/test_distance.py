"""Distances against a brute-force point-to-triangle reference and analytic spheres."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from recon.errors import InvalidInputError
from recon.mesh.distance import (
    bounding_box_diagonal,
    points_to_mesh_distance,
    sample_mesh_surface,
    two_sided_distance,
    unsigned_distance,
)
from recon.mesh.mesh import Mesh


def _brute_force_distance(points: np.ndarray, mesh: Mesh) -> np.ndarray:
    """Exact distance by the closest point of every triangle (Ericson, Real-Time Collision Detection 5.1.5).

    Written independently of the BVH under test: the closest point of a triangle is in its
    interior (projection with non-negative barycentrics) or on one of its three edges
    (clamped segment projection); take the minimum of the four candidates.
    """
    p = points[:, None, :]  # (N, 1, 3)
    a = mesh.vertices[mesh.faces[:, 0]][None]  # (1, F, 3)
    b = mesh.vertices[mesh.faces[:, 1]][None]
    c = mesh.vertices[mesh.faces[:, 2]][None]

    def seg(p, u, w):
        d = w - u
        t = np.clip(np.sum((p - u) * d, axis=-1) / np.sum(d * d, axis=-1), 0.0, 1.0)
        return np.linalg.norm(p - (u + t[..., None] * d), axis=-1)

    n = np.cross(b - a, c - a)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    dist_plane = np.sum((p - a) * n, axis=-1)
    q = p - dist_plane[..., None] * n
    # barycentric coordinates of the projection
    v0, v1, v2 = b - a, c - a, q - a
    d00, d01, d11 = np.sum(v0 * v0, -1), np.sum(v0 * v1, -1), np.sum(v1 * v1, -1)
    d20, d21 = np.sum(v2 * v0, -1), np.sum(v2 * v1, -1)
    den = d00 * d11 - d01 * d01
    bv = (d11 * d20 - d01 * d21) / den
    bw = (d00 * d21 - d01 * d20) / den
    inside = (bv >= 0) & (bw >= 0) & (bv + bw <= 1)
    interior = np.where(inside, np.abs(dist_plane), np.inf)
    best = np.minimum.reduce([interior, seg(p, a, b), seg(p, b, c), seg(p, c, a)])
    return best.min(axis=1)


def _icosphere(subdivisions: int, radius: float = 1.0) -> Mesh:
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Mesh(np.asarray(s.vertices, dtype=np.float64), np.asarray(s.faces, dtype=np.int64))


def test_unsigned_distance_matches_brute_force_on_a_sphere():
    mesh = _icosphere(2)
    rng = np.random.default_rng(3)
    # points inside, outside and on the surface, including near vertices and edges
    pts = np.concatenate([rng.normal(size=(300, 3)) * 0.8, rng.normal(size=(100, 3)) * 3.0, mesh.vertices[:50] * 1.001])
    ours = unsigned_distance(pts, mesh)
    ref = _brute_force_distance(pts, mesh)
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=2e-6)


def test_unsigned_distance_single_triangle_regions():
    tri = Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    pts = np.array(
        [
            [0.2, 0.2, 0.5],  # above the interior: the height
            [-1.0, -1.0, 0.0],  # vertex region of (0, 0, 0)
            [0.5, -2.0, 0.0],  # edge region of the x edge
            [1.0, 1.0, 0.0],  # beyond the hypotenuse
        ]
    )
    expected = np.array([0.5, np.sqrt(2.0), 2.0, np.sqrt(0.5)])
    np.testing.assert_allclose(unsigned_distance(pts, tri), expected, rtol=1e-6)


def test_far_from_origin_keeps_precision():
    """A scan in UTM-like coordinates: the float32 BVH must not lose the small distances."""
    mesh = _icosphere(3)
    rng = np.random.default_rng(0)
    pts = sample_mesh_surface(mesh, 2000, seed=1) + rng.normal(scale=1e-3, size=(2000, 3))
    near = unsigned_distance(pts, mesh)
    offset = np.array([5.0e5, 4.2e6, 300.0])
    far = unsigned_distance(pts + offset, Mesh(mesh.vertices + offset, mesh.faces))
    # float64 coordinates at 4e6 carry ~1e-9 absolute error; float32 about 0 carries ~1e-7
    np.testing.assert_allclose(far, near, atol=5e-6)


def test_samples_lie_on_the_surface_and_are_area_uniform():
    # two triangles of areas 1/2 and 9/2 side by side: samples split 1:9
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [5, 0, 0], [2, 3, 0]])
    mesh = Mesh(v, np.array([[0, 1, 2], [3, 4, 5]]))
    s = sample_mesh_surface(mesh, 20000, seed=7)
    assert s.shape == (20000, 3)
    assert np.abs(s[:, 2]).max() == 0.0
    frac_small = np.mean(s[:, 0] < 1.5)
    assert abs(frac_small - 0.1) < 4 * np.sqrt(0.1 * 0.9 / 20000)
    # uniform inside a triangle: the mean is its centroid
    big = s[s[:, 0] >= 1.5]
    np.testing.assert_allclose(big.mean(axis=0), v[3:].mean(axis=0), atol=0.03)
    assert unsigned_distance(s, mesh).max() < 1e-6
    np.testing.assert_array_equal(s, sample_mesh_surface(mesh, 20000, seed=7))


def test_concentric_spheres_distance_is_the_radius_gap():
    inner = _icosphere(4, 1.0)
    outer = _icosphere(4, 1.1)
    r = two_sided_distance(inner, outer, n_samples=20000)
    # faces sit inside the sphere by at most the sagitta (~1e-3 at this subdivision), scaled by radius
    assert r["mean"] == pytest.approx(0.1, abs=2e-3)
    assert r["a_to_b"]["mean"] == pytest.approx(0.1, abs=2e-3)
    assert r["b_to_a"]["mean"] == pytest.approx(0.1, abs=2e-3)
    assert r["mean"] <= r["p99"] <= r["hausdorff"] <= 0.1 + 3e-3
    assert r["diagonal"] == pytest.approx(bounding_box_diagonal(outer.vertices))
    assert r["hausdorff_rel"] == pytest.approx(r["hausdorff"] / r["diagonal"])
    assert r["n"] == 40000


def test_two_sided_catches_a_missing_part_one_side_does_not():
    """A hemisphere is close to the sphere one way and far from it the other."""
    sphere = _icosphere(3)
    keep = sphere.vertices[sphere.faces].mean(axis=1)[:, 2] > 0
    used = np.unique(sphere.faces[keep])
    remap = -np.ones(len(sphere.vertices), dtype=np.int64)
    remap[used] = np.arange(len(used))
    half = Mesh(sphere.vertices[used], remap[sphere.faces[keep]])
    r = two_sided_distance(half, sphere, n_samples=20000)
    assert r["a_to_b"]["hausdorff"] < 1e-6
    assert r["b_to_a"]["hausdorff"] > 0.9  # the south pole is ~1 from the hemisphere's rim
    assert r["hausdorff"] == r["b_to_a"]["hausdorff"]


def test_self_distance_is_zero_and_points_summary():
    mesh = _icosphere(3)
    assert two_sided_distance(mesh, mesh, n_samples=5000)["hausdorff"] < 1e-6
    pts = mesh.vertices * 1.05
    r = points_to_mesh_distance(pts, mesh)
    assert r["hausdorff"] == pytest.approx(0.05, rel=1e-3)  # vertices lie on the sphere: exact
    assert r["diagonal"] == pytest.approx(bounding_box_diagonal(pts))
    assert r["n"] == len(pts)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda m: unsigned_distance(np.zeros((3, 2)), m), r"\(N, 3\).*got shape \(3, 2\)"),
        (lambda m: unsigned_distance(np.full((2, 3), np.nan), m), "2 points are not finite"),
        (lambda m: unsigned_distance(np.zeros((0, 3)), m), "no points"),
        (lambda m: unsigned_distance(np.zeros((1, 3)), Mesh(np.zeros((0, 3)), np.zeros((0, 3), int))), "no faces"),
        (lambda m: sample_mesh_surface(m, 0), "at least 1, got 0"),
        (lambda m: sample_mesh_surface(Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]])), 5), "zero total area"),
        (lambda m: two_sided_distance(m, Mesh(m.vertices, m.faces + 1000)), r"mesh_b: face indices"),
        (lambda m: two_sided_distance(m.vertices, m), "expected a recon.mesh.Mesh, got ndarray"),
    ],
)
def test_bad_input_is_refused(call, match):
    with pytest.raises(InvalidInputError, match=match):
        call(_icosphere(1))


def test_local_distance_is_exact_given_a_bound():
    from recon.mesh.distance import local_distance
    from scipy.spatial import cKDTree

    sphere = _icosphere(3)
    rng = np.random.default_rng(7)
    pts = rng.normal(size=(300, 3))
    pts *= (rng.uniform(0.7, 1.3, 300) / np.linalg.norm(pts, axis=1))[:, None]
    bound = cKDTree(sphere.vertices).query(pts)[0]  # the nearest vertex bounds the distance
    np.testing.assert_allclose(local_distance(pts, sphere, bound), _brute_force_distance(pts, sphere),
                               rtol=0, atol=1e-12)
    # and it agrees with the BVH
    np.testing.assert_allclose(local_distance(pts, sphere, bound), unsigned_distance(pts, sphere), atol=1e-6)
