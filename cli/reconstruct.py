"""``recon reconstruct``: one point cloud in, one checked mesh (and its report) out."""

from __future__ import annotations

import argparse
import sys

from cli._options import add_pipeline_options, config_from_args


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "reconstruct",
        help="reconstruct a mesh from a point cloud",
        description=(
            "Load a point cloud (PLY, PCD, XYZ/PTS/TXT/CSV, LAS/LAZ, NPY/NPZ, OBJ/OFF/STL vertices, or a "
            "scanalyze .conf of several scans), estimate and orient normals, sample a band-limited signed "
            "distance on a regular grid, extract it with recon's marching cubes, check the result, and write "
            "the mesh (format by extension: .ply .obj .stl .off) with a JSON report beside it, as one set. "
            "An OUTPUT (or its report) that is the INPUT, or a scan its .conf names, is refused (exit 3)."
        ),
    )
    p.add_argument("input", metavar="INPUT", help="point cloud file")
    p.add_argument("-o", "--output", required=True, metavar="OUTPUT", help="mesh file to write (.ply .obj .stl .off)")
    add_pipeline_options(p)
    p.add_argument("--tiles", metavar="auto|N|AxBxC",
                   help="reconstruct tile by tile (one scan bigger than one process); the mesh is the untiled one, "
                        "exactly. auto: about a million points a tile")
    p.add_argument("--scheduler", metavar="local|tcp://HOST:PORT", default=None,
                   help="with --tiles: Dask scheduler (default: local, a LocalCluster of --jobs workers)")
    p.add_argument("--jobs", type=int, default=None, metavar="N", help="with --tiles: LocalCluster workers (default 2)")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="with --tiles: cores each worker uses (default: this machine's cores / --jobs)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.set_defaults(run=run)
    return p


def run(args: argparse.Namespace) -> int:
    from recon.pipeline import reconstruct, to_json
    from recon.report.summary import format_reconstruct_summary

    cfg = config_from_args(args)
    if args.tiles is None:
        if args.scheduler is not None or args.jobs is not None or args.threads is not None:
            from recon.errors import InvalidInputError

            raise InvalidInputError("--scheduler, --jobs and --threads go with --tiles")
        result = reconstruct(args.input, args.output, config=cfg, keep_grid=False)
    else:
        from recon.jobs.tiles import reconstruct_tiled

        jobs = 2 if args.jobs is None else args.jobs
        if jobs < 1:
            from recon.errors import InvalidInputError

            raise InvalidInputError(f"--jobs must be at least 1, got {jobs}")
        if args.threads is not None and args.threads < 1:
            from recon.errors import InvalidInputError

            raise InvalidInputError(f"--threads must be at least 1, got {args.threads}")
        result = reconstruct_tiled(args.input, args.output, config=cfg, tiles=args.tiles,
                                   scheduler=args.scheduler or "local", jobs=jobs, threads=args.threads,
                                   progress=lambda stage, text: print(f"[tiles] {stage}: {text}", file=sys.stderr))
    if args.json:
        sys.stdout.write(to_json(result.report))
    else:
        print(format_reconstruct_summary(result.report))
    return 0
