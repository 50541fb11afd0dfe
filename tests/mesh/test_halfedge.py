"""Halfedge structure: invariants, queries against brute force, refusals, face sets, memory."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recon.errors import InvalidInputError
from recon.mesh import Mesh
from recon.mesh.halfedge import (
    HalfedgeMesh,
    from_face_set,
    representation_bytes,
    to_face_set,
    validate_connectivity,
)
from tests.mesh_fixtures import FIXTURES, icosphere, open_cone, torus

BUILDABLE = ["tetrahedron", "cube", "sphere", "torus", "double_torus", "open_cone", "isolated_vertex", "empty"]
REFUSED = {
    "bowtie": r"vertex 0 has 2 boundary fans",
    "tetrahedra_touching": r"vertex 0 has 2 separate fans",
    "flipped_face": r"used twice in the same direction",
    "mobius": r"used twice in the same direction",
    "three_faces_on_edge": r"edge \[0, 1\] has 3 faces",
    "duplicated_face": r"has 3 faces",
    "degenerate_face": r"face 4 \[1, 1, 2\] repeats a vertex",
}


@pytest.mark.parametrize("name", BUILDABLE)
def test_builds_validates_and_gives_back_the_faces(name):
    m = FIXTURES[name]()
    hm = HalfedgeMesh.from_mesh(m)
    validate_connectivity(hm)
    validate_connectivity(m, require_manifold=True)
    assert np.array_equal(hm.faces(), m.faces)
    assert hm.n_edges * 2 == hm.n_halfedges
    assert int(hm.is_boundary_halfedge.sum()) == (8 if name == "open_cone" else 0)


@pytest.mark.parametrize("name, match", sorted(REFUSED.items()))
def test_refuses_what_it_cannot_represent(name, match):
    with pytest.raises(InvalidInputError, match=match):
        HalfedgeMesh.from_mesh(FIXTURES[name]())


@pytest.mark.parametrize("name", ["sphere", "torus", "open_cone", "double_torus"])
def test_queries_match_brute_force(name):
    m = FIXTURES[name]()
    hm = HalfedgeMesh.from_mesh(m)
    f = m.faces
    edges = {frozenset((int(a), int(b))) for t in f for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    for v in range(m.n_vertices):
        ring = hm.vertex_one_ring(v).tolist()
        faces_v = sorted(np.flatnonzero((f == v).any(axis=1)).tolist())
        assert sorted(hm.vertex_faces(v).tolist()) == faces_v
        assert sorted(ring) == sorted({int(w) for t in f[faces_v] for w in t if w != v})
        assert len(hm.vertex_edges(v)) == len(ring)
        # counter-clockwise: consecutive ring vertices (v, r_i, r_i+1) form a face in its winding
        closed = not hm.is_boundary_vertex[v]
        for i in range(len(ring) - (0 if closed else 1)):
            a, b = ring[i], ring[(i + 1) % len(ring)]
            tri = {(v, a, b), (a, b, v), (b, v, a)}
            assert any(tuple(t) in tri for t in f[faces_v].tolist()), (v, ring)
        for fi in faces_v[:2]:
            assert hm.face_vertices(fi).tolist() == f[fi].tolist()
    rng = np.random.default_rng(0)
    for u, w in rng.integers(0, m.n_vertices, size=(300, 2)):
        adj = frozenset((int(u), int(w))) in edges and u != w
        assert hm.are_adjacent(int(u), int(w)) == adj
        ef = hm.edge_faces(int(u), int(w))
        want = [i for i, t in enumerate(f.tolist()) if u in t and w in t] if adj else []
        assert sorted(ef.tolist()) == want
    assert np.array_equal(hm.valences(), np.array([len(hm.vertex_one_ring(v)) for v in range(m.n_vertices)]))


def test_boundary_vertex_ring_starts_and_ends_at_the_gap():
    hm = HalfedgeMesh.from_mesh(open_cone(6))
    ring = hm.vertex_one_ring(1).tolist()  # rim vertex: neighbours apex 0, rim 6 and 2
    assert hm.is_boundary_vertex[1] and not hm.is_boundary_vertex[0]
    assert ring == [2, 0, 6]
    assert hm.he_face[hm.vertex_halfedge[1]] == -1


@pytest.mark.parametrize(
    "field, change, match",
    [
        ("he_next", lambda a: a.__setitem__(0, a[1]), "he_next is not a permutation"),
        ("he_face", lambda a: a.__setitem__(0, (a[0] + 1) % 20), "next"),
        ("vertex_halfedge", lambda a: a.__setitem__(3, a[4]), r"vertex_halfedge\[3\]"),
        ("he_vertex", lambda a: a.__setitem__(0, a[1]), "itself|origin"),
    ],
)
def test_validator_names_the_broken_invariant(field, change, match):
    hm = HalfedgeMesh.from_mesh(icosphere(0))
    arr = getattr(hm, field).copy()
    change(arr)
    broken = HalfedgeMesh(**{**hm.__dict__, field: arr})
    with pytest.raises(InvalidInputError, match="connectivity invariant broken: .*" + match):
        validate_connectivity(broken)


def test_validator_on_a_mesh_refuses_repeated_vertex_and_bad_index():
    with pytest.raises(InvalidInputError, match=r"face 0 \[0, 0, 1\] repeats a vertex"):
        validate_connectivity(Mesh(np.zeros((3, 3)), np.array([[0, 0, 1]])))
    with pytest.raises(InvalidInputError, match="vertex index 9"):
        validate_connectivity(Mesh(np.zeros((3, 3)), np.array([[0, 1, 9]])))
    # a non-manifold mesh is a valid face set unless manifoldness is required
    validate_connectivity(FIXTURES["bowtie"]())
    with pytest.raises(InvalidInputError, match="bowtie"):
        validate_connectivity(FIXTURES["bowtie"](), require_manifold=True)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_face_set_round_trip_welds_exactly(seed):
    rng = np.random.default_rng(seed)
    m = torus(7, 5)
    pf = rng.permutation(m.n_faces)
    soup = to_face_set(Mesh(m.vertices, m.faces[pf]))
    w = from_face_set(soup)
    validate_connectivity(w)
    assert w.n_vertices == m.n_vertices and w.n_faces == m.n_faces
    assert np.array_equal(w.vertices[w.faces], soup)  # same triangles, same corners, same order


def test_face_set_keeps_near_duplicates_apart_and_merges_signed_zero():
    t = np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], [[-0.0, 0, 0], [1, 0, 0], [0, 0, np.nextafter(1.0, 2)]]])
    w = from_face_set(t)
    assert w.n_vertices == 4 and w.faces.tolist() == [[0, 1, 2], [0, 1, 3]]
    with pytest.raises(InvalidInputError, match="face 0 corner 1 is not finite"):
        from_face_set(np.array([[[0.0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]]))


def test_representation_bytes_per_vertex():
    s = icosphere(3)
    hm = HalfedgeMesh.from_mesh(s)
    b = representation_bytes(s.n_vertices, s.n_faces, hm.n_edges)
    per = b["per_vertex"]
    # F ~ 2V, E ~ 3V: 72, 36 and 96 bytes per vertex with 4-byte numbers
    assert per["face_set"] == pytest.approx(72, rel=0.01)
    assert per["indexed_face_set"] == pytest.approx(36, rel=0.01)
    assert per["halfedge"] == pytest.approx(96, rel=0.01)
    assert b["face_set"] == to_face_set(s).astype(np.float32).nbytes
