"""The kernel warm-up: compiled once, judged by a marker keyed on the kernel sources, announced when cold."""

from __future__ import annotations

import io

import numba  # noqa: F401  (imported first: numba reads NUMBA_CACHE_DIR once, at import)
import pytest

from recon import warmup


@pytest.fixture
def marker_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_kernel_sources_are_the_numba_modules():
    names = {p.name for p in warmup._kernel_sources()}
    assert {"_kernels.py", "_octree_kernels.py"} <= names
    assert "warmup.py" not in names and "config.py" not in names


def test_cache_key_follows_the_kernel_sources(tmp_path, monkeypatch):
    pkg = tmp_path / "recon"
    (pkg / "sdf").mkdir(parents=True)
    kernel = pkg / "sdf" / "_kernels.py"
    kernel.write_text("from numba import njit\n@njit(cache=True)\ndef f(x):\n    return x\n")
    (pkg / "plain.py").write_text("x = 1\n")
    monkeypatch.setattr(warmup, "PACKAGE", pkg)
    before = warmup.cache_key()
    (pkg / "plain.py").write_text("x = 2\n")  # not a kernel module: same key
    assert warmup.cache_key() == before
    kernel.write_text(kernel.read_text() + "# edited\n")
    assert warmup.cache_key() != before


def test_ensure_compiled_compiles_once_and_says_so(marker_dir, monkeypatch):
    calls = []
    monkeypatch.setattr(warmup, "compile_kernels", lambda: (calls.append(1), warmup.mark_warm()))
    err = io.StringIO()
    assert warmup.ensure_compiled(err) is True
    assert err.getvalue().count("\n") == 1 and "compiling kernels, once" in err.getvalue()
    assert warmup.marker_path().parent == marker_dir and warmup.is_warm()
    err2 = io.StringIO()
    assert warmup.ensure_compiled(err2) is False
    assert err2.getvalue() == "" and calls == [1]


def test_unwritable_cache_folder_is_said_not_compiled_twice(tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(blocker / "cache"))  # under a file: can never be created
    monkeypatch.setattr(warmup, "_writable", lambda folder: False)
    monkeypatch.setattr(warmup, "compile_kernels", lambda: pytest.fail("must not precompile without a cache"))
    err = io.StringIO()
    assert warmup.ensure_compiled(err) is False
    assert "cannot be written" in err.getvalue() and "NUMBA_CACHE_DIR" in err.getvalue()


def test_compile_kernels_runs_every_stage_and_marks_warm(marker_dir):
    seconds = warmup.compile_kernels()
    assert seconds > 0
    assert warmup.is_warm()
