"""recon sweep: convergence order on analytic shapes, fault isolation, refusal, outputs, CLI."""

from __future__ import annotations

import csv
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from cli.main import main
from cli.sweep import parse_memory, parse_resolutions
from recon.config import PipelineConfig
from recon.errors import InvalidInputError, NoSurfaceError
from recon.mesh.mesh import Mesh
from recon.jobs.sweep import (
    add_convergence_orders,
    convergence_order,
    predict_geometry,
    recommend_resolution,
    run_sweep,
    write_sweep_outputs,
)
from recon.synthetic import Sphere, Torus, sample_surface

# The pipeline's defaults (sdf.method: simls), less the scikit-image cross-check, which the sweep
# does not need.
FAST = PipelineConfig().replace(validation={"compare_skimage": False})


def _write_xyzn(path: Path, shape, n: int, seed: int = 1) -> Path:
    p, nrm = sample_surface(shape, n, seed=seed)
    np.savetxt(path, np.hstack([p, nrm]), fmt="%.9f")
    return path


def _sphere_reference(subdivisions: int = 8) -> Mesh:
    # vertices on the unit sphere; at 8 subdivisions faces lie inside it by at most ~4e-6,
    # under 5 % of the finest run's mean error below (~1e-4)
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    return Mesh(np.asarray(s.vertices), np.asarray(s.faces))


def _torus_reference(shape: Torus, nu: int = 1200, nv: int = 480) -> Mesh:
    """A parametric grid on the torus: every vertex exactly on the surface."""
    u = np.linspace(0, 2 * np.pi, nu, endpoint=False)
    v = np.linspace(0, 2 * np.pi, nv, endpoint=False)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    r = shape.major + shape.minor * np.cos(vv)
    verts = np.stack([r * np.cos(uu), r * np.sin(uu), shape.minor * np.sin(vv)], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = i * nv + j
    b = ((i + 1) % nu) * nv + j
    c = ((i + 1) % nu) * nv + (j + 1) % nv
    d = i * nv + (j + 1) % nv
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return Mesh(verts, faces)


# --------------------------------------------------------------------------------------------
# the claim of the issue: order ~2 on densely sampled analytic shapes with exact normals


@pytest.mark.slow
@pytest.mark.parametrize("name", ["sphere", "torus"])
def test_convergence_order_is_two_on_analytic_shapes(tmp_path, name):
    shape = Sphere() if name == "sphere" else Torus()
    src = _write_xyzn(tmp_path / f"{name}.xyzn", shape, 50_000)
    reference = _sphere_reference() if name == "sphere" else _torus_reference(shape)
    result = run_sweep(src, [24, 48, 96], config=FAST, reference=reference, n_samples=50_000, isolate=False)
    assert [r["status"] for r in result.runs] == ["ok", "ok", "ok"]
    errors = [r["error"]["mean"] for r in result.runs]
    assert errors[0] > errors[1] > errors[2]
    orders = [r["order"] for r in result.runs[1:]]
    assert all(1.7 <= o <= 2.3 for o in orders), orders
    # the input points lie on the true surface: their distance converges the same way
    for prev, run in zip(result.runs, result.runs[1:]):
        o = convergence_order(
            prev["error"]["points"]["mean"], run["error"]["points"]["mean"], prev["voxel_size"], run["voxel_size"]
        )
        assert 1.7 <= o <= 2.3, o
    genus = 0 if name == "sphere" else 1
    for r in result.runs:
        assert r["watertight"] and r["components"] == 1 and r["genus"] == genus
        assert r["error"]["primary"] == "reference"
        # relative to the bounding-box diagonal of the input points
        assert r["error"]["mean_rel"] == pytest.approx(r["error"]["mean"] / result.info["diagonal"])
        assert r["error"]["mean"] <= r["error"]["p99"] <= r["error"]["hausdorff"]


# Why simls (the default since the config follows the sampler): Kolluri's IMLS (sdf.method: imls)
# is biased by about H sigma^2 / 2, outward on these convex shapes, which cancels part of the
# inward faceting error at these sizes: orders 2.27 and 2.84 on this sphere, 2.16 and 2.76 on the
# torus, and on finer grids the error stops falling (a floor ~1e-5 of the diagonal at 100k samples).
# simls cancels the bias: 2.03 / 2.14 and 2.04 / 2.09.


# --------------------------------------------------------------------------------------------
# the pure parts


def test_convergence_order_recovers_a_power_law():
    h = np.array([0.2, 0.09, 0.04])
    e = 3.0 * h**2.0
    assert convergence_order(e[0], e[1], h[0], h[1]) == pytest.approx(2.0)
    assert convergence_order(e[1], e[2], h[1], h[2]) == pytest.approx(2.0)
    assert convergence_order(1.0, 1.0, 0.1, 0.05) == pytest.approx(0.0)
    assert convergence_order(0.0, 1e-3, 0.1, 0.05) is None
    assert convergence_order(1e-3, 1e-4, 0.1, 0.1) is None
    assert convergence_order(None, 1e-4, 0.1, 0.05) is None


def _run(res, h, err, status="ok"):
    e = {m: err for m in ("mean", "p99", "hausdorff")}
    e.update({f"{m}_rel": err for m in ("mean", "p99", "hausdorff")})
    return {"resolution": res, "voxel_size": h, "status": status, "error": e if status == "ok" else {}, "faces": 10}


def test_orders_skip_failed_runs_and_recommendation():
    runs = [_run(32, 0.1, 4e-3), _run(64, 0.05, 1e-3), _run(128, 0.025, None, "failed"), _run(256, 0.0125, 6.25e-5)]
    add_convergence_orders(runs)
    assert runs[0]["order"] is None and runs[2]["order"] is None
    assert runs[1]["order"] == pytest.approx(2.0)
    assert runs[3]["order"] == pytest.approx(2.0)  # against 64, the previous ok run: 16x over 4x

    rec = recommend_resolution(runs, 2e-3)
    assert rec["resolution"] == 64 and rec["error"] == pytest.approx(1e-3) and rec["metric"] == "mean_rel"
    assert recommend_resolution(runs, 1.0)["resolution"] == 32
    assert recommend_resolution(runs, None)["resolution"] is None
    far = recommend_resolution(runs, 6.25e-5 / 4, memory_for=lambda n: n**3 * 24)
    assert far["resolution"] is None and "no run reached" in far["reason"]
    assert far["estimated_resolution"] == 512  # order 2: 4x smaller error at twice the resolution
    assert far["estimated_memory_mb"] == pytest.approx(512**3 * 24 / 2**20, rel=1e-3)
    with pytest.raises(InvalidInputError, match="metric must be one of mean, p99, hausdorff, got 'max'"):
        recommend_resolution(runs, 1e-3, "max")


def test_plateau_is_noted():
    runs = [_run(64, 0.05, 1e-3), _run(128, 0.025, 0.9e-3)]
    add_convergence_orders(runs)
    rec = recommend_resolution(runs, None)
    assert "plateau" in rec and "order 0.15" in rec["plateau"]


def test_predicted_geometry_is_the_samplers(tmp_path):
    """The shape predicted before a run is the grid sample_sdf then lays (the memory model's input)."""
    from recon.sdf.grid import estimate_spacing, sample_sdf

    p, n = sample_surface(Torus(), 4000, seed=2)
    spacing = estimate_spacing(p, k=8)
    for res in (24, 37, 64):
        shape, h, band = predict_geometry(p.min(0), p.max(0), res, spacing=spacing)
        grid = sample_sdf(p, n, resolution=res, k=8, method="hoppe")
        assert shape == grid.values.shape
        assert h == pytest.approx(grid.voxel_size)
        assert band == pytest.approx(grid.info["band"])


@pytest.mark.parametrize(
    "text, match",
    [("32,x", "got 'x'"), ("4", "at least 8, got 4"), (",", "at least one integer")],
)
def test_parse_resolutions_refuses(text, match):
    with pytest.raises(InvalidInputError, match=match):
        parse_resolutions(text)


def test_parse_memory():
    assert parse_resolutions("32, 64,128") == [32, 64, 128]
    assert parse_memory("512M") == 512 * 2**20
    assert parse_memory("1.5GiB") == int(1.5 * 2**30)
    assert parse_memory("2") == 2 * 2**30
    for bad in ("lots", "0", "-1G"):
        with pytest.raises(InvalidInputError, match="--max-memory"):
            parse_memory(bad)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"resolutions": []}, "at least one"),
        ({"resolutions": [4, 32]}, "at least 8, got 4"),
        ({"grid_kind": "sparse"}, "grid kind 'sparse' is not available.*available: regular, octree"),
        ({"target_error": -1.0}, "target error must be positive"),
        ({"metric": "median"}, "metric must be one of"),
    ],
)
def test_run_sweep_refuses_bad_arguments(tmp_path, kwargs, match):
    args = {"resolutions": [32], **kwargs}
    with pytest.raises(InvalidInputError, match=match):
        run_sweep(tmp_path / "never_read.xyzn", args.pop("resolutions"), config=FAST, **args)


# --------------------------------------------------------------------------------------------
# fault isolation: real crashes of the worker process


def crashing_reconstruct(source, output=None, *, config=None):
    """Top-level (picklable) stand-in run by the spawned worker: really crashes at some resolutions."""
    from recon.pipeline import reconstruct

    n = config.grid.resolution
    if n == 32:
        os.abort()  # SIGABRT: the worker dies without a word
    if n == 40:
        raise NoSurfaceError("no crossing of level 0 (raised on purpose by the test)")
    if n == 48:
        time.sleep(120)
    return reconstruct(source, output, config=config)


@pytest.mark.slow
def test_a_crashing_or_failing_resolution_does_not_stop_the_others(tmp_path):
    src = _write_xyzn(tmp_path / "s.xyzn", Sphere(), 5000)
    result = run_sweep(src, [40, 24, 32], config=FAST, reconstruct_fn=crashing_reconstruct, n_samples=5000)
    by = {r["resolution"]: r for r in result.runs}
    assert [r["resolution"] for r in result.runs] == [24, 32, 40]
    assert by[24]["status"] == "ok" and by[24]["watertight"]
    assert by[32]["status"] == "failed" and "SIGABRT" in by[32]["message"]
    assert by[40]["status"] == "failed" and by[40]["message"].startswith("NoSurfaceError: no crossing")
    assert not result.ok
    assert set(result.meshes) == {24}


@pytest.mark.slow
def test_a_run_over_its_timeout_is_killed(tmp_path):
    src = _write_xyzn(tmp_path / "s.xyzn", Sphere(), 2000)
    t0 = time.monotonic()
    result = run_sweep(src, [48], config=FAST, reconstruct_fn=crashing_reconstruct, timeout=5)
    assert time.monotonic() - t0 < 60  # the worker sleeps 120 s
    assert result.runs[0]["status"] == "failed" and "timed out after 5 s" in result.runs[0]["message"]


# --------------------------------------------------------------------------------------------
# the command, end to end


@pytest.mark.slow
def test_cli_sweep_end_to_end(tmp_path, capsys):
    from recon.io.mesh import write_mesh

    src = _write_xyzn(tmp_path / "sphere.xyzn", Sphere(), 20_000)
    ref = tmp_path / "ref.ply"
    write_mesh(ref, _sphere_reference(6))
    out = tmp_path / "out"
    code = main([
        "sweep", str(src), "--resolutions", "24,48,1024", "--reference", str(ref), "--target-error", "1.0",
        "--max-memory", "3G", "--samples", "20000", "-o", str(out), "--json",
    ])
    captured = capsys.readouterr()
    assert code == 1  # 1024 is refused
    doc = json.loads(captured.out)
    runs = doc["runs"]
    assert [r["resolution"] for r in runs] == [24, 48, 1024]
    assert [r["status"] for r in runs] == ["ok", "ok", "refused"]
    assert "exceeds the limit of 3,072 MiB" in runs[2]["message"]
    for key in ("resolution", "voxel_size", "error", "order", "timings", "peak_memory_mb", "vertices", "faces",
                "watertight", "components", "genus", "status"):
        assert key in runs[0]
    assert runs[0]["order"] is None and 1.5 < runs[1]["order"] < 2.5
    assert runs[1]["error"]["primary"] == "reference" and "points" in runs[1]["error"]
    for r in runs[:2]:
        assert r["timings"]["total"] > 0 and r["peak_memory_mb"] > r["baseline_memory_mb"] > 0
        assert len(r["grid_shape"]) == 3 and r["predicted_memory_mb"] > 0
        assert r["memory_delta_mb"] == pytest.approx(r["peak_memory_mb"] - r["baseline_memory_mb"], abs=0.2)
    assert doc["recommendation"]["resolution"] == 24  # everything meets 1.0
    # one line per run on a non-terminal stderr, no carriage returns
    lines = [line for line in captured.err.splitlines() if line.startswith("sweep ")]
    assert [line.split(":")[0] for line in lines] == ["sweep 1/3", "sweep 2/3", "sweep 3/3"]
    assert lines[0].startswith("sweep 1/3: resolution 24: ok, ")
    assert lines[2].startswith("sweep 3/3: resolution 1024: refused: predicted memory")
    assert "\r" not in captured.err

    for name in ("sweep.csv", "sweep.json", "summary.md", "error.png", "cost.png", "res_24.ply", "res_48.ply"):
        assert (out / name).is_file(), name
    assert not (out / "res_1024.ply").exists()
    with open(out / "sweep.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["resolution"] for r in rows] == ["24", "48", "1024"]
    assert float(rows[1]["error.mean_rel"]) == pytest.approx(runs[1]["error"]["mean_rel"])
    summary = (out / "summary.md").read_text()
    assert "| 48 | ok |" in summary and "![Error against voxel size](error.png)" in summary
    assert (out / "error.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from recon.io.mesh import read_mesh

    assert read_mesh(out / "res_48.ply").n_faces == runs[1]["faces"]


def test_cli_sweep_refuses_an_unknown_grid_in_one_line(tmp_path, capsys):
    src = _write_xyzn(tmp_path / "s.xyzn", Sphere(), 500)
    code = main(["sweep", str(src), "--grid", "sparse", "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 3
    assert err.count("\n") == 1 and "grid kind 'sparse' is not available" in err


def test_cli_sweep_octree_matches_the_regular_grid(tmp_path, capsys):
    src = _write_xyzn(tmp_path / "t.xyzn", Torus(), 8000)
    runs = {}
    for kind in ("regular", "octree"):
        code = main(["sweep", str(src), "--resolutions", "16,32", "--grid", kind, "--no-renders",
                     "-o", str(tmp_path / kind), "--json"])
        assert code == 0
        runs[kind] = json.loads(capsys.readouterr().out)["runs"]
    for a, b in zip(runs["regular"], runs["octree"]):
        assert (a["faces"], a["vertices"], a["watertight"], a["genus"]) == (b["faces"], b["vertices"], b["watertight"], b["genus"])
        assert a["error"]["mean_rel"] == pytest.approx(b["error"]["mean_rel"], rel=1e-9)


def test_cli_sweep_missing_input_is_an_io_error(tmp_path, capsys):
    code = main(["sweep", str(tmp_path / "nope.ply"), "--resolutions", "32", "-o", str(tmp_path / "o")])
    assert code == 4
    assert "nope.ply" in capsys.readouterr().err


def test_outputs_from_runs_in_this_process(tmp_path):
    """Writers and plots without subprocesses: two quick runs, and a refused one in the table."""
    src = _write_xyzn(tmp_path / "t.xyzn", Torus(), 8000)
    result = run_sweep(src, [24, 32], config=FAST, isolate=False, n_samples=5000)
    assert result.ok and result.info["primary_error"] == "points"
    # without a reference, every run but the finest is also compared with the finest
    assert "finest" in result.runs[0]["error"] and "finest" not in result.runs[1]["error"]
    assert result.runs[0]["error"]["finest"]["hausdorff"] > 0
    assert result.runs[0]["memory_delta_mb"] is None  # no per-run delta in a shared process
    written = write_sweep_outputs(result, tmp_path / "o", renders=False)
    assert set(written) == {"csv", "json", "summary", "html", "error_plot", "cost_plot"}
    doc = json.loads((tmp_path / "o" / "sweep.json").read_text())
    assert doc["runs"][1]["order"] == pytest.approx(result.runs[1]["order"])
    assert math.isfinite(doc["runs"][1]["order"])


# --------------------------------------------------------------------------------------------
# the page: the error plot beside a render of each run


def _page_result(tmp_path):
    """A sweep of two ok runs (icospheres) and a refused one, built by hand: no pipeline runs."""
    from recon.jobs.sweep import SweepResult

    runs, meshes = [], {}
    for res, sub, h, err in ((16, 1, 0.2, 4e-3), (32, 2, 0.1, 1e-3)):
        s = trimesh.creation.icosphere(subdivisions=sub)
        meshes[res] = Mesh(np.asarray(s.vertices), np.asarray(s.faces))
        path = tmp_path / "o" / f"res_{res}.ply"
        path.parent.mkdir(exist_ok=True)
        s.export(path)  # as the sweep's runs write it
        run = _run(res, h, err)
        run.update(faces=meshes[res].n_faces, timings={"sdf": 0.5, "total": 1.0}, peak_memory_mb=300.0,
                   baseline_memory_mb=200.0, predicted_memory_mb=90.0, mesh_path=str(path))
        runs.append(run)
    runs.append({"resolution": 4096, "status": "refused", "message": "predicted memory 1 TiB exceeds the limit",
                 "error": {}, "timings": {}, "predicted_memory_mb": 2.0**20})
    add_convergence_orders(runs)
    info = {"input": str(tmp_path / "scan <1>.ply"), "points": 1000, "diagonal": 3.46, "reference": None,
            "metric": "mean", "primary_error": "points", "memory_limit_mb": 1000.0, "memory_measured": "per run"}
    return SweepResult(runs, recommend_resolution(runs, 2e-3), info, meshes)


def _links(page: str) -> list[str]:
    from html.parser import HTMLParser

    found: list[str] = []

    class P(HTMLParser):
        def handle_starttag(self, tag, attrs):
            found.extend(v for k, v in attrs if k in ("src", "href"))

    P().feed(page)
    return found


def test_sweep_page_shows_the_error_plot_beside_a_render_per_resolution(tmp_path):
    from urllib.parse import unquote

    from recon.jobs.sweep import THUMBNAIL_SIZE

    result = _page_result(tmp_path)
    out = tmp_path / "o"
    written = write_sweep_outputs(result, out)
    page = (out / "index.html").read_text()
    assert written["html"] == out / "index.html"
    links = _links(page)
    # every link is relative and names a file the sweep wrote: the page works from the folder, offline
    assert links and not any(":" in link or link.startswith("/") for link in links)
    for link in links:
        assert (out / unquote(link)).is_file(), link
    assert "<script" not in page
    # one render per ok run, linked to its 3D view; nothing for the refused run but its message
    renders = [link for link in links if link.startswith("res_") and link.endswith(".png")]
    assert renders == ["res_16.png", "res_32.png"]
    assert links.count("res_16.view.html") == 2 and links.count("res_32.view.html") == 2  # picture + "3D view"
    assert links.count("res_16.ply") == 1 and "res_4096" not in page and "1 TiB exceeds the limit" in page
    import matplotlib.image as mpimg

    for name in renders:
        assert mpimg.imread(out / name).shape[:2] == (THUMBNAIL_SIZE[1], THUMBNAIL_SIZE[0])
    assert "<title>recon sweep: res_32.ply" not in page and "scan &lt;1&gt;.ply" in page  # escaped
    # side by side: the error plot and the renders in the same row container, plot first
    side = page.split('<div class="side">')[1].split("</div>\n</div>")[0]
    assert side.index('src="error.png"') < side.index('src="res_16.png"') < side.index('src="res_32.png"')
    assert "cost.png" not in side and page.index("cost.png") > page.index("res_32.png")
    assert '<div class="card rec">' in side and "resolution 32</b> (recommended)" in side  # 1e-3 <= 2e-3
    assert {"render_16", "view_32", "renders", "error_plot", "cost_plot"} <= set(written)


def test_sweep_page_stands_without_a_renderer(tmp_path, monkeypatch):
    import recon.report.render as render

    def no_renderer(*args, **kwargs):
        raise RuntimeError("no OpenGL here")

    monkeypatch.setattr(render, "render_mesh_png", no_renderer)
    result = _page_result(tmp_path)
    out = tmp_path / "o"
    written = write_sweep_outputs(result, out)
    page = (out / "index.html").read_text()
    links = _links(page)
    assert not any(link.endswith(".png") and link.startswith("res_") for link in links)
    assert "renders" not in written and not (out / "renders.png").exists()
    assert "resolution 16: render skipped: RuntimeError: no OpenGL here" in page
    assert "render skipped" in (out / "summary.md").read_text()
    assert "error.png" in links and "res_16.view.html" in links  # the plot and the 3D views stand
    for link in links:
        assert (out / link).is_file(), link
