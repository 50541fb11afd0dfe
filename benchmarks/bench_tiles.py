"""Tiled reconstruction (recon.jobs.tiles): exactness against the untiled run, Dask workers, a large input.

    .venv/bin/python benchmarks/bench_tiles.py --case exact [--resolution 256] [--tiles 2x2x1,4x4x2] [--grid octree]
    .venv/bin/python benchmarks/bench_tiles.py --case workers [--points 2000000] [--tiles auto] [--repeat 3]
    .venv/bin/python benchmarks/bench_tiles.py --case big [--points 10000000] [--voxel-size 30]

* exact: the untiled run and the tiled runs (tasks in this process) on the three Stanford scans
  aligned by ``bun3.conf`` (viewpoint orientation), ~360k points sampled on ``bun_zipper_res2``
  with 0.1 mm noise (no viewpoint: propagation), and the shared LAS (no viewpoint); "exact" means
  the same vertex array bit for bit and the same faces in the same order; with ``--grid octree``
  both runs use the octree configuration and "exact" is the same vertices bit for bit and the same
  triangles, up to order (the untiled octree lists them in its own order).
* workers: a generated terrain, the shared LAS repeated over a K x K area with offsets and 0.1-unit
  noise (written as LAS): the untiled pipeline, the tiled run with its tasks in this process, then
  on a Dask LocalCluster of 1 worker and of 2 workers (``--tiles auto`` tiles by the workers), rounds interleaved; the three meshes must
  be identical.  Wall time of the whole run (scan, stage, tasks, stitch, write), CPU time (this
  process and the cluster's workers, reaped when it closes), the load average.
* big: the same generator at ``--points``; peak memory per worker (VmHWM of the worker processes)
  and of this process, time per point.

Times are wall-clock on this shared 2-core machine: compare ratios within one run, not seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
DATA = Path(os.environ.get("RECON_DATA", ROOT.parent / "shared" / "data"))


def _same(a, b) -> bool:
    va, vb = np.asarray(a.vertices), np.asarray(b.vertices)
    return (va.shape == vb.shape and np.array_equal(va.view(np.uint64), vb.view(np.uint64))
            and np.array_equal(np.asarray(a.faces), np.asarray(b.faces)))


def _same_up_to_order(a, b) -> bool:
    """The same vertices bit for bit and the same triangles (orientation kept), in any order."""
    from recon.mesh.mesh import canonical_form

    return all(x.shape == y.shape and np.array_equal(x, y) for x, y in zip(canonical_form(a), canonical_form(b)))


def _config(resolution=None, voxel_size=None, kind="regular"):
    from recon.config import PipelineConfig

    grid = {"voxel_size": voxel_size} if voxel_size else {"resolution": resolution}
    return PipelineConfig().replace(source="bench", validation={"compare_skimage": False}, grid={**grid, "kind": kind})


def exact_case(args, tmp: Path) -> list[dict]:
    from bench_reconstruct import _dense_bunny

    from recon.io.mesh import read_mesh
    from recon.pipeline import reconstruct
    from recon.jobs.tiles import reconstruct_tiled

    dense = tmp / "bunny_dense.xyz"
    ref = read_mesh(DATA / "stanford_bunny" / "reference" / "bun_zipper_res2.ply")
    np.savetxt(dense, _dense_bunny(360_000, ref), fmt="%.17g")
    cases = [("bunny bun3.conf (viewpoints)", DATA / "stanford_bunny" / "scans" / "bun3.conf"),
             ("bunny-dense 360k (no viewpoint)", dense),
             ("autzen-thin.las (no viewpoint)", DATA / "las" / "autzen-thin.las")]
    cfg = _config(args.resolution, kind=args.grid)
    # the octree's untiled mesh is in its own order; the tiled one in the dense grid's
    same = _same if args.grid == "regular" else _same_up_to_order
    rows = []
    for name, path in cases:
        t = time.perf_counter()
        base = reconstruct(path, None, config=cfg)
        t_base = time.perf_counter() - t
        for tiles in args.tiles.split(","):
            t = time.perf_counter()
            res = reconstruct_tiled(path, None, config=cfg, tiles=tiles, scheduler=None)
            rows.append({"case": name, "points": base.report["input"]["points_used"], "tiles": tiles,
                         "grid": args.grid, "faces": res.mesh.n_faces, "exact": same(base.mesh, res.mesh),
                         "untiled_s": round(t_base, 1), "tiled_s": round(time.perf_counter() - t, 1),
                         "orientation": res.report["normals"]["method"]})
            print(json.dumps(rows[-1]), flush=True)
    return rows


def terrain_las(path: Path, n_points: int, seed: int = 0) -> dict:
    """The shared LAS repeated over a K x K area (offsets of its own extent) with 0.1-unit noise,
    cut to ``n_points``; written in chunks as LAS 1.2 (scale 0.01)."""
    import laspy

    src = laspy.read(DATA / "las" / "autzen-thin.las")
    base = np.stack([np.asarray(src.x), np.asarray(src.y), np.asarray(src.z)], axis=1)
    base -= base.min(axis=0)
    ext = base.max(axis=0)
    k = int(np.ceil(np.sqrt(n_points / len(base))))
    header = laspy.LasHeader(point_format=0, version="1.2")
    header.scales = np.array([0.01, 0.01, 0.01])
    header.offsets = np.zeros(3)
    rng = np.random.default_rng(seed)
    written = 0
    with laspy.open(str(path), mode="w", header=header) as fh:
        for i in range(k):
            for j in range(k):
                if written >= n_points:
                    break
                m = min(len(base), n_points - written)
                p = base[:m] + np.array([i * ext[0], j * ext[1], 0.0]) + rng.normal(scale=0.1, size=(m, 3))
                rec = laspy.ScaleAwarePointRecord.zeros(m, header=header)
                rec.x, rec.y, rec.z = p[:, 0], p[:, 1], p[:, 2]
                fh.write_points(rec)
                written += m
    return {"points": written, "repeat": k, "extent": [float(k * ext[0]), float(k * ext[1]), float(ext[2])]}


def _cpu_seconds() -> float:
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def workers_case(args, tmp: Path) -> list[dict]:
    """The untiled pipeline, then the tiled run on 1 and on 2 LocalCluster workers, ``--repeat`` rounds
    interleaved (the load on a shared machine drifts), on the same generated input; medians."""
    from recon.pipeline import reconstruct
    from recon.jobs.tiles import reconstruct_tiled

    path = tmp / "terrain.las"
    gen = terrain_las(path, args.points)
    cfg = _config(voxel_size=args.voxel_size)
    runs = ("untiled", "in-process", "1", "2")
    times: dict[str, list[float]] = {k: [] for k in runs}
    cpus: dict[str, list[float]] = {k: [] for k in runs}
    rows, meshes = [], {}
    for rnd in range(args.repeat):
        for what in runs:
            load = os.getloadavg()[0]
            c = _cpu_seconds()
            t = time.perf_counter()
            if what == "untiled":
                res = reconstruct(path, None, config=cfg)
            elif what == "in-process":
                res = reconstruct_tiled(path, None, config=cfg, tiles=args.tiles, scheduler=None)
            else:
                res = reconstruct_tiled(path, tmp / f"out{what}_{rnd}" / "terrain.ply", config=cfg, tiles=args.tiles,
                                        scheduler="local", jobs=int(what))
            sec = time.perf_counter() - t
            cpu = _cpu_seconds() - c  # this process and its reaped children (the cluster's workers)
            times[what].append(sec)
            cpus[what].append(cpu)
            meshes.setdefault(what, res.mesh)
            tiled = res.report.get("tiled") or {}
            rows.append({"case": "workers", "round": rnd, "run": what, "points": gen["points"],
                         "tiles": tiled.get("tiles"), "seconds": round(sec, 1),
                         "us_per_point": round(1e6 * sec / gen["points"], 1), "cpu_s": round(cpu, 1),
                         "cpu_us_per_point": round(1e6 * cpu / gen["points"], 1), "faces": res.mesh.n_faces,
                         "load_before": round(load, 2), "load_after": round(os.getloadavg()[0], 2),
                         "worker_peak_mb": tiled.get("worker_peak_mb"),
                         "client_peak_mb": tiled.get("client_peak_mb", res.report.get("peak_memory_mb")),
                         "timings": res.report["timings"]})
            print(json.dumps(rows[-1]), flush=True)
    med = {k: float(np.median(v)) for k, v in times.items()}
    rows.append({"case": "workers", "median_s": {k: round(v, 1) for k, v in med.items()},
                 "us_per_point": {k: round(1e6 * v / gen["points"], 1) for k, v in med.items()},
                 "cpu_us_per_point": {k: round(1e6 * float(np.median(v)) / gen["points"], 1) for k, v in cpus.items()},
                 "speedup_2_vs_1": round(med["1"] / med["2"], 2), "tiled1_vs_untiled": round(med["1"] / med["untiled"], 2),
                 "same_mesh": all(_same(meshes["untiled"], meshes[k]) for k in runs[1:])})
    print(json.dumps(rows[-1]), flush=True)
    return rows


def big_case(args, tmp: Path) -> list[dict]:
    from recon.jobs.tiles import reconstruct_tiled

    path = tmp / "terrain.las"
    t = time.perf_counter()
    gen = terrain_las(path, args.points)
    t_gen = time.perf_counter() - t
    cfg = _config(voxel_size=args.voxel_size)
    t = time.perf_counter()
    res = reconstruct_tiled(path, tmp / "out" / "terrain.ply", config=cfg, tiles=args.tiles, scheduler="local",
                            jobs=args.jobs, progress=lambda s, x: print(f"  [{s}] {x}", flush=True))
    sec = time.perf_counter() - t
    row = {"case": "big", "points": gen["points"], "generate_s": round(t_gen, 1), "tiles": res.report["tiled"]["tiles"],
           "jobs": args.jobs, "seconds": round(sec, 1), "us_per_point": round(1e6 * sec / gen["points"], 2),
           "faces": res.mesh.n_faces, "worker_peak_mb": res.report["tiled"]["worker_peak_mb"],
           "client_peak_mb": res.report["tiled"]["client_peak_mb"], "timings": res.report["timings"]}
    print(json.dumps(row), flush=True)
    return [row]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", choices=("exact", "workers", "big"), default="exact")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--grid", choices=("regular", "octree"), default="regular",
                    help="exact case: the grid of both runs (octree: compared up to order)")
    ap.add_argument("--tiles", default=None)
    ap.add_argument("--points", type=int, default=2_000_000)
    ap.add_argument("--voxel-size", type=float, default=30.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args(argv)
    if args.tiles is None:
        args.tiles = {"exact": "2x2x1,4x4x2", "workers": "auto", "big": "auto"}[args.case]
    with tempfile.TemporaryDirectory(prefix="bench_tiles_") as tmp:
        fn = {"exact": exact_case, "workers": workers_case, "big": big_case}[args.case]
        fn(args, Path(tmp))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
