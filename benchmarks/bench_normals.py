"""Normal estimation and orientation: recon vs Open3D, same neighbourhoods, in one run.

Usage::

    .venv/bin/python benchmarks/bench_normals.py [--sizes 100000 360000] [--repeat 3]
        [--o3d-orient-max 400000] [--memory 1000000 3000000] [--no-orient]

- estimation: ``recon.estimate_normals(k=16)`` (the point + 16 neighbours) vs Open3D
  ``estimate_normals(KDTreeSearchParamKNN(17))``, the same 17-point neighbourhood, run interleaved,
  medians of ``--repeat`` runs;
- the kNN alone on Morton-ordered points: ``recon.normals.estimate.knn`` (grid search) vs scipy's
  cKDTree (build + query, all cores; recon's search before the grid) vs Open3D's
  ``core.nns.NearestNeighborSearch.knn_search``;
- orientation without viewpoint: ``recon.orient_normals(k=16)`` vs Open3D
  ``orient_normals_consistent_tangent_plane(16)``; Open3D is timed once per size (it takes
  tens of seconds to minutes);
- peak RSS (VmHWM) of estimation + orientation, each size in a fresh subprocess, with the per-point
  figure and its extrapolation to 10M points.

Clouds: the three aligned bunny scans (110,732 points) when the shared data is present, a noisy
torus otherwise, resampled with jitter to each size.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def cloud(n: int, seed: int = 0) -> np.ndarray:
    """n points: the aligned bunny scans (subsampled) up to their 110,732 points; above that, points
    sampled area-uniformly on Stanford's reconstruction (bun_zipper_res2) with 0.1 mm noise; a torus
    when the shared data is absent."""
    rng = np.random.default_rng(seed)
    data = Path(os.environ.get("RECON_DATA", ROOT.parent / "shared" / "data")) / "stanford_bunny"
    if (data / "scans/bun3.conf").is_file():
        from recon.io.points import read_points

        base = read_points(data / "scans/bun3.conf").points
        if n <= len(base):
            return base[np.sort(rng.permutation(len(base))[:n])]
        import open3d as o3d

        mesh = o3d.io.read_triangle_mesh(str(data / "reference/bun_zipper_res2.ply"))
        v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
        tri = rng.choice(len(f), n, p=area / area.sum())
        r1, r2 = rng.uniform(size=(2, n))
        s1 = np.sqrt(r1)[:, None]
        p = (1 - s1) * a[tri] + s1 * (1 - r2[:, None]) * b[tri] + s1 * r2[:, None] * c[tri]
        return p + rng.normal(scale=1e-4, size=p.shape)
    u, v = rng.uniform(0, 2 * np.pi, (2, n))
    return np.c_[(1 + 0.4 * np.cos(v)) * np.cos(u), (1 + 0.4 * np.cos(v)) * np.sin(u), 0.4 * np.sin(v)]


def median_time(fn, repeat):
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def median_times(fns, repeat):
    """Median wall time of each function, run interleaved (a, b, c, a, b, c, ...) so that a burst of
    load on a shared machine falls on all of them alike."""
    ts = [[] for _ in fns]
    for _ in range(repeat):
        for t_list, fn in zip(ts, fns):
            t = time.perf_counter()
            fn()
            t_list.append(time.perf_counter() - t)
    return [float(np.median(t)) for t in ts]


def _ckdtree_knn(points, k):
    """scipy's cKDTree kNN as recon used it before the grid search: build + query on all cores."""
    from scipy.spatial import cKDTree

    return cKDTree(points, balanced_tree=False).query(points, k=k + 1, workers=-1)[1]


def _o3d_knn(points, k):
    """Open3D's multi-threaded kNN (nanoflann): index + query."""
    import open3d.core as o3c

    nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(points))
    nns.knn_index()
    return nns.knn_search(o3c.Tensor(points), k + 1)[0].numpy()


def _peak_rss_kib() -> int:
    """This process's peak RSS (VmHWM).  Not ru_maxrss: Linux carries that across exec from the parent."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    raise RuntimeError("no VmHWM in /proc/self/status")


def memory_child(n: int) -> None:
    """Run estimation + orientation on n points; print peak RSS (VmHWM) as JSON."""
    from recon.normals import estimate_normals, orient_normals

    base = _peak_rss_kib()  # interpreter + numpy/scipy/numba
    rng = np.random.default_rng(0)
    p = np.empty((n, 3))
    for s in range(0, n, 1 << 20):  # a torus, generated in chunks so the input costs only its 24 B/point
        u, v = rng.uniform(0, 2 * np.pi, (2, min(1 << 20, n - s)))
        p[s:s + len(u)] = np.c_[(1 + 0.4 * np.cos(v)) * np.cos(u), (1 + 0.4 * np.cos(v)) * np.sin(u), 0.4 * np.sin(v)]
    t = time.perf_counter()
    nrm = estimate_normals(p, k=16)
    t_est = time.perf_counter() - t
    t = time.perf_counter()
    _, info = orient_normals(p, nrm, k=16)
    t_or = time.perf_counter() - t
    peak = _peak_rss_kib()
    print(json.dumps({"n": n, "peak_kib": peak, "before_kib": base, "t_est": t_est, "t_orient": t_or,
                      "components": info["components"]}))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 360_000])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-orient", action="store_true", help="estimation (and kNN) only")
    ap.add_argument("--o3d-orient-max", type=int, default=400_000, help="skip Open3D orientation above this size")
    ap.add_argument("--memory", type=int, nargs="*", default=[1_000_000])
    ap.add_argument("--memory-child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.memory_child:
        memory_child(args.memory_child)
        return

    import open3d as o3d

    from recon.normals import estimate_normals, orient_normals
    from recon.normals.estimate import knn, spatial_order

    k = 16
    estimate_normals(cloud(2000), k=k)  # compile the numba kernels outside the timing
    orient_normals(*(lambda p: (p, estimate_normals(p, k=k)))(cloud(2000)), k=k)
    print(f"threads: numba {__import__('numba').get_num_threads()}, cpus {os.cpu_count()}; k = {k}")
    for n in args.sizes:
        p = cloud(n)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        t_ours, t_o3d = median_times([lambda: estimate_normals(p, k=k),
                                      lambda: pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k + 1))],
                                     args.repeat)
        print(f"n={n:>9,}  estimate  recon {t_ours:8.3f} s   open3d {t_o3d:8.3f} s   recon/open3d {t_ours / t_o3d:5.2f}x")
        # the kNN alone (what estimation spends most of its time on), on the Morton-ordered points
        sp = np.ascontiguousarray(p[spatial_order(p)])
        t_knn, t_ckd, t_nns = median_times([lambda: knn(sp, k), lambda: _ckdtree_knn(sp, k), lambda: _o3d_knn(sp, k)],
                                           args.repeat)
        print(f"n={n:>9,}  kNN       recon {t_knn:8.3f} s   cKDTree {t_ckd:6.3f} s   open3d nns {t_nns:6.3f} s   "
              f"recon/cKDTree {t_knn / t_ckd:5.2f}x")
        if args.no_orient:
            continue
        nrm = estimate_normals(p, k=k)
        t_or = median_time(lambda: orient_normals(p, nrm, k=k), args.repeat)
        out, info = orient_normals(p, nrm, k=k)
        if n <= args.o3d_orient_max:
            pc.normals = o3d.utility.Vector3dVector(nrm)
            t = time.perf_counter()
            pc.orient_normals_consistent_tangent_plane(k)
            t_o3o = time.perf_counter() - t
            theirs = np.asarray(pc.normals)
            agree = float(np.mean(np.einsum("ij,ij->i", out, theirs) > 0))
            agree = max(agree, 1 - agree)  # Open3D has no outward rule: compare up to a global sign
            print(f"n={n:>9,}  orient    recon {t_or:8.3f} s   open3d {t_o3o:8.3f} s (1 run)   "
                  f"open3d/recon {t_o3o / t_or:6.1f}x   sign agreement {agree:.4f}   {info}")
        else:
            print(f"n={n:>9,}  orient    recon {t_or:8.3f} s   open3d skipped (> --o3d-orient-max)   {info}")
    for n in [] if args.no_orient else args.memory:
        res = subprocess.run([sys.executable, __file__, "--memory-child", str(n)], capture_output=True, text=True,
                             check=True)
        r = json.loads(res.stdout.strip().splitlines()[-1])
        gib = r["peak_kib"] / 2**20
        per_point = (r["peak_kib"] - r["before_kib"]) * 1024 / n
        print(f"memory n={n:>10,}: peak RSS {gib:6.2f} GiB (estimate {r['t_est']:.1f} s, orient {r['t_orient']:.1f} s); "
              f"{per_point:.0f} B/point above the {r['before_kib'] / 2**20:.2f} GiB baseline (input included) "
              f"-> 10M points ~ {(r['before_kib'] * 1024 + per_point * 1e7) / 2**30:.1f} GiB")


if __name__ == "__main__":
    main()
