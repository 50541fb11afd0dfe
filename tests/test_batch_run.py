"""recon batch end to end, with real worker processes: outputs, resume, faults, interruption, determinism."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from recon.config import PipelineConfig
from recon.io.mesh import read_mesh
from recon.pipeline import reconstruct
from recon.jobs.batch import run_batch
from tests.test_batch_hooks import FAST, sphere_cloud, torus_cloud, write_xyzn

ROOT = Path(__file__).resolve().parents[1]
CFG = PipelineConfig().replace(**FAST)
HOOKS = "tests.test_batch_hooks"


@pytest.fixture(autouse=True)
def _importable_hooks(monkeypatch, tmp_path):
    # worker processes import the hooks module by name, from wherever the test was started
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    markers = tmp_path / "markers"
    markers.mkdir()
    monkeypatch.setenv("RECON_TEST_MARKERS", str(markers))


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def same_mesh(written, ref) -> bool:
    """``written`` (read back from a file, float32 positions by default) is ``ref`` (in memory)."""
    v = ref.vertices if written.vertices.dtype == ref.vertices.dtype and np.array_equal(written.vertices, ref.vertices) \
        else np.asarray(ref.vertices, dtype=np.float32).astype(np.float64)
    return np.array_equal(written.vertices, v) and np.array_equal(written.faces, ref.faces)


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    d = tmp_path_factory.mktemp("scans")
    write_xyzn(d / "a" / "sphere.xyzn", *sphere_cloud(seed=1))
    write_xyzn(d / "b" / "sphere.xyzn", *sphere_cloud(radius=2.0, seed=2))
    write_xyzn(d / "torus.xyzn", *torus_cloud())
    (d / "corrupt.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\n"
                                    b"property float x\nend_header\n\x00\x01")
    (d / "empty.xyz").write_bytes(b"")
    return d


@pytest.fixture(scope="module")
def batch2(scans, tmp_path_factory):
    """One batch of the five scans with --jobs 2, through the CLI with --json."""
    out = tmp_path_factory.mktemp("out2")
    cfg_file = out.parent / "fast.yaml"
    cfg_file.write_text("grid:\n  resolution: 32\nvalidation:\n  compare_skimage: false\n")
    argv = ["batch", str(scans / "a"), str(scans / "b"), str(scans / "torus.xyzn"), str(scans / "corrupt.ply"),
            str(scans / "empty.xyz"), "-o", str(out), "--config", str(cfg_file), "--jobs", "2", "--json"]
    proc = subprocess.run([sys.executable, "-m", "cli.main", *argv], capture_output=True, text=True, cwd=ROOT,
                          timeout=300)
    return out, proc


def test_batch_outputs_status_and_exit_code(batch2, scans):
    out, proc = batch2
    assert proc.returncode == 1, proc.stderr  # two scans failed
    result = json.loads(proc.stdout)
    by_name = {r["name"]: r for r in result["scans"]}
    assert list(by_name) == ["sphere-a", "sphere-b", "torus", "corrupt", "empty"]  # input order, clash resolved
    assert result["totals"] == {**result["totals"], "scans": 5, "ok": 3, "failed": 2, "skipped": 0, "jobs": 2}
    for name in ("sphere-a", "sphere-b", "torus"):
        r = by_name[name]
        assert r["status"] == "ok" and r["error"] is None and r["attempts"] == 1
        assert Path(r["output"]) == out / f"{name}.ply" and Path(r["report"]) == out / f"{name}.report.json"
        assert (out / f"{name}.png").stat().st_size > 0 and (out / f"{name}.done.json").is_file()
        report = json.loads(Path(r["report"]).read_text())
        assert report["mesh"]["faces"] == r["faces"] == read_mesh(r["output"]).n_faces
    # analytic references: the spheres are closed genus 0, the torus closed genus 1
    assert [by_name[n]["genus"] for n in ("sphere-a", "sphere-b", "torus")] == [0, 0, 1]
    assert all(by_name[n]["watertight"] for n in ("sphere-a", "sphere-b", "torus"))
    assert by_name["corrupt"]["status"] == "failed" and "corrupt.ply" in by_name["corrupt"]["error"]
    assert by_name["empty"]["status"] == "failed" and "empty.xyz" in by_name["empty"]["error"]
    assert by_name["corrupt"]["attempts"] == 1  # a scan's own error is not retried
    assert leftovers(out) == []
    assert "recon batch: [5/5]" in proc.stderr and "ETA" in proc.stderr  # plain lines: stderr is no terminal


def test_batch_meshes_equal_the_single_run_pipeline(batch2, scans):
    out, _ = batch2
    for name, src in (("sphere-a", scans / "a" / "sphere.xyzn"), ("torus", scans / "torus.xyzn")):
        ref = reconstruct(src, config=CFG).mesh
        assert same_mesh(read_mesh(out / f"{name}.ply"), ref)


def test_batch_summary_files(batch2):
    out, proc = batch2
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scans"] == json.loads(proc.stdout)["scans"]
    csv_lines = (out / "summary.csv").read_text().splitlines()
    assert len(csv_lines) == 6 and csv_lines[0].startswith("name,input,status,error,output,attempts,watertight")
    page = (out / "index.html").read_text()
    assert page.count("<img ") == 3 and 'src="torus.png"' in page and "3 ok, 2 failed" in page
    # each mesh's interactive view sits beside its thumbnail, linked from the page
    assert (out / "torus.view.html").is_file() and page.count(">3D view</a>") == 3
    assert 'href="torus.view.html"' in page


def test_rerun_skips_unchanged_and_redoes_changed(batch2, scans, tmp_path):
    out, _ = batch2
    # the same batch into a copy of the outputs, with one input changed: only it (and the failures) rerun
    import shutil

    scans2 = tmp_path / "scans"
    shutil.copytree(scans, scans2)
    out2 = tmp_path / "out"
    shutil.copytree(out, out2)
    for p in out2.glob("*.done.json"):  # the manifests name absolute input paths: point them at the copies
        p.write_text(p.read_text().replace(str(scans), str(scans2)))
    write_xyzn(scans2 / "torus.xyzn", *torus_cloud(seed=5))
    sphere_mtime = (out2 / "sphere-a.ply").stat().st_mtime_ns
    result = run_batch([scans2 / "a", scans2 / "b", scans2 / "torus.xyzn", scans2 / "corrupt.ply",
                        scans2 / "empty.xyz"], out2, config=CFG, jobs=2)
    status = {r["name"]: (r["status"], r["attempts"]) for r in result["scans"]}
    assert status == {"sphere-a": ("skipped", 0), "sphere-b": ("skipped", 0), "torus": ("ok", 1),
                      "corrupt": ("failed", 1), "empty": ("failed", 1)}
    assert (out2 / "sphere-a.ply").stat().st_mtime_ns == sphere_mtime  # not rewritten
    skipped = result["scans"][0]
    assert skipped["faces"] > 0 and skipped["watertight"] is True  # figures kept from the manifest
    assert same_mesh(read_mesh(out2 / "torus.ply"), reconstruct(scans2 / "torus.xyzn", config=CFG).mesh)


def test_jobs_1_gives_the_same_bytes_as_jobs_2(batch2, scans, tmp_path):
    out2, _ = batch2
    # --jobs 1 runs its worker with twice the threads of --jobs 2: the mesh must not change
    result = run_batch([scans / "torus.xyzn"], tmp_path, config=CFG, jobs=1)
    assert result["scans"][0]["status"] == "ok"
    assert (tmp_path / "torus.ply").read_bytes() == (out2 / "torus.ply").read_bytes()


def test_crashes_kills_and_oom_fail_their_scan_only(tmp_path):
    src = tmp_path / "in"
    for stem in ("segv", "sigkill", "oom", "flaky", "good"):
        write_xyzn(src / f"{stem}.xyzn", *sphere_cloud(n=800, seed=3))
    out = tmp_path / "out"
    result = run_batch([src], out, config=CFG, jobs=2, retries=1, reconstruct=f"{HOOKS}:misbehave")
    rows = {r["name"]: r for r in result["scans"]}
    assert rows["good"]["status"] == "ok" and rows["good"]["attempts"] == 1
    assert rows["flaky"]["status"] == "ok" and rows["flaky"]["attempts"] == 2  # crashed once, retried
    assert rows["segv"]["status"] == "failed" and "segmentation fault (SIGSEGV)" in rows["segv"]["error"]
    assert rows["segv"]["attempts"] == 2 and "all 2 attempts failed" in rows["segv"]["error"]
    assert "faulthandler" not in rows["segv"]["error"] or "Fatal Python error" in rows["segv"]["error"]
    assert rows["sigkill"]["status"] == "failed" and "SIGKILL" in rows["sigkill"]["error"]
    assert rows["oom"]["status"] == "failed" and rows["oom"]["error"].startswith("out of memory")
    markers = Path(os.environ["RECON_TEST_MARKERS"])
    assert len((markers / "segv.started").read_text().splitlines()) == 2  # two real processes crashed
    assert same_mesh(read_mesh(out / "good.ply"), reconstruct(src / "good.xyzn", config=CFG).mesh)
    assert same_mesh(read_mesh(out / "flaky.ply"), reconstruct(src / "flaky.xyzn", config=CFG).mesh)
    assert not (out / "segv.ply").exists() and not (out / "segv.done.json").exists()
    assert leftovers(out) == []


def test_timeout_kills_the_scan(tmp_path):
    write_xyzn(tmp_path / "in" / "hang.xyzn", *sphere_cloud(n=200))
    t0 = time.monotonic()
    result = run_batch([tmp_path / "in"], tmp_path / "out", config=CFG, timeout=4, retries=0,
                       reconstruct=f"{HOOKS}:misbehave")
    (row,) = result["scans"]
    assert row["status"] == "failed" and row["error"].startswith("timed out after 4 s")
    assert time.monotonic() - t0 < 60  # killed, not slept for the hour
    assert main(["batch", str(tmp_path / "in"), "-o", str(tmp_path / "out"), "--resolution", "16", "--timeout",
                 "0.001", "--retries", "0", "-q"]) == 1  # the CLI's verdict for a failed scan


def _wait_for(predicate, timeout=120.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("timed out waiting")
        time.sleep(0.1)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().split(")")[-1].split()[0] == "Z")


def test_ctrl_c_stops_cleanly_and_the_rerun_resumes(tmp_path, monkeypatch):
    src = tmp_path / "in"
    for i in range(3):
        write_xyzn(src / f"s{i}.xyzn", *sphere_cloud(n=600, seed=i))
    out = tmp_path / "out"
    markers = Path(os.environ["RECON_TEST_MARKERS"])
    monkeypatch.setenv("RECON_TEST_DELAY", "30")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("grid:\n  resolution: 32\nvalidation:\n  compare_skimage: false\n")
    runner = (
        "import sys\n"
        "from recon.config import load_config\n"
        "from recon.jobs.batch import run_batch\n"
        f"run_batch([{str(src)!r}], {str(out)!r}, config=load_config({str(cfg)!r}), jobs=2,\n"
        f"          reconstruct='{HOOKS}:slow')\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", runner], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    _wait_for(lambda: len(list(markers.glob("*.started"))) >= 2)  # two scans running, sleeping
    time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole process group
    _, err = proc.communicate(timeout=180)  # a hang guard (slower under pytest -n)
    assert proc.returncode != 0 and "KeyboardInterrupt" in err
    assert leftovers(out) == []
    assert not list(out.glob("*.ply"))  # interrupted before any scan finished: no mesh at all
    summary = json.loads((out / "summary.json").read_text())
    assert summary["totals"]["interrupted"] is True
    assert {r["error"] for r in summary["scans"]} <= {"interrupted", "interrupted before it started"}
    # resume: everything runs now, the CLI exit status is 0
    assert main(["batch", str(src), "-o", str(out), "--config", str(cfg), "--jobs", "2", "-q"]) == 0
    assert main(["batch", str(src), "-o", str(out), "--config", str(cfg), "--jobs", "2", "-q"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [r["status"] for r in summary["scans"]] == ["skipped"] * 3


def test_killed_batch_leaves_no_orphan_and_no_partial_file(tmp_path, monkeypatch):
    src = tmp_path / "in"
    for i in range(2):
        write_xyzn(src / f"k{i}.xyzn", *sphere_cloud(n=600, seed=i))
    out = tmp_path / "out"
    markers = Path(os.environ["RECON_TEST_MARKERS"])
    monkeypatch.setenv("RECON_TEST_DELAY", "30")
    runner = (
        "from recon.config import PipelineConfig\n"
        "from recon.jobs.batch import run_batch\n"
        f"run_batch([{str(src)!r}], {str(out)!r}, config=PipelineConfig().replace(grid={{'resolution': 32}}),\n"
        f"          jobs=2, reconstruct='{HOOKS}:slow')\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", runner], cwd=ROOT, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for(lambda: len(list(markers.glob("*.started"))) == 2)
    children = [int(p.read_text().split()[0]) for p in markers.glob("*.started")]
    # a temporary file as a killed writer would leave it, to be swept by the rerun
    (out / ".k0.ply.deadbeef.tmp").write_bytes(b"half a mesh")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    _wait_for(lambda: not any(_pid_alive(pid) for pid in children), timeout=10)
    assert not list(out.glob("*.ply"))
    result = run_batch([src / "k0.xyzn"], out, config=CFG)
    assert result["scans"][0]["status"] == "ok" and leftovers(out) == []
