"""Mesh containers and checks: indexed face set, halfedge structure, topology, statistics."""

from recon.mesh.mesh import Mesh

__all__ = ["Mesh"]
