"""The main job end to end, beside Open3D Poisson (depth 8) and pyvista's reconstruct_surface, in one run.

    .venv/bin/python benchmarks/bench_reconstruct.py [--case torus|bunny|all] [--skip-pyvista]
                                                      [--resolution 256] [--torus-resolution 240]

Each method runs in its own fresh process (so its peak memory is its own), from the same points
saved once to an .npz; the parent computes the accuracy figures:

* torus: 100k uniform samples of an analytic torus (R=1, r=0.4) with exact normals (issue 4
  item 7). Mean two-sided distance to the true surface / bounding-box diagonal: mesh -> surface
  is the mean |sdf| of the mesh vertices, surface -> mesh the mean exact point-to-triangle
  distance of 200k fresh surface samples. Watertightness and genus by recon's checks.
* bunny: the three real Stanford scans aligned by ``bun3.conf`` (issue 4 items 7-8), normals
  estimated and oriented by each tool (recon: estimate_normals + orient_normals without
  viewpoints; Open3D: estimate_normals(KNN 16) + orient_normals_consistent_tangent_plane(16)).
  99th-percentile distance of 200k mesh-surface samples to ``bun_zipper_res2.ply`` against the
  same figure for the scan points themselves; "phantom" share = mesh vertices farther than
  recon's data-proximity band from every input point.

recon is timed twice in its process: "cold" is the first call (numba loads its cached kernels,
~0.7 s), "warm" the second, as in a batch; imports happen before either timing, recon's as the
peers' (a one-off ``recon reconstruct`` also pays ~0.5 s of interpreter start and imports, as would
an Open3D script).

* bunny-dense (``--case bunny-dense``, not in ``all``): ~360k points (the size the issue quotes for
  the full scan set, which the shared data does not hold) sampled area-uniformly on
  ``bun_zipper_res2`` with 0.1 mm noise, as ``bench_normals.py`` does; time and memory against
  Poisson as above (its p99 to the reference it was sampled from is reported but says little). Times are wall-clock medians over ``--repeat`` runs on this (shared, noisy, 2-core) machine;
compare ratios, not seconds. Scaling: recon's cost grows with the surface (points evaluated
~ N^2), Poisson's with the octree depth (~4x per level), pyvista's with the volume (N^3).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = Path(os.environ.get("RECON_DATA", ROOT.parent / "shared" / "data"))


# ----------------------------------------------------------------------------- workers


def _peak_mb() -> float:
    from recon.pipeline import peak_memory_mb  # VmHWM: ru_maxrss would carry the parent's peak

    return peak_memory_mb()


def worker(method: str, npz: str, out: str, resolution: int, given_normals: bool) -> dict:
    """Run one method on the saved points, write its mesh, return time and memory."""
    data = np.load(npz)
    points = data["points"]
    normals = data["normals"] if given_normals else None
    base_mb = _peak_mb()
    if method == "recon":
        from recon.config import PipelineConfig
        from recon.io.points import PointCloud
        from recon.pipeline import reconstruct

        cloud = PointCloud(points=points, normals=normals, source=npz)
        cfg = PipelineConfig().replace(grid={"resolution": resolution})
        _import_stage_modules()  # as the peers' imports, outside the timing
        # cold: the first call in a fresh process (imports and numba's cached kernels load);
        # warm: the same call again, as in a batch or a long-lived process
        t0 = time.perf_counter()
        reconstruct(cloud, out, config=cfg)
        cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = reconstruct(cloud, out, config=cfg)
        elapsed = time.perf_counter() - t0
        return {"time": elapsed, "cold_time": cold, "peak_mb": _peak_mb(), "base_mb": base_mb,
                "timings": res.report["timings"], "band": res.report["grid"]["band"], "faces": res.mesh.n_faces}
    if method == "poisson":
        import open3d as o3d

        base_mb = _peak_mb()
        t0 = time.perf_counter()
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        if normals is not None:
            pcd.normals = o3d.utility.Vector3dVector(normals)
        else:
            pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
            pcd.orient_normals_consistent_tangent_plane(16)
        t_normals = time.perf_counter() - t0
        mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=8)
        elapsed = time.perf_counter() - t0
        from recon.io.mesh import write_mesh
        from recon.mesh.mesh import Mesh

        write_mesh(out, Mesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles)))
        return {"time": elapsed, "normals_time": t_normals, "peak_mb": _peak_mb(), "base_mb": base_mb}
    if method == "pyvista":
        import pyvista as pv

        base_mb = _peak_mb()
        t0 = time.perf_counter()
        surf = pv.PolyData(points).reconstruct_surface()
        elapsed = time.perf_counter() - t0
        surf = surf.triangulate()
        faces = surf.faces.reshape(-1, 4)[:, 1:]
        from recon.io.mesh import write_mesh
        from recon.mesh.mesh import Mesh

        write_mesh(out, Mesh(np.asarray(surf.points, dtype=np.float64), faces))
        return {"time": elapsed, "peak_mb": _peak_mb(), "base_mb": base_mb}
    raise SystemExit(f"unknown method {method}")


def _import_stage_modules() -> None:
    """The modules reconstruct() imports lazily (numba, scipy.spatial, scikit-image: ~0.45 s)."""
    import skimage.measure  # noqa: F401

    import recon.extract.marching_cubes  # noqa: F401
    import recon.mesh.stats  # noqa: F401
    import recon.mesh.topology  # noqa: F401
    import recon.mesh.trim  # noqa: F401
    import recon.normals.estimate  # noqa: F401
    import recon.normals.orient  # noqa: F401
    import recon.sdf.grid  # noqa: F401


def run_worker(method, npz, out, resolution, given_normals) -> dict:
    cmd = [sys.executable, __file__, "--worker", method, npz, out, str(resolution), str(int(given_normals))]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        return {"error": (r.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(r.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- metrics


def mesh_quality(path: str) -> dict:
    from recon.io.mesh import read_mesh
    from recon.mesh.topology import analyze_mesh

    mesh = read_mesh(path)
    t = analyze_mesh(mesh)
    return mesh, {"faces": mesh.n_faces, "watertight": t["watertight"], "genus": t["genus"],
                  "components": t["components"], "boundary_loops": t["boundary_loops"]}


def torus_case(args, tmp: Path) -> list[dict]:
    from recon import synthetic
    from recon.mesh.distance import bounding_box_diagonal, unsigned_distance

    torus = synthetic.Torus(1.0, 0.4)
    points, normals = synthetic.sample_surface(torus, 100_000, seed=3)
    npz = tmp / "torus.npz"
    np.savez(npz, points=points, normals=normals)
    diag = bounding_box_diagonal(points)
    probe, _ = synthetic.sample_surface(torus, 200_000, seed=11)
    rows = []
    for method in ("recon", "poisson", "pyvista"):
        if method == "pyvista" and args.skip_pyvista:
            continue
        runs = [run_worker(method, str(npz), str(tmp / f"torus_{method}.ply"), args.torus_resolution, True)
                for _ in range(args.repeat)]
        if "error" in runs[0]:
            rows.append({"case": "torus", "method": method, "error": runs[0]["error"]})
            continue
        mesh, q = mesh_quality(str(tmp / f"torus_{method}.ply"))
        m2s = np.abs(torus.sdf(mesh.vertices)).mean()
        s2m = unsigned_distance(probe, mesh).mean()
        rows.append({"case": "torus", "method": method, "time": statistics.median(r["time"] for r in runs),
                     "cold_time": statistics.median(r.get("cold_time", r["time"]) for r in runs),
                     "stages": runs[0].get("timings"),
                     "peak_mb": max(r["peak_mb"] for r in runs), **q,
                     "mean_two_sided_rel": 0.5 * (m2s + s2m) / diag})
    return rows


def _dense_bunny(n: int, ref, seed: int = 0) -> np.ndarray:
    """n points sampled area-uniformly on the reference mesh, with 0.1 mm Gaussian noise."""
    from recon.mesh.distance import sample_mesh_surface

    rng = np.random.default_rng(seed)
    p = sample_mesh_surface(ref, n, seed=seed)
    return p + rng.normal(scale=1e-4, size=p.shape)


def bunny_case(args, tmp: Path, dense: int | None = None) -> list[dict]:
    from scipy.spatial import cKDTree

    from recon.io.mesh import read_mesh
    from recon.io.points import read_points
    from recon.mesh.distance import bounding_box_diagonal, sample_mesh_surface, unsigned_distance

    conf = DATA / "stanford_bunny" / "scans" / "bun3.conf"
    ref_path = DATA / "stanford_bunny" / "reference" / "bun_zipper_res2.ply"
    if not conf.is_file():
        print(f"bunny case skipped: {conf} not found (set RECON_DATA)")
        return []
    ref = read_mesh(ref_path)
    case = "bunny" if dense is None else "bunny-dense"
    cloud = read_points(conf)
    if dense is not None:
        from recon.io.points import PointCloud

        cloud = PointCloud(points=_dense_bunny(dense, ref), source=f"{ref_path} (sampled)")
    npz = tmp / "bunny.npz"
    np.savez(npz, points=cloud.points, normals=np.zeros_like(cloud.points))
    diag = bounding_box_diagonal(cloud.points)
    scan_p99 = float(np.percentile(unsigned_distance(cloud.points, ref), 99)) / diag
    tree = cKDTree(cloud.points)
    rows = []
    band = None
    for method in ("recon", "poisson", "pyvista"):
        if method == "pyvista" and args.skip_pyvista:
            continue
        repeat = args.repeat if method != "pyvista" else 1
        runs = [run_worker(method, str(npz), str(tmp / f"bunny_{method}.ply"), args.resolution, False)
                for _ in range(repeat)]
        if "error" in runs[0]:
            rows.append({"case": case, "method": method, "error": runs[0]["error"]})
            continue
        if method == "recon":
            band = runs[0]["band"]
        mesh, q = mesh_quality(str(tmp / f"bunny_{method}.ply"))
        d_ref = unsigned_distance(sample_mesh_surface(mesh, 200_000, seed=5), ref)
        d_data = tree.query(mesh.vertices, workers=-1)[0]
        rows.append({"case": case, "method": method, "points": cloud.n_points,
                     "time": statistics.median(r["time"] for r in runs),
                     "cold_time": statistics.median(r.get("cold_time", r["time"]) for r in runs),
                     "stages": runs[0].get("timings"),
                     "peak_mb": max(r["peak_mb"] for r in runs), **q,
                     "p99_to_reference_rel": float(np.percentile(d_ref, 99)) / diag,
                     "scan_points_p99_rel": scan_p99,
                     "phantom_share": float((d_data > band).mean()) if band else None,
                     "max_vertex_to_data_rel": float(d_data.max()) / diag})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", choices=("torus", "bunny", "bunny-dense", "all"), default="all")
    ap.add_argument("--dense-points", type=int, default=360_000, help="points of the bunny-dense case")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--resolution", type=int, default=256, help="recon's grid on the bunny")
    ap.add_argument("--torus-resolution", type=int, default=240, help="recon's grid on the torus (~300k faces)")
    ap.add_argument("--skip-pyvista", action="store_true", help="leave out pyvista (minutes on the bunny)")
    ap.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = ap.parse_args(argv)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        # warm numba's cache once so no timed run pays compilation
        run_worker("recon", *_warm_input(tmp), 32, True)
        if args.case in ("torus", "all"):
            rows += torus_case(args, tmp)
        if args.case in ("bunny", "all"):
            rows += bunny_case(args, tmp)
        if args.case == "bunny-dense":
            rows += bunny_case(args, tmp, dense=args.dense_points)
    _print(rows)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


def _warm_input(tmp: Path):
    from recon import synthetic

    p, n = synthetic.sample_surface(synthetic.Sphere(1.0), 5000, seed=0)
    np.savez(tmp / "warm.npz", points=p, normals=n)
    return str(tmp / "warm.npz"), str(tmp / "warm.ply")


def _print(rows: list[dict]) -> None:
    for case in ("torus", "bunny", "bunny-dense"):
        sel = [r for r in rows if r["case"] == case]
        if not sel:
            continue
        print(f"\n== {case} ==")
        ref = {r["method"]: r for r in sel if "error" not in r}
        for r in sel:
            if "error" in r:
                print(f"{r['method']:>8}: error: {r['error']}")
                continue
            extra = (f"mean two-sided/diag {r['mean_two_sided_rel']:.3g}" if case == "torus" else
                     f"p99->ref/diag {r['p99_to_reference_rel']:.3%} (scan points {r['scan_points_p99_rel']:.3%}), "
                     f"phantom vertices {r['phantom_share']:.2%}, max vertex->data/diag {r['max_vertex_to_data_rel']:.2%}")
            print(f"{r['method']:>8}: {r['time']:7.2f} s  peak {r['peak_mb']:6.0f} MiB  faces {r['faces']:>8,}  "
                  f"watertight {r['watertight']!s:5}  genus {r['genus']!s:4}  components {r['components']:>3}  {extra}")
        if "recon" in ref:
            rc = ref["recon"]
            stages = ", ".join(f"{k} {v:.2f}" for k, v in (rc.get("stages") or {}).items() if k != "total")
            print(f"  recon stages (warm, s): {stages}")
            for other in ("poisson", "pyvista"):
                if other in ref:
                    print(f"  recon / {other}: time {rc['time'] / ref[other]['time']:.2f}x warm, "
                          f"{rc['cold_time'] / ref[other]['time']:.2f}x cold (first call in a fresh process), "
                          f"peak memory {rc['peak_mb'] / ref[other]['peak_mb']:.2f}x")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        _, _, method, npz, out, res, given = sys.argv
        print(json.dumps(worker(method, npz, out, int(res), bool(int(given)))))
        sys.exit(0)
    sys.exit(main())
