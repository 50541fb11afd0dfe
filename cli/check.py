"""``recon check MESH... [--json] [--cross-check] [--no-self-intersections]``: the watertightness report.

Exit code 0 only if every mesh is watertight, 1 otherwise.  Every file is
checked on its own: one that cannot be read or checked is reported (one stderr
line naming it; an ``"error"`` entry with ``--json``) and the others are still
checked; the exit code is then the one of the first failure (4 I/O, 3 invalid
content, e.g. an empty file or a mesh without faces, 70 a recon bug).  The text
report of each file is printed as soon as it is done; ``--json`` prints the
whole list at the end.

``--cross-check`` runs the peers (Open3D, trimesh) in child processes within
``--peer-timeout`` seconds (default: 9x recon's own check time, at least 30 s);
a peer's crash or timeout is reported and changes neither the verdict nor the
exit code.
"""

from __future__ import annotations

import argparse
import json
import sys

from recon.errors import InvalidInputError, describe_bug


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
        "--peer-timeout", type=_positive_seconds, default=None, metavar="SECONDS",
        help="wall-clock limit of the --cross-check peers per mesh (default: 9x recon's own check, at least 30 s, so that the whole run stays within 10x it); "
        "Open3D's all-pairs self-intersection test is skipped when it cannot finish within it",
    )
    p.add_argument(
        "--self-intersections", action=argparse.BooleanOptionalAction, default=True,
        help="look for faces that cross each other, with recon's exact test (default: on; it costs about 3x the "
        "rest of the check, some 60k faces a second per core; --no-self-intersections skips it)",
    )
    p.set_defaults(run=run)


def _positive_seconds(text: str) -> float:
    import math

    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (math.isfinite(x) and x > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return x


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


def _cross_check_lines(cc: dict) -> list[str]:
    lines = []
    for p in cc["peers"]:
        if p["status"] != "ok":
            lines.append(f"  {p['peer']}: {p['status']}")
    for sk in cc["skipped"]:
        lines.append(f"  {sk['why']}")
    if cc.get("open3d", {}).get("faces_left_out"):
        lines.append(f"  open3d was given the mesh without its {cc['open3d']['faces_left_out']} faces that repeat "
                     "a vertex (its vertex-manifold test crashes on them)")
    pairs = (cc.get("open3d_pairs") or {}).get("summary")
    if pairs and not any(pairs in c.get("why", "") for c in cc["comparisons"]):
        lines.append(f"  {pairs}")
    for c in cc["comparisons"]:
        if not c["agree"]:
            lines.append(f"  {c['peer']} disagrees on {c['quantity']} (recon {c['recon']}, {c['peer']} {c['theirs']}): {c['why']}")
    compared = {c["peer"] for c in cc["comparisons"]}
    if cc["comparisons"] and all(c["agree"] for c in cc["comparisons"]):
        verb = "agree" if len(compared) > 1 else "agrees"
        lines.append(f"  {' and '.join(sorted(compared))} {verb} on every shared quantity")
    return lines


def check_one(path: str, args) -> tuple[dict, int]:
    """Read and check one file: ``(item, code)``, ``code`` 0 or 1 (verdict) or the failure's exit code."""
    import time

    from cli.main import EXIT_NEGATIVE, EXIT_OK
    from recon.io.mesh import read_mesh
    from recon.mesh.stats import mesh_statistics
    from recon.mesh.topology import check_mesh, cross_check

    mesh = read_mesh(path)
    if mesh.n_faces == 0:
        raise InvalidInputError(f"{path}: the file holds no faces ({mesh.n_vertices} vertices); expected a triangle mesh")
    t0 = time.perf_counter()
    report = check_mesh(mesh, self_intersections=args.self_intersections)
    seconds = time.perf_counter() - t0
    item = {"path": path, "topology": report.to_dict(), "statistics": mesh_statistics(mesh)}
    if args.cross_check:
        item["cross_check"] = cross_check(mesh, report, timeout=args.peer_timeout, recon_seconds=seconds)
    return item, (EXIT_OK if report.watertight else EXIT_NEGATIVE)


def run(args) -> int:
    from cli.main import EXIT_INTERNAL, EXIT_NEGATIVE, EXIT_OK, exit_code_for

    results, code = [], EXIT_OK
    for path in args.meshes:
        try:
            item, verdict = check_one(path, args)
        except (KeyboardInterrupt, BrokenPipeError):
            raise
        except Exception as exc:  # one file's failure, whatever it is, never loses the others
            fail = exit_code_for(exc)
            if fail == EXIT_INTERNAL:
                # a bug: name the exception and where in recon, never its text (it may quote the file)
                msg = describe_bug(exc)
                print(f"recon: {path}: {msg}", file=sys.stderr)
            else:
                msg = " ".join(str(exc).split()) or type(exc).__name__
                if not msg.startswith(str(path)):  # a stage's message: say which file it is about
                    msg = f"{path}: {msg}"
                print(f"recon: error: {msg}", file=sys.stderr)
            item = {"path": path, "error": msg}
            if code in (EXIT_OK, EXIT_NEGATIVE):
                code = fail
            verdict = None
        results.append(item)
        if verdict == EXIT_NEGATIVE and code == EXIT_OK:
            code = EXIT_NEGATIVE
        if not args.json:
            if "error" in item:
                print(f"{item['path']}: error: {item['error']}", flush=True)
                continue
            print(_summary(item["path"], item["topology"], item["statistics"]))
            if "cross_check" in item:
                for line in _cross_check_lines(item["cross_check"]):
                    print(line)
            sys.stdout.flush()
    if args.json:
        print(json.dumps(results, indent=2))
    return code
