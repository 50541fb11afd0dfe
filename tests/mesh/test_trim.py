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
    from recon.mesh._kernels import interior_pairs_into
    from recon.mesh.trim import _interior_pairs as interior_pairs

    m = getattr(mesh_fixtures, name)()
    faces = np.ascontiguousarray(m.faces, dtype=np.int64)
    got = interior_pairs(faces, m.n_vertices)
    want = _pairs_by_sorting(faces, m.n_vertices)
    assert got[0].dtype == np.int32  # 3F fits int32
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    # the int64 buffers (3F past int32) give the same pairs
    n_h = 3 * len(faces)
    h1, h2 = np.full(n_h // 2, -7, np.int64), np.full(n_h // 2, -7, np.int64)
    k = interior_pairs_into(faces, m.n_vertices, np.empty(n_h, np.int64), np.empty(n_h, np.int64), h1, h2)
    np.testing.assert_array_equal(h1[:k], want[0])
    np.testing.assert_array_equal(h2[:k], want[1])


def test_interior_pairs_kernel_on_a_shuffled_marching_cubes_mesh():
    from recon.mesh.trim import _interior_pairs as interior_pairs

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


def _whole_mesh_trim(mesh, distances, radius, min_fragment_area):
    """The trim as it was written before it looked only at the faces with an unsupported corner:
    every decision on the whole mesh, numpy's cross and norm for the areas, components from
    explicit edge lists.  The reference :func:`trim_unsupported` must equal bit for bit."""
    from recon._unionfind import label_components
    from recon.mesh.trim import _interior_pairs as interior_pairs
    from recon.mesh.mesh import Mesh

    def pairs_of(f, n):
        return interior_pairs(np.ascontiguousarray(f, dtype=np.int64), n)

    def areas(v, f):
        return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)

    def drop_open(m):
        f = np.asarray(m.faces, dtype=np.int64)
        h1, h2 = pairs_of(f, m.n_vertices)
        a, b = f.reshape(-1), f[:, [1, 2, 0]].reshape(-1)
        _, lab = label_components(m.n_vertices, a, b, np.ones(m.n_vertices, dtype=bool))
        fl = lab[f[:, 0]]
        paired = np.zeros(3 * len(f), dtype=bool)
        paired[h1] = paired[h2] = True
        is_open = np.zeros(fl.max() + 1, dtype=bool)
        is_open[fl[np.flatnonzero(~paired) // 3]] = True
        area = np.bincount(fl, weights=areas(np.asarray(m.vertices, dtype=np.float64), f), minlength=len(is_open))
        drop = (is_open & (area < min_fragment_area))[fl]
        if not min_fragment_area > 0 or not drop.any():
            return m
        kept = f[~drop]
        used = np.zeros(m.n_vertices, dtype=bool)
        used[kept.reshape(-1)] = True
        return Mesh(np.asarray(m.vertices)[used], (np.cumsum(used) - 1)[kept])

    faces = np.asarray(mesh.faces, dtype=np.int64)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    n_v = len(v)
    a, b = faces.reshape(-1), faces[:, [1, 2, 0]].reshape(-1)
    h1, h2 = pairs_of(faces, n_v)
    paired = np.zeros(3 * len(faces), dtype=bool)
    paired[h1] = paired[h2] = True
    if paired.all():
        return mesh
    excess = np.asarray(distances, dtype=np.float64) - radius
    out = excess > 0
    boundary = np.zeros(n_v, dtype=bool)
    boundary[a[~paired]] = True
    seed = boundary & out
    if not seed.any():
        return drop_open(mesh)
    both = out[a] & out[b]
    _, label = label_components(n_v, a[both], b[both], np.ones(n_v, dtype=bool))
    flap = np.isin(label, np.unique(label[seed])) & out
    in_flap = flap[faces]
    n_in = in_flap.sum(axis=1)
    pieces = [faces[n_in == 0]]
    cut = np.flatnonzero((n_in == 1) | (n_in == 2))
    cf, cin = faces[cut], in_flap[cut]
    odd = np.where(cin.sum(axis=1) == 1, np.argmax(cin, axis=1), np.argmin(cin, axis=1))
    f = np.take_along_axis(cf, (odd[:, None] + np.arange(3)[None, :]) % 3, axis=1)
    one_out = cin.sum(axis=1) == 1
    keys, inv = np.unique(np.concatenate([np.sort(f[:, [0, 1]], axis=1), np.sort(f[:, [2, 0]], axis=1)]),
                          axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    lo, hi = keys[:, 0], keys[:, 1]
    p_out, p_in = np.where(flap[lo], lo, hi), np.where(flap[lo], hi, lo)
    t = np.clip(excess[p_out] / (excess[p_out] - excess[p_in]), 0.0, 0.99)[:, None]
    new_v = v[p_out] + t * (v[p_in] - v[p_out])
    x01, x20 = n_v + inv[: len(f)], n_v + inv[len(f):]
    q, r = one_out, ~one_out
    pieces += [np.column_stack([x01[q], f[q, 1], f[q, 2]]), np.column_stack([x01[q], f[q, 2], x20[q]]),
               np.column_stack([f[r, 0], x01[r], x20[r]])]
    kept = np.concatenate(pieces)
    all_v = np.concatenate([v, new_v])
    used = np.zeros(len(all_v), dtype=bool)
    used[kept.reshape(-1)] = True
    trimmed = Mesh(all_v[used], (np.cumsum(used) - 1)[kept])
    # the fans, from explicit corner edges (the split is a safeguard: a manifold input needs none)
    tf = np.asarray(trimmed.faces, dtype=np.int64)
    g1, g2 = pairs_of(tf, trimmed.n_vertices)
    nxt = lambda h: h - h % 3 + (h % 3 + 1) % 3  # noqa: E731
    _, fan = label_components(3 * len(tf), np.concatenate([g1, nxt(g1)]), np.concatenate([nxt(g2), g2]),
                              np.ones(3 * len(tf), dtype=bool))
    fan_vertex = np.zeros(fan.max() + 1, dtype=np.int64)
    fan_vertex[fan] = tf.reshape(-1)
    assert np.bincount(fan_vertex).max() <= 1, "the reference covers inputs that need no split"
    return drop_open(trimmed)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_trim_equals_the_whole_mesh_algorithm(seed):
    """Cut decided on the faces with an unsupported corner only, kernels for the fans, the pieces
    and the areas: the same mesh as every decision taken on the whole mesh (a scan patch with a
    ragged edge, stray samples that leave islands, and a closed ball that is never touched)."""
    from recon.mesh.mesh import Mesh

    sheet, h = _plane_mesh()
    g = np.linspace(-1.5, 1.5, 16)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    ball = marching_cubes(np.sqrt(x**2 + y**2 + z**2) - 1.0, 0.0, spacing=(0.05,) * 3, origin=(3, 3, 3))
    mesh = Mesh(np.concatenate([sheet.vertices, ball.vertices]),
                np.concatenate([sheet.faces, ball.faces + sheet.n_vertices]))
    rng = np.random.default_rng(seed)
    n = 20000
    ragged = 0.4 + 0.1 * np.sin(7 * rng.uniform(0, 1, n))
    data = np.column_stack([rng.uniform(-0.1, 1.1, n) * ragged, rng.uniform(-0.1, 1.1, n), np.zeros(n)])
    strays = np.column_stack([rng.uniform(0.7, 1.1, 6), rng.uniform(-0.1, 1.1, 6), np.zeros(6)])
    data = np.concatenate([data, strays])
    d = cKDTree(data).query(mesh.vertices)[0]
    d[sheet.n_vertices:] = np.inf  # the ball: unsupported everywhere, closed, so kept whole
    for mfa in (0.0, (10 * h) ** 2):
        got, info = trim_unsupported(mesh, None, 2 * h, distances=d, min_fragment_area=mfa)
        want = _whole_mesh_trim(mesh, d, 2 * h, mfa)
        assert info["faces_clipped"] > 0 and info["vertices_split"] == 0
        assert (info["fragments_removed"] > 0) == (mfa > 0)
        np.testing.assert_array_equal(got.vertices, want.vertices)
        np.testing.assert_array_equal(got.faces, want.faces)


def test_mesh_kernels_equal_the_numpy_they_replace():
    from recon._unionfind import label_components
    from recon.mesh._kernels import face_areas, label_corner_fans, label_face_pieces
    from recon.mesh.trim import _interior_pairs as interior_pairs

    sheet, _ = _plane_mesh()
    rng = np.random.default_rng(5)
    v = sheet.vertices * rng.uniform(0.5, 2.0, 3) + rng.normal(0, 1e-3, sheet.vertices.shape)
    f = np.ascontiguousarray(sheet.faces[rng.permutation(sheet.n_faces)], dtype=np.int64)
    want = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    np.testing.assert_array_equal(face_areas(v, f), want)  # bit for bit
    # two pieces: the sheet cut in two by dropping a band of faces
    cx = v[f].mean(axis=1)[:, 0]
    f2 = f[np.abs(cx - np.median(cx)) > 0.05]
    n_v = len(v)
    want = label_components(n_v, f2.reshape(-1), f2[:, [1, 2, 0]].reshape(-1), np.ones(n_v, dtype=bool))
    got = label_face_pieces(f2, n_v)
    assert got[0] == want[0] >= 2
    np.testing.assert_array_equal(got[1], want[1])
    h1, h2 = interior_pairs(f2, n_v)
    nxt = lambda h: h - h % 3 + (h % 3 + 1) % 3  # noqa: E731
    want = label_components(3 * len(f2), np.concatenate([h1, nxt(h1)]), np.concatenate([nxt(h2), h2]),
                            np.ones(3 * len(f2), dtype=bool))
    for ix in (np.int32, np.int64):  # int32 corners where 3F fits, else int64: the same fans
        got = label_corner_fans(h1.astype(ix), h2.astype(ix), np.arange(3 * len(f2), dtype=ix))
        assert got[0] == want[0]
        np.testing.assert_array_equal(got[1], want[1])
