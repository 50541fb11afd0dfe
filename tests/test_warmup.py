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


_PROBE = """
import io, sys
import numba
from recon import warmup

def fresh(module):
    namespace = {"__name__": module}
    exec("def probe(x):\\n    return x + 1\\n", namespace)
    return numba.njit(namespace["probe"])

err = io.StringIO()
warmup.announce_compilation(err)
assert fresh("somebody_else")(1) == 2            # not recon's: nothing said
assert err.getvalue() == "", err.getvalue()
a = fresh("recon._probe_a")
assert a(1) == 2 and fresh("recon._probe_b")(2) == 3   # two recon kernels compile: said once
first = err.getvalue()
err2 = io.StringIO()
warmup.announce_compilation(err2)                  # the next command in the same process
assert a(5) == 6                                   # compiled already: no compile event, nothing said
sys.stdout.write(first + "|" + err2.getvalue())
"""


def test_compiling_a_recon_kernel_is_said_once_and_warm_runs_say_nothing():
    # in a fresh interpreter: numba's compile events, not a stand-in (and no thread pool of the suite's)
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=120,
                         cwd=str(warmup.PACKAGE.parent))
    assert out.returncode == 0, out.stderr
    first, second = out.stdout.split("|")
    assert first.count("\n") == 1 and first.startswith("recon: compiling kernels, once, about")
    assert second == ""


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
