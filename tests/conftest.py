"""Shared test fixtures: where the real scans live, and skipping when they are absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """``$RECON_DATA`` if set, else ``../shared/data`` beside the project root."""
    return Path(os.environ.get("RECON_DATA", ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def data_dir() -> Path:
    d = shared_data_dir()
    if not d.is_dir():
        if os.environ.get("RECON_REQUIRE_DATA"):
            pytest.fail(f"real scan data required (RECON_REQUIRE_DATA is set) but not found at {d}")
        pytest.skip(f"real scan data not found at {d} (set RECON_DATA to its folder)")
    return d


@pytest.fixture
def data_file(data_dir):
    """data_file('pcl/milk.pcd') -> Path, skipping with a reason when that file is absent."""

    def get(rel: str) -> Path:
        p = data_dir / rel
        if not p.is_file():
            if os.environ.get("RECON_REQUIRE_DATA"):
                pytest.fail(f"real scan file {p} required but not found")
            pytest.skip(f"real scan file {p} not found")
        return p

    return get


@pytest.fixture(autouse=True)
def _sigint_handler_restored(request):
    """Every test starts with Python's own SIGINT handler and leaves it so.

    Signal tests (``test_outputs_safety``, the batch's Ctrl-C) need SIGINT to raise, in this process
    and in the children it starts (which inherit an ignored SIGINT).  A test, or a library it drives,
    that leaves another handler installed is named in a warning and the handler put back.
    """
    import signal
    import warnings

    before = signal.getsignal(signal.SIGINT)
    if before is not signal.default_int_handler:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    after = signal.getsignal(signal.SIGINT)
    if after is not signal.default_int_handler:
        warnings.warn(f"{request.node.nodeid} left SIGINT's handler as {after!r}; restored")
        signal.signal(signal.SIGINT, signal.default_int_handler)


_THREAD_ENV = ("NUMBA_NUM_THREADS", "NUMBA_THREADING_LAYER")


@pytest.fixture(autouse=True)
def _thread_env_unchanged(request):
    """No test leaves numba's thread environment changed.

    numba re-reads its configuration on every compilation and refuses to compile once
    ``NUMBA_NUM_THREADS`` differs from the value its threads started with, so a test that sets it in
    this process breaks every later test that compiles a new signature (CI's clean cache shows it;
    a warm local cache hides it).  The culprit fails here, by name, and the environment is put back.
    (Dask's LocalCluster sets OMP/MKL/OPENBLAS_NUM_THREADS=1 in the process for its workers; numba
    does not read those, so they are left alone.)
    """
    before = {k: os.environ.get(k) for k in _THREAD_ENV}
    yield
    after = {k: os.environ.get(k) for k in _THREAD_ENV}
    if after != before:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        changed = {k: (before[k], after[k]) for k in _THREAD_ENV if before[k] != after[k]}
        pytest.fail(f"{request.node.nodeid} changed numba's thread environment {changed}; restored")


def _serialize_numba_cache_saves() -> None:
    """Make numba's cache saves whole under ``pytest -n``: one process at a time adds an entry.

    numba adds a compiled signature to a kernel's cache by reading the index, taking the first free
    data-file number, writing the index, then the data.  Two test workers compiling two signatures
    of one kernel at once (float32 and float64 volumes, say) can both take number 2: the index then
    names one signature's machine code for the other's, which a later process would load.  A lock
    around the read-modify-write closes that window (it costs nothing: saves are rare and small).
    """
    import fcntl

    import recon  # noqa: F401  (first: it sets numba's threading-layer and cache environment)
    from numba.core import caching

    save = caching.IndexDataCacheFile.save
    if getattr(save, "_recon_locked", False):
        return

    def locked_save(self, key, data):
        os.makedirs(self._cache_path, exist_ok=True)
        with open(os.path.join(self._cache_path, ".recon-numba-save.lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            return save(self, key, data)

    locked_save._recon_locked = True
    caching.IndexDataCacheFile.save = locked_save


_serialize_numba_cache_saves()

# Files whose tests run longest, started first under ``pytest -n`` (``--dist loadfile`` keeps a file on
# one worker and hands files out in order): the others then fill the second worker meanwhile.
_FIRST = ("tests/test_hostile_corpus.py",)


def pytest_collection_modifyitems(config, items):
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    rank = {name: i for i, name in enumerate(_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(_FIRST)))  # stable: files stay whole
