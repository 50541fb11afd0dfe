"""The kernel warm-up: compiled once, judged by a marker keyed on the kernel sources, announced when cold."""

from __future__ import annotations

import io
import types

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


def _fresh_kernel(module: str):
    """A new numba function whose module is ``module`` (never compiled, never cached)."""
    namespace: dict = {"__name__": module}
    exec("def probe(x):\n    return x + 1\n", namespace)
    return numba.njit(namespace["probe"])


def test_compiling_a_recon_kernel_is_said_once():
    err = io.StringIO()
    warmup.announce_compilation(err)
    assert _fresh_kernel("recon._probe_a")(1) == 2
    assert _fresh_kernel("recon._probe_b")(2) == 3
    assert err.getvalue().count("\n") == 1
    assert err.getvalue().startswith("recon: compiling kernels, once, about")


def test_other_compilations_and_warm_runs_say_nothing():
    err = io.StringIO()
    warmup.announce_compilation(err)
    assert _fresh_kernel("somebody_else")(1) == 2  # not recon's
    kernel = _fresh_kernel("recon._probe_c")
    kernel(1)
    err2 = io.StringIO()
    warmup.announce_compilation(err2)  # the next command in this process
    assert kernel(5) == 6  # already compiled: no compile event
    assert "somebody" not in err.getvalue() and err2.getvalue() == ""


def test_uncached_kernels_are_said_to_compile_every_run(monkeypatch):
    import recon

    monkeypatch.setattr(recon, "KERNEL_CACHE", "uncached", raising=False)
    err = io.StringIO()
    notice = warmup._CompileNotice(err)
    event = types.SimpleNamespace(data={"dispatcher": types.SimpleNamespace(
        py_func=types.SimpleNamespace(__module__="recon.sdf._kernels"))})
    notice.on_start(event)
    notice.on_start(event)
    assert err.getvalue().count("\n") == 1 and "every run compiles" in err.getvalue()


def test_compile_kernels_runs_every_stage_and_marks_warm(marker_dir):
    assert not warmup.is_warm()
    seconds = warmup.compile_kernels()
    assert seconds > 0
    assert warmup.is_warm() and warmup.marker_path().parent == marker_dir
