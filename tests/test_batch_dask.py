"""recon batch on Dask: a LocalCluster of 2 workers, one killed in the middle of the batch."""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from recon.config import PipelineConfig
from recon.io.mesh import read_mesh
from recon.pipeline import reconstruct
from recon.jobs.batch import run_batch
from tests.test_batch_hooks import FAST, sphere_cloud, torus_cloud, write_xyzn

distributed = pytest.importorskip("distributed")

ROOT = Path(__file__).resolve().parents[1]
CFG = PipelineConfig().replace(**FAST)


def keep_thread_env(monkeypatch):
    """distributed's nanny writes OMP/OPENBLAS/MKL_NUM_THREADS=1 into this process's environment for the
    workers it spawns: recorded here so that monkeypatch puts them back (conftest fails a test leaving them)."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.setenv(var, os.environ.get(var, ""))
        if not os.environ[var]:
            monkeypatch.delenv(var)


@pytest.fixture
def cluster(monkeypatch, tmp_path):
    # set before the workers start: they and the scan processes they launch inherit it
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    markers = tmp_path / "markers"
    markers.mkdir()
    monkeypatch.setenv("RECON_TEST_MARKERS", str(markers))
    monkeypatch.setenv("RECON_TEST_DELAY", "3")
    keep_thread_env(monkeypatch)
    cl = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=logging.WARNING)
    try:
        yield cl, markers
    finally:
        cl.close()


def test_killed_worker_mid_batch_every_scan_completes_once(cluster, tmp_path):
    cl, markers = cluster
    src = tmp_path / "in"
    inputs = [write_xyzn(src / "t.xyzn", *torus_cloud(n=1500))]
    inputs += [write_xyzn(src / f"s{i}.xyzn", *sphere_cloud(n=600, seed=i)) for i in range(3)]
    out = tmp_path / "out"
    box: dict = {}

    def batch():
        try:
            box["result"] = run_batch([src], out, config=CFG, scheduler=cl.scheduler_address,
                                      reconstruct="tests.test_batch_hooks:slow")
        except BaseException as exc:  # surfaced by the assertion below
            box["error"] = exc

    runner = threading.Thread(target=batch)
    runner.start()
    # wait until both workers are inside a scan (sleeping in the hook), then SIGKILL one of them
    deadline = time.monotonic() + 120
    while len(list(markers.glob("*.started"))) < 2:
        assert time.monotonic() < deadline, "the scans never started"
        time.sleep(0.1)
    first = sorted(markers.glob("*.started"))[0]
    victim_stem = first.name.split(".")[0]
    scan_pid, worker_pid = map(int, first.read_text().split())
    with distributed.Client(cl.scheduler_address) as client:
        assert worker_pid in client.run(os.getpid).values()  # the scan's parent is a Dask worker
    os.kill(worker_pid, signal.SIGKILL)
    runner.join(timeout=240)
    assert not runner.is_alive() and "error" not in box, box.get("error")

    result = box["result"]
    names = [r["name"] for r in result["scans"]]
    assert sorted(names) == ["s0", "s1", "s2", "t"]  # each scan once in the summary
    assert all(r["status"] == "ok" for r in result["scans"]), result["scans"]
    assert result["totals"]["ok"] == 4 and result["totals"]["scheduler"] == cl.scheduler_address
    # the killed scan was started again elsewhere and finished once; its first process died with its worker
    starts = (markers / f"{victim_stem}.started").read_text().splitlines()
    finishes = (markers / f"{victim_stem}.finished").read_text().splitlines()
    assert len(starts) == 2 and len(finishes) == 1
    assert not Path(f"/proc/{scan_pid}").exists() or "Z" in Path(f"/proc/{scan_pid}/stat").read_text().split(")")[1][:3]
    # correct outputs: the same meshes as the pipeline run here, no temporary file left
    for stem, path in (("t", src / "t.xyzn"), ("s0", src / "s0.xyzn"), ("s2", src / "s2.xyzn")):
        got, ref = read_mesh(out / f"{stem}.ply"), reconstruct(path, config=CFG).mesh
        # (the file holds float32 positions, output.precision's default)
        assert np.array_equal(got.vertices, ref.vertices.astype(np.float32).astype(np.float64))
        assert np.array_equal(got.faces, ref.faces)
    assert [p.name for p in out.iterdir() if p.name.endswith(".tmp")] == []
    assert len(list(out.glob("*.ply"))) == 4 and len(list(out.glob("*.done.json"))) == 4


def test_local_scheduler_and_staged_inputs_match_the_process_pool(tmp_path, monkeypatch):
    keep_thread_env(monkeypatch)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    src = tmp_path / "in"
    write_xyzn(src / "t.xyzn", *torus_cloud(n=1500))
    (src / "bad.xyz").write_text("1 2\n")
    pool = run_batch([src], tmp_path / "pool", config=CFG, jobs=1)
    staged = run_batch([src], tmp_path / "dask", config=CFG, jobs=2, scheduler="local", stage=True)
    assert [r["status"] for r in pool["scans"]] == [r["status"] for r in staged["scans"]] == ["failed", "ok"]
    assert "bad.xyz" in staged["scans"][0]["error"]
    for stem in ("t",):
        assert (tmp_path / "dask" / f"{stem}.ply").read_bytes() == (tmp_path / "pool" / f"{stem}.ply").read_bytes()
        assert (tmp_path / "dask" / f"{stem}.png").is_file()
    report = (tmp_path / "dask" / "t.report.json").read_text()
    assert str(src / "t.xyzn") in report and "recon-batch-" not in report  # paths point here, not at the worker
    # staged outputs are complete for the resume check too
    again = run_batch([src], tmp_path / "dask", config=CFG, jobs=2)
    assert [r["status"] for r in again["scans"]] == ["failed", "skipped"]
