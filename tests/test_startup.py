"""What ``import recon`` does before numba loads: scipy.linalg's cost kept out of numba's BLAS check."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_PROBE = """
import sys
import recon
from recon._arrays import bounds  # a cached kernel: numba sets up its target here
import numpy as np
bounds(np.ones((4, 3)))
import numba.np.arraymath as am
print(recon.CYTHON_BLAS_PRELOADED, am._HAVE_BLAS, "scipy.linalg" in sys.modules)
# a BLAS kernel still compiles and runs (numba finds the functions in the preloaded module)
from numba import njit
@njit
def matmul(a, b):
    return np.dot(a, b)
a = np.arange(16.0).reshape(4, 4)
print(np.array_equal(matmul(a, a), a @ a))
# scipy.linalg itself imports as usual afterwards, with the same extension module
import scipy.linalg
from scipy.linalg import cython_blas
import scipy.linalg.cython_blas as cb
print(cython_blas is cb is sys.modules["scipy.linalg.cython_blas"], scipy.linalg.solve(np.eye(2), np.ones(2)).tolist())
"""


def _probe(code: str) -> list[str]:
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()


def test_numba_finds_blas_without_importing_scipy_linalg():
    lines = _probe(_PROBE)
    assert lines[0] == "True True False"  # preloaded; numba has BLAS; scipy.linalg not imported
    assert lines[1] == "True"
    assert lines[2] == "True [1.0, 1.0]"


def test_nothing_is_preloaded_once_scipy_linalg_is_there():
    # imported before recon: numba's own import finds it, and recon leaves sys.modules alone
    lines = _probe("import scipy.linalg, sys\nimport recon\nprint(recon.CYTHON_BLAS_PRELOADED)\n")
    assert lines == ["False"]
