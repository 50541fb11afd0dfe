"""``recon batch``: many point clouds in, a mesh and a report per scan and a summary out."""

from __future__ import annotations

import argparse
import sys

from cli._options import add_pipeline_options, config_from_args


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "batch",
        help="reconstruct many scans, in parallel, resumably",
        description=(
            "Reconstruct every scan named (files, folders, globs), each in its own worker process, into "
            "OUTDIR/<name>.ply with <name>.report.json and a <name>.png thumbnail; then write "
            "OUTDIR/summary.csv, summary.json and index.html. A crashed, killed or timed-out scan fails "
            "alone. A rerun skips scans whose outputs are complete and whose input and config are "
            "unchanged. A named input that yields no scan (missing, a dangling link, a folder without point "
            "clouds, a FIFO or device, unreadable) is a failed row and the others run. Exit status 0 only when every "
            "scan succeeded (or was unchanged), 1 otherwise, 130 when interrupted (143 SIGTERM, 129 SIGHUP), 4 when "
            "no input yields a scan, OUTDIR is unusable, or another batch or sweep holds OUTDIR's lock."
        ),
    )
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="point-cloud file, folder of them, or glob ('**' recurses)")
    p.add_argument("-o", "--output", "--outdir", dest="outdir", required=True, metavar="OUTDIR", help="output folder")
    add_pipeline_options(p)
    p.add_argument("-j", "--jobs", type=int, default=1, metavar="N", help="scans at once (default: 1)")
    p.add_argument(
        "--scheduler", metavar="ADDRESS",
        help="run on Dask: 'local' starts a LocalCluster of --jobs workers; tcp://HOST:PORT joins a running scheduler",
    )
    p.add_argument("--stage", action="store_true",
                   help="with --scheduler: ship inputs to the workers and outputs back (no shared filesystem)")
    p.add_argument("--tiles", metavar="auto|N|AxBxC",
                   help="reconstruct each scan tile by tile in its own process (scans bigger than one piece); "
                        "the mesh is the untiled one, exactly")
    p.add_argument("--timeout", type=float, metavar="SECONDS", help="kill a scan's attempt after this long (default: none)")
    p.add_argument("--retries", type=int, default=1, metavar="N",
                   help="further attempts after a crash, out-of-memory or timeout (default: 1)")
    p.add_argument("--format", default="ply", choices=("ply", "obj", "stl", "off"), help="mesh format (default: ply)")
    p.add_argument("--thumbnail-size", type=int, default=256, metavar="PX", help="thumbnail size (default: 256)")
    p.add_argument("--force", action="store_true", help="redo scans whose outputs are complete and unchanged")
    p.add_argument("--json", action="store_true", help='print {"scans": [...], "totals": {...}} as JSON on stdout')
    p.add_argument("-q", "--quiet", action="store_true", help="no progress display")
    p.set_defaults(run=run)
    return p


def run(args: argparse.Namespace) -> int:
    from recon.errors import InvalidInputError
    from recon.pipeline import to_json
    from recon.jobs.batch import batch_exit_code, run_batch
    from recon.jobs.progress import make_progress

    if args.thumbnail_size < 16:
        raise InvalidInputError(f"--thumbnail-size: expected at least 16 pixels, got {args.thumbnail_size}")
    cfg = config_from_args(args)
    result = run_batch(
        args.inputs,
        args.outdir,
        config=cfg,
        jobs=args.jobs,
        scheduler=args.scheduler,
        timeout=args.timeout,
        retries=args.retries,
        suffix="." + args.format,
        thumbnail_size=args.thumbnail_size,
        force=args.force,
        stage=args.stage,
        tiles=args.tiles,
        progress=None if args.quiet else make_progress(sys.stderr),
    )
    if args.quiet:  # no progress display, whose FAILED line would name it: one line per unusable input
        for row in result["scans"]:
            if row["status"] == "failed" and row.get("attempts") == 0:
                print(f"recon: batch: {row['error'].partition(': ')[2] or row['error']} (failed, the others ran)",
                      file=sys.stderr)
    else:
        for path in result["totals"].get("ignored_inputs", []):
            print(f"recon: batch: not reading {path}: an output an earlier batch wrote in {args.outdir}", file=sys.stderr)
    if args.json:
        sys.stdout.write(to_json(result))
    return batch_exit_code(result)
