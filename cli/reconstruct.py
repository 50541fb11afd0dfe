"""``recon reconstruct``: one point cloud in, one checked mesh (and its report) out."""

from __future__ import annotations

import argparse
import sys


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "reconstruct",
        help="reconstruct a mesh from a point cloud",
        description=(
            "Load a point cloud (PLY, PCD, XYZ/PTS/TXT/CSV, LAS/LAZ, NPY/NPZ, OBJ/OFF/STL vertices, or a "
            "scanalyze .conf of several scans), estimate and orient normals, sample a band-limited signed "
            "distance on a regular grid, extract it with recon's marching cubes, check the result, and write "
            "the mesh (format by extension: .ply .obj .stl .off) with a JSON report beside it."
        ),
    )
    p.add_argument("input", metavar="INPUT", help="point cloud file")
    p.add_argument("-o", "--output", required=True, metavar="OUTPUT", help="mesh file to write (.ply .obj .stl .off)")
    p.add_argument("--config", metavar="FILE", help="YAML preset (default: configs/default.yaml)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--resolution", type=int, metavar="N", help="cells along the longest side of the padded box")
    size.add_argument("--voxel-size", type=float, metavar="H", help="cell size in world units")
    p.add_argument("--grid", choices=("regular", "octree"), help="sampling grid (default from the config: regular)")
    p.add_argument("--depth", type=int, metavar="D", help="octree depth: 2**D cells along the longest side")
    p.add_argument("--close-holes", action="store_true", help="seal data holes wider than the band (watertight mesh)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.set_defaults(run=run)
    return p


def run(args: argparse.Namespace) -> int:
    from recon.config import load_config
    from recon.pipeline import reconstruct, to_json
    from recon.report.summary import format_reconstruct_summary

    cfg = load_config(args.config)
    overrides: dict = {}
    if args.resolution is not None:
        overrides.setdefault("grid", {})["resolution"] = args.resolution
    if args.voxel_size is not None:
        overrides.setdefault("grid", {})["voxel_size"] = args.voxel_size
    if args.grid is not None:
        overrides.setdefault("grid", {})["kind"] = args.grid
    if args.depth is not None:
        overrides.setdefault("grid", {})["depth"] = args.depth
    if args.close_holes:
        overrides.setdefault("sdf", {})["close_holes"] = True
    if overrides:
        cfg = cfg.replace(**overrides)
    result = reconstruct(args.input, args.output, config=cfg)
    if args.json:
        sys.stdout.write(to_json(result.report))
    else:
        print(format_reconstruct_summary(result.report))
    return 0
