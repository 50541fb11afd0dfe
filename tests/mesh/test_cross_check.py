"""Cross-checks against Open3D and trimesh: peers in a child process, bounded, their claims verified."""

from __future__ import annotations

import numpy as np
import pytest

from recon.mesh import Mesh
from recon.mesh import _tritri as tt
from recon.mesh import peers
from recon.mesh.topology import check_mesh, cross_check, verify_intersecting_pairs
from tests.mesh_fixtures import tetrahedron


def _tet(origin, scale=1.0):
    t = tetrahedron()
    return t.vertices * scale + origin, t.faces


def interpenetrating_tetrahedra() -> Mesh:
    """Two closed tetrahedra, the second's corner pushed through the first's faces: a real crossing."""
    v1, f1 = _tet(np.zeros(3))
    v2, f2 = _tet(np.array([0.25, 0.25, 0.25]))
    return Mesh(np.vstack([v1, v2]), np.vstack([f1, f2 + v1.shape[0]]))


def sliver_pair(gap=1e-6) -> Mesh:
    """Two closed tetrahedra whose faces nearly touch: a face of the second ends ``gap`` outside the first."""
    v1, f1 = _tet(np.zeros(3))
    v2, f2 = _tet(np.array([0.0, 0.0, -1.0 - gap]))
    return Mesh(np.vstack([v1, v2]), np.vstack([f1, f2 + v1.shape[0]]))


def _pair_of(faces_a: np.ndarray, vertices: np.ndarray, z: float) -> int:
    return int(np.flatnonzero(np.all(np.isclose(vertices[faces_a][:, :, 2], z), axis=1))[0])


# --------------------------------------------------------------------------- exact pair test


def test_tritri_sliver_apart_touching_and_crossing():
    a = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    for gap, want in ((1e-6, tt.APART), (1e-15, tt.APART), (0.0, tt.INTERSECT)):
        v = np.vstack([a, np.c_[a[:, :2] + 0.2, np.full(3, gap)]])  # over the first, ``gap`` above
        st = tt.triangle_pairs_intersect(v, [[0, 1, 2], [3, 4, 5]], [[0, 1]])
        assert st[0] == want, gap
        if want == tt.APART:
            assert tt.triangle_pair_distance(v, [[0, 1, 2], [3, 4, 5]], [[0, 1]])[0] == pytest.approx(gap, rel=1e-6)
    # sharing one vertex: coplanar fans meet only there; a face through the other does cross
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [1, 0.5, 0], [0.3, 0.3, -1], [0.5, 0.5, 1], [0.5, 1, 0]], float)
    f = [[0, 1, 2], [0, 3, 4], [0, 5, 8], [0, 7, 6]]
    st = tt.triangle_pairs_intersect(v, f, [[0, 1], [0, 2], [0, 3], [0, 0]])
    assert st.tolist() == [tt.APART, tt.INTERSECT, tt.INTERSECT, tt.SHARE_EDGE]


def test_tritri_agrees_with_open3d_on_random_pairs():
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(3)
    for _ in range(300):
        v = rng.normal(size=(6, 3))
        f = np.array([[0, 1, 2], [3, 4, 5]])
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32)))
        theirs = len(np.asarray(m.get_self_intersecting_triangles())) > 0
        assert (tt.triangle_pairs_intersect(v, f, [[0, 1]])[0] == tt.INTERSECT) == theirs


# --------------------------------------------------------------------------- sandbox


def test_regression_cross_check_segfault_on_degenerate_face(tmp_path):
    """Open3D's vertex-manifold test segfaults on a face that repeats a vertex: in a child, and filtered."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    runs = peers.run_peers(v, np.array([[0, 0, 1]]), {"open3d": ["is_edge_manifold", "is_vertex_manifold"]}, 60)
    assert runs["open3d"]["status"] == "crashed (SIGSEGV) in is_vertex_manifold"
    assert runs["open3d"]["values"] == {"is_edge_manifold": True}  # what finished before the crash is kept
    mesh = Mesh(v, np.array([[0, 0, 1]]))
    c = cross_check(mesh, timeout=60)
    assert [p["status"] for p in c["peers"]] == ["ok", "ok"]
    assert c["open3d"]["faces_left_out"] == 1
    assert not [x for x in c["comparisons"] if not x["agree"] and x["why"] == "unexplained"]


@pytest.mark.parametrize("mode, signame", [("abort", "SIGABRT"), ("segv", "SIGSEGV")])
def test_injected_peer_crash_is_reported_and_changes_nothing(monkeypatch, mode, signame):
    monkeypatch.setenv("RECON_PEER_FAULT", f"open3d:{mode}")
    mesh = tetrahedron()
    c = cross_check(mesh, timeout=60)
    st = {p["peer"]: p["status"] for p in c["peers"]}
    assert st["open3d"].startswith(f"crashed ({signame})") and st["trimesh"] == "ok"
    assert {x["peer"] for x in c["comparisons"]} == {"trimesh"}  # nothing from the crashed peer
    assert all(x["agree"] for x in c["comparisons"])


def test_hanging_peer_is_killed_at_the_limit(monkeypatch):
    monkeypatch.setenv("RECON_PEER_FAULT", "trimesh:hang")
    t = tetrahedron()
    runs = peers.run_peers(t.vertices, t.faces, {"trimesh": ["is_watertight"]}, 1.5)
    assert runs["trimesh"]["status"].startswith("timed out after 1.5 s")
    assert runs["trimesh"]["values"] == {}


# --------------------------------------------------------------------------- verified explanations


def test_regression_cross_check_unverified_explanation(monkeypatch):
    """A peer's claim of intersecting pairs is tested before it explains anything."""
    mesh = sliver_pair(1e-6)
    r = check_mesh(mesh)
    assert r.watertight
    top = _pair_of(mesh.faces[:4], mesh.vertices, 0.0)  # the first tetrahedron's face on z = 0, against each
    claim = np.array([[top, f] for f in range(4, 8)])
    truth = verify_intersecting_pairs(mesh, claim)
    assert truth["intersect"] == 0 and truth["apart"] == 4
    assert truth["min_distance"] == pytest.approx(1e-6, rel=1e-3)

    real_run = peers.run_peers

    def wrong_open3d(vertices, faces, tasks, timeout):  # Open3D as it behaves on slivers: pairs that do not meet
        out = real_run(vertices, faces, tasks, timeout)
        v = out["open3d"]["values"]
        v["self_intersecting_pairs"] = {"count": 4, "pairs": claim.tolist()}
        v["is_watertight"] = False
        return out

    monkeypatch.setattr(peers, "run_peers", wrong_open3d)
    c = cross_check(mesh, r, timeout=60)
    (d,) = [x for x in c["comparisons"] if x["peer"] == "open3d" and x["quantity"] == "watertight"]
    assert d["agree"] is False
    assert "Open3D reports 4 intersecting pairs" in d["why"] and "none intersects: all are 1e-06" in d["why"]
    assert c["open3d_pairs"]["intersect"] == 0


def test_cross_check_real_crossing_is_confirmed():
    mesh = interpenetrating_tetrahedra()
    r = check_mesh(mesh)
    assert r.watertight  # recon's verdict does not look for self-intersections by default
    c = cross_check(mesh, r, timeout=60)
    assert c["open3d"]["self_intersecting_pairs"] > 0
    v = c["open3d_pairs"]
    assert v["intersect"] == v["tested"] == c["open3d"]["self_intersecting_pairs"]
    (d,) = [x for x in c["comparisons"] if x["peer"] == "open3d" and x["quantity"] == "watertight"]
    assert not d["agree"] and "intersect (e.g. faces" in d["why"] and "--self-intersections" in d["why"]


# --------------------------------------------------------------------------- bounded


def test_regression_cross_check_unbounded_time():
    """Open3D's all-pairs test is left out, saying so, when it cannot finish within the limit."""
    tasks, skipped = peers.peer_tasks(570_000, peers.default_peer_timeout(2.0))
    assert "self_intersecting_pairs" not in tasks["open3d"]
    assert skipped[0]["why"].startswith("open3d self-intersection test skipped: 570k faces, all-pairs")
    assert "--peer-timeout" in skipped[0]["why"]
    tasks, skipped = peers.peer_tasks(2_000, 30.0)
    assert "self_intersecting_pairs" in tasks["open3d"] and not skipped
    assert peers.default_peer_timeout(0.01) == peers.PEER_TIMEOUT_MIN_S
    assert peers.default_peer_timeout(10.0) == 90.0  # with recon's own 10 s, the run stays within 10x it
    assert peers.all_pairs_seconds(570_000) > 600
