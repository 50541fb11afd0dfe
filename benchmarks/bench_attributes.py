"""What the mesh's vertex attributes (colours, normals, quality) cost: the same run with them on and off.

    .venv/bin/python benchmarks/bench_attributes.py [--points 360000] [--resolution 256] [--repeat 3]

The input is bench_reconstruct's ``bunny-dense`` case (the points the issue's ~360k-point
multi-view bunny run stands for, which the shared data does not hold: ``--points`` samples
area-uniformly on ``bun_zipper_res2`` with 0.1 mm noise), given a smooth colour per point (a
function of its position) so that the colour step has work to do.  Both settings run in this one
process, alternated, after one warm-up run each; the figures are medians over ``--repeat`` runs:

* ``attributes``: the pipeline's own timing of the attributes stage (colours, normals, quality);
* ``write``: the mesh writing (the attributes add 23 bytes per vertex to the PLY);
* the whole run's time with attributes on over off, wall-clock and CPU time of the process (all
  threads: steadier than the wall-clock on a loaded machine).

The issue's budget: the attribute steps add at most 10 % to the run (``attributes`` plus the extra
``write`` time over the run without them).  Times are wall-clock on a shared, noisy machine:
compare ratios.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from bench_reconstruct import DATA, _dense_bunny  # noqa: E402  one copy of the dense bunny


def _colors(points: np.ndarray) -> np.ndarray:
    """A smooth colour field over the bunny: each channel a cosine of one coordinate."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    t = (points - lo) / (hi - lo)
    return 0.5 + 0.5 * np.cos(np.pi * np.stack([2 * t[:, 0], 3 * t[:, 1], 4 * t[:, 2]], axis=1))


def main(argv=None) -> int:
    from recon.config import PipelineConfig
    from recon.io.mesh import read_mesh
    from recon.io.points import PointCloud
    from recon.pipeline import reconstruct

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=360_000)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    ref_path = DATA / "stanford_bunny" / "reference" / "bun_zipper_res2.ply"
    if not ref_path.is_file():
        print(f"skipped: {ref_path} not found (set RECON_DATA)")
        return 0
    points = _dense_bunny(args.points, read_mesh(ref_path))
    cloud = PointCloud(points=points, colors=_colors(points), source=f"{ref_path} (sampled)")
    base = PipelineConfig().replace(grid={"resolution": args.resolution}, source="bench_attributes")
    settings = {"on": base, "off": base.replace(output={"colors": False, "normals": False, "quality": False},
                                                source="bench_attributes")}
    runs: dict[str, list[dict]] = {"on": [], "off": []}
    with tempfile.TemporaryDirectory(prefix="recon-bench-attrs-") as tmp:
        for i in range(args.repeat + 1):  # the first round warms the kernels and caches
            for name, cfg in settings.items():
                out = Path(tmp) / f"{name}.ply"
                t0, c0 = time.perf_counter(), time.process_time()
                report = reconstruct(cloud, out, config=cfg).report
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                if i:
                    runs[name].append({"wall": wall, "cpu": cpu, "size": out.stat().st_size, **report["timings"]})
    med = {name: {k: statistics.median(r.get(k, 0.0) for r in rs) for k in rs[0]} for name, rs in runs.items()}
    on, off = med["on"], med["off"]
    added = on.get("attributes", 0.0) + max(0.0, on["write"] - off["write"])
    print(f"bunny-dense: {args.points:,} points with colours, resolution {args.resolution}, "
          f"median of {args.repeat} runs each")
    for name in ("off", "on"):
        m = med[name]
        stages = ", ".join(f"{k} {m[k]:.2f}" for k in ("normals", "sdf", "extract", "validate", "trim",
                                                       "attributes", "write") if k in m)
        print(f"  attributes {name:3s}: {m['wall']:.2f} s ({stages}); PLY {m['size'] / 2**20:.1f} MiB")
    print(f"  attribute steps: {added:.3f} s = {added / off['wall']:.1%} of the run without them "
          f"(budget 10%); whole run on/off: {on['wall'] / off['wall']:.3f}x wall-clock, "
          f"{on['cpu'] / off['cpu']:.3f}x CPU time ({off['cpu']:.1f} s / {on['cpu']:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
