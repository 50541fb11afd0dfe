"""Statistics against analytic shapes and trimesh."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from recon.mesh import Mesh
from recon.mesh.stats import mesh_statistics, triangle_aspect_ratios
from tests.mesh_fixtures import FIXTURES, cube, icosphere, torus


def test_cube():
    s = mesh_statistics(cube())
    assert s["area"] == pytest.approx(6.0) and s["volume"] == pytest.approx(1.0)
    assert s["n_vertices"] == 8 and s["n_edges"] == 18 and s["n_faces"] == 12
    assert s["edge_length"]["min"] == pytest.approx(1.0) and s["edge_length"]["max"] == pytest.approx(2**0.5)
    assert sum(s["valence_histogram"].values()) == 8


def test_icosphere_converges_to_the_sphere():
    errs = []
    for level in (2, 3, 4):
        s = mesh_statistics(icosphere(level))
        errs.append((abs(s["area"] - 4 * np.pi), abs(s["volume"] - 4 / 3 * np.pi)))
        assert s["valence_histogram"] == {5: 12, 6: 10 * 4**level - 10}
    # halving the edge length divides the error by ~4
    for (a0, v0), (a1, v1) in zip(errs, errs[1:]):
        assert 3.5 < a0 / a1 < 4.5 and 3.5 < v0 / v1 < 4.5
    s = mesh_statistics(icosphere(4))
    assert s["average_valence"] == pytest.approx(6, abs=0.01)
    assert s["edges_per_vertex"] == pytest.approx(3, abs=0.01) and s["faces_per_vertex"] == pytest.approx(2, abs=0.01)


def test_torus_area_and_volume():
    R, r = 2.0, 0.5
    s = mesh_statistics(torus(200, 100, R, r))
    assert s["area"] == pytest.approx(4 * np.pi**2 * R * r, rel=2e-3)
    assert s["volume"] == pytest.approx(2 * np.pi**2 * R * r**2, rel=2e-3)
    assert s["average_valence"] == pytest.approx(6.0)


@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_area_volume_edges_match_trimesh(name):
    m = FIXTURES[name]()
    s = mesh_statistics(m)
    if m.n_faces == 0:
        assert s["area"] == 0 and s["average_valence"] is None
        return
    t = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert s["area"] == pytest.approx(t.area)
    if name in ("tetrahedron", "cube", "sphere", "torus", "double_torus"):
        assert s["volume"] == pytest.approx(t.volume)
    el = np.linalg.norm(np.diff(m.vertices[t.edges_unique], axis=1)[:, 0], axis=1)
    if name != "degenerate_face":
        assert s["n_edges"] == len(t.edges_unique)
        assert s["edge_length"]["max"] == pytest.approx(el.max())


def test_aspect_ratio():
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, 3**0.5 / 2, 0], [2, 0, 0], [0, 1, 0]], float)
    q = triangle_aspect_ratios(v, np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]]))
    assert q[0] == pytest.approx(1.0) and np.isinf(q[1])
    # right isosceles: R = sqrt(2)/2, r = (2 - sqrt(2))/2
    assert q[2] == pytest.approx((2**0.5 / 2) / (2 - 2**0.5))
    s = mesh_statistics(Mesh(v, np.array([[0, 1, 2], [0, 1, 3]])))
    assert s["aspect_ratio"]["flat"] == 1 and s["aspect_ratio"]["max"] == pytest.approx(1.0)


def test_longest_edge_kernel_equals_numpy():
    from recon.mesh import Mesh
    from recon.mesh.stats import longest_edge

    rng = np.random.default_rng(0)
    v = rng.normal(size=(5000, 3)) * np.array([1.0, 1e-3, 1e3])
    f = rng.integers(0, len(v), size=(20000, 3))
    want = 0.0
    for a, b in ((0, 1), (1, 2), (2, 0)):
        d = v[f[:, a]] - v[f[:, b]]
        want = max(want, float(np.einsum("ij,ij->i", d, d).max()))
    assert longest_edge(Mesh(v, f)) == np.sqrt(want)
    assert longest_edge(Mesh(v, np.zeros((0, 3), np.int64))) == 0.0


def test_canonical_form_equal_up_to_order_only():
    from recon.mesh.mesh import canonical_form

    m = icosphere(2)
    rng = np.random.default_rng(1)
    pv, pf = rng.permutation(m.n_vertices), rng.permutation(m.n_faces)
    inv = np.empty_like(pv)
    inv[pv] = np.arange(len(pv))
    f = inv[np.asarray(m.faces)[pf]]
    f = np.roll(f, 1, axis=1)  # each face rotated: the same triangle, the same orientation
    same = Mesh(np.asarray(m.vertices)[pv], f)
    for a, b in zip(canonical_form(m), canonical_form(same)):
        assert a.shape == b.shape and np.array_equal(a, b)
    flipped = Mesh(same.vertices, f[:, ::-1].copy())  # every triangle's orientation reversed
    assert not np.array_equal(canonical_form(m)[1], canonical_form(flipped)[1])
    moved = np.array(same.vertices)
    moved[0, 0] = np.nextafter(moved[0, 0], np.inf)  # one bit of one vertex
    assert not np.array_equal(canonical_form(m)[0], canonical_form(Mesh(moved, f))[0])
