"""``recon check MESH... [--json] [--cross-check] [--self-intersections]``: the watertightness report.

Exit code 0 only if every mesh is watertight, 1 otherwise.  A file that cannot
be read is reported (one stderr line naming it; an ``"error"`` entry with
``--json``) and the other files are still checked; the exit code is then the
one of the first failure (4 I/O, 3 invalid content).
"""

from __future__ import annotations

import json
import sys

from recon.errors import InvalidInputError, ReconIOError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "check",
        help="report whether meshes are watertight, and what is wrong where",
        description="Topology and statistics of each mesh (PLY, OBJ, STL, OFF). "
        "Exit 0 only if every mesh is watertight.",
    )
    p.add_argument("meshes", nargs="+", metavar="MESH", help="mesh files")
    p.add_argument("--json", action="store_true", help="print a JSON list, one object per mesh")
    p.add_argument(
        "--cross-check", action="store_true", help="also run Open3D's and trimesh's checks and explain disagreements"
    )
    p.add_argument(
        "--self-intersections", action="store_true", help="also look for self-intersecting faces (pymeshlab)"
    )
    p.set_defaults(run=run)


def _summary(path: str, topo: dict, stats: dict) -> str:
    verdict = "watertight" if topo["watertight"] else "NOT watertight"
    lines = [
        f"{path}: {verdict}",
        f"  V {topo['n_vertices']}  E {topo['n_edges']}  F {topo['n_faces']}  components {topo['components']}"
        f"  euler {topo['euler']}  genus {topo['genus']}",
    ]
    problems = []
    for key, label in (
        ("boundary_edges", "boundary edges"),
        ("nonmanifold_edges", "non-manifold edges"),
        ("nonmanifold_vertices", "non-manifold vertices"),
        ("inconsistent_edges", "edges used twice in one direction"),
        ("degenerate_faces", "degenerate faces"),
        ("duplicated_faces", "duplicated faces"),
        ("unreferenced_vertices", "unreferenced vertices"),
        ("self_intersecting_faces", "self-intersecting faces"),
    ):
        n = topo.get(key)
        if n:
            where = topo["where"].get(key, [])
            extra = f" in {topo['boundary_loops']} loops {topo['boundary_loop_lengths']}" if key == "boundary_edges" else ""
            problems.append(f"  {n} {label}{extra}, e.g. {where[:4]}")
    lines += problems
    if stats.get("average_valence") is not None:
        lines.append(
            f"  area {stats['area']:.6g}  volume {stats['volume']:.6g}  average valence {stats['average_valence']:.3f}"
        )
    return "\n".join(lines)


def run(args) -> int:
    from cli.main import EXIT_INVALID_INPUT, EXIT_IO, EXIT_NEGATIVE, EXIT_OK, error_line
    from recon.io.mesh import read_mesh
    from recon.mesh.stats import mesh_statistics
    from recon.mesh.topology import check_mesh, cross_check

    results, code = [], EXIT_OK
    for path in args.meshes:
        try:
            mesh = read_mesh(path)
            report = check_mesh(mesh, self_intersections=args.self_intersections)
        except (ReconIOError, InvalidInputError, OSError) as exc:
            print(error_line(exc), file=sys.stderr)
            results.append({"path": path, "error": " ".join(str(exc).split())})
            if code in (EXIT_OK, EXIT_NEGATIVE):
                code = EXIT_INVALID_INPUT if isinstance(exc, InvalidInputError) else EXIT_IO
            continue
        item = {"path": path, "topology": report.to_dict(), "statistics": mesh_statistics(mesh)}
        if args.cross_check:
            item["cross_check"] = cross_check(mesh, report)
        results.append(item)
        if not report.watertight and code == EXIT_OK:
            code = EXIT_NEGATIVE
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        for item in results:
            if "error" in item:
                print(f"{item['path']}: error: {item['error']}")
                continue
            print(_summary(item["path"], item["topology"], item["statistics"]))
            for c in item.get("cross_check", {}).get("comparisons", []):
                if not c["agree"]:
                    print(f"  {c['peer']} disagrees on {c['quantity']} (recon {c['recon']}, {c['peer']} {c['theirs']}): {c['why']}")
            if "cross_check" in item and all(c["agree"] for c in item["cross_check"]["comparisons"]):
                print("  open3d and trimesh agree on every shared quantity")
    return code
