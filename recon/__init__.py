"""recon: surface reconstruction from scanned point clouds.

The pipeline, one function per stage::

    read_points -> clean_points -> estimate_normals -> orient_normals
      -> sample_sdf -> marching_cubes -> analyze_mesh -> write_mesh

Public names are imported lazily so that ``import recon`` stays cheap (open3d,
numba kernels and friends load only when a stage that needs them is used).
"""

from __future__ import annotations

import importlib
import os

# numba tries TBB first; the TBB some wheels bundle (open3d's) is too old for it, and numba then
# prints a warning at the first parallel kernel.  Prefer OpenMP (libgomp), which the setup installs.
os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp tbb workqueue")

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
