"""Adaptive octree: cost per depth on the real bunny scans and a sphere, beside Open3D Poisson depth 10.

    .venv/bin/python benchmarks/bench_octree.py [--depths 7 8 9 10 11] [--no-sphere] [--no-poisson]

Each run is a fresh subprocess (so ``ru_maxrss`` is that run's peak): input
(bunny: read the three scans + estimate_normals + orient_normals; sphere:
200k exact samples), ``sample_sdf_octree`` at depth D, ``marching_cubes_octree``.
Printed per depth: nodes per level, crossing leaves, stored corners, the
band's points (what the dense grid evaluates), the points evaluated at the
finest level and at all levels (the hierarchical evaluation), seconds (sdf,
extract, end to end), peak memory, and the ratio of each figure to the previous
depth (4x means the cost follows the surface, 8x the volume).  The bunny scans hold 110,732 points (issue 6 says ~360k; the
three scans in ../shared/data are what there is).  For the bunny at depth 10,
Open3D's screened Poisson at depth 10 runs on the same points and normals, and
both meshes get the p99 of the distance from 200k samples of the mesh to
Stanford's reconstruction ``bun_zipper_res2.ply`` (as a fraction of its
bounding-box diagonal).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data" / "stanford_bunny"


def _inputs(which):
    import numpy as np

    import recon
    from recon import synthetic

    if which == "sphere":
        return synthetic.sample_surface(synthetic.Sphere(radius=1.0), 200000, seed=1)
    cloud = recon.read_points(DATA / "scans" / "bun3.conf")
    n = recon.estimate_normals(cloud.points)
    n, _ = recon.orient_normals(cloud.points, n)
    return np.ascontiguousarray(cloud.points), n


def _accuracy(mesh_v, mesh_f):
    import numpy as np

    import recon
    from recon.mesh.distance import bounding_box_diagonal, sample_mesh_surface, unsigned_distance
    from recon.mesh.mesh import Mesh

    ref = recon.read_mesh(DATA / "reference" / "bun_zipper_res2.ply")
    d = unsigned_distance(sample_mesh_surface(Mesh(mesh_v, mesh_f), 200000), ref)
    return float(np.percentile(d, 99)) / bounding_box_diagonal(ref.vertices)


def child(which, depth, tool):
    """One measured run; prints one JSON line."""
    import numpy as np

    t0 = time.perf_counter()
    p, n = _inputs(which)
    t_in = time.perf_counter() - t0
    out = {"which": which, "depth": depth, "tool": tool, "points": int(len(p)), "input_s": t_in}
    if tool == "recon":
        from recon.extract.octree import marching_cubes_octree
        from recon.sdf.octree import sample_sdf_octree

        t = time.perf_counter()
        o = sample_sdf_octree(p, n, depth=depth)
        out["sdf_s"] = time.perf_counter() - t
        t = time.perf_counter()
        mesh = marching_cubes_octree(o)
        out["extract_s"] = time.perf_counter() - t
        v, f = mesh.vertices, mesh.faces
        keep = ("nodes_per_level", "crossing_leaves", "corners", "points_evaluated", "nodes", "leaves",
                "band_voxels", "memory_bytes", "dense_bytes", "timings", "finest_evaluated", "evaluations",
                "evaluated_per_level", "coarsest_level")
        out.update({k: o.info[k] for k in keep})
    else:
        import open3d as o3d

        t = time.perf_counter()
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        pc.normals = o3d.utility.Vector3dVector(n)
        m, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth)
        out["sdf_s"] = time.perf_counter() - t
        out["extract_s"] = 0.0
        v, f = np.asarray(m.vertices), np.asarray(m.triangles).astype(np.int64)
    out["total_s"] = time.perf_counter() - t0
    out["peak_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out["faces"] = int(len(f))
    if which == "bunny" and depth == 10:
        out["p99_over_diag"] = _accuracy(v, f)
    print(json.dumps(out))


def run(which, depth, tool):
    r = subprocess.run([sys.executable, __file__, "--child", which, str(depth), tool],
                       capture_output=True, text=True)
    if r.returncode:
        print(f"  {which} D={depth} {tool}: failed\n{r.stderr[-2000:]}")
        return None
    return json.loads(r.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--depths", type=int, nargs="+", default=[7, 8, 9, 10, 11])
    ap.add_argument("--no-sphere", action="store_true")
    ap.add_argument("--no-poisson", action="store_true")
    ap.add_argument("--child", nargs=3)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], int(args.child[1]), args.child[2])
        return
    run("sphere", 6, "recon")  # compile the kernels outside the timings
    for which in ["bunny"] + ([] if args.no_sphere else ["sphere"]):
        print(f"\n{which}: octree per depth (subprocess per run; ratio = this depth / previous)")
        print(f"{'D':>3} {'band/h':>6} {'nodes':>10} {'x':>5} {'crossing':>9} {'x':>5} {'corners':>9} {'x':>5} "
              f"{'band pts':>11} {'x':>5} {'finest ev':>10} {'x':>5} {'all ev':>10} {'x':>5} {'sdf s':>7} {'x':>5} {'ext s':>6} {'total s':>7} {'peak MiB':>8} "
              f"{'x':>5} {'faces':>9} {'p99/diag':>9}")
        prev = None
        rows = []
        for d in args.depths:
            r = run(which, d, "recon")
            if r is None:
                continue
            rows.append(r)

            def ratio(key):
                return f"{r[key] / prev[key]:5.2f}" if prev else f"{'':>5}"

            acc = f"{r['p99_over_diag']:9.2e}" if "p99_over_diag" in r else ""
            print(f"{d:3d} {r['band_voxels']:6.1f} {r['nodes']:10d} {ratio('nodes')} {r['crossing_leaves']:9d} "
                  f"{ratio('crossing_leaves')} {r['corners']:9d} {ratio('corners')} {r['points_evaluated']:11d} "
                  f"{ratio('points_evaluated')} {r['finest_evaluated']:10d} {ratio('finest_evaluated')} "
                  f"{r['evaluations']:10d} {ratio('evaluations')} {r['sdf_s']:7.2f} {ratio('sdf_s')} {r['extract_s']:6.2f} "
                  f"{r['total_s']:7.2f} {r['peak_mib']:8.0f} {ratio('peak_mib')} {r['faces']:9d} {acc}")
            prev = r
        for r in rows:
            print(f"  D={r['depth']} nodes per level: {r['nodes_per_level']}; evaluated per level from "
                  f"{r['coarsest_level']}: {r['evaluated_per_level']}")
        if which == "bunny" and not args.no_poisson and 10 in args.depths:
            po = run("bunny", 10, "open3d")
            me = next((r for r in rows if r["depth"] == 10), None)
            if po and me:
                print("\nbunny, depth 10, same points and normals, end to end (read + normals + surface):")
                print(f"  recon octree D=10: {me['total_s']:6.1f} s, peak {me['peak_mib']:6.0f} MiB, "
                      f"{me['faces']} faces, p99 {me['p99_over_diag']:.2e} of the diagonal")
                print(f"  Open3D Poisson 10: {po['total_s']:6.1f} s, peak {po['peak_mib']:6.0f} MiB, "
                      f"{po['faces']} faces, p99 {po['p99_over_diag']:.2e} of the diagonal")
                print(f"  ratio recon/Open3D: time {me['total_s'] / po['total_s']:.2f}, "
                      f"memory {me['peak_mib'] / po['peak_mib']:.2f}")


if __name__ == "__main__":
    main()
