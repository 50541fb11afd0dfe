"""Hostile and careless numbers (issue 16, parts 5 and 6): the kernel cache, the scale of the
coordinates, extreme options, far outliers, the memory model and a closed stdout."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PYTHON = sys.executable

# every module with cached kernels, imported (their kernels are defined at import) in the cache tests
_KERNEL_MODULES = ("recon._unionfind", "recon.extract._kernels", "recon.extract.octree", "recon.io._pcd",
                   "recon.mesh._kernels", "recon.normals._kernels", "recon.sdf._kernels",
                   "recon.sdf._octree_kernels")


def _read_only_copy(tmp_path: Path) -> Path:
    """A copy of the package whose ``__pycache__`` folders cannot be made (a file stands in each)."""
    dst = tmp_path / "site"
    shutil.copytree(ROOT / "recon", dst / "recon", ignore=shutil.ignore_patterns("__pycache__"))
    for d in [dst / "recon", *[p for p in (dst / "recon").iterdir() if p.is_dir()]]:
        (d / "__pycache__").write_text("")
    return dst


def _env(site: Path, **extra) -> dict:
    env = dict(os.environ)
    env.pop("NUMBA_CACHE_DIR", None)
    # as root no permission bit stops a write: a path under a file can never be made
    env.update(PYTHONPATH=str(site), HOME="/dev/null/home", XDG_CACHE_HOME="/dev/null/cache", **extra)
    return env


_IMPORT_AND_CALL = (
    "import importlib, numpy as np, recon\n"
    f"for m in {_KERNEL_MODULES!r}: importlib.import_module(m)\n"
    "from recon.sdf import _kernels\n"
    "assert _kernels.count_finite(np.array([1.0, np.nan], np.float32)) == 1\n"
    "print(recon.KERNEL_CACHE)\n"
)


def test_regression_unwritable_kernel_cache(tmp_path):
    """No writable __pycache__, HOME nor XDG cache: the kernels cache in the temporary folder."""
    site = _read_only_copy(tmp_path)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    r = subprocess.run([PYTHON, "-c", _IMPORT_AND_CALL], env=_env(site, TMPDIR=str(tmp)), cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    chosen = r.stdout.strip().splitlines()[-1]
    assert Path(chosen).parent == tmp
    assert any(Path(chosen).rglob("*.nbi")), "the kernel was not cached in the fallback folder"


def test_regression_unwritable_kernel_cache_unusable_env_dir(tmp_path):
    """NUMBA_CACHE_DIR naming a path that cannot exist, and nowhere writable at all: uncached, no error."""
    site = _read_only_copy(tmp_path)
    code = "import tempfile\ntempfile.gettempdir = lambda: '/dev/null/tmp'\n" + _IMPORT_AND_CALL
    r = subprocess.run([PYTHON, "-c", code], env=_env(site, NUMBA_CACHE_DIR="/dev/null/numba"), cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "uncached"


def test_kernel_cache_keeps_a_usable_env_dir(tmp_path):
    site = _read_only_copy(tmp_path)
    cache = tmp_path / "numba-cache"
    r = subprocess.run([PYTHON, "-c", "import recon; print(recon.KERNEL_CACHE)"],
                       env=_env(site, NUMBA_CACHE_DIR=str(cache)), cwd=tmp_path, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "env"
