"""Mesh containers and checks: indexed face set, halfedge structure, topology, statistics."""

from recon.mesh.mesh import Mesh

__all__ = ["Mesh", "HalfedgeMesh", "analyze_mesh", "check_mesh", "validate_connectivity", "mesh_statistics"]

_LAZY = {
    "HalfedgeMesh": "recon.mesh.halfedge",
    "validate_connectivity": "recon.mesh.halfedge",
    "analyze_mesh": "recon.mesh.topology",
    "check_mesh": "recon.mesh.topology",
    "mesh_statistics": "recon.mesh.stats",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'recon.mesh' has no attribute {name!r}")
