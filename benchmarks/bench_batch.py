"""Throughput of ``recon batch``: --jobs 2 vs --jobs 1, and the Dask path's overhead vs the local pool.

Generates N small virtual scans (spheres and tori with normals, a few thousand points each),
then times, in one run on this machine:

- ``loop``: a plain in-process loop over ``recon.reconstruct`` (no isolation; the floor),
- ``pool -j1`` and ``pool -j2``: the local pool, one fresh process per scan,
- ``dask -j2``: a Dask LocalCluster of 2 single-threaded workers (cluster start-up timed apart).

Per-scan overhead = (batch wall time x slots - sum of the pipeline's own time) / scans: process
start-up, imports, thumbnail, manifest, scheduling and idle slots.  Targets (issue 8): pool -j2 at
least 1.7x the scans/s of pool -j1, Dask overhead per scan within 10% of the pool's.

Run: ``.venv/bin/python benchmarks/bench_batch.py [--scans 20] [--resolution 48] [--repeats 1]``.
The machine is shared: run it a couple of times at most and read medians, not single figures.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from recon.config import PipelineConfig  # noqa: E402
from recon.jobs.batch import run_batch  # noqa: E402


def make_scans(folder: Path, n: int, points: int) -> list[Path]:
    rng = np.random.default_rng(2024)
    paths = []
    for i in range(n):
        if i % 2 == 0:
            d = rng.normal(size=(points, 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            p, nrm = (1.0 + 0.1 * i) * d, d
        else:
            u, v = rng.uniform(0, 2 * np.pi, size=(2, points))
            ring = np.stack([np.cos(u), np.sin(u), np.zeros(points)], axis=1)
            nrm = np.cos(v)[:, None] * ring + np.sin(v)[:, None] * np.array([0.0, 0.0, 1.0])
            p = ring + (0.3 + 0.01 * i) * nrm
        path = folder / f"scan{i:02d}.xyzn"
        np.savetxt(path, np.hstack([p, nrm]), fmt="%.7f")
        paths.append(path)
    return paths


def pipeline_seconds(result) -> float:
    return sum(r.get("seconds") or 0.0 for r in result["scans"])


def time_loop(paths, cfg) -> tuple[float, float]:
    from recon.pipeline import reconstruct

    t0 = time.perf_counter()
    inner = 0.0
    with tempfile.TemporaryDirectory() as out:
        for p in paths:
            r = reconstruct(p, Path(out) / (p.stem + ".ply"), config=cfg)
            inner += r.report["timings"]["total"]
    return time.perf_counter() - t0, inner


def time_batch(paths, cfg, out: Path, **kw):
    t0 = time.perf_counter()
    result = run_batch(paths, out, config=cfg, force=True, **kw)
    wall = time.perf_counter() - t0
    bad = [r for r in result["scans"] if r["status"] != "ok"]
    if bad:
        raise SystemExit(f"bench_batch: {len(bad)} scans failed, first: {bad[0]['error']}")
    return wall, pipeline_seconds(result), result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=20)
    ap.add_argument("--points", type=int, default=4000)
    ap.add_argument("--resolution", type=int, default=48)
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args(argv)
    cfg = PipelineConfig().replace(grid={"resolution": args.resolution}, validation={"compare_skimage": False})
    print(f"bench_batch: {args.scans} scans of {args.points} points, resolution {args.resolution}, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}, {args.repeats} repeat(s)")
    runs: dict[str, list[tuple[float, float]]] = {k: [] for k in ("loop", "pool -j1", "pool -j2", "dask -j2")}
    cluster_start = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "in").mkdir()
        paths = make_scans(tmp / "in", args.scans, args.points)
        time_loop(paths[:1], cfg)  # numba cache load and imports, outside the timings
        meshes = {}
        for _ in range(args.repeats):
            runs["loop"].append(time_loop(paths, cfg))
            for label, kw, slots in (("pool -j1", dict(jobs=1), 1), ("pool -j2", dict(jobs=2), 2)):
                wall, inner, _ = time_batch(paths, cfg, tmp / label.replace(" ", ""), **kw)
                runs[label].append((wall, inner))
            from distributed import Client, LocalCluster

            t0 = time.perf_counter()
            cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                   silence_logs=40)
            Client(cluster).close()
            cluster_start.append(time.perf_counter() - t0)
            try:
                wall, inner, _ = time_batch(paths, cfg, tmp / "dask", jobs=2, scheduler=cluster.scheduler_address)
            finally:
                cluster.close()
            runs["dask -j2"].append((wall, inner))
        for label in ("pool-j1", "pool-j2", "dask"):
            meshes[label] = [(tmp / label / f"{p.stem}.ply").read_bytes() for p in paths]
        identical = meshes["pool-j1"] == meshes["pool-j2"] == meshes["dask"]

    n = args.scans
    slots = {"loop": 1, "pool -j1": 1, "pool -j2": 2, "dask -j2": 2}
    med = {k: (statistics.median(w for w, _ in v), statistics.median(i for _, i in v)) for k, v in runs.items()}
    print(f"{'path':<10} {'wall s':>8} {'scans/s':>8} {'pipeline s':>11} {'overhead s/scan':>16}")
    overhead = {}
    for k, (wall, inner) in med.items():
        overhead[k] = (wall * slots[k] - inner) / n
        print(f"{k:<10} {wall:8.2f} {n / wall:8.2f} {inner:11.2f} {overhead[k]:16.3f}")
    ratio = med["pool -j1"][0] / med["pool -j2"][0]
    print(f"pool -j2 vs -j1 throughput: {ratio:.2f}x (target >= 1.7x)")
    print(f"dask -j2 vs pool -j2 overhead per scan: {overhead['dask -j2'] / overhead['pool -j2']:.2f}x "
          f"(target <= 1.10x); LocalCluster start-up {statistics.median(cluster_start):.2f} s, not included")
    print(f"isolation cost, pool -j1 vs in-process loop: {med['pool -j1'][0] / med['loop'][0]:.2f}x wall "
          f"({overhead['pool -j1'] - overhead['loop']:.2f} s per scan)")
    print(f"meshes identical across pool -j1, pool -j2 and dask: {identical}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
