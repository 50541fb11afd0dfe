"""Trimming unsupported flaps keeps closed parts closed and the mesh a manifold."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from recon.extract.marching_cubes import marching_cubes
from recon.mesh.halfedge import validate_connectivity
from recon.mesh.topology import analyze_mesh
from recon.mesh.trim import split_nonmanifold_vertices, trim_unsupported
from tests import mesh_fixtures


def test_bowtie_vertex_is_split_into_one_per_fan():
    bow = mesh_fixtures.bowtie()
    assert analyze_mesh(bow)["nonmanifold_vertices"] == 1
    fixed, n = split_nonmanifold_vertices(bow)
    assert n == 1 and fixed.n_vertices == bow.n_vertices + 1
    t = analyze_mesh(fixed)
    assert t["nonmanifold_vertices"] == 0 and t["components"] == 2 and t["boundary_loops"] == 2
    np.testing.assert_array_equal(fixed.vertices[fixed.faces], bow.vertices[bow.faces])  # same geometry
    validate_connectivity(fixed, require_manifold=True)


def test_manifold_meshes_are_left_alone():
    for name in ("tetrahedron", "torus", "open_cone"):
        m = getattr(mesh_fixtures, name)()
        out, n = split_nonmanifold_vertices(m)
        assert n == 0 and out is m


def _plane_mesh(n=40):
    """A flat sheet z = 0 over [0, 1]^2 from marching cubes (vertices on a regular lattice)."""
    x = np.linspace(-0.1, 1.1, n)
    zz = np.linspace(-0.2, 0.2, 5)
    vol = np.broadcast_to(zz[None, None, :], (n, n, 5)).copy()
    h = x[1] - x[0]
    return marching_cubes(vol, 0.0, spacing=(h, h, zz[1] - zz[0]), origin=(-0.1, -0.1, -0.2)), h


def test_flap_beyond_the_data_is_removed_and_supported_part_kept():
    sheet, h = _plane_mesh()
    rng = np.random.default_rng(0)
    data = np.column_stack([rng.uniform(-0.1, 0.5, 20000), rng.uniform(-0.1, 1.1, 20000), np.zeros(20000)])
    radius = 2 * h
    trimmed, info = trim_unsupported(sheet, data, radius=radius)
    assert info["faces_removed"] > 0 and info["faces_clipped"] > 0
    x = trimmed.vertices[:, 0]
    edge = data[:, 0].max()
    # the cut follows the support's edge (distance interpolated along the cut edges),
    # not whole faces up to a face width (sqrt(2) h) beyond it
    assert edge + radius - 0.1 * h < x.max() < edge + radius + 0.1 * h
    d = cKDTree(data).query(trimmed.vertices)[0]
    assert d.max() < radius + 0.1 * h
    assert x.min() < -0.1 + 1e-9  # the supported part is untouched, to the sheet's own border
    # what is kept is the sheet up to the cut: area (1.2 wide) to within the cut's zigzag
    kept_area = float(np.linalg.norm(np.cross(*(trimmed.vertices[trimmed.faces[:, 1:]]
                                                 - trimmed.vertices[trimmed.faces[:, :1]]).transpose(1, 0, 2)),
                                     axis=1).sum() / 2)
    assert abs(kept_area - 1.2 * (edge + radius + 0.1)) < 1.2 * 0.1 * h
    t = analyze_mesh(trimmed)
    assert t["nonmanifold_vertices"] == 0 and t["nonmanifold_edges"] == 0 and t["oriented"]
    validate_connectivity(trimmed, require_manifold=True)


def test_closed_mesh_is_never_trimmed():
    g = np.linspace(-1.5, 1.5, 24)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    sphere = marching_cubes(np.sqrt(x**2 + y**2 + z**2) - 1.0, 0.0)
    data = sphere.vertices[sphere.vertices[:, 2] > 0]  # half of it unsupported
    out, info = trim_unsupported(sphere, data, radius=1e-3)
    assert out is sphere and info["faces_removed"] == 0


def test_unsupported_faces_enclosed_by_supported_ones_stay():
    sheet, h = _plane_mesh()
    rng = np.random.default_rng(1)
    data = np.column_stack([rng.uniform(-0.1, 1.1, 30000), rng.uniform(-0.1, 1.1, 30000), np.zeros(30000)])
    hole = np.linalg.norm(data[:, :2] - 0.5, axis=1) < 0.2  # a gap in the data, inside the sheet
    trimmed, info = trim_unsupported(sheet, data[~hole], radius=2 * h)
    assert info["faces_removed"] == 0 and trimmed.n_faces == sheet.n_faces


def _pairs_by_sorting(faces, n_vertices):
    """Reference for the linear-time kernel: sort halfedges by undirected edge."""
    a = faces.reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    key = np.minimum(a, b) * n_vertices + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    k = key[order]
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    counts = np.diff(np.r_[starts, len(k)])
    two = starts[counts == 2]
    h1, h2 = order[two], order[two + 1]
    opposite = a[h1] == b[h2]
    return h1[opposite], h2[opposite]


@pytest.mark.parametrize("name", ["tetrahedron", "torus", "open_cone", "bowtie", "three_faces_on_edge",
                                  "flipped_face", "duplicated_face", "mobius", "degenerate_face"])
def test_interior_pairs_kernel_equals_sorting(name):
    from recon.mesh._kernels import interior_pairs

    m = getattr(mesh_fixtures, name)()
    faces = np.ascontiguousarray(m.faces, dtype=np.int64)
    got = interior_pairs(faces, m.n_vertices)
    want = _pairs_by_sorting(faces, m.n_vertices)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


def test_interior_pairs_kernel_on_a_shuffled_marching_cubes_mesh():
    from recon.mesh._kernels import interior_pairs

    sheet, _ = _plane_mesh()
    rng = np.random.default_rng(3)
    faces = np.ascontiguousarray(sheet.faces[rng.permutation(sheet.n_faces)], dtype=np.int64)
    got = interior_pairs(faces, sheet.n_vertices)
    want = _pairs_by_sorting(faces, sheet.n_vertices)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


def test_small_open_pieces_are_dropped_and_closed_ones_kept():
    from recon.mesh.mesh import Mesh
    from recon.mesh.trim import drop_fragments

    sheet, h = _plane_mesh()  # 1.2 x 1.2, open
    g = np.linspace(-1.5, 1.5, 16)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    ball = marching_cubes(np.sqrt(x**2 + y**2 + z**2) - 1.0, 0.0, spacing=(0.01,) * 3, origin=(3, 3, 3))
    # debris: two loose triangles of the sheet, moved away
    chip = Mesh(sheet.vertices[sheet.faces[:2]].reshape(-1, 3) + 5.0, np.arange(6).reshape(2, 3))
    parts = [sheet, ball, chip]
    offsets = np.cumsum([0] + [p.n_vertices for p in parts[:-1]])
    mesh = Mesh(np.concatenate([p.vertices for p in parts]),
                np.concatenate([p.faces + o for p, o in zip(parts, offsets)]))
    chip_area = 2 * 0.5 * h * h
    out, n_pieces, n_faces = drop_fragments(mesh, min_area=10 * chip_area)
    assert (n_pieces, n_faces) == (2, 2)
    assert out.n_faces == sheet.n_faces + ball.n_faces  # the closed ball (area ~0.001) stays
    t = analyze_mesh(out)
    assert t["components"] == 2 and t["nonmanifold_vertices"] == 0
    # nothing under the threshold, or threshold 0: the mesh itself
    assert drop_fragments(mesh, min_area=0.1 * chip_area)[0] is mesh
    assert drop_fragments(mesh, min_area=0.0)[0] is mesh


def test_trim_reports_the_fragments_it_drops():
    sheet, h = _plane_mesh()
    rng = np.random.default_rng(4)
    data = np.column_stack([rng.uniform(-0.1, 0.5, 20000), rng.uniform(-0.1, 1.1, 20000), np.zeros(20000)])
    lone = np.array([[0.9, 0.5, 0.0]])  # one stray sample beyond the edge: an island once the flap goes
    data = np.concatenate([data, lone])
    kept, info = trim_unsupported(sheet, data, radius=2 * h)
    assert info["fragments_removed"] == 0 and analyze_mesh(kept)["components"] == 2
    cleaned, info = trim_unsupported(sheet, data, radius=2 * h, min_fragment_area=(10 * h) ** 2)
    assert info["fragments_removed"] == 1 and info["fragment_faces_removed"] > 0
    assert analyze_mesh(cleaned)["components"] == 1
    assert np.linalg.norm(cleaned.vertices[:, :2] - lone[0, :2], axis=1).min() > 2 * h


def test_given_distances_cut_alike_when_exact_to_radius_plus_an_edge():
    """The tiled run hands the trim each vertex's sample distance, exact up to radius + 2 voxels and inf
    beyond (its tiles search no farther): the same mesh as the trim's own search."""
    sheet, h = _plane_mesh()
    rng = np.random.default_rng(0)
    data = np.column_stack([rng.uniform(-0.1, 0.5, 20000), rng.uniform(-0.1, 1.1, 20000), np.zeros(20000)])
    radius = 2 * h
    own, info = trim_unsupported(sheet, data, radius=radius)
    d = cKDTree(data).query(sheet.vertices, distance_upper_bound=radius + 2 * h)[0]
    assert np.isinf(d).any() and info["faces_clipped"] > 0
    given, info2 = trim_unsupported(sheet, None, radius=radius, distances=d)
    assert info2 == info
    assert np.array_equal(given.vertices.view(np.uint64), own.vertices.view(np.uint64))
    assert np.array_equal(given.faces, own.faces)
