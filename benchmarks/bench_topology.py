"""Full topology check of a ~1M-face mesh: recon vs Open3D, side by side in one run.

recon's ``check_mesh`` (every check of issue 5: boundary, non-manifold edges and
vertices, orientation, orientability, duplicates, degenerate faces, components,
genus, volume sign) against Open3D's ``is_edge_manifold`` + ``is_vertex_manifold``
+ ``is_orientable`` called together on the same mesh.  Open3D's ``is_watertight``
adds a self-intersection test; it is compared only against recon with
``self_intersections=True`` (``--self-intersections``, slow on both sides).

Usage::

    .venv/bin/python benchmarks/bench_topology.py [--level 8] [--repeats 3] [--self-intersections]
    .venv/bin/python benchmarks/bench_topology.py --compare-self-intersections [--faces 300000 1500000]

``--compare-self-intersections``: recon's own test (:mod:`recon.mesh.intersect`) against pymeshlab's
``compute_selection_by_self_intersections_per_face`` and Open3D's ``is_self_intersecting`` on a
marching-cubes torus and on an icosphere subdivided twice by flat midpoints (coplanar neighbours),
both rotated and without any real crossing, of about each ``--faces`` count; Open3D's test
compares all pairs of triangles, so it is skipped above ``--o3d-max-faces`` (said so).  Printed:
times, ratios, and the faces / pairs each reports (every one a false positive here).

The mesh is an icosphere, ``20 * 4**level`` faces (level 8: 1,310,720), vertices
and faces shuffled so that neither side profits from a cache-friendly order.
Both sides are O(F log F) here (recon sorts its halfedges once); the printed
times at level 7 and 8 show how they scale.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recon.mesh import Mesh  # noqa: E402
from recon.mesh.topology import check_mesh  # noqa: E402
from tests.mesh_fixtures import icosphere  # noqa: E402


def timed(fn, repeats):
    out, ts = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def mc_torus(n_faces: int, seed: int = 1) -> Mesh:
    """A marching-cubes torus (R = 0.6, r = 0.25) of about ``n_faces`` faces, rotated at random."""
    from recon.extract.marching_cubes import marching_cubes

    n = int(round(np.sqrt(n_faces / 4.2)))  # faces ~ 4.2 n**2 for this torus in [-1, 1]^3
    x = np.linspace(-1, 1, n)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij", sparse=True)
    field = np.sqrt((np.sqrt(X**2 + Y**2) - 0.6) ** 2 + Z**2) - 0.25
    m = marching_cubes(field, 0.0, spacing=(x[1] - x[0],) * 3, origin=(-1.0, -1.0, -1.0))
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return Mesh(m.vertices @ (q * np.sign(np.diag(r))).T, m.faces)


def subdivided_icosphere(n_faces: int, seed: int = 1) -> Mesh:
    """An icosphere twice subdivided by flat midpoints (coplanar neighbours), rotated: ~``n_faces``."""
    from tests.mesh.test_intersect import midpoint_subdivide, rotation

    level = max(0, int(round(np.log(n_faces / 320) / np.log(4))))
    s = icosphere(level)
    return midpoint_subdivide(Mesh(s.vertices @ rotation(seed).T, s.faces), 2)


def compare_self_intersections(face_counts, o3d_max_faces):
    import open3d as o3d
    import pymeshlab

    from recon.mesh.intersect import intersecting_faces, self_intersections

    self_intersections(np.eye(4)[:, :3], np.array([[0, 1, 2], [1, 2, 3]]))  # compile outside the timing
    for target, (shape, make) in ((t, s) for t in face_counts for s in (
            ("marching-cubes torus, rotated", mc_torus),
            ("icosphere subdivided twice by midpoints, rotated", subdivided_icosphere))):
        mesh = make(target)
        rep = check_mesh(mesh)
        print(f"\n{shape}: V {mesh.n_vertices:,}  F {mesh.n_faces:,}  "
              f"watertight={rep.watertight} genus={rep.genus}")
        t_check, _ = timed(lambda: check_mesh(mesh), 1)
        t_ours, pairs = timed(lambda: self_intersections(mesh.vertices, mesh.faces), 1)
        ours_f = intersecting_faces(pairs)
        print(f"recon check_mesh (without self-intersections)          {t_check:8.3f} s")
        print(f"recon self_intersections                               {t_ours:8.3f} s  "
              f"{len(pairs)} pairs, {len(ours_f)} faces  ({mesh.n_faces / t_ours:,.0f} faces/s, "
              f"{t_ours / t_check:.2f}x check_mesh)")

        def meshlab():
            ms = pymeshlab.MeshSet()
            ms.add_mesh(pymeshlab.Mesh(vertex_matrix=mesh.vertices, face_matrix=mesh.faces.astype(np.int32)))
            ms.compute_selection_by_self_intersections_per_face()
            return np.flatnonzero(ms.current_mesh().face_selection_array())

        t_ml, ml_f = timed(meshlab, 1)
        print(f"pymeshlab self_intersections_per_face                  {t_ml:8.3f} s  {len(ml_f)} faces  "
              f"(ratio recon / pymeshlab {t_ours / t_ml:.2f})")
        if mesh.n_faces > o3d_max_faces:
            print(f"open3d is_self_intersecting                            skipped: all pairs of "
                  f"{mesh.n_faces:,} faces (above --o3d-max-faces {o3d_max_faces:,}) would take hours")
            continue
        om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                       o3d.utility.Vector3iVector(mesh.faces.astype(np.int32)))
        t_o3d, o3d_pairs = timed(lambda: np.asarray(om.get_self_intersecting_triangles()), 1)
        print(f"open3d get_self_intersecting_triangles                 {t_o3d:8.3f} s  {len(o3d_pairs)} pairs  "
              f"(ratio recon / open3d {t_ours / t_o3d:.3f})")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--level", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--self-intersections", action="store_true")
    ap.add_argument("--compare-self-intersections", action="store_true")
    ap.add_argument("--faces", type=int, nargs="+", default=[50_000, 300_000, 1_500_000])
    ap.add_argument("--o3d-max-faces", type=int, default=100_000)
    a = ap.parse_args(argv)
    if a.compare_self_intersections:
        compare_self_intersections(a.faces, a.o3d_max_faces)
        return
    import open3d as o3d

    s = icosphere(a.level)
    rng = np.random.default_rng(0)
    pv = rng.permutation(s.n_vertices)
    inv = np.empty_like(pv)
    inv[pv] = np.arange(pv.size)
    mesh = Mesh(s.vertices[pv], inv[s.faces][rng.permutation(s.n_faces)])
    om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces.astype(np.int32)))
    print(f"icosphere level {a.level}: V {mesh.n_vertices:,}  F {mesh.n_faces:,}  (median of {a.repeats})")

    t_ours, rep = timed(lambda: check_mesh(mesh), a.repeats)
    t_o3d, res = timed(
        lambda: (om.is_edge_manifold(True), om.is_vertex_manifold(), om.is_orientable()), a.repeats
    )
    assert rep.watertight and rep.genus == 0 and all(res)
    print(f"recon check_mesh (all checks)                          {t_ours:8.3f} s")
    print(f"open3d is_edge_manifold+is_vertex_manifold+is_orientable {t_o3d:8.3f} s")
    print(f"ratio recon / open3d                                    {t_ours / t_o3d:8.2f}")
    if a.self_intersections:
        t_si, rep = timed(lambda: check_mesh(mesh, self_intersections=True), 1)
        t_ow, ow = timed(lambda: om.is_watertight(), 1)
        print(f"recon check_mesh(self_intersections=True)             {t_si:8.3f} s  watertight={rep.watertight}")
        print(f"open3d is_watertight                                   {t_ow:8.3f} s  watertight={ow}")
        print(f"ratio recon / open3d                                    {t_si / t_ow:8.2f}")


if __name__ == "__main__":
    main()
