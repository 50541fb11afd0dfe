"""Worker-side wrappers of ``recon.pipeline.reconstruct`` for the batch tests (no tests here).

``run_batch(..., reconstruct="tests.test_batch_hooks:<function>")`` makes every worker process call
one of these instead of the pipeline.  They misbehave for real, by the input's file name (a
segfault is a real SIGSEGV of the worker, an out-of-memory is a real failed allocation), and
otherwise run the real pipeline.  Markers go to ``$RECON_TEST_MARKERS`` (a folder) so a test can
see which processes ran which scan.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np


def _mark(source, what: str) -> None:
    folder = os.environ.get("RECON_TEST_MARKERS")
    if folder:
        with open(Path(folder) / f"{Path(source).stem}.{what}", "a") as fh:
            fh.write(f"{os.getpid()} {os.getppid()}\n")


def misbehave(source, output, *, config):
    """Crash, die, exhaust memory or hang when the input's stem says so; else reconstruct."""
    from recon.pipeline import reconstruct

    stem = Path(source).stem
    _mark(source, "started")
    if stem.startswith("segv"):
        os.kill(os.getpid(), signal.SIGSEGV)
    if stem.startswith("abort"):
        os.abort()
    if stem.startswith("sigkill"):
        os.kill(os.getpid(), signal.SIGKILL)
    if stem.startswith("oom"):
        np.ones(1 << 60, dtype=np.uint8)  # 1 EiB: the allocation itself fails with MemoryError
    if stem.startswith("hang"):
        time.sleep(3600)
    if stem.startswith("flaky"):
        # crash on the first attempt only: the marker file counts attempts across processes
        starts = (Path(os.environ["RECON_TEST_MARKERS"]) / f"{stem}.started").read_text().splitlines()
        if len(starts) == 1:
            os.kill(os.getpid(), signal.SIGSEGV)
    return reconstruct(source, output, config=config)


def slow(source, output, *, config):
    """Reconstruct after a pause, so a test can interrupt or kill a batch while scans are running."""
    from recon.pipeline import reconstruct

    _mark(source, "started")
    time.sleep(float(os.environ.get("RECON_TEST_DELAY", "3")))
    result = reconstruct(source, output, config=config)
    _mark(source, "finished")
    return result


# ----------------------------------------------------------------------------------------------
# small analytic clouds, written as ``x y z nx ny nz`` lines (.xyzn)

FAST = {"grid": {"resolution": 32}, "validation": {"compare_skimage": False}}


def sphere_cloud(n: int = 1200, radius: float = 1.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return radius * d, d


def torus_cloud(n: int = 2500, major: float = 1.0, minor: float = 0.4, seed: int = 0):
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0, 2 * np.pi, size=(2, n))
    ring = np.stack([np.cos(u), np.sin(u), np.zeros(n)], axis=1)
    normals = np.cos(v)[:, None] * ring + np.sin(v)[:, None] * np.array([0.0, 0.0, 1.0])
    return major * ring + minor * normals, normals


def write_xyzn(path, points, normals) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.hstack([points, normals]), fmt="%.9f")
    return path
