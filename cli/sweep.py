"""``recon sweep``: the pipeline at several grid resolutions, compared; a resolution picked."""

from __future__ import annotations

import argparse
import re
import sys

from cli._options import add_input_options, input_overrides
from recon.errors import InvalidInputError

_SIZE = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*([kKmMgGtT]?)(?:i?[bB])?\s*$")
_UNITS = {"": 2**30, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}


def parse_resolutions(text: str) -> list[int]:
    """``"32,64,128"`` -> ``[32, 64, 128]``; a bad item is refused by name."""
    out = []
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        try:
            n = int(item)
        except ValueError:
            raise InvalidInputError(f"--resolutions: expected comma-separated integers, got {item!r} in {text!r}") from None
        if n < 8:
            raise InvalidInputError(f"--resolutions: each must be at least 8, got {n}")
        out.append(n)
    if not out:
        raise InvalidInputError(f"--resolutions: expected at least one integer, got {text!r}")
    return out


def parse_memory(text: str) -> int:
    """``"4G"``, ``"512M"``, ``"1.5GiB"`` -> bytes; a bare number is GiB."""
    m = _SIZE.match(text)
    if not m:
        raise InvalidInputError(f"--max-memory: expected a size such as 4G or 512M, got {text!r}")
    value = float(m.group(1)) * _UNITS[m.group(2).lower()]
    if not value > 0:
        raise InvalidInputError(f"--max-memory: must be positive, got {text!r}")
    return int(value)


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "sweep",
        help="compare grid resolutions on one scan and pick one",
        description=(
            "Run the full pipeline at each resolution (each in a fresh process), record time per stage, "
            "peak memory, mesh counts and topology, and the error: the two-sided distance to --reference "
            "when given, else the distance from the input points to the mesh and the two-sided distance to "
            "the finest run, all relative to the bounding-box diagonal of the input. The convergence order "
            "between successive resolutions, log(error ratio) / log(resolution ratio), is about 2 where the "
            "grid limits accuracy. Writes DIR/index.html (the error plot beside a render of each run, each linked "
            "to its 3D view res_<N>.view.html), sweep.csv, sweep.json, summary.md, error.png, cost.png, "
            "renders.png, res_<N>.png and res_<N>.ply. Exit code 1 if any run failed or was refused; 3 (before any work) "
            "if an output would overwrite the input or the reference; 4 if another sweep or batch holds DIR's lock."
        ),
    )
    p.add_argument("input", metavar="INPUT", help="point cloud file")
    p.add_argument("--resolutions", default="32,64,128,256", metavar="N,N,...",
                   help="comma-separated resolutions (cells along the longest side; default: %(default)s)")
    p.add_argument("--grid", default="regular", metavar="KIND", help="grid kind (default: regular)")
    p.add_argument("--reference", metavar="MESH", help="true surface to measure the error against")
    p.add_argument("--target-error", type=float, metavar="E",
                   help="recommend the smallest resolution whose error / diagonal is at most E (e.g. 1e-3)")
    p.add_argument("--metric", choices=("mean", "p99", "hausdorff"), default="mean",
                   help="error statistic for the order and the recommendation (default: mean)")
    p.add_argument("--max-memory", metavar="SIZE",
                   help="refuse runs predicted to need more (e.g. 4G, 512M; default: grid.max_memory_gb, "
                        "else half the available memory)")
    p.add_argument("--timeout", type=float, metavar="S", help="seconds per run; a run over it is killed and failed")
    p.add_argument("--samples", type=int, default=100_000, metavar="N",
                   help="surface samples per mesh for two-sided distances (default: %(default)s)")
    p.add_argument("--no-renders", action="store_true", help="skip the offscreen renders and 3D views of the meshes")
    p.add_argument("--config", metavar="FILE", help="YAML preset (default: configs/default.yaml)")
    add_input_options(p)
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="folder for the tables, plots and meshes")
    p.add_argument("--json", action="store_true", help="print the sweep as JSON on stdout")
    p.set_defaults(run=run)
    return p


def run(args: argparse.Namespace) -> int:
    from recon.config import load_config
    from recon.pipeline import to_json
    from recon.jobs.sweep import format_summary, run_sweep, write_sweep_outputs

    resolutions = parse_resolutions(args.resolutions)
    cfg = load_config(args.config)
    if input_overrides(args):
        cfg = cfg.replace(source="command line", **input_overrides(args))
    if args.max_memory is not None:
        limit = parse_memory(args.max_memory)
    elif cfg.grid.max_memory_gb is not None:
        limit = int(cfg.grid.max_memory_gb * 2**30)
    else:
        limit = None
    if args.samples < 1:
        raise InvalidInputError(f"--samples: must be at least 1, got {args.samples}")
    if args.timeout is not None and not args.timeout > 0:
        raise InvalidInputError(f"--timeout: must be positive, got {args.timeout}")
    from recon.io._atomic import output_lock
    from recon.jobs.sweep import check_sweep_outputs

    check_sweep_outputs(args.input, resolutions, args.output, reference=args.reference)  # before the lock file
    with output_lock(args.output):  # one lock for the runs and the tables: no other sweep or batch in between
        result = _sweep(args, resolutions, cfg, limit, run_sweep, write_sweep_outputs)
    if args.json:
        sys.stdout.write(to_json({"runs": result.runs, "recommendation": result.recommendation, "info": result.info}))
    else:
        print(format_summary(result))
        print(f"outputs: {args.output}/ (index.html, sweep.csv, sweep.json, summary.md, *.png, res_<N>.ply)")
    return 0 if result.ok else 1


def _sweep(args, resolutions, cfg, limit, run_sweep, write_sweep_outputs):
    result = run_sweep(
        args.input,
        resolutions,
        config=cfg,
        reference=args.reference,
        target_error=args.target_error,
        metric=args.metric,
        grid_kind=args.grid,
        max_memory=limit,
        out_dir=args.output,
        n_samples=args.samples,
        timeout=args.timeout,
        progress=True,
    )
    write_sweep_outputs(result, args.output, renders=not args.no_renders)
    return result
