"""Watertight meshes from scans with holes: recon --close-holes beside Open3D Poisson (depth 8), one run.

    .venv/bin/python benchmarks/bench_close_holes.py [--repeat 3] [--case bunny|merged|holey|virtual|all]

Cases (each method in a fresh process, normals estimated by each tool unless the input has them):

* bunny: the three shared Stanford scans, ``bun3.conf`` (lines of sight: each scan looks along
  +z of its frame); recon as the command ``recon reconstruct bun3.conf -o m.ply --close-holes``
  (interpreter start, imports and normals included); Poisson on the same aligned points with
  Open3D's normals (KNN 16, tangent-plane orientation).
* merged: the same points in one PLY, no viewpoint (the far field signed by the indicator).
* holey: ``samples/holey_scan.ply`` (a torus with a data hole; genus 1 expected), its normals.
* virtual: virtual range scans the project makes (``recon.synthetic``) of closed shapes with
  occluded regions: the bracket (a box with a bore and a sphere on top, genus 1) from 6 views and
  a cup (a box with a deep well, genus 0) from 5 views, steep faces unseen; recon with the
  scanners' positions, normals estimated; the two-sided mean distance to the true surface (mesh
  vertices' |sdf|, and 100k true-surface samples to the mesh), relative to the box diagonal.

Printed: watertight, components, genus, the lid share (recon), time and peak memory, and the
ratios recon / Poisson.  Times are medians over ``--repeat`` runs on a shared, noisy 2-core
machine; compare ratios (the machine's load is printed).  recon's cost grows with the surface
(the band) plus one pass over the grid for the fill; Poisson's with its octree depth.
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
DATA = Path(os.environ.get("RECON_DATA", ROOT.parent / "shared" / "data"))
PY = sys.executable


def _peak_mb() -> float:
    from recon.pipeline import peak_memory_mb

    return peak_memory_mb()


def _recon_command(src: str, out: str) -> dict:
    """``recon reconstruct SRC -o OUT --close-holes`` as a user runs it; wall time and the report."""
    t0 = time.perf_counter()
    r = subprocess.run([PY, "-m", "cli.main", "reconstruct", src, "-o", out, "--close-holes"],
                       capture_output=True, text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    elapsed = time.perf_counter() - t0
    if r.returncode != 0:
        return {"error": (r.stderr.strip().splitlines() or ["failed"])[-1]}
    rep = json.loads(Path(out).with_name(Path(out).stem + ".report.json").read_text())
    return {"time": elapsed, "peak_mb": rep["peak_memory_mb"], "stages": rep["timings"], "lids": rep["lids"]}


def _worker_virtual(npz: str, out: str, resolution: int) -> dict:
    from recon.config import PipelineConfig
    from recon.io.points import PointCloud
    from recon.pipeline import reconstruct

    d = np.load(npz)
    cloud = PointCloud(points=d["points"], viewpoints=d["viewpoints"], source=npz)
    cfg = PipelineConfig().replace(grid={"resolution": resolution}, sdf={"close_holes": True})
    t0 = time.perf_counter()
    res = reconstruct(cloud, out, config=cfg)
    return {"time": time.perf_counter() - t0, "peak_mb": _peak_mb(), "stages": res.report["timings"],
            "lids": res.report["lids"]}


def _poisson(npz: str, out: str, given_normals: bool) -> dict:
    cmd = [PY, str(ROOT / "benchmarks" / "bench_reconstruct.py"), "--worker", "poisson", npz, out, "0",
           str(int(given_normals))]
    for _ in range(2):  # Open3D's tangent-plane orientation now and then dies (a signal): once more
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode == 0:
            return json.loads(r.stdout.strip().splitlines()[-1])
    return {"error": (r.stderr.strip().splitlines() or [f"failed, exit {r.returncode}"])[-1]}


def _quality(path: str) -> tuple:
    from recon.io.mesh import read_mesh
    from recon.mesh.topology import analyze_mesh

    mesh = read_mesh(path)
    t = analyze_mesh(mesh)
    return mesh, {"faces": mesh.n_faces, "watertight": t["watertight"], "genus": t["genus"],
                  "components": t["components"]}


def _median(runs: list[dict]) -> dict:
    ok = [r for r in runs if "error" not in r]
    if not ok:
        return runs[0]
    out = dict(ok[0])
    out["time"] = statistics.median(r["time"] for r in ok)
    out["peak_mb"] = max(r["peak_mb"] for r in ok)
    return out


def _save_points(path: Path, points: np.ndarray, normals=None, viewpoints=None) -> None:
    np.savez(path, points=points, normals=normals if normals is not None else np.zeros_like(points),
             viewpoints=viewpoints if viewpoints is not None else np.zeros_like(points))


def case_bunny(args, tmp: Path) -> list[dict]:
    from recon.io.points import read_points

    conf = DATA / "stanford_bunny" / "scans" / "bun3.conf"
    if not conf.is_file():
        print(f"bunny cases skipped: {conf} not found (set RECON_DATA)")
        return []
    cloud = read_points(conf)
    npz = tmp / "bunny.npz"
    _save_points(npz, cloud.points)
    return _compare(args, tmp, "bunny (bun3.conf, lines of sight)", str(conf), npz, given_normals=False)


def case_merged(args, tmp: Path) -> list[dict]:
    from recon.io.points import read_points

    conf = DATA / "stanford_bunny" / "scans" / "bun3.conf"
    if not conf.is_file():
        return []
    cloud = read_points(conf)
    ply = tmp / "bunny_merged.ply"
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {cloud.n_points}\n" \
             "property double x\nproperty double y\nproperty double z\nend_header\n"
    ply.write_bytes(header.encode() + np.ascontiguousarray(cloud.points, dtype="<f8").tobytes())
    npz = tmp / "merged.npz"
    _save_points(npz, cloud.points)
    return _compare(args, tmp, "bunny merged (one PLY, no viewpoint)", str(ply), npz, given_normals=False)


def case_holey(args, tmp: Path) -> list[dict]:
    from recon.io.points import read_points

    path = ROOT / "samples" / "holey_scan.ply"
    if not path.is_file():
        subprocess.run([PY, str(ROOT / "samples" / "make_samples.py"), "--quiet"], check=True)
    cloud = read_points(path)
    npz = tmp / "holey.npz"
    _save_points(npz, cloud.points, cloud.normals)
    return _compare(args, tmp, "holey_scan (torus, data hole)", str(path), npz, given_normals=True)


def _compare(args, tmp, name, src, npz, given_normals) -> list[dict]:
    rows = []
    for method in ("recon", "poisson"):
        out = str(tmp / f"{Path(str(npz)).stem}_{method}.ply")
        runs = [(_recon_command(src, out) if method == "recon" else _poisson(str(npz), out, given_normals))
                for _ in range(args.repeat)]
        r = _median(runs)
        if "error" in r:
            rows.append({"case": name, "method": method, "error": r["error"]})
            continue
        _, q = _quality(out)
        rows.append({"case": name, "method": method, **r, **q})
    return rows


def case_virtual(args, tmp: Path) -> list[dict]:
    from recon import synthetic
    from recon.mesh.distance import bounding_box_diagonal, sample_mesh_surface, unsigned_distance

    cup = synthetic.Difference(synthetic.Box(half=(1.0, 1.0, 0.8), center=(0.013, 0.021, 0.017)),
                               synthetic.Cylinder(radius=0.6, half_height=1.0, center=(0.013, 0.021, 0.517)))
    shapes = {
        "virtual bracket (genus 1, 6 views)": (synthetic.bracket_with_hole(), 6, 1),
        "virtual cup (genus 0, 5 views)": (cup, None, 0),
    }
    rows = []
    for name, (shape, n_views, genus) in shapes.items():
        if n_views is None:
            sensors = np.array([[0, 0, 4.0], [4, 0, 1.0], [-4, 0, 1.0], [0, 4, 1.0], [0, -4, 1.0]])
        else:
            sensors = synthetic.viewpoints(shape, n_views, seed=2)
        p, _, who = synthetic.scan(shape, sensors, rays=200, noise=0.002, max_incidence=70, seed=1)
        npz = tmp / f"virtual{len(rows)}.npz"
        _save_points(npz, p, viewpoints=sensors[who])
        probe, _ = synthetic.sample_surface(shape, 100_000, seed=9)
        diag = bounding_box_diagonal(p)
        for method in ("recon", "poisson"):
            out = str(tmp / f"{npz.stem}_{method}.ply")
            if method == "recon":
                cmd = [PY, __file__, "--worker", str(npz), out, str(args.resolution)]
                runs = []
                for _ in range(args.repeat):
                    r = subprocess.run(cmd, capture_output=True, text=True)
                    runs.append(json.loads(r.stdout.strip().splitlines()[-1]) if r.returncode == 0 else
                                {"error": (r.stderr.strip().splitlines() or ["failed"])[-1]})
            else:
                runs = [_poisson(str(npz), out, False) for _ in range(args.repeat)]
            r = _median(runs)
            if "error" in r:
                rows.append({"case": name, "method": method, "error": r["error"]})
                continue
            mesh, q = _quality(out)
            m2s = float(np.abs(shape.sdf(mesh.vertices)).mean())
            # the same over the mesh's area (uniform samples of its triangles): a vertex mean
            # underweights the large, coarse triangles of an adaptive mesh (Poisson's octree)
            m2s_area = float(np.abs(shape.sdf(sample_mesh_surface(mesh, 200_000, seed=3))).mean())
            s2m = float(unsigned_distance(probe, mesh).mean())
            rows.append({"case": name, "method": method, **r, **q, "expected_genus": genus,
                         "mean_two_sided_rel": 0.5 * (m2s + s2m) / diag,
                         "mean_two_sided_area_rel": 0.5 * (m2s_area + s2m) / diag})
    return rows


def render(mesh_path: str, png: str) -> None:
    """Front, back and underside of a closed mesh, the lids (vertex property ``observed`` 0) tinted."""
    os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")
    import pyvista as pv

    from recon.io.mesh import read_mesh_and_attributes

    mesh, attrs = read_mesh_and_attributes(mesh_path)
    faces = np.hstack([np.full((mesh.n_faces, 1), 3), mesh.faces]).ravel()
    poly = pv.PolyData(np.asarray(mesh.vertices, dtype=np.float64), faces)
    observed = np.asarray(attrs.get("observed", np.ones(mesh.n_vertices)), dtype=float)
    poly.point_data["observed"] = observed
    views = [((0.2, 0.3, 1.0), "front (scanned)"), ((-0.2, 0.3, -1.0), "back (lid)"), ((0.1, -1.0, 0.15), "base (lid)")]
    p = pv.Plotter(off_screen=True, shape=(1, len(views)), window_size=(1500, 520))
    for i, (d, title) in enumerate(views):
        p.subplot(0, i)
        p.add_mesh(poly, scalars="observed", cmap=["#8fb8de", "#d9d9d9"], clim=(0, 1), show_scalar_bar=False)
        p.add_text(title, font_size=10)
        c = np.array(poly.center)
        p.camera.focal_point = c
        p.camera.position = c + np.array(d) / np.linalg.norm(d) * poly.length * 1.4
        p.camera.up = (0, 1, 0)
    p.screenshot(png)


def _print(rows: list[dict]) -> None:
    print(f"machine load (1, 5, 15 min): {os.getloadavg()}")
    for case in dict.fromkeys(r["case"] for r in rows):
        sel = {r["method"]: r for r in rows if r["case"] == case}
        print(f"\n== {case} ==")
        for m, r in sel.items():
            if "error" in r:
                print(f"{m:>8}: error: {r['error']}")
                continue
            acc = (f"  two-sided mean/diag {r['mean_two_sided_rel']:.3g} (vertices), "
                   f"{r['mean_two_sided_area_rel']:.3g} (area)" if "mean_two_sided_rel" in r else "")
            lid = (f"  lid {r['lids']['filled_area_share']:.1%} in {r['lids']['lids']} lid(s), bend p95 lid/rim/data "
                   f"{r['lids']['lid_bend_p95_deg'] or 0:.1f}/{r['lids']['rim_bend_p95_deg'] or 0:.1f}/"
                   f"{r['lids']['data_bend_p95_deg'] or 0:.1f} deg" if r.get("lids") else "")
            print(f"{m:>8}: {r['time']:7.2f} s  peak {r['peak_mb']:6.0f} MiB  faces {r['faces']:>8,}  watertight "
                  f"{r['watertight']!s:5}  components {r['components']:>3}  genus {r['genus']!s:4}{acc}{lid}")
        if "recon" in sel and "poisson" in sel and "error" not in sel["recon"] and "error" not in sel["poisson"]:
            rc, po = sel["recon"], sel["poisson"]
            print(f"  recon / poisson: time {rc['time'] / po['time']:.2f}x, peak memory {rc['peak_mb'] / po['peak_mb']:.2f}x"
                  + (f", accuracy {rc['mean_two_sided_rel'] / po['mean_two_sided_rel']:.2f}x (vertices), "
                     f"{rc['mean_two_sided_area_rel'] / po['mean_two_sided_area_rel']:.2f}x (area)"
                     if "mean_two_sided_rel" in rc else ""))
            stages = ", ".join(f"{k} {v:.2f}" for k, v in (rc.get("stages") or {}).items() if k != "total")
            print(f"  recon stages (s): {stages}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", choices=("bunny", "merged", "holey", "virtual", "all"), default="all")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--resolution", type=int, default=256, help="recon's grid on the virtual scans (Poisson depth 8 is 256 cells)")
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--render", metavar="PNG", help="also render recon's closed bunny (lids tinted blue)")
    args = ap.parse_args(argv)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        if args.case in ("bunny", "all"):
            rows += case_bunny(args, tmp)
        if args.case in ("merged", "all"):
            rows += case_merged(args, tmp)
        if args.case in ("holey", "all"):
            rows += case_holey(args, tmp)
        if args.case in ("virtual", "all"):
            rows += case_virtual(args, tmp)
        if args.render and (tmp / "bunny_recon.ply").is_file():
            render(str(tmp / "bunny_recon.ply"), args.render)
    _print(rows)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2, default=str))
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        _, _, npz, out, res = sys.argv
        print(json.dumps(_worker_virtual(npz, out, int(res))))
        sys.exit(0)
    sys.exit(main())
