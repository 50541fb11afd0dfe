"""Counts and shape statistics of a triangle mesh.

For a closed surface of small genus, Euler's ``V - E + F = 2 - 2g`` with
``2E = 3F`` gives ``F ~ 2V``, ``E ~ 3V`` and an average valence ``2E / V ~ 6``;
the report shows how far a mesh is from that.
"""

from __future__ import annotations

import math

import numpy as np

from recon.mesh._kernels import face_areas as _face_areas
from recon.mesh._kernels import longest_edge_squared, triangle_area_sum
from recon.mesh.mesh import Mesh
from recon.mesh.topology import build_edge_table, collapsed_faces, validate_mesh


def _summary(x: np.ndarray) -> dict:
    if x.size == 0:
        return {"min": None, "max": None, "mean": None, "median": None}
    return {
        "min": float(x.min()),
        "max": float(x.max()),
        "mean": float(x.mean()),
        "median": float(np.median(x)),
    }


def triangle_aspect_ratios(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) float64: circumradius over twice the inradius, 1 for an equilateral triangle, inf when flat.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int64
    """
    p = np.asarray(vertices, dtype=np.float64)[faces]
    a = np.linalg.norm(p[:, 1] - p[:, 2], axis=1)
    b = np.linalg.norm(p[:, 2] - p[:, 0], axis=1)
    c = np.linalg.norm(p[:, 0] - p[:, 1], axis=1)
    s = (a + b + c) / 2
    # R / (2 r) = a b c / (8 (s - a)(s - b)(s - c))
    den = 8 * (s - a) * (s - b) * (s - c)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(den > 0, a * b * c / np.where(den > 0, den, 1), np.inf)
    return q


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) float64 area of each triangle, ``|(b - a) x (c - a)| / 2``."""
    return _face_areas(np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int64))


def longest_edge(mesh: Mesh) -> float:
    """Length of the mesh's longest triangle edge (0 for no faces)."""
    faces = np.asarray(mesh.faces)
    if not len(faces):
        return 0.0
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    return math.sqrt(longest_edge_squared(v, np.ascontiguousarray(faces, dtype=np.int64)))


def surface_area(mesh: Mesh) -> float:
    """Sum of the triangle areas of ``mesh`` (float64, summed in face order)."""
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    if not len(faces):
        return 0.0
    return float(triangle_area_sum(np.ascontiguousarray(mesh.vertices, dtype=np.float64), faces))


def mesh_statistics(mesh: Mesh) -> dict:
    """V, E, F, valences, ratios, edge lengths, triangle quality, area and volume.

    Parameters
    ----------
    mesh : Mesh

    Returns
    -------
    dict
        ``n_vertices``, ``n_edges``, ``n_faces`` (E counts distinct undirected
        edges of faces that do not repeat a vertex), ``valence_histogram``
        (``{valence: count}`` over referenced vertices, valence = number of
        edges), ``average_valence``, ``edges_per_vertex`` (E / V),
        ``faces_per_vertex`` (F / V), ``edge_length`` and ``aspect_ratio``
        summaries (min, max, mean, median; aspect ratio R / 2r, 1 for an
        equilateral triangle), ``area``, ``volume`` (signed, positive for
        outward faces; meaningful for a closed, oriented mesh) and
        ``bounding_box`` (min and max corner).  V / E / F ratios use the
        referenced vertices.
    """
    validate_mesh(mesh)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = mesh.faces
    valid = ~collapsed_faces(f)
    et = build_edge_table(f, mesh.n_vertices, valid)
    edges = et.edges
    valence = np.bincount(edges.ravel(), minlength=mesh.n_vertices)
    referenced = np.zeros(mesh.n_vertices, dtype=bool)
    referenced[f.ravel()] = True
    nref = int(referenced.sum())
    hist_vals, hist_counts = np.unique(valence[referenced], return_counts=True)
    lengths = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1) if edges.size else np.zeros(0)
    p = v[f]
    area = surface_area(mesh)
    if f.size:
        c = v[referenced].mean(axis=0)
        q = p - c
        volume = float(np.einsum("ij,ij->i", q[:, 0], np.cross(q[:, 1], q[:, 2])).sum() / 6.0)
    else:
        volume = 0.0
    aspect = triangle_aspect_ratios(v, f[valid]) if f.size else np.zeros(0)
    finite_aspect = aspect[np.isfinite(aspect)]
    asp = _summary(finite_aspect)
    asp["flat"] = int((~np.isfinite(aspect)).sum())
    return {
        "n_vertices": mesh.n_vertices,
        "n_referenced_vertices": nref,
        "n_edges": int(edges.shape[0]),
        "n_faces": mesh.n_faces,
        "valence_histogram": {int(k): int(n) for k, n in zip(hist_vals, hist_counts)},
        "average_valence": float(2 * edges.shape[0] / nref) if nref else None,
        "edges_per_vertex": float(edges.shape[0] / nref) if nref else None,
        "faces_per_vertex": float(mesh.n_faces / nref) if nref else None,
        "edge_length": _summary(lengths),
        "aspect_ratio": asp,
        "area": area,
        "volume": volume,
        "bounding_box": (
            [v[referenced].min(axis=0).tolist(), v[referenced].max(axis=0).tolist()] if nref else None
        ),
    }
