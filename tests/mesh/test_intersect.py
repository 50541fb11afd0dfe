"""recon.mesh.intersect: exact self-intersection pairs, no false positives on neighbours."""

from __future__ import annotations

import numpy as np
import pytest

from recon.errors import InvalidInputError
from recon.mesh.intersect import default_tol, intersecting_faces, self_intersections, triangles_intersect
from recon.mesh.mesh import Mesh
from recon.mesh.topology import check_mesh
from tests.mesh_fixtures import cube, icosphere, tetrahedron, torus


def midpoint_subdivide(mesh: Mesh, times: int = 1) -> Mesh:
    """Split every face into 4 at its edge midpoints (flat: the new vertices stay in the face's plane)."""
    v, f = mesh.vertices, mesh.faces
    for _ in range(times):
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        ue, inv = np.unique(e, axis=0, return_inverse=True)
        m = inv.reshape(3, -1).T + len(v)
        v = np.concatenate([v, 0.5 * (v[ue[:, 0]] + v[ue[:, 1]])])
        a, b, c = f.T
        m01, m12, m20 = m.T
        f = np.concatenate([np.stack(x, axis=1) for x in
                            ((a, m01, m20), (b, m12, m01), (c, m20, m12), (m01, m12, m20))])
    return Mesh(v, f)


def rotation(seed: int = 3) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.diag(r))


def brute_force(mesh: Mesh) -> np.ndarray:
    tol = default_tol(mesh.vertices)
    tri = mesh.vertices[mesh.faces]
    out = [(i, j) for i in range(len(tri)) for j in range(i + 1, len(tri))
           if triangles_intersect(tri[i], tri[j], tol=tol)]
    return np.array(out, dtype=np.int64).reshape(-1, 2)


T = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float64)


def test_regression_false_self_intersection_coplanar_neighbours():
    # a rotated cube subdivided twice by midpoints: 192 faces, many coplanar neighbours sharing one
    # vertex or one edge, coplanar only up to rounding after the rotation; pymeshlab flagged 2 faces
    c = cube()
    m = midpoint_subdivide(Mesh((c.vertices - 0.5) @ rotation().T * 3.7 + 11.0, c.faces), 2)
    assert m.n_faces == 192
    assert self_intersections(m.vertices, m.faces).shape == (0, 2)
    rep = check_mesh(m, self_intersections=True)
    assert rep.self_intersecting_faces.shape == (0,) and rep.watertight
    s = icosphere(3)
    s = Mesh(s.vertices @ rotation(5).T, s.faces)
    assert midpoint_subdivide(s, 1).n_faces == 5120
    assert self_intersections(*(lambda x: (x.vertices, x.faces))(midpoint_subdivide(s, 1))).shape == (0, 2)


def test_interpenetrating_tetrahedra_give_the_crossing_pairs():
    a = tetrahedron()  # faces: z=0, y=0, x=0, x+y+z=1 (face 3)
    v = np.concatenate([a.vertices, a.vertices + 0.2])
    f = np.concatenate([a.faces, a.faces + 4])
    # the shifted copy's corner (0.2, 0.2, 0.2) is inside the first: its three faces at that corner
    # (4, 5, 6) cross the first's slanted face (3); nothing else meets
    pairs = self_intersections(v, f)
    assert pairs.tolist() == [[3, 4], [3, 5], [3, 6]]
    assert intersecting_faces(pairs).tolist() == [3, 4, 5, 6]
    assert np.array_equal(pairs, brute_force(Mesh(v, f)))
    rep = check_mesh(Mesh(v, f), self_intersections=True)
    assert rep.self_intersecting_faces.tolist() == [3, 4, 5, 6] and not rep.watertight


def test_folded_strip_gives_the_right_pairs():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.3, 0.3, -0.5], [0.2, 0.2, 0.5]], dtype=np.float64)
    # face 0 flat; face 1 on 0's edge (1, 2), bent down (meets 0 only along it); face 2 on 1's edge
    # (1, 3), folded back up through face 0: shares only vertex 1 with it and crosses it at (.25, .25, 0)
    f = np.array([[0, 1, 2], [2, 1, 3], [1, 4, 3]])
    assert self_intersections(v, f).tolist() == [[0, 2]]
    # folded flat over its edge: coplanar, third corners on the same side -> overlapping
    v2 = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.3, 0.3, 0]], dtype=np.float64)
    assert self_intersections(v2, np.array([[0, 1, 2], [2, 1, 3]])).tolist() == [[0, 1]]
    # the same strip unfolded: coplanar, opposite sides -> no pair
    v2[3] = [1, 1, 0]
    assert self_intersections(v2, np.array([[0, 1, 2], [2, 1, 3]])).shape == (0, 2)
    # folded nearly flat (the third corner 1e-6 above the plane): meets only along the edge
    v2[3] = [0.3, 0.3, 1e-6]
    assert self_intersections(v2, np.array([[0, 1, 2], [2, 1, 3]])).shape == (0, 2)


def test_sliver_pair_1e6_apart_does_not_count():
    b = T + [0.1, 0.1, 1e-6]
    assert not triangles_intersect(T, b)
    # tilted so that it passes 1e-6 beside an edge of the other
    c = np.array([[0.5, -1e-6, -1], [0.5, -1e-6, 1], [0.5, -1, 0]])
    assert not triangles_intersect(T, c)
    # sharing a vertex, 1e-6 off the plane at its far corners
    d = np.array([[0, 0, 0], [0.6, 0.6, 1e-6], [-0.2, 0.9, 1e-6]])
    assert not triangles_intersect(T, d)
    v = np.concatenate([T, b])
    assert self_intersections(v, np.array([[0, 1, 2], [3, 4, 5]])).shape == (0, 2)
    # but a crossing 1e-6 deep does count
    e = np.array([[0.2, 0.2, -1e-6], [0.2, 0.2, 1], [0.3, 0.2, 1]])
    assert triangles_intersect(T, e)


def test_pair_rules():
    # crossing through the interior
    assert triangles_intersect(T, [[0.2, 0.2, -1], [0.2, 0.2, 1], [2, 2, 0.5]])
    # touching at a point, and edge on edge (a T-junction on a crease): not counted
    assert not triangles_intersect(T, [[0.2, 0.2, 0], [0.2, 0.2, 1], [0.3, 0.2, 1]])
    assert not triangles_intersect(T, [[0.2, 0.0, 0], [0.6, 0.0, 0], [0.3, -0.5, 1]])
    # standing on the interior along an edge: counted
    assert triangles_intersect(T, [[0.2, 0.2, 0], [0.5, 0.2, 0], [0.3, 0.2, 1]])
    # coplanar: overlapping, disjoint, inscribed, coincident with other corners
    assert triangles_intersect(T, T + [0.2, 0.2, 0])
    assert not triangles_intersect(T, T + [2, 0, 0])
    assert triangles_intersect(T, [[0.5, 0, 0], [0.5, 0.5, 0], [0, 0.5, 0]])
    assert not triangles_intersect(T, [[1, 0, 0], [2, 0, 0], [1, 1, 0]])  # shares a corner, beside
    # shared vertex, crossing beyond it / opening away from it
    assert triangles_intersect(T, [[0, 0, 0], [0.5, 0.2, -0.5], [0.5, 0.2, 0.5]])
    assert not triangles_intersect(T, [[0, 0, 0], [-0.5, -0.2, -0.5], [-0.5, -0.2, 0.5]])
    # shared edge, not coplanar; the same face twice; a degenerate face
    assert not triangles_intersect(T, [[1, 0, 0], [0, 1, 0], [0.2, 0.2, 0.7]])
    assert not triangles_intersect(T, T[[1, 2, 0]])
    assert not triangles_intersect(T, [[0.2, 0.2, -1], [0.2, 0.2, 1], [0.2, 0.2, 0]])
    with pytest.raises(InvalidInputError):
        triangles_intersect(T, np.zeros((2, 3)))
    with pytest.raises(InvalidInputError):
        triangles_intersect(T, T, tol=-1.0)


def test_grid_agrees_with_all_pairs_and_is_order_independent():
    rng = np.random.default_rng(7)
    centers = rng.uniform(0, 4, size=(150, 1, 3))
    tri = centers + rng.normal(scale=0.4, size=(150, 3, 3))
    tri[:5] *= 3.0  # a few large ones across many cells
    v = tri.reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    pairs = self_intersections(v, f)
    assert len(pairs) > 20
    assert np.array_equal(pairs, brute_force(Mesh(v, f)))
    perm = rng.permutation(len(f))
    p2 = perm[self_intersections(v, f[perm])]  # back to the original face numbers
    p2 = np.sort(p2, axis=1)
    p2 = p2[np.lexsort((p2[:, 1], p2[:, 0]))]
    assert np.array_equal(p2, pairs)


def test_closed_meshes_have_none_and_welding_does_not_matter():
    for m in (torus(), icosphere(4)):
        assert self_intersections(m.vertices, m.faces).shape == (0, 2)
        soup = m.vertices[m.faces].reshape(-1, 3)  # unwelded: corners shared by coordinates
        assert self_intersections(soup, np.arange(len(soup)).reshape(-1, 3)).shape == (0, 2)


def test_bad_input_is_refused():
    with pytest.raises(InvalidInputError):
        self_intersections(np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    with pytest.raises(InvalidInputError):
        self_intersections(T, np.array([[0, 1, 3]]))
    with pytest.raises(InvalidInputError):
        self_intersections(np.zeros((3, 2)), np.array([[0, 1, 2]]))
    assert self_intersections(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)).shape == (0, 2)


def test_regression_false_self_intersection_snapped_sliver():
    # two pairs of neighbours from a 1.5M-face marching-cubes sphere (grid 505^3, r = 0.8), each a
    # near-coplanar sliver sharing one corner with its neighbour; exactly, one of each pair lies on
    # one side of the other's plane (its corners 1.5e-9 and 2.3e-9 off it), so they meet only at the
    # shared corner.  Snapping those corners onto the plane (the old 1e-9 relative tolerance) made
    # them cross.
    pairs = [
        ([[-0.47619047619047805, -0.46061692285702216, -0.4484126984127004],
          [-0.47619047619047805, -0.4642857142857162, -0.4446132743037783],
          [-0.480158730158732, -0.46031746031746223, -0.44447199543525673]],
         [[-0.4763481128793601, -0.4642857142857162, -0.4444444444444464],
          [-0.480158730158732, -0.46034406665530203, -0.4444444444444464],
          [-0.480158730158732, -0.46031746031746223, -0.44447199543525673]]),
        ([[-0.45634159249104733, -0.5436507936507953, -0.3690476190476213],
          [-0.4523809523809543, -0.5469498609537623, -0.3690476190476213],
          [-0.4563492063492083, -0.5436507936507953, -0.36903819176497]],
         [[-0.4523809523809543, -0.5476190476190492, -0.36805232955149325],
          [-0.45478334209679316, -0.5476190476190492, -0.36507936507936734],
          [-0.4563492063492083, -0.5436507936507953, -0.36903819176497]]),
    ]
    tol = 1e-12 * 2 * 3**0.5  # the default on that mesh (its box is [-0.8, 0.8]^3, about)
    for a, b in pairs:
        assert not triangles_intersect(a, b, tol=tol)
        assert not triangles_intersect(b, a, tol=tol)
        v = np.array(a + b)
        assert self_intersections(v, np.array([[0, 1, 2], [3, 4, 5]])).shape == (0, 2)
