"""recon batch, the parts that need no worker process: inputs, names, keys, resume checks, summary, progress."""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path

import numpy as np
import pytest

from recon.config import PipelineConfig
from recon.errors import InvalidInputError, ReconIOError
from recon.mesh.mesh import Mesh
from recon.jobs.batch import (
    PlannedScan,
    completed_row,
    expand_inputs,
    input_sha256,
    output_names,
    plan_scans,
    remove_stale_temporaries,
    run_batch,
    scan_key,
    summary_csv,
    summary_html,
)
from recon.jobs._worker import file_sha256, output_paths, run_isolated, ScanSpec
from recon.jobs.progress import LiveProgress, LogProgress, format_duration, make_progress
from recon.report.render import render_mesh_png


def touch(path: Path, text: str = "0 0 0\n") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


# ---------------------------------------------------------------------------------------------- inputs


def test_expand_inputs_files_folders_globs(tmp_path):
    a = touch(tmp_path / "in" / "b.xyz")
    b = touch(tmp_path / "in" / "a.ply")
    touch(tmp_path / "in" / "notes.md")  # a folder yields only point-cloud extensions
    touch(tmp_path / "in" / ".hidden.ply")
    c = touch(tmp_path / "deep" / "x" / "c.pcd")
    d = touch(tmp_path / "odd.dat")  # a file named explicitly is taken whatever its extension
    got = expand_inputs([tmp_path / "in", str(tmp_path / "deep" / "**" / "*.pcd"), d, a])
    assert got == [b, a, c, d]  # folder sorted, then the glob, then the file; `a` only once


def test_expand_inputs_excludes_the_output_folder(tmp_path):
    src = touch(tmp_path / "scan.ply")
    touch(tmp_path / "out" / "scan.ply")  # last run's mesh, matched by the glob
    assert expand_inputs([str(tmp_path / "**" / "*.ply")], exclude=tmp_path / "out") == [src]


@pytest.mark.parametrize(
    "args, error, match",
    [
        ([], InvalidInputError, "no inputs given"),
        (["{tmp}/missing.ply"], ReconIOError, "missing.ply: no such file or folder"),
        (["{tmp}/*.nothing"], ReconIOError, r"\*.nothing: no such file or folder, and no file matches"),
        (["{tmp}/empty"], ReconIOError, "empty: folder holds no point-cloud file"),
    ],
)
def test_expand_inputs_refuses(tmp_path, args, error, match):
    (tmp_path / "empty").mkdir()
    with pytest.raises(error, match=match):
        expand_inputs([a.format(tmp=tmp_path) for a in args])


# ---------------------------------------------------------------------------------------------- names


def test_output_names_unique_stems_unchanged():
    assert output_names([Path("x/bunny.ply"), Path("y/milk.pcd")]) == ["bunny", "milk"]


def test_output_names_disambiguate_by_folder_then_extension(tmp_path):
    paths = [tmp_path / "a" / "scan.ply", tmp_path / "b" / "scan.ply", tmp_path / "a" / "scan.xyz",
             tmp_path / "c" / "Scan.ply", tmp_path / "other.ply"]
    names = output_names(paths)
    assert names == ["scan-a_ply", "scan-b_ply", "scan-a_xyz", "Scan-c_ply", "other"]
    assert len({n.lower() for n in names}) == len(names)
    assert output_names(paths) == names  # deterministic
    assert output_names([tmp_path / "a" / "s.ply", tmp_path / "b" / "s.ply"]) == ["s-a", "s-b"]
    assert output_names([tmp_path / "x" / "s.ply", tmp_path / "x" / "s.xyz"]) == ["s-ply", "s-xyz"]


def test_output_names_last_resort_hash(tmp_path):
    # "s-a" is both a real stem and the disambiguated name of a/s.ply: the clash gets hashes
    paths = [tmp_path / "a" / "s.ply", tmp_path / "b" / "s.ply", tmp_path / "s-a.ply"]
    names = output_names(paths)
    assert len({n.lower() for n in names}) == 3
    assert names[1] == "s-b" and names[0].startswith("s-a-") and names[2].startswith("s-a-")


def test_output_names_make_unsafe_stems_safe():
    assert output_names([Path("dir/my scan (1).ply")]) == ["my_scan_1"]


# ---------------------------------------------------------------------------------------------- keys


def test_scan_key_follows_input_config_and_format(tmp_path):
    p = touch(tmp_path / "s.xyz", "1 2 3\n")
    cfg = PipelineConfig()
    k = scan_key(input_sha256(p), cfg)
    assert k == scan_key(input_sha256(p), PipelineConfig())
    assert k != scan_key(input_sha256(p), cfg.replace(grid={"resolution": 64}))
    assert k != scan_key(input_sha256(p), cfg, suffix=".obj")
    p.write_text("1 2 4\n")
    assert k != scan_key(input_sha256(p), cfg)


def test_conf_key_covers_the_scans_it_names(tmp_path):
    scan = touch(tmp_path / "one.ply", "ply v1")
    conf = touch(tmp_path / "all.conf", "bmesh one.ply 0 0 0 0 0 0 1\n")
    before = input_sha256(conf)
    scan.write_text("ply v2")
    assert input_sha256(conf) != before


def test_regression_conf_key_misses_outside_scans_with_allow_flag(tmp_path):
    """With --allow-outside-conf the reader reads a .conf's scans outside its folder: the batch key
    must follow their bytes too (it covered only the .conf's)."""
    scan = touch(tmp_path / "elsewhere" / "one.ply", "ply v1")
    conf = touch(tmp_path / "confs" / "all.conf", "bmesh ../elsewhere/one.ply 0 0 0 0 0 0 1\n")
    cfg = PipelineConfig().replace(input={"allow_outside_conf": True})
    (before,) = plan_scans([conf], cfg)
    confined = input_sha256(conf)
    scan.write_text("ply v2")
    (after,) = plan_scans([conf], cfg)
    assert before.key != after.key
    assert input_sha256(conf) == confined  # without the flag the scan is refused, not read


def test_regression_conf_outside_scan_in_outdir_overwritten(tmp_path):
    """A scan outside the .conf's folder (read under --allow-outside-conf) is an input too: an output
    name that would land on it is changed (it was missing from the inputs, so it was overwritten)."""
    from recon.jobs.batch import spare_inputs

    touch(tmp_path / "out" / "s.ply", "ply")
    conf = touch(tmp_path / "confs" / "s.conf", "bmesh ../out/s.ply 0 0 0 0 0 0 1\n")
    assert spare_inputs([conf], ["s"], tmp_path / "out", ".ply") == ["s-out"]


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs and /dev/zero")
def test_regression_file_sha256_blocks_on_fifo(tmp_path):
    """Hashing an input swapped for a FIFO after its stat would wait for a writer forever, and
    /dev/zero would be read forever: both are refused by fstat of what was opened, unread."""
    os.mkfifo(tmp_path / "pipe.xyz")
    os.symlink("/dev/zero", tmp_path / "zero.xyz")
    for name, kind in (("pipe.xyz", "a FIFO"), ("zero.xyz", "a character device")):
        with pytest.raises(OSError, match=f"not a regular file \\({kind}\\)"):
            file_sha256(tmp_path / name)
        with pytest.raises(ReconIOError, match=f"{name}: not a regular file \\({kind}\\)"):
            input_sha256(tmp_path / name)


def _fake_outputs(tmp_path, plan: PlannedScan, suffix=".ply"):
    """Files as a worker leaves them, manifest last (its format is the worker's)."""
    paths = output_paths(tmp_path, plan.name, suffix)
    paths["mesh"].write_bytes(b"mesh")
    paths["report"].write_text("{}")
    manifest = {"key": plan.key, "files": {r: {"name": paths[r].name, "sha256": file_sha256(paths[r])}
                                           for r in ("mesh", "report")},
                "row": {"faces": 12, "watertight": True}}
    paths["done"].write_text(json.dumps(manifest))
    return paths


def test_completed_row_requires_matching_key_and_intact_files(tmp_path):
    src = touch(tmp_path / "in" / "s.xyz")
    (plan,) = plan_scans([src], PipelineConfig())
    assert completed_row(tmp_path, plan, ".ply") is None  # nothing yet
    paths = _fake_outputs(tmp_path, plan)
    row = completed_row(tmp_path, plan, ".ply")
    assert row["status"] == "skipped" and row["faces"] == 12 and row["attempts"] == 0
    assert row["output"] == str(paths["mesh"])
    (other,) = plan_scans([src], PipelineConfig().replace(grid={"resolution": 64}))
    assert completed_row(tmp_path, other, ".ply") is None  # config changed
    paths["mesh"].write_bytes(b"mesh, edited")
    assert completed_row(tmp_path, plan, ".ply") is None  # output changed since
    _fake_outputs(tmp_path, plan)
    paths["report"].unlink()
    assert completed_row(tmp_path, plan, ".ply") is None  # output missing
    paths["done"].write_text("{not json")
    assert completed_row(tmp_path, plan, ".ply") is None


def test_remove_stale_temporaries_only_ours(tmp_path):
    ours = [tmp_path / ".s.ply.abc123.tmp", tmp_path / ".s.done.json.x.tmp", tmp_path / ".summary.csv.q.tmp"]
    theirs = [tmp_path / ".other.ply.abc.tmp", tmp_path / "s.ply"]
    for p in ours + theirs:
        p.write_text("x")
    assert remove_stale_temporaries(tmp_path, ["s"]) == 3
    assert not any(p.exists() for p in ours) and all(p.exists() for p in theirs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"jobs": 0}, "jobs: expected 1 or more, got 0"),
        ({"retries": -1}, "retries: expected 0 or more"),
        ({"timeout": 0}, "timeout: expected a positive number"),
        ({"suffix": ".vtk"}, "unknown mesh format '.vtk'"),
        ({"scheduler": "myhost:8786"}, "scheduler: expected 'local' or an address"),
        ({"stage": True}, "staged inputs need a Dask scheduler"),
    ],
)
def test_run_batch_refuses_bad_options_before_any_work(tmp_path, kwargs, match):
    src = touch(tmp_path / "s.xyz")
    with pytest.raises(InvalidInputError, match=match):
        run_batch([src], tmp_path / "out", **kwargs)
    assert not (tmp_path / "out").exists()


def test_run_isolated_refuses_bad_options():
    spec = ScanSpec(input="x", name="x", outdir=".", config={}, key="k", input_sha256="h")
    with pytest.raises(ValueError, match="retries"):
        run_isolated(spec, retries=-1)
    with pytest.raises(ValueError, match="timeout"):
        run_isolated(spec, timeout=-2)


# ---------------------------------------------------------------------------------------------- summary


ROWS = {
    "scans": [
        {"name": "a", "input": "in/a.ply", "status": "ok", "error": None, "output": "/o/a.ply", "attempts": 1,
         "watertight": True, "vertices": 10, "faces": 16, "genus": 0, "thumbnail": "/o/a.png", "seconds": 1.5},
        {"name": "b<script>", "input": "in/b.ply", "status": "failed", "output": None, "attempts": 2,
         "error": "worker crashed: segmentation fault (SIGSEGV) & more"},
    ],
    "totals": {"scans": 2, "ok": 1, "failed": 1, "skipped": 0, "seconds": 3.0, "jobs": 2,
               "scheduler": "processes", "recon_version": "0.1.0"},
}


def test_summary_csv_has_one_row_per_scan():
    rows = list(csv.DictReader(io.StringIO(summary_csv(ROWS))))
    assert [r["name"] for r in rows] == ["a", "b<script>"]
    assert rows[0]["watertight"] == "True" and rows[0]["faces"] == "16" and rows[1]["faces"] == ""
    assert rows[1]["error"].startswith("worker crashed") and rows[1]["attempts"] == "2"


def test_summary_html_escapes_and_links_relative():
    page = summary_html(ROWS, "/o")
    assert '<img src="a.png"' in page and 'href="a.ply"' in page
    assert "<script>" not in page and "b&lt;script&gt;" in page and "(SIGSEGV) &amp; more" in page
    assert "1 ok, 1 failed, 0 skipped" in page


def test_render_mesh_png_makes_a_picture_of_the_mesh(tmp_path):
    import matplotlib.image as mpimg
    import trimesh

    t = trimesh.creation.icosphere(subdivisions=2)
    mesh = Mesh(np.asarray(t.vertices), np.asarray(t.faces))
    renderer = render_mesh_png(mesh, tmp_path / "s.png", size=(96, 64))
    img = mpimg.imread(tmp_path / "s.png")
    assert renderer in ("vtk", "matplotlib") and img.shape[:2] == (64, 96)
    background = np.all(img[..., :3] > 0.97, axis=-1)
    # the sphere fills the middle of the frame and leaves the corners to the background
    assert not background[32, 48] and background[0, 0] and background[-1, -1]
    assert 0.1 < 1 - background.mean() < 0.9
    with pytest.raises(ValueError, match="the mesh is empty"):
        render_mesh_png(Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)), tmp_path / "e.png")
    with pytest.raises(ValueError, match="at least 16x16"):
        render_mesh_png(mesh, tmp_path / "t.png", size=8)


# ---------------------------------------------------------------------------------------------- progress


def test_format_duration():
    assert [format_duration(s) for s in (None, 2.345, 42.4, 125, 7322)] == ["–", "2.3 s", "42 s", "2m05s", "2h02m"]


def test_log_progress_lines():
    out = io.StringIO()
    p = make_progress(out)
    assert isinstance(p, LogProgress)  # not a terminal
    p.begin(["a", "b", "c"], ["c"])
    p.start("a", 1)
    p.finish("a", {"status": "ok", "faces": 1234, "watertight": True, "wall_seconds": 2.0, "attempts": 1})
    p.start("b", 2)
    p.finish("b", {"status": "failed", "error": "timed out after 5 s (worker killed)"})
    p.end({"ok": 1, "failed": 1, "skipped": 1, "seconds": 4.0})
    lines = out.getvalue().splitlines()
    assert lines[0] == "recon batch: 3 scans, 1 unchanged since the last run, 2 to run"
    assert lines[1].startswith("recon batch: [1/2] ok      a: 1,234 faces, watertight (2.0 s); ETA ")
    assert lines[2] == "recon batch: retry   b: attempt 2"
    assert lines[3] == "recon batch: [2/2] FAILED  b: timed out after 5 s (worker killed); ETA 0.0 s"
    assert lines[4] == "recon batch: done: 1 ok, 1 failed, 1 unchanged in 4.0 s"


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_live_progress_redraws_running_scans_and_eta():
    out = _Tty()
    p = make_progress(out)
    assert isinstance(p, LiveProgress)
    p.begin(["a", "b"], [])
    p.start("a", 1)
    p.start("b", 1)
    assert "  running a" in out.getvalue() and "  running b" in out.getvalue()
    p.finish("a", {"status": "ok", "faces": 8, "watertight": False, "wall_seconds": 1.0})
    p.end({"ok": 1, "failed": 0, "skipped": 0, "seconds": 1.0})
    text = out.getvalue()
    assert "\x1b[" in text  # cursor movement: the block is redrawn in place
    assert "ok      a: 8 faces, open" in text
    assert "[1/2] 1 ok, 0 failed" in text and "ETA" in text
    assert text.endswith("recon batch: done: 1 ok, 0 failed, 0 unchanged in 1.0 s\n")


def test_threads_per_scan_outside_a_dask_worker():
    from recon.jobs._worker import _host_of, default_threads

    assert _host_of("tcp://10.0.0.5:40123") == "10.0.0.5" and _host_of("tls://[::1]:8786") == "[::1]"
    assert default_threads() == os.cpu_count()  # no worker: this process's cores, one slot
    assert default_threads({"10.0.0.5": 3}) == os.cpu_count()
