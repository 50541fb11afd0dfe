"""Distances and the sweep's memory model, measured side by side in one run.

1. ``recon.mesh.distance.two_sided_distance`` against PyMeshLab's ``get_hausdorff_distance``
   (sampled both ways, as ours is) on a reconstructed sphere against a fine icosphere:
   median time of 3 and the mean / Hausdorff values each reports.
2. ``recon sweep`` on a 100k-point sphere at 64, 128, 256: the memory predicted before each
   run against the measured peak-minus-baseline of its spawned worker, and time per run.

Run: ``.venv/bin/python benchmarks/bench_sweep.py``.  Distance cost grows linearly with the
samples and as log(F) per query with the faces; the sweep's memory and time grow ~N^3 for the
dense grid and ~N^2 for the surface.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _median_time(fn, repeat=3):
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def bench_distance(tmp: Path) -> None:
    import pymeshlab
    import trimesh

    from recon.config import PipelineConfig
    from recon.mesh.distance import two_sided_distance
    from recon.mesh.mesh import Mesh
    from recon.pipeline import reconstruct
    from recon.synthetic import Sphere, sample_surface

    p, n = sample_surface(Sphere(), 50_000, seed=1)
    src = tmp / "s.xyzn"
    np.savetxt(src, np.hstack([p, n]), fmt="%.9f")
    mesh = reconstruct(src, config=PipelineConfig().replace(grid={"resolution": 128}, validation={"compare_skimage": False})).mesh
    ico = trimesh.creation.icosphere(subdivisions=7)
    ref = Mesh(np.asarray(ico.vertices), np.asarray(ico.faces))
    ns = 100_000
    t_ours, ours = _median_time(lambda: two_sided_distance(mesh, ref, n_samples=ns))

    def meshlab():
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(mesh.vertices, mesh.faces))
        ms.add_mesh(pymeshlab.Mesh(ref.vertices, ref.faces))
        ab = ms.get_hausdorff_distance(sampledmesh=0, targetmesh=1, samplenum=ns, samplevert=True, sampleface=True)
        ba = ms.get_hausdorff_distance(sampledmesh=1, targetmesh=0, samplenum=ns, samplevert=True, sampleface=True)
        return ab, ba

    t_ml, (ab, ba) = _median_time(meshlab)
    print(f"two-sided distance, {mesh.n_faces:,} faces vs {ref.n_faces:,} faces, {ns:,} samples per side (median of 3)")
    print(f"  recon      {t_ours:7.3f} s   mean {ours['mean']:.4e}  hausdorff {ours['hausdorff']:.4e}")
    ml_mean = 0.5 * (ab["mean"] + ba["mean"])
    ml_max = max(ab["max"], ba["max"])
    print(f"  pymeshlab  {t_ml:7.3f} s   mean {ml_mean:.4e}  hausdorff {ml_max:.4e}")
    print(f"  ratio recon / pymeshlab: time {t_ours / t_ml:.2f}x, mean {ours['mean'] / ml_mean:.3f}, "
          f"hausdorff {ours['hausdorff'] / ml_max:.3f}")


def bench_memory_model(tmp: Path) -> None:
    from recon.jobs.sweep import run_sweep
    from recon.synthetic import Sphere, sample_surface

    p, n = sample_surface(Sphere(), 100_000, seed=1)
    src = tmp / "s100k.xyzn"
    np.savetxt(src, np.hstack([p, n]), fmt="%.9f")
    result = run_sweep(src, [64, 128, 256], n_samples=50_000)
    print("sweep on a 100k-point sphere (pipeline defaults, one spawned worker per run)")
    print("  res   grid          faces     run s  wall s  peak MiB  delta MiB  predicted MiB  predicted/delta")
    for r in result.runs:
        if r["status"] != "ok":
            print(f"  {r['resolution']:4d}  {r['status']}: {r['message']}")
            continue
        print(
            f"  {r['resolution']:4d}  {'x'.join(map(str, r['grid_shape'])):12s}  {r['faces']:8,d}  "
            f"{r['timings']['total']:6.2f}  {r['wall_s']:6.2f}  {r['peak_memory_mb']:8.0f}  "
            f"{r['memory_delta_mb']:9.0f}  {r['predicted_memory_mb']:13.0f}  "
            f"{r['predicted_memory_mb'] / r['memory_delta_mb']:15.2f}"
        )
    print("  orders (mean, points):", [None if r["order"] is None else round(r["order"], 2) for r in result.runs])


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as d:
        bench_distance(Path(d))
        bench_memory_model(Path(d))
