"""Options shared by the commands that run the pipeline (reconstruct, batch): one copy of each."""

from __future__ import annotations

import argparse


def add_pipeline_options(p: argparse.ArgumentParser) -> None:
    """--config, --resolution | --voxel-size, --grid, --depth, --close-holes, --precision, --allow-outside-conf."""
    p.add_argument("--config", metavar="FILE", help="YAML preset (default: configs/default.yaml)")
    add_input_options(p)
    size = p.add_mutually_exclusive_group()
    size.add_argument("--resolution", type=int, metavar="N", help="cells along the longest side of the padded box")
    size.add_argument("--voxel-size", type=float, metavar="H", help="cell size in world units")
    p.add_argument("--grid", choices=("regular", "octree"), help="sampling grid (default from the config: regular)")
    p.add_argument("--depth", type=int, metavar="D", help="octree depth: 2**D cells along the longest side")
    p.add_argument("--close-holes", action="store_true", help="seal data holes wider than the band (watertight mesh)")
    p.add_argument("--precision", choices=("float32", "float64"),
                   help="type of the written vertex positions (default from the config: float32)")


def add_input_options(p: argparse.ArgumentParser) -> None:
    """--allow-outside-conf (also used by sweep, which has no other pipeline option)."""
    p.add_argument("--allow-outside-conf", action="store_true",
                   help="let a .conf name scans outside its own folder (after links and '..'); refused by default")


def input_overrides(args: argparse.Namespace) -> dict:
    """The config sections the input options change (``{}`` when none)."""
    return {"input": {"allow_outside_conf": True}} if getattr(args, "allow_outside_conf", False) else {}


def config_from_args(args: argparse.Namespace):
    """The YAML preset (or the defaults) with the command-line overrides applied, validated."""
    from recon.config import load_config

    cfg = load_config(args.config)
    grid: dict = {}
    if args.resolution is not None:
        grid["resolution"] = args.resolution
    if args.voxel_size is not None:
        grid["voxel_size"] = args.voxel_size
    if args.grid is not None:
        grid["kind"] = args.grid
    if args.depth is not None:
        grid["depth"] = args.depth
    overrides: dict = {"grid": grid} if grid else {}
    overrides.update(input_overrides(args))
    if args.close_holes:
        overrides["sdf"] = {"close_holes": True}
    if getattr(args, "precision", None) is not None:
        overrides["output"] = {"precision": args.precision}
    return cfg.replace(source="command line", **overrides) if overrides else cfg
