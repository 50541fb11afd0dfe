"""The pipeline's stage table on real clouds, as a command, beside Open3D Poisson, in one run.

    .venv/bin/python benchmarks/bench_pipeline_stages.py [--case scans|dense360k|dense4m|all]
                                                         [--repeat 3] [--skip-open3d]

Cases (issue 13 point 3):

* ``scans``: the real Stanford bunny scans aligned by ``bun3.conf`` (the three the shared data
  holds), read from their ASCII PLY files;
* ``dense360k``: 360k points sampled on ``bun_zipper_res2`` with 0.1 mm noise (the size the issue
  quotes for the ten-scan set, which the shared data does not hold), no normals;
* ``dense4m``: 4M points sampled alike, no normals, at ``--dense-resolution`` (default 512).

recon runs as a command (``python -m cli.main reconstruct ... --json``) in a fresh process, so its
time includes interpreter start, imports and loading numba's cached kernels; its peak memory is
that process's (RUSAGE_CHILDREN of a fresh wrapper).  The stage table is the report's
``timings``.  Open3D (scans and dense360k): its normals (KNN 16, tangent-plane orientation 16) and
Poisson depth 8, via ``bench_reconstruct.py``'s worker, in its own process.  Medians over
``--repeat`` runs; the machine's load average is printed before and after (shared, noisy 2-core
box: compare ratios).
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
sys.path.insert(0, str(ROOT / "benchmarks"))
DATA = Path(os.environ.get("RECON_DATA", ROOT.parent / "shared" / "data"))

# a fresh wrapper per run: its children's peak RSS is the command's alone
_WRAP = (
    "import resource, subprocess, sys, time\n"
    "t = time.perf_counter(); r = subprocess.run(sys.argv[1:], capture_output=True, text=True)\n"
    "dt = time.perf_counter() - t\n"
    "sys.stderr.write(r.stderr)\n"
    "print(r.returncode, dt, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
    "print(r.stdout)\n"
)


def run_command(inp: Path, out: Path, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "cli.main", "reconstruct", str(inp), "-o", str(out), "--json", *extra]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", _WRAP, *cmd], capture_output=True, text=True, cwd=ROOT, env=env)
    head, _, body = r.stdout.partition("\n")
    rc, wall, rss_kb = head.split()
    if int(rc) != 0:
        return {"error": (r.stderr.strip().splitlines() or [f"exit {rc}"])[-1]}
    report = json.loads(body)
    return {"time": float(wall), "peak_mb": int(rss_kb) / 1024, "timings": report["timings"],
            "faces": report.get("mesh", {}).get("faces", report.get("faces"))}


def sampled_bunny(n: int, path: Path) -> Path:
    from bench_reconstruct import _dense_bunny

    from recon.io.mesh import read_mesh

    ref = read_mesh(DATA / "stanford_bunny" / "reference" / "bun_zipper_res2.ply")
    np.save(path, _dense_bunny(n, ref))
    return path


def open3d_poisson(points: np.ndarray, tmp: Path, repeat: int) -> dict:
    from bench_reconstruct import run_worker

    npz = tmp / "o3d_in.npz"
    np.savez(npz, points=points)
    runs = [run_worker("poisson", str(npz), str(tmp / "o3d.ply"), 0, False) for _ in range(repeat)]
    if "error" in runs[0]:
        return runs[0]
    return {"time": statistics.median(r["time"] for r in runs), "peak_mb": max(r["peak_mb"] for r in runs)}


def case_rows(name: str, inp: Path, extra: list[str], points, args, tmp: Path) -> dict:
    runs = [run_command(inp, tmp / f"{name}.ply", extra) for _ in range(args.repeat)]
    if "error" in runs[0]:
        return {"case": name, "error": runs[0]["error"]}
    stages = {k: statistics.median(r["timings"][k] for r in runs) for k in runs[0]["timings"]}
    row = {"case": name, "time": statistics.median(r["time"] for r in runs), "times": [r["time"] for r in runs],
           "peak_mb": max(r["peak_mb"] for r in runs), "stages": stages, "faces": runs[0]["faces"]}
    if points is not None and not args.skip_open3d:
        row["open3d"] = open3d_poisson(points, tmp, args.repeat)
    return row


def print_row(row: dict) -> None:
    if "error" in row:
        print(f"{row['case']}: error: {row['error']}")
        return
    print(f"\n{row['case']}: command {row['time']:.2f} s (runs {', '.join(f'{t:.2f}' for t in row['times'])}),"
          f" peak {row['peak_mb']:.0f} MiB, {row['faces']} faces")
    for k, v in row["stages"].items():
        print(f"  {k:24} {v:8.3f} s")
    o3d = row.get("open3d")
    if o3d and "error" not in o3d:
        print(f"  Open3D normals + Poisson depth 8: {o3d['time']:.2f} s, peak {o3d['peak_mb']:.0f} MiB;"
              f" recon / Open3D = {row['time'] / o3d['time']:.3f}")
    elif o3d:
        print(f"  Open3D: error: {o3d['error']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=("scans", "dense360k", "dense4m", "all"), default="all")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--dense-resolution", type=int, default=512)
    ap.add_argument("--skip-open3d", action="store_true")
    args = ap.parse_args(argv)
    print(f"load average (1, 5, 15 min): {os.getloadavg()}", flush=True)
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        if args.case in ("scans", "all"):
            from recon.io.points import read_points

            conf = DATA / "stanford_bunny" / "scans" / "bun3.conf"
            pts = read_points(conf).points
            print_row(case_rows("scans", conf, [], pts, args, tmp))
        if args.case in ("dense360k", "all"):
            inp = sampled_bunny(360_000, tmp / "dense360k.npy")
            print_row(case_rows("dense360k", inp, [], np.load(inp), args, tmp))
        if args.case in ("dense4m", "all"):
            inp = sampled_bunny(4_000_000, tmp / "dense4m.npy")
            print_row(case_rows("dense4m", inp, ["--resolution", str(args.dense_resolution)], None, args, tmp))
    print(f"\nload average at the end: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
