"""recon: surface reconstruction from scanned point clouds.

The pipeline, one function per stage::

    read_points -> clean_points -> estimate_normals -> orient_normals
      -> sample_sdf -> marching_cubes -> trim_unsupported -> compute_attributes
      -> analyze_mesh -> write_mesh

Public names are imported lazily so that ``import recon`` stays cheap (open3d,
numba kernels and friends load only when a stage that needs them is used).
"""

from __future__ import annotations

import importlib
import os

# numba tries TBB first; the TBB some wheels bundle (open3d's) is too old for it, and numba then
# prints a warning at the first parallel kernel.  Prefer OpenMP (libgomp), which the setup installs.
os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp tbb workqueue")

# Folders of recon's modules with cached (``@njit(cache=True)``) kernels.
_KERNEL_PACKAGES = ("", "extract", "io", "mesh", "normals", "sdf")


def _usable_dir(path: str) -> bool:
    """Whether numba could keep its cache in ``path``: its own test (create the folder, write a file)."""
    import tempfile

    try:
        os.makedirs(path, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except (OSError, ValueError):
        return False
    return True


def _kernel_cache_candidates():
    """Where the kernel cache may go when the package's own ``__pycache__`` cannot be written."""
    import tempfile

    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg:
        yield os.path.join(xdg, "recon", "numba")
    home = os.path.expanduser("~")
    if home and home != "~":
        yield os.path.join(home, ".cache", "recon", "numba")
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    yield os.path.join(tempfile.gettempdir(), f"recon-numba-{uid}")


def _setup_kernel_cache() -> str:
    """Make sure numba can cache recon's kernels, or compile them uncached: never fail an import.

    numba keeps compiled kernels in ``NUMBA_CACHE_DIR`` when that is set and writable, else beside
    the sources (``__pycache__``), else in the user's cache folder; and when none of these can be
    written (a read-only install run by a service account whose HOME is not writable) every
    ``cache=True`` kernel raises RuntimeError as it is defined.  So, before numba loads: keep a
    usable ``NUMBA_CACHE_DIR`` or a writable ``__pycache__``; otherwise point ``NUMBA_CACHE_DIR``
    at the first writable of ``$XDG_CACHE_HOME/recon/numba``, ``~/.cache/recon/numba`` and
    ``<tempdir>/recon-numba-<uid>``; and when there is none, kernels are compiled on every run
    (numba's "no locator" error is turned into "no cache").  Returns what was decided:
    ``"env"``, ``"in-tree"``, the folder chosen, or ``"uncached"``.
    """
    given = os.environ.get("NUMBA_CACHE_DIR")
    if given and _usable_dir(given):
        return "env"
    here = os.path.dirname(os.path.abspath(__file__))
    if all(_usable_dir(os.path.join(here, sub, "__pycache__")) for sub in _KERNEL_PACKAGES):
        return "in-tree"
    for path in _kernel_cache_candidates():
        if _usable_dir(path):
            _set_numba_cache_dir(path)
            return path
    _set_numba_cache_dir("")
    _allow_uncached_kernels()
    return "uncached"


def _set_numba_cache_dir(path: str) -> None:
    if path:
        os.environ["NUMBA_CACHE_DIR"] = path
    else:
        os.environ.pop("NUMBA_CACHE_DIR", None)
    import sys

    config = sys.modules.get("numba.core.config")  # numba read the variable already: tell it too
    if config is not None:
        config.CACHE_DIR = path


def _allow_uncached_kernels() -> None:
    """No writable cache anywhere: let ``cache=True`` kernels compile without one."""
    from numba.core import dispatcher

    enable = dispatcher.Dispatcher.enable_caching
    if getattr(enable, "_recon_uncached", False):
        return

    def enable_caching(self):
        try:
            enable(self)
        except RuntimeError as exc:  # "cannot cache function ...: no locator available"
            if "no locator available" not in str(exc):
                raise

    enable_caching._recon_uncached = True
    dispatcher.Dispatcher.enable_caching = enable_caching


KERNEL_CACHE = _setup_kernel_cache()
"""Where numba caches recon's kernels (see :func:`_setup_kernel_cache`)."""


def _preload_cython_blas() -> bool:
    """Load ``scipy.linalg.cython_blas`` alone, so that numba's BLAS check does not import scipy.linalg.

    When numba sets up its target (at the first kernel a process loads, cached or not),
    ``numba.np.arraymath`` asks whether BLAS is there by ``import scipy.linalg.cython_blas``;
    that runs ``scipy/linalg/__init__.py`` first, which imports scipy's array-API layer,
    ``numpy.f2py`` and ``numpy.testing``: 0.25-0.4 s of every command here, for a module recon's
    kernels never call (none uses BLAS).  Loading the extension module itself under its own name
    (its spec, from the file next to that ``__init__``) answers the same import from
    ``sys.modules`` in ~5 ms, and it is the very module numba would get: a kernel that used BLAS
    would find its functions there, and numba's LP64/ILP64 check (read from ``scipy.__config__``)
    still runs.  ``scipy.linalg`` itself is imported as usual by whatever asks for it; the one
    difference is that its ``cython_blas`` attribute is then unset (``from scipy.linalg import
    cython_blas`` and ``import scipy.linalg.cython_blas`` still give the module).  Anything
    unexpected (no scipy, another layout, numba's target already set up) leaves the import to
    numba as it was.  Returns whether the module was loaded here.
    """
    import sys

    name = "scipy.linalg.cython_blas"
    if name in sys.modules or "scipy.linalg" in sys.modules or "numba.np.arraymath" in sys.modules:
        return False
    try:
        import importlib.machinery
        import importlib.util

        scipy_spec = importlib.util.find_spec("scipy")
        if scipy_spec is None or not scipy_spec.origin:
            return False
        folder = os.path.join(os.path.dirname(scipy_spec.origin), "linalg")
        path = next((os.path.join(folder, "cython_blas" + suffix) for suffix in importlib.machinery.EXTENSION_SUFFIXES
                     if os.path.isfile(os.path.join(folder, "cython_blas" + suffix))), None)
        if path is None:
            return False
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)
        except BaseException:
            sys.modules.pop(name, None)
            raise
        return True
    except Exception:  # leave the import to numba, as it was
        return False


CYTHON_BLAS_PRELOADED = _preload_cython_blas()
"""Whether :func:`_preload_cython_blas` loaded ``scipy.linalg.cython_blas`` for numba."""

__version__ = "0.1.0"

# public name -> module that defines it
_EXPORTS = {
    "Mesh": "recon.mesh.mesh",
    "marching_cubes": "recon.extract.marching_cubes",
    "PointCloud": "recon.io.points",
    "read_points": "recon.io.points",
    "clean_points": "recon.io.points",
    "read_mesh": "recon.io.mesh",
    "write_mesh": "recon.io.mesh",
    "estimate_normals": "recon.normals.estimate",
    "complete_normals": "recon.normals.estimate",
    "orient_normals": "recon.normals.orient",
    "HalfedgeMesh": "recon.mesh.halfedge",
    "analyze_mesh": "recon.mesh.topology",
    "mesh_statistics": "recon.mesh.stats",
    "sample_sdf": "recon.sdf.grid",
    "sample_sdf_octree": "recon.sdf.octree",
    "marching_cubes_octree": "recon.extract.octree",
    "trim_unsupported": "recon.mesh.trim",
    "compute_attributes": "recon.mesh.attributes",
    "reconstruct": "recon.pipeline",
    "InvalidInputError": "recon.errors",
    "ReconIOError": "recon.errors",
    "NoSurfaceError": "recon.errors",
    "ResourceLimitError": "recon.errors",
    "ReconError": "recon.errors",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'recon' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
