"""Tiled reconstruction (recon.jobs.tiles): exactness against the untiled run, Dask workers, a large input.

    .venv/bin/python benchmarks/bench_tiles.py --case exact [--resolution 256] [--tiles 2x2x1,4x4x2] [--grid octree]
    .venv/bin/python benchmarks/bench_tiles.py --case workers [--points 2000000] [--tiles auto] [--repeat 3]
    .venv/bin/python benchmarks/bench_tiles.py --case big [--points 10000000,50000000] [--voxel-size 30]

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
                         "orientation": res.report["normals"]["method"], "trim": res.report["tiled"]["trim"],
                         "same_trim": res.report["mesh"]["trim"] == base.report["mesh"]["trim"],
                         "clipped": res.report["mesh"]["trim"]["faces_clipped"],
                         "fragments": res.report["mesh"]["trim"]["fragments_removed"]})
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
    gen = terrain_las(path, int(args.points))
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
                                        scheduler="local", jobs=int(what), threads=args.threads)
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


class _RssSteps:
    """Peak resident memory of this process (the client) per progress step, sampled every 50 ms:
    a step runs from its first progress line to the next step's, so ``orient`` is the global
    propagation and ``stitch``, ``trim``, ``topology``, ``write`` the client's work on the mesh."""

    def __init__(self):
        import threading

        self.step, self.peaks, self._stop = "start", {}, False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @staticmethod
    def rss_mb() -> float:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        return 0.0

    def _run(self):
        while not self._stop:
            k = self.step
            self.peaks[k] = max(self.peaks.get(k, 0.0), self.rss_mb())
            time.sleep(0.05)

    def close(self) -> dict:
        self._stop = True
        self._thread.join()
        return {k: round(v) for k, v in self.peaks.items()}


def big_case(args, tmp: Path) -> list[dict]:
    """The generated terrain at each of ``--points`` (a comma list), one after the other, on the
    same voxel size (the same density: the area grows with the count); each input and its staging
    folder removed before the next."""
    import shutil

    from recon.jobs.tiles import reconstruct_tiled

    rows = []
    for n in [int(x) for x in str(args.points).split(",")]:
        work = tmp / f"big{n}"
        work.mkdir()
        path = work / "terrain.las"
        t = time.perf_counter()
        gen = terrain_las(path, n)
        t_gen = time.perf_counter() - t
        cfg = _config(voxel_size=args.voxel_size)
        mon = _RssSteps()
        load = os.getloadavg()[0]

        def progress(step, text, mon=mon):
            mon.step = step
            if "tiles, elapsed" in text:  # a task's tick: only the last of the step
                done, total = text.split(" ", 1)[0].split("/")
                if done != total:
                    return
            print(f"  [{step}] {text}", flush=True)

        t = time.perf_counter()
        res = reconstruct_tiled(path, work / "out" / "terrain.ply", config=cfg, tiles=args.tiles, scheduler="local",
                                jobs=args.jobs, threads=args.threads, progress=progress)
        sec = time.perf_counter() - t
        steps = mon.close()
        rep = res.report
        row = {"case": "big", "points": gen["points"], "extent": gen["extent"], "generate_s": round(t_gen, 1),
               "voxel_size": args.voxel_size, "lattice": rep["grid"]["shape"], "tiles": rep["tiled"]["tiles"],
               "jobs": args.jobs, "threads_per_worker": args.threads, "seconds": round(sec, 1),
               "us_per_point": round(1e6 * sec / gen["points"], 2), "faces": res.mesh.n_faces,
               "worker_peak_mb": rep["tiled"]["worker_peak_mb"], "client_peak_mb": rep["tiled"]["client_peak_mb"],
               "client_step_peaks_mb": steps, "load_before": round(load, 2),
               "load_after": round(os.getloadavg()[0], 2), "timings": rep["timings"]}
        print(json.dumps(row), flush=True)
        rows.append(row)
        del res
        shutil.rmtree(work, ignore_errors=True)
    if len(rows) > 1:
        per = [r["us_per_point"] for r in rows]
        print(json.dumps({"case": "big", "us_per_point": per, "largest_vs_smallest": round(per[-1] / per[0], 2)}),
              flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", choices=("exact", "workers", "big"), default="exact")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--grid", choices=("regular", "octree"), default="regular",
                    help="exact case: the grid of both runs (octree: compared up to order)")
    ap.add_argument("--tiles", default=None)
    ap.add_argument("--points", default="2000000", help="big case: a comma list of sizes, run one after the other")
    ap.add_argument("--voxel-size", type=float, default=30.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="cores per worker (default: the machine's cores / jobs)")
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
