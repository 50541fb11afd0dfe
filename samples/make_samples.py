"""Write the small sample inputs of recon: virtual scans of analytic and CSG shapes.

Usage::

    .venv/bin/python samples/make_samples.py [--out samples] [--quiet]

Every file is a deterministic function of this script (fixed seeds, fixed
formatting): rerunning it gives the same bytes.  See ``samples/README.md`` for
what each file is.  The files are git-ignored; the script is the source.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from recon import synthetic  # noqa: E402
from recon.io._atomic import atomic_write_bytes  # noqa: E402


def ply_bytes(points: np.ndarray, normals: np.ndarray | None, comment: str) -> bytes:
    """Binary little-endian PLY with float32 vertex properties x y z [nx ny nz]."""
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
    header = ["ply", "format binary_little_endian 1.0", f"comment {comment}", f"element vertex {len(points)}"]
    header += [f"property float {n}" for n in names]
    header.append("end_header")
    cols = points if normals is None else np.hstack([points, normals])
    body = np.ascontiguousarray(cols, dtype="<f4").tobytes()
    return ("\n".join(header) + "\n").encode("ascii") + body


def xyz_bytes(points: np.ndarray) -> bytes:
    return "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in points).encode("ascii")


def make_all() -> dict[str, bytes]:
    """File name -> content of every sample."""
    torus = synthetic.Torus(major=1.0, minor=0.4)
    views = synthetic.viewpoints(torus, 14, seed=1)
    out = {}
    p, n, _ = synthetic.scan(torus, views, rays=96, seed=0)
    out["torus_scan.ply"] = ply_bytes(p, n, "recon sample: torus R=1 r=0.4, 14 virtual views, exact normals")
    p, n, _ = synthetic.scan(torus, views, rays=96, hole=((1.4, 0.0, 0.0), 0.25), seed=0)
    out["holey_scan.ply"] = ply_bytes(p, n, "recon sample: torus R=1 r=0.4 with no data within 0.25 of (1.4,0,0)")
    bracket = synthetic.bracket_with_hole()
    views = synthetic.viewpoints(bracket, 20, seed=1)
    p, n, _ = synthetic.scan(bracket, views, rays=72, noise=0.004, seed=2)
    out["noisy_scan.ply"] = ply_bytes(p, n, "recon sample: bored block + sphere, 20 views, range noise sd 0.004, exact normals")
    p, _, _ = synthetic.scan(bracket, views, rays=64, seed=3)
    out["csg_scan.xyz"] = xyz_bytes(p)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Write recon's sample inputs (virtual scans).")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent), help="output folder (default: samples/)")
    parser.add_argument("--quiet", action="store_true", help="print nothing")
    args = parser.parse_args(argv)
    out = Path(args.out)
    for name, data in make_all().items():
        atomic_write_bytes(out / name, data)
        if not args.quiet:
            print(f"{out / name}: {len(data) / 1024:.0f} KiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
