"""Signed-distance stage: time, sparsity and accuracy, beside Open3D Poisson in the same run.

    .venv/bin/python benchmarks/bench_sdf.py [--repeat 2] [--threads T] [--no-bunny] [--no-poisson]

Prints, for a 100k-point torus with exact normals and for the three real bunny
scans (normals by recon's estimate_normals + orient_normals): the median time of
``sample_sdf`` at resolutions 128/256/512 (on ``--threads`` numba threads: the
evaluation runs in parallel over 32**3-point bricks), its peak memory (``VmHWM``
reset before each configuration, minus the resident size then: what the call
itself added), grid points evaluated as a fraction of the grid size (nx*ny*nz),
and, for the torus, the accuracy figure of issue 4 item 7: mean
two-sided distance between the mesh (recon.marching_cubes of the field) and the
analytic torus, divided by the bounding-box diagonal.  Mesh -> surface is the
mean |sdf| of the mesh vertices; surface -> mesh the mean point-to-triangle
distance of 200k fresh uniform surface samples (Open3D raycasting scene).
Open3D Poisson depth 8 on the same torus samples is measured the same way.

Scaling: the evaluation does ``n_samples * (band / h)**3`` point visits, and the
band is ``2.5 * spacing + 2 h``, so once ``h`` is well below the spacing time grows
about 8x per doubling of the resolution (and falls with the thread count); the
grid-sized arrays (values, and sign resolution's labels and masks, now the
memory peak) grow 8x too.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import recon  # noqa: E402
from recon import synthetic  # noqa: E402
from recon.sdf.grid import sample_sdf  # noqa: E402


def timed(fn, repeat):
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def _status_mib(field):
    with open("/proc/self/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def timed_peak(fn, repeat):
    """``timed`` plus the peak resident memory the calls added, MiB (NaN where VmHWM cannot be reset)."""
    gc.collect()
    try:  # hand freed heap back to the system, or the calls reuse it unseen by VmHWM
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        with open("/proc/self/clear_refs", "w") as fh:  # "5" resets VmHWM to the current RSS
            fh.write("5")
    except OSError:
        return (*timed(fn, repeat), float("nan"))
    base = _status_mib("VmRSS")
    t, out = timed(fn, repeat)
    return t, out, _status_mib("VmHWM") - base


def two_sided(shape, vertices, faces, seed=7):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32)))
    q, _ = synthetic.sample_surface(shape, 200000, seed=seed)
    s2m = float(scene.compute_distance(o3d.core.Tensor(q.astype(np.float32))).numpy().mean())
    m2s = float(np.abs(shape.sdf(vertices)).mean())
    d = shape.diagonal
    return m2s / d, s2m / d, (m2s + s2m) / 2 / d


def torus_section(repeat, poisson):
    torus = synthetic.Torus(1.0, 0.4)
    p, n = synthetic.sample_surface(torus, 100000, seed=1)
    print(f"torus R=1 r=0.4, {len(p)} samples with exact normals, diagonal {torus.diagonal:.3f}")
    sample_sdf(p, n, resolution=32)  # compile the kernels outside the timings
    print(f"{'method':>6} {'N':>4} {'sdf s':>7} {'peak MiB':>8} {'evaluated':>10} {'/grid':>7} {'faces':>8} "
          f"{'m->s':>9} {'s->m':>9} {'two-sided':>9}")
    for method, res in [("simls", 128), ("simls", 240), ("simls", 256), ("simls", 512), ("hoppe", 240), ("imls", 240)]:
        t, g, mem = timed_peak(lambda: sample_sdf(p, n, resolution=res, method=method), repeat)
        m = recon.marching_cubes(g.values, 0.0, spacing=(g.voxel_size,) * 3, origin=g.origin)
        a, b, c = two_sided(torus, m.vertices, m.faces)
        ev = g.info["points_evaluated"]
        print(f"{method:>6} {res:>4} {t:7.2f} {mem:8.0f} {ev:10d} {ev / g.values.size:7.4f} {m.n_faces:8d} "
              f"{a:9.2e} {b:9.2e} {c:9.2e}")
    if poisson:
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        pc.normals = o3d.utility.Vector3dVector(n)
        t, (mesh, _), mem = timed_peak(
            lambda: o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=8), repeat)
        v = np.asarray(mesh.vertices)
        f = np.asarray(mesh.triangles)
        a, b, c = two_sided(torus, v, f)
        print(f"{'o3d Poisson d8':>11} {t:7.2f} {mem:8.0f} {'':>18} {len(f):8d} {a:9.2e} {b:9.2e} {c:9.2e}")


def bunny_section(repeat):
    conf = ROOT.parent / "shared" / "data" / "stanford_bunny" / "scans" / "bun3.conf"
    if not conf.is_file():
        print(f"bunny: {conf} not found, skipped")
        return
    cloud = recon.read_points(str(conf))
    pts = cloud.points
    t0 = time.perf_counter()
    nrm = recon.estimate_normals(pts)
    if isinstance(nrm, tuple):
        nrm = nrm[0]
    nrm = recon.orient_normals(pts, nrm, viewpoints=cloud.viewpoints)
    if isinstance(nrm, tuple):
        nrm = nrm[0]
    tn = time.perf_counter() - t0
    print(f"\nbunny, three aligned scans: {len(pts)} points, normals estimated and oriented in {tn:.1f} s")
    print(f"{'N':>4} {'sdf s':>7} {'peak MiB':>8} {'evaluated':>10} {'/grid':>7} {'open':>5} {'faces':>8} {'band':>9}")
    for res in (128, 256, 512):
        t, g, mem = timed_peak(lambda: sample_sdf(pts, nrm, resolution=res), repeat)
        m = recon.marching_cubes(g.values, 0.0, spacing=(g.voxel_size,) * 3, origin=g.origin)
        ev = g.info["points_evaluated"]
        print(f"{res:>4} {t:7.2f} {mem:8.0f} {ev:10d} {ev / g.values.size:7.4f} {g.info['open_regions']:>5} "
              f"{m.n_faces:8d} {g.info['band']:9.2e}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="numba threads (default: numba's, all cores)")
    ap.add_argument("--no-bunny", action="store_true")
    ap.add_argument("--no-poisson", action="store_true")
    args = ap.parse_args(argv)
    import numba

    if args.threads:
        numba.set_num_threads(args.threads)
    print(f"numba threads: {numba.get_num_threads()}; median of {args.repeat}")
    torus_section(args.repeat, not args.no_poisson)
    if not args.no_bunny:
        bunny_section(args.repeat)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
