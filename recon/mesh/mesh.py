"""The indexed face set every stage of recon passes around, with optional per-vertex attributes."""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

VECTOR_ATTRIBUTES = ("colors", "normals")
"""Attributes of shape (V, 3): ``colors`` (RGB in 0..1) and ``normals`` (unit, outward)."""

SCALAR_DTYPES = ("int8", "uint8", "int16", "uint16", "int32", "uint32", "float32", "float64")
"""The dtypes a scalar (V,) attribute may have: the PLY scalar types, so every writer can store it."""

_ATTRIBUTE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh as an indexed face set.

    Attributes
    ----------
    vertices : (V, 3) float array
        Vertex positions in world coordinates.
    faces : (F, 3) int64 array
        Vertex indices of each triangle, counter-clockwise seen from outside
        (the normal ``(b - a) x (c - a)`` points out).
    vertex_attributes : dict of str -> ndarray, default: empty
        One row per vertex.  ``"colors"``: (V, 3) float, RGB in 0..1; ``"normals"``:
        (V, 3) float, unit and outward; any other name (a letter or ``_``, then letters,
        digits, ``_``): a (V,) scalar of one of :data:`SCALAR_DTYPES`, e.g. the qualities
        ``"sample_distance"`` and ``"sample_density"`` (float32) or ``"observed"`` (uint8,
        1 = data, 0 = filled hole).  The writers store every scalar attribute under its name
        (PLY) and its type; stages that change the vertices (trimming, splitting) return a
        mesh without attributes, so they are computed on the final mesh.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_attributes: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices)
        f = np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"Mesh.vertices must be (V, 3), got shape {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"Mesh.faces must be (F, 3), got shape {f.shape}")
        if f.size and not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"Mesh.faces must be integers, got dtype {f.dtype}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f.astype(np.int64, copy=False))
        object.__setattr__(self, "vertex_attributes", _checked_attributes(self.vertex_attributes, v.shape[0]))

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def with_attributes(self, **attributes: np.ndarray) -> "Mesh":
        """The same mesh with ``attributes`` added to (or replacing) its vertex attributes."""
        return Mesh(self.vertices, self.faces, {**self.vertex_attributes, **attributes})

    def __repr__(self) -> str:
        extra = f", vertex_attributes={list(self.vertex_attributes)}" if self.vertex_attributes else ""
        return f"Mesh(n_vertices={self.n_vertices}, n_faces={self.n_faces}{extra})"


def _checked_attributes(attributes, n_vertices: int) -> dict:
    """A new dict of the attributes as arrays, each checked against the conventions of :class:`Mesh`."""
    if attributes is None:
        return {}
    if not isinstance(attributes, dict):
        raise ValueError(f"Mesh.vertex_attributes must be a dict of name -> array, got {type(attributes).__name__}")
    out = {}
    for name, value in attributes.items():
        if not isinstance(name, str) or not _ATTRIBUTE_NAME.fullmatch(name):
            raise ValueError(f"Mesh.vertex_attributes: name {name!r} is not a letter or '_' then letters, digits, '_'")
        a = np.asarray(value)
        if name in VECTOR_ATTRIBUTES:
            if a.shape != (n_vertices, 3) or a.dtype.kind != "f":
                raise ValueError(f"Mesh.vertex_attributes[{name!r}] must be ({n_vertices}, 3) float, "
                                 f"got shape {a.shape} dtype {a.dtype}")
        else:
            if a.shape != (n_vertices,):
                raise ValueError(f"Mesh.vertex_attributes[{name!r}] must be ({n_vertices},), got shape {a.shape}")
            if a.dtype.name not in SCALAR_DTYPES:
                raise ValueError(f"Mesh.vertex_attributes[{name!r}] has dtype {a.dtype}; expected one of "
                                 f"{', '.join(SCALAR_DTYPES)}")
        out[name] = a
    return out


def canonical_form(mesh: Mesh) -> tuple[np.ndarray, np.ndarray]:
    """``(vertex bits, faces)`` of ``mesh`` in an order of its own: the vertices sorted by the bits of
    their coordinates (float64 viewed as uint64), the faces renumbered onto them, each rotated to
    start at its smallest index (its orientation kept), and sorted.  Two meshes hold the same
    vertices bit for bit and the same triangles, whatever their order, iff these are equal (the
    tiled octree run against the untiled one, which lists them in the octree's order)."""
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    order = np.lexsort(v.view(np.uint64).T[::-1])
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    g = rank[f]
    g = np.take_along_axis(g, (np.argmin(g, axis=1)[:, None] + np.arange(3)) % 3, axis=1)
    return v[order].view(np.uint64), g[np.lexsort(g.T[::-1])]
