"""Full topology check of a ~1M-face mesh: recon vs Open3D, side by side in one run.

recon's ``check_mesh`` (every check of issue 5: boundary, non-manifold edges and
vertices, orientation, orientability, duplicates, degenerate faces, components,
genus, volume sign) against Open3D's ``is_edge_manifold`` + ``is_vertex_manifold``
+ ``is_orientable`` called together on the same mesh.  Open3D's ``is_watertight``
adds a self-intersection test; it is compared only against recon with
``self_intersections=True`` (``--self-intersections``, slow on both sides).

Usage::

    .venv/bin/python benchmarks/bench_topology.py [--level 8] [--repeats 3] [--self-intersections]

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


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--level", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--self-intersections", action="store_true")
    a = ap.parse_args(argv)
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
