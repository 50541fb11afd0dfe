"""Topology checks: exact counts on the defect fixtures, invariance, brute force, Open3D / trimesh, the real bunny."""

from __future__ import annotations

from collections import Counter
from functools import lru_cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recon.errors import InvalidInputError
from recon.mesh import Mesh
from recon.mesh.halfedge import validate_connectivity
from recon.mesh.topology import analyze_mesh, check_mesh, cross_check
from tests.mesh_fixtures import EXPECTED, FIXTURES, icosphere, torus


@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_fixture_counts_exact(name):
    mesh = FIXTURES[name]()
    if name != "degenerate_face":  # that one repeats a vertex on purpose
        validate_connectivity(mesh)
    d = analyze_mesh(mesh)
    for key, want in EXPECTED[name].items():
        got = d["where"][key[6:]] if key.startswith("where_") else d[key]
        assert got == want, f"{name}: {key} = {got}, expected {want}"


@lru_cache(maxsize=None)
def _cross_check(name):  # each call starts the peers' child processes: once per fixture
    return cross_check(FIXTURES[name]())


@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_cross_check_has_no_unexplained_disagreement(name):
    c = _cross_check(name)
    for item in c["comparisons"]:
        if not item["agree"]:
            assert "unexplained" not in item["why"], item


@pytest.mark.parametrize("name", ["tetrahedron", "cube", "sphere", "torus", "double_torus", "open_cone", "mobius"])
def test_agrees_with_open3d_and_trimesh_on_clean_fixtures(name):
    c = _cross_check(name)
    bad = [x for x in c["comparisons"] if not x["agree"]]
    assert not bad, bad


def test_real_bunny_against_open3d_and_trimesh(data_file):
    import open3d as o3d
    import trimesh

    from recon.io.mesh import read_mesh

    mesh = read_mesh(data_file("stanford_bunny/reference/bun_zipper_res2.ply"))
    r = check_mesh(mesh)
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces.astype(np.int32)))
    nm = np.sort(np.asarray(m.get_non_manifold_edges(allow_boundary_edges=True)), axis=1)
    assert sorted(map(tuple, nm.tolist())) == sorted(map(tuple, r.nonmanifold_edges.tolist()))
    with_b = np.sort(np.asarray(m.get_non_manifold_edges(allow_boundary_edges=False)), axis=1)
    assert with_b.shape[0] == r.nonmanifold_edges.shape[0] + r.boundary_edges.shape[0]
    assert m.euler_poincare_characteristic() == r.euler + r.unreferenced_vertices.shape[0]
    t = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert t.euler_number == r.euler
    assert not r.watertight and not t.is_watertight
    # the 87 later copies, per trimesh's own grouping of sorted faces
    from trimesh.grouping import group_rows

    groups = group_rows(np.sort(mesh.faces, axis=1))
    assert sum(len(g) - 1 for g in groups) == r.duplicated_faces.shape[0]
    assert set(r.unreferenced_vertices.tolist()) == set(range(mesh.n_vertices)) - set(np.unique(mesh.faces).tolist())


def _brute(faces):
    """Per-edge face counts and directed counts with Python dicts."""
    und, dire = Counter(), Counter()
    for f in faces:
        if len(set(f)) < 3:
            continue
        for k in range(3):
            a, b = int(f[k]), int(f[(k + 1) % 3])
            und[(min(a, b), max(a, b))] += 1
            dire[(a, b)] += 1
    return und, dire


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(*[st.integers(0, 7)] * 3), min_size=0, max_size=25))
def test_edge_counts_match_brute_force_on_random_soups(tris):
    faces = np.array(tris, dtype=np.int64).reshape(-1, 3)
    verts = np.random.default_rng(0).normal(size=(8, 3))
    r = check_mesh(Mesh(verts, faces))
    und, dire = _brute(faces)
    assert r.n_edges == len(und)
    assert r.boundary_edges.shape[0] == sum(1 for c in und.values() if c == 1)
    assert r.nonmanifold_edges.shape[0] == sum(1 for c in und.values() if c > 2)
    inc = {e for (a, b), c in dire.items() if c > 1 for e in [(min(a, b), max(a, b))]}
    assert sorted(map(tuple, r.inconsistent_edges.tolist())) == sorted(inc)
    ref = set(faces.ravel().tolist())
    assert r.unreferenced_vertices.tolist() == [v for v in range(8) if v not in ref]


def _edge_table_by_argsort(faces, n_vertices, valid):
    """The reference: one stable argsort of the halfedges' undirected keys (the table's definition)."""
    src, dst = faces.reshape(-1), faces[:, [1, 2, 0]].reshape(-1)
    hv = np.flatnonzero(np.repeat(valid, 3))
    a, b = src[hv], dst[hv]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    srt = np.argsort(lo * np.int64(max(n_vertices, 1)) + hi, kind="stable")
    order = hv[srt]
    ks = (lo * n_vertices + hi)[srt]
    start = np.ones(ks.shape[0], dtype=bool)
    start[1:] = ks[1:] != ks[:-1]
    first = np.flatnonzero(start)
    he_edge = np.full(src.shape[0], -1, dtype=np.int64)
    he_edge[order] = np.cumsum(start) - 1
    count = np.diff(np.append(first, ks.shape[0]))
    n_forward = np.add.reduceat((a[srt] < b[srt]).astype(np.int64), first) if first.size else np.zeros(0, int)
    edges = np.stack([lo[srt][first], hi[srt][first]], axis=1) if first.size else np.zeros((0, 2), int)
    return edges, count, n_forward, he_edge, order


@pytest.mark.parametrize("case", ["soup", "fan", "torus", "collapsed", "empty"])
def test_edge_table_equals_a_stable_argsort_of_the_halfedges(case):
    """The linear-time kernel (counting sort by the smaller vertex, insertion or merge sort within a
    vertex) gives the table a stable sort by ``lo * V + hi`` gives, array for array."""
    from recon.mesh.topology import build_edge_table, collapsed_faces

    rng = np.random.default_rng(7)
    if case == "soup":  # repeated, flipped and non-manifold edges
        nv, faces = 40, rng.integers(0, 40, size=(2000, 3))
    elif case == "fan":  # one vertex of 300 edges: the merge-sorted bucket, and duplicated faces
        ring = rng.permutation(300)
        faces = np.stack([np.zeros(300, int), ring + 1, np.roll(ring, 1) + 1], axis=1)
        nv, faces = 301, np.concatenate([faces, faces[:40], faces[:20, ::-1]])
    elif case == "torus":
        t = torus(20, 12)
        nv, faces = t.n_vertices, t.faces[rng.permutation(t.n_faces)]
    elif case == "collapsed":
        nv, faces = 10, rng.integers(0, 4, size=(200, 3))
    else:
        nv, faces = 5, np.zeros((0, 3), int)
    faces = faces.astype(np.int64)
    valid = ~collapsed_faces(faces)
    et = build_edge_table(faces, nv, valid)
    want = _edge_table_by_argsort(faces, nv, valid)
    for name, got, ref in zip(("edges", "count", "n_forward", "he_edge", "order"),
                              (et.edges, et.count, et.n_forward, et.he_edge, et.order), want):
        assert got.dtype == np.int64, name
        np.testing.assert_array_equal(got, ref.reshape(got.shape), err_msg=name)
    if case == "fan":
        assert et.count.max() > 2 and np.bincount(et.edges[:, 0]).max() > 32  # the merge-sort path ran


def test_edge_table_refuses_indices_outside_the_vertices():
    from recon.mesh.topology import build_edge_table

    with pytest.raises(InvalidInputError, match=r"face indices must lie in \[0, 3\), found 0\.\.3"):
        build_edge_table(np.array([[0, 1, 3]]), 3)
    with pytest.raises(InvalidInputError, match=r"valid must be \(1,\) bools, one per face, got \(2,\)"):
        build_edge_table(np.array([[0, 1, 2]]), 3, np.ones(2, bool))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_invariant_under_relabelling_and_face_order(seed):
    rng = np.random.default_rng(seed)
    base = torus(8, 6)
    pv = rng.permutation(base.n_vertices)
    pf = rng.permutation(base.n_faces)
    inv = np.empty_like(pv)
    inv[pv] = np.arange(pv.size)
    faces = inv[base.faces][pf]
    faces = np.roll(faces, rng.integers(0, 3), axis=1)  # rotating corners keeps the winding
    a, b = analyze_mesh(base), analyze_mesh(Mesh(base.vertices[pv], faces))
    for k in ("watertight", "n_edges", "euler", "genus", "components", "oriented", "orientable", "volume_sign"):
        assert a[k] == b[k]


def test_several_components_genus_is_summed():
    s, t = icosphere(1), torus(10, 6)
    m = Mesh(np.concatenate([s.vertices, t.vertices + 10]), np.concatenate([s.faces, t.faces + s.n_vertices]))
    d = analyze_mesh(m)
    assert d["components"] == 2 and d["component_genus"] == [0, 1] and d["genus"] == 1 and d["euler"] == 2


def test_inside_out_sphere_has_negative_volume_sign():
    s = icosphere(1)
    d = analyze_mesh(Mesh(s.vertices, s.faces[:, ::-1]))
    assert d["watertight"] and d["volume_sign"] == -1


def test_to_dict_stays_small_on_many_defects():
    rng = np.random.default_rng(1)
    faces = rng.integers(0, 500, size=(3000, 3))
    d = analyze_mesh(Mesh(rng.normal(size=(500, 3)), faces), max_examples=5)
    assert all(len(v) <= 5 for v in d["where"].values())
    assert len(d["component_genus"]) <= 5


def test_self_intersections_through_pymeshlab():
    s = icosphere(1)
    clean = check_mesh(s, self_intersections=True)
    assert clean.self_intersecting_faces.shape[0] == 0 and clean.watertight
    t = s.vertices.copy() + [0.5, 0, 0]
    m = Mesh(np.concatenate([s.vertices, t]), np.concatenate([s.faces, s.faces + s.n_vertices]))
    r = check_mesh(m, self_intersections=True)
    assert r.self_intersecting_faces.shape[0] > 0 and not r.watertight
    assert check_mesh(m).watertight  # two closed spheres; only the intersection test objects


@pytest.mark.parametrize(
    "vertices, faces, match",
    [
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 3]], r"face 0 has vertex index 3, expected 0 <= index < 3"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, -1]], r"face 0 has vertex index -1"),
        ([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]], [[0, 1, 2]], r"vertex 1 is not finite"),
        ([[0, 0, 0], [np.inf, 0, 0], [0, 1, 0]], [[0, 1, 2]], r"vertex 1 is not finite"),
    ],
)
def test_bad_input_is_named(vertices, faces, match):
    with pytest.raises(InvalidInputError, match=match):
        analyze_mesh(Mesh(np.array(vertices, float), np.array(faces)))


@pytest.mark.parametrize("name", ["torus", "bowtie", "tetrahedra_touching", "flipped_face", "three_faces_on_edge",
                                  "duplicated_face", "degenerate_face", "mobius", "open_cone"])
def test_adjacency_kernel_equals_unions_over_edge_lists(name):
    """``adjacency_labels`` (one walk over the sorted halfedges) gives the labels of unions over
    explicit edge lists, as check_mesh built them before: components, orientation, fans."""
    from recon._unionfind import label_components
    from recon.mesh._kernels import adjacency_labels
    from recon.mesh.topology import build_edge_table, collapsed_faces

    m = FIXTURES[name]()
    rng = np.random.default_rng(0)
    faces = np.ascontiguousarray(np.asarray(m.faces, dtype=np.int64)[rng.permutation(m.n_faces)])
    nf = len(faces)
    valid = ~collapsed_faces(faces)
    et = build_edge_table(faces, m.n_vertices, valid)
    o = et.order
    same = et.he_edge[o[1:]] == et.he_edge[o[:-1]]
    h1, h2 = o[:-1][same], o[1:][same]
    f1, f2 = h1 // 3, h2 // 3
    src = faces.reshape(-1)
    want_comp = label_components(nf, f1, f2, valid)
    two = et.count[et.he_edge[h1]] == 2
    g1, g2 = f1[two], f2[two]
    flip = (src[h1[two]] == src[h2[two]]).astype(np.int64)
    want_flip = label_components(2 * nf, np.concatenate([g1, g1 + nf]),
                                 np.concatenate([g2 + flip * nf, g2 + (1 - flip) * nf]), np.ones(2 * nf, bool))
    nxt = lambda h: 3 * (h // 3) + (h % 3 + 1) % 3  # noqa: E731
    lo = et.edges[et.he_edge[h1], 0]
    at1, at2 = src[h1] == lo, src[h2] == lo
    n1, n2 = nxt(h1), nxt(h2)
    want_fan = label_components(3 * nf, np.concatenate([np.where(at1, h1, n1), np.where(at1, n1, h1)]),
                                np.concatenate([np.where(at2, h2, n2), np.where(at2, n2, h2)]), np.repeat(valid, 3))
    n_comp, comp, flips, n_fans, fans = adjacency_labels(faces, valid, o, et.count, True)
    assert n_comp == want_comp[0] and n_fans == want_fan[0]
    np.testing.assert_array_equal(comp, want_comp[1])
    np.testing.assert_array_equal(flips, want_flip[1])
    np.testing.assert_array_equal(fans, want_fan[1])
    # without the orientation walk (check_mesh skips it when every two-face edge is consistent),
    # the other two partitions are the same
    again = adjacency_labels(faces, valid, o, et.count, False)
    assert again[0] == n_comp and again[3] == n_fans and again[2].shape == (0,)
    np.testing.assert_array_equal(again[1], comp)
    np.testing.assert_array_equal(again[4], fans)


def test_check_mesh_scatter_kernels_equal_numpys_fancy_assignment():
    # the fans' vertices and components, and any face of each edge, as numpy's index arrays gave
    # them (check_mesh used those: 90-135 MB of (3F,) temporaries at 1.9M faces)
    from recon.mesh._kernels import adjacency_labels, any_face_of_edges, fan_vertices_and_components
    from recon.mesh.topology import build_edge_table

    rng = np.random.default_rng(8)
    faces = rng.integers(0, 200, (3000, 3)).astype(np.int64)  # a soup: fans, pinches, collapsed faces
    valid = ~((faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0]))
    et = build_edge_table(faces, 200, valid)
    n_comp, face_comp, _, n_fans, corner_fan = adjacency_labels(faces, valid, et.order, et.count, True)
    fan_vertex, fan_comp = np.zeros(n_fans, np.int64), np.zeros(n_fans, np.int64)
    fan_vertices_and_components(faces, valid, corner_fan, face_comp, fan_vertex, fan_comp)
    vc = np.flatnonzero(np.repeat(valid, 3))
    want_v, want_c = np.zeros(n_fans, np.int64), np.zeros(n_fans, np.int64)
    want_v[corner_fan[vc]] = faces.reshape(-1)[vc]
    want_c[corner_fan[vc]] = face_comp[vc // 3]
    np.testing.assert_array_equal(fan_vertex, want_v)
    np.testing.assert_array_equal(fan_comp, want_c)
    edge_face = np.zeros(len(et.edges), np.int64)
    any_face_of_edges(et.order, et.count, edge_face)
    want = np.zeros(len(et.edges), np.int64)
    want[et.he_edge[et.order]] = et.order // 3
    np.testing.assert_array_equal(edge_face, want)


def test_components_numbered_by_first_kept_node_when_the_root_is_not_kept():
    # the tree's number is kept at its root's place while numbering: an unkept root still ends -1
    from recon._unionfind import label_components

    i = np.array([0, 1, 3, 5], np.int64)
    j = np.array([2, 2, 4, 6], np.int64)
    keep = np.array([False, True, True, True, False, False, True, True])
    count, labels = label_components(8, i, j, keep)
    assert count == 4
    np.testing.assert_array_equal(labels, [-1, 0, 0, 1, -1, -1, 2, 3])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_numbering_in_place_equals_the_numbering_with_every_node_kept(seed):
    from numba import njit

    from recon._unionfind import _numbered, _union, numbered_in_place

    @njit
    def unions(parent, pairs):
        for e in range(pairs.shape[0]):
            _union(parent, pairs[e, 0], pairs[e, 1])

    rng = np.random.default_rng(seed)
    n = 3000
    parent = np.arange(n)
    unions(parent, rng.integers(0, n, (1000 * (seed + 1), 2)))  # few to many trees
    want = _numbered(parent.copy(), np.ones(n, np.bool_))
    got = numbered_in_place(parent)
    assert got[0] == want[0] > 1
    np.testing.assert_array_equal(got[1], want[1])


@pytest.mark.parametrize("big_ids", [False, True])
def test_duplicated_faces_are_the_later_copies_of_each_vertex_set(big_ids):
    """Duplicates found in the edges' runs of the sorted halfedges are those a sort of every face's
    vertex set finds: copies in either orientation, triples and more of one face, a copy beside a
    non-manifold fan, collapsed faces left out (vertex numbers below and above 2**21)."""
    from recon.mesh.mesh import Mesh

    rng = np.random.default_rng(17)
    n_v = 3000
    faces = np.array([rng.choice(n_v, 3, replace=False) for _ in range(4000)])
    picks = rng.integers(0, len(faces), 300)
    copies = faces[picks][:, [0, 2, 1]].copy()  # flipped copies
    copies[::2] = faces[picks[::2]]  # and plain ones
    fan = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4], [1, 0, 3]])  # an edge of four faces, one a copy
    faces = np.concatenate([faces, copies, faces[picks[:40]], fan, [[5, 5, 6], [5, 6, 5]]])
    faces = faces[rng.permutation(len(faces))]
    if big_ids:
        faces = faces + 2**21
        n_v += 2**21
    verts = rng.random((n_v, 3))
    r = check_mesh(Mesh(verts, faces))
    key = np.sort(faces, axis=1)
    valid = (key[:, 0] != key[:, 1]) & (key[:, 1] != key[:, 2])
    seen, want = set(), []
    for f in range(len(faces)):
        if valid[f]:
            k = tuple(key[f])
            if k in seen:
                want.append(f)
            seen.add(k)
    np.testing.assert_array_equal(r.duplicated_faces, want)
    assert len(want) >= 300


def test_check_mesh_reads_strided_vertices_as_their_contiguous_copy():
    # the centroid and extent come from the vertices themselves where every one is used: a strided
    # (Fortran-order) array must give the report of its C-order copy, the signed volume bit for bit
    from recon.mesh.topology import analyze_mesh

    m = FIXTURES["torus"]()
    strided = Mesh(np.asfortranarray(m.vertices, dtype=np.float64), m.faces)
    assert not strided.vertices.flags.c_contiguous
    a = analyze_mesh(strided)
    b = analyze_mesh(Mesh(np.ascontiguousarray(m.vertices, dtype=np.float64), m.faces))
    assert a == b and a["signed_volume"] == b["signed_volume"]
