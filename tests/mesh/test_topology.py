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
