"""Inputs are sacred, outputs come whole: no command writes onto its inputs; an interrupt leaves the
previous mesh + report or the complete new pair and no temporary file; one batch or sweep per output
folder; one unreadable scan fails alone; names reaching summary.csv / index.html are escaped.

The signal tests run the real CLI in a subprocess and stop it at a named moment with
``RECON_TEST_PAUSE_AT`` (see ``recon/io/_atomic.py``).
"""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cli.main import main
from recon.errors import InvalidInputError
from recon.io._atomic import (
    OutputLockedError,
    atomic_file_set,
    deferred_signals,
    output_lock,
    refuse_overwriting_inputs,
)
from recon.io.mesh import read_mesh
from recon.jobs.batch import run_batch, spreadsheet_cell, summary_csv, summary_html
from tests.test_batch_hooks import sphere_cloud, write_xyzn

ROOT = Path(__file__).resolve().parents[1]
FAST = ["--resolution", "16"]


@pytest.fixture(autouse=True)
def _env(monkeypatch):
    # subprocesses (the CLI, batch workers) import this tree's recon
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))


def cloud(path: Path, n: int = 500, seed: int = 0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_xyzn(path, *sphere_cloud(n=n, seed=seed))
    return path


def ply_cloud(path: Path, n: int = 500) -> Path:
    """A point cloud as an ASCII PLY (the extension a mesh output has too)."""
    pts, _ = sphere_cloud(n=n)
    lines = [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in pts]
    path.write_text("ply\nformat ascii 1.0\nelement vertex %d\nproperty float x\nproperty float y\n"
                    "property float z\nend_header\n%s\n" % (n, "\n".join(lines)))
    return path


def temporaries(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.name.endswith(".tmp"))


# ---------------------------------------------------------------------------------------------- inputs are sacred


@pytest.mark.parametrize("spelling", ["same", "dot", "absolute", "dotdot", "symlink", "hardlink", "report-symlink"])
def test_regression_output_overwrites_input(tmp_path, monkeypatch, capsys, spelling):
    monkeypatch.chdir(tmp_path)
    src = ply_cloud(tmp_path / "in.ply")
    before = src.read_bytes()
    (tmp_path / "sub").mkdir()
    out = {"same": "in.ply", "dot": "./in.ply", "absolute": str(src), "dotdot": "sub/../in.ply",
           "symlink": "link.ply", "hardlink": "hard.ply", "report-symlink": "m.ply"}[spelling]
    if spelling == "symlink":
        os.symlink("in.ply", "link.ply")
    if spelling == "hardlink":
        os.link("in.ply", "hard.ply")
    if spelling == "report-symlink":  # the report beside the mesh, m.report.json, is the input
        os.symlink("in.ply", "m.report.json")
    assert main(["reconstruct", "in.ply", "-o", out, *FAST]) == 3
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "in.ply" in err and "refusing to write" in err
    assert src.read_bytes() == before
    assert temporaries(tmp_path) == []
    assert not (tmp_path / "m.ply").exists()


def test_regression_conf_scan_overwritten(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "scans").mkdir()
    scan = ply_cloud(tmp_path / "scans" / "bun000.ply")
    before = scan.read_bytes()
    conf = tmp_path / "scans" / "bun.conf"
    conf.write_text("camera 0 0 0 0 0 0 1\nbmesh bun000.ply 0 0 0 0 0 0 1\n")
    assert main(["reconstruct", str(conf), "-o", "scans/bun000.ply", *FAST]) == 3
    err = capsys.readouterr().err
    assert "scans/bun000.ply" in err and "bun000.ply" in err.split("input", 1)[1]
    assert scan.read_bytes() == before


def test_regression_sweep_overwrites_input(tmp_path, capsys):
    d = tmp_path / "d"
    src = cloud(d / "res_32.ply.xyzn")  # any name; the collision below is by file identity
    os.link(src, d / "res_32.ply")
    before = src.read_bytes()
    assert main(["sweep", str(d / "res_32.ply"), "--resolutions", "32", "-o", str(d), "--no-renders"]) == 3
    assert "res_32.ply" in capsys.readouterr().err
    ref = cloud(tmp_path / "ref" / "res_16.ply")  # the reference mesh is an input too
    assert main(["sweep", str(src), "--resolutions", "16", "--reference", str(ref), "-o", str(ref.parent)]) == 3
    assert src.read_bytes() == before and (d / "res_32.ply").read_bytes() == before
    assert not (ref.parent / ".recon.lock").exists()  # refused before anything was written


def test_refuse_overwriting_inputs_ignores_new_paths(tmp_path):
    a = tmp_path / "a.ply"
    a.write_text("x")
    refuse_overwriting_inputs([tmp_path / "new.ply"], [a])  # does not exist yet: cannot be an input
    with pytest.raises(InvalidInputError, match="a.ply"):
        refuse_overwriting_inputs([tmp_path / "." / "a.ply"], [a])


def test_regression_batch_input_in_outdir(tmp_path, capsys):
    d = tmp_path / "d"
    d.mkdir()
    src = ply_cloud(d / "scan.ply")
    before = src.read_bytes()
    args = ["batch", str(src), "-o", str(d), "--resolution", "16", "-q"]
    assert main(args) == 0
    assert src.read_bytes() == before  # the input is intact; its outputs got another name
    assert (d / "scan-out.ply").is_file() and (d / "scan-out.report.json").is_file()
    mesh_bytes = (d / "scan-out.ply").read_bytes()
    # the rerun, given both files (as `d/*.ply` expands), does not re-mesh last run's mesh
    assert main(["batch", str(src), str(d / "scan-out.ply"), *args[2:]]) == 0
    summary = json.loads((d / "summary.json").read_text())
    assert [(r["name"], r["status"]) for r in summary["scans"]] == [("scan-out", "skipped")]
    assert summary["totals"]["ignored_inputs"] == [str(d / "scan-out.ply")]
    assert (d / "scan-out.ply").read_bytes() == mesh_bytes and src.read_bytes() == before
    assert not list(d.glob("scan-out-*"))


# ---------------------------------------------------------------------------------------------- interrupts


def previous_set(out: Path) -> tuple[bytes, bytes]:
    """A stand-in for an earlier run's pair: any mesh, and a report saying which one."""
    mesh = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n" \
           b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    report = b'{"previous": true}\n'
    out.write_bytes(mesh)
    out.with_name(out.stem + ".report.json").write_bytes(report)
    return mesh, report


def run_until(args: list[str], point: str, signum: int, cwd: Path) -> tuple[int, str]:
    """Run the CLI, send ``signum`` when it pauses at ``point``; its exit code and stderr."""
    env = dict(os.environ, RECON_TEST_PAUSE_AT=point)
    proc = subprocess.Popen([sys.executable, "-m", "cli.main", *args], cwd=cwd, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if line.startswith(f"recon: test pause at {point}"):
            proc.send_signal(signum)
            break
    rest = proc.stderr.read()
    proc.wait(timeout=60)
    return proc.returncode, "".join(lines) + rest


@pytest.mark.parametrize("point, signum", [
    ("before-write", signal.SIGHUP),
    ("before-rename", signal.SIGTERM),
    ("between-renames", signal.SIGTERM),
])
def test_regression_sigterm_leaves_tmp(tmp_path, point, signum):
    """SIGTERM / SIGHUP before, during and after the write: the previous pair or the new one, no temporary."""
    src = cloud(tmp_path / "in.xyzn")
    out = tmp_path / "out" / "m.ply"
    out.parent.mkdir()
    old_mesh, old_report = previous_set(out)
    rc, err = run_until(["reconstruct", str(src), "-o", str(out), *FAST], point, signum, tmp_path)
    name = signal.Signals(signum).name
    assert rc == 128 + signum, err
    assert err.strip().splitlines()[-1] == f"recon: interrupted ({name})"
    assert temporaries(tmp_path) == []
    mesh_now, report_now = out.read_bytes(), out.with_name("m.report.json").read_bytes()
    if point == "between-renames":  # the renames had begun: held back until the new pair was complete
        report = json.loads(report_now)
        assert mesh_now != old_mesh and report["mesh"]["path"] == str(out)
        assert report["mesh"]["vertices"] == read_mesh(out).n_vertices
    else:  # interrupted before: the previous pair, untouched
        assert (mesh_now, report_now) == (old_mesh, old_report)


def test_regression_sigint_after_rename_leaves_mesh_without_report(tmp_path):
    """SIGINT just after the mesh's rename: held back until its report is in place too."""
    src = cloud(tmp_path / "in.xyzn")
    out = tmp_path / "m.obj"
    old_mesh, _ = previous_set(out)
    rc, err = run_until(["reconstruct", str(src), "-o", str(out), *FAST], "between-renames", signal.SIGINT,
                        tmp_path)
    assert rc == 130 and err.strip().splitlines()[-1] == "recon: interrupted (SIGINT)"
    report = json.loads((tmp_path / "m.report.json").read_text())
    assert out.read_bytes() != old_mesh and report["mesh"]["faces"] == read_mesh(out).n_faces
    assert temporaries(tmp_path) == []


def test_regression_sigterm_batch_leaves_tmp(tmp_path):
    """SIGTERM to a batch while a worker is writing: the worker is stopped and cleans up, the summary
    lists the scan as interrupted, exit 143."""
    src = cloud(tmp_path / "in" / "s.xyzn")
    out = tmp_path / "out"
    env = dict(os.environ, RECON_TEST_PAUSE_AT="before-rename")  # the worker inherits it
    proc = subprocess.Popen([sys.executable, "-m", "cli.main", "batch", str(src), "-o", str(out), *FAST, "-q"],
                            cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not list(out.glob(".s.ply.*.tmp")):  # the worker's mesh + report are in their temporary folder
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert err.strip().splitlines()[-1] == "recon: interrupted (SIGTERM)"
    assert temporaries(out) == []
    assert not (out / "s.ply").exists() and not (out / "s.report.json").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["totals"]["interrupted"] is True and summary["scans"][0]["status"] == "failed"


def test_file_set_failure_leaves_targets(tmp_path):
    a, b = tmp_path / "m.ply", tmp_path / "m.report.json"
    a.write_text("old mesh")
    with pytest.raises(RuntimeError):
        with atomic_file_set([a, b]) as (ta, tb):
            ta.write_text("new mesh")
            raise RuntimeError("disk on fire")
    assert a.read_text() == "old mesh" and not b.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply"]
    with atomic_file_set([a, b]) as (ta, tb):
        ta.write_text("new mesh")
        tb.write_text("new report")
    assert (a.read_text(), b.read_text()) == ("new mesh", "new report")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply", "m.report.json"]


def test_deferred_signals_deliver_after_the_block():
    order = []
    with pytest.raises(KeyboardInterrupt):
        with deferred_signals():
            signal.raise_signal(signal.SIGINT)
            order.append("after the signal, still inside")
    assert order == ["after the signal, still inside"]


# ---------------------------------------------------------------------------------------------- concurrency


@pytest.fixture
def other_run_holds(tmp_path):
    """Another process holding OUTDIR's lock, as a running batch does."""
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, time\nfrom recon.io._atomic import output_lock\n"
         f"with output_lock({str(out)!r}):\n    print('locked', flush=True)\n    time.sleep(120)\n"],
        stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    yield out, holder
    holder.kill()
    holder.wait()


def test_regression_two_batches_same_outdir(tmp_path, capsys, other_run_holds):
    out, holder = other_run_holds
    live_tmp = out / ".s.ply.abc123.tmp"  # the other run's temporary: must survive
    live_tmp.write_text("being written")
    src = cloud(tmp_path / "in" / "s.xyzn")
    assert main(["batch", str(src), "-o", str(out), *FAST, "-q"]) == 4
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "another recon batch or sweep" in err and f"pid {holder.pid}" in err
    assert main(["sweep", str(src), "--resolutions", "16", "-o", str(out), "--no-renders"]) == 4
    assert live_tmp.read_text() == "being written" and not (out / "summary.json").exists()
    holder.kill()
    holder.wait()
    assert main(["batch", str(src), "-o", str(out), *FAST, "-q"]) == 0  # lock free: it runs, and tidies up
    assert not live_tmp.exists() and (out / "s.ply").is_file()


def test_output_lock_is_reentrant_in_one_process(tmp_path):
    with output_lock(tmp_path):
        with output_lock(tmp_path):
            pass
    # released: another process can take it now
    rc = subprocess.run([sys.executable, "-c", f"from recon.io._atomic import output_lock\n"
                         f"with output_lock({str(tmp_path)!r}): pass"]).returncode
    assert rc == 0
    assert issubclass(OutputLockedError, OSError)


# ---------------------------------------------------------------------------------------------- faults stay with their scan


def test_regression_unreadable_input_aborts_batch(tmp_path, monkeypatch):
    good = cloud(tmp_path / "in" / "good.xyzn")
    bad = cloud(tmp_path / "in" / "bad.xyzn", seed=1)
    bad.chmod(0)
    import recon.jobs.batch as batch

    real = batch.file_sha256

    def sha(path, *a, **k):  # root reads a mode-000 file anyway: refuse it as the kernel would for a user
        if Path(path).name == "bad.xyzn":
            raise PermissionError(13, "Permission denied", str(path))
        return real(path, *a, **k)

    monkeypatch.setattr(batch, "file_sha256", sha)
    try:
        result = run_batch([tmp_path / "in"], tmp_path / "out",
                           config=batch.PipelineConfig().replace(grid={"resolution": 16},
                                                                 validation={"compare_skimage": False}))
    finally:
        bad.chmod(0o644)
    rows = {r["name"]: r for r in result["scans"]}
    assert rows["good"]["status"] == "ok" and (tmp_path / "out" / "good.ply").is_file()
    assert rows["bad"]["status"] == "failed" and "bad.xyzn" in rows["bad"]["error"]
    assert "Permission denied" in rows["bad"]["error"] and rows["bad"]["attempts"] == 0


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs and /dev/zero")
def test_regression_batch_named_input_missing_or_special(tmp_path):
    """A named input that yields no scan (dangling link, a name matching nothing, a folder without
    point clouds, a FIFO, a link to /dev/zero) is a failed row, never opened; the others run (exit 1).
    Nothing usable at all is still exit 4, before any work."""
    cloud(tmp_path / "a.xyzn")
    cloud(tmp_path / "b.xyzn", seed=1)
    os.symlink("gone.xyzn", tmp_path / "dangling.xyzn")
    (tmp_path / "nodata").mkdir()
    (tmp_path / "nodata" / "notes.md").write_text("no scans here\n")
    os.mkfifo(tmp_path / "pipe.xyzn")  # opening it for reading would wait for a writer forever
    os.symlink("/dev/zero", tmp_path / "zero.xyzn")  # reading it never ends
    bad = ["dangling.xyzn", "nomatch*.xyzn", "nodata", "pipe.xyzn", "zero.xyzn"]
    cmd = [sys.executable, "-m", "cli.main", "batch"]

    def batch(*args):
        return subprocess.run([*cmd, *args, "-q", *FAST], cwd=tmp_path, capture_output=True, text=True, timeout=300)

    r = batch("a.xyzn", *bad, "b.xyzn", "-o", "out")
    assert r.returncode == 1, r.stderr
    out = tmp_path / "out"
    assert read_mesh(out / "a.ply").faces.shape[0] > 0 and read_mesh(out / "b.ply").faces.shape[0] > 0
    rows = json.loads((out / "summary.json").read_text())["scans"]
    assert [r_["input"] for r_ in rows] == ["a.xyzn", *bad, "b.xyzn"]  # argument order
    assert [r_["status"] for r_ in rows] == ["ok", *["failed"] * len(bad), "ok"]
    for row, name in zip(rows[1:-1], bad):
        assert name in row["error"] and row["attempts"] == 0 and row["output"] is None
    reasons = [row["error"] for row in rows[1:-1]]
    assert "symbolic link to a file that does not exist" in reasons[0]
    assert "no file matches it as a glob" in reasons[1]
    assert "folder holds no point-cloud file" in reasons[2]
    assert "a FIFO" in reasons[3] and "a character device" in reasons[4]
    csv_inputs = [row["input"] for row in csv.DictReader(io.StringIO((out / "summary.csv").read_text()))]
    assert csv_inputs == ["a.xyzn", *bad, "b.xyzn"]
    page = (out / "index.html").read_text()
    assert all(name in page for name in bad)
    lines = r.stderr.splitlines()
    assert len(lines) == len(bad) and all(ln.startswith("recon: batch: ") for ln in lines)
    assert all(name in ln for name, ln in zip(bad, lines))
    assert sorted(p.name for p in tmp_path.iterdir() if not p.is_symlink()) == \
        ["a.xyzn", "b.xyzn", "nodata", "out", "pipe.xyzn"]  # nothing written beside the inputs

    r = batch(*bad, "-o", "none")  # no input yields a scan: refused before any work
    assert r.returncode == 4 and not (tmp_path / "none").exists()
    assert r.stderr.startswith("recon: error: dangling.xyzn: ") and "and 4 more inputs yield no scan" in r.stderr


# ---------------------------------------------------------------------------------------------- escaping


@pytest.fixture(scope="module")
def hostile_batch(tmp_path_factory):
    """A batch whose inputs are named like a formula, a script and a URL scheme, given as relative
    paths (so the summary's input cells begin with them)."""
    from recon.config import PipelineConfig

    d = tmp_path_factory.mktemp("hostile")
    names = ['=HYPERLINK("https:evil.example","x").xyzn', "<script>alert(1).xyz"]
    cloud(d / "in" / names[0])
    (d / "in" / names[1]).write_bytes(b"")  # a failed scan: its error message carries its name too
    cwd = os.getcwd()
    os.chdir(d / "in")
    try:
        result = run_batch(names, d / "out", config=PipelineConfig().replace(
            grid={"resolution": 16}, validation={"compare_skimage": False}))
    finally:
        os.chdir(cwd)
    return d / "out", result


def test_regression_csv_formula_injection(hostile_batch):
    out, result = hostile_batch
    text = (out / "summary.csv").read_text()
    cells = [c for row in csv.reader(io.StringIO(text)) for c in row]
    assert cells and not any(c.startswith(("=", "+", "-", "@", "\t", "\r")) for c in cells)
    assert any(c.startswith("'=HYPERLINK") for c in cells)
    assert spreadsheet_cell("-2+3") == "'-2+3" and spreadsheet_cell("\tx") == "'\tx"
    assert spreadsheet_cell(-1) == -1 and spreadsheet_cell(None) == "" and spreadsheet_cell("a=b") == "a=b"
    row = {"name": "+x", "input": "=cmd|' /C calc'!A0", "status": "failed", "error": "@SUM(1)"}
    line = summary_csv({"scans": [row]}).splitlines()[1]
    assert line.startswith("'+x,'=cmd") and "'@SUM(1)" in line


def test_regression_html_path_escaped(hostile_batch):
    out, result = hostile_batch
    page = (out / "index.html").read_text()
    assert "<script>" not in page and "&lt;script&gt;alert(1).xyz" in page
    assert "=HYPERLINK(&quot;https:evil.example&quot;" in page
    row = {"name": "x", "input": "<img src=x onerror=alert(1)>", "status": "ok", "output": str(out / "a\"b.ply"),
           "thumbnail": str(out / "javascript:alert(1).png"), "error": "</td><script>"}
    page = summary_html({"scans": [row], "totals": result["totals"]}, out)
    assert "<img src=x" not in page and "<script>" not in page and 'href="a%22b.ply"' in page
    assert 'src="javascript%3Aalert%281%29.png"' in page and '="javascript:' not in page


def test_stale_temporary_folders_of_a_killed_set_are_removed(tmp_path):
    """A SIGKILLed run leaves its set's folder (.<mesh>.<random>.tmp/); the next batch, under the lock, removes it."""
    from recon.jobs.batch import remove_stale_temporaries

    stale = tmp_path / ".s.ply.k1ll3d.tmp"
    stale.mkdir()
    (stale / "s.ply").write_text("half")
    (tmp_path / ".t.ply.x.tmp").mkdir()  # another scan's: kept
    assert remove_stale_temporaries(tmp_path, ["s"]) == 1
    assert not stale.exists() and (tmp_path / ".t.ply.x.tmp").exists()


def test_regression_signal_inside_a_kernel_is_an_interruption_not_a_bug(capsys):
    """SIGTERM's exception raised while a compiled kernel runs surfaces as a SystemError over it
    (hostile corpus, signal_SIGTERM_50ms: exit 70 'SystemError at orient.py'): exit 143, not 70."""
    import types

    from cli.main import _run
    from recon.io._atomic import Interrupted

    def run(_args):
        try:
            raise Interrupted(signal.SIGTERM)
        except Interrupted as exc:
            raise SystemError("<built-in function> returned a result with an exception set") from exc

    code = _run(types.SimpleNamespace(command="none", run=run))
    assert code == 143
    assert capsys.readouterr().err.strip() == "recon: interrupted (SIGTERM)"


def test_regression_sigint_while_the_handlers_are_put_back(tmp_path, monkeypatch, capsys):
    """SIGINT after the run's last rename, as main puts the signal handlers back (hostile corpus,
    signal_SIGINT_on_renamed_1: a KeyboardInterrupt traceback out of restore_signals): one line and
    exit 130, the new mesh and report whole."""
    import recon.io._atomic as atomic

    src = cloud(tmp_path / "in.xyzn")
    out = tmp_path / "m.ply"
    real = atomic.restore_signals

    def restore_then_sigint(previous):
        real(previous)
        raise KeyboardInterrupt  # what Python's SIGINT handler raises at that moment

    monkeypatch.setattr(atomic, "restore_signals", restore_then_sigint)
    try:
        code = main(["reconstruct", str(src), "-o", str(out), *FAST])
    except KeyboardInterrupt:  # (not raised through pytest: that would stop the whole session)
        pytest.fail("a KeyboardInterrupt escaped main: the user sees a traceback")
    assert code == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == "recon: interrupted (SIGINT)"
    report = json.loads((tmp_path / "m.report.json").read_text())
    assert report["mesh"]["faces"] == read_mesh(out).n_faces
    assert temporaries(tmp_path) == []
