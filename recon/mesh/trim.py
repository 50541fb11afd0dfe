"""Trimming a reconstruction back to where the data supports it, keeping it a manifold.

Where a scan is open, the band-limited signed distance extrapolates the last
samples' tangent planes up to the band's edge, so the mesh ends in a *flap*
that no sample supports.  :func:`trim_unsupported` removes those flaps: faces
reached from the mesh boundary through faces whose vertices are all farther
than ``radius`` from every sample.  Faces enclosed by supported ones are never
touched, so a closed part of the mesh stays closed, and a mesh without
boundary is returned as it is.

Removing faces can leave a vertex whose remaining faces form two fans (a
bowtie); :func:`split_nonmanifold_vertices` gives each fan its own copy of the
vertex, so the result stays an oriented 2-manifold with boundary.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from recon.mesh.mesh import Mesh


def _halfedges(faces: np.ndarray):
    """Directed edges a -> b of every face corner, with the corner's face and local index."""
    a = faces.reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    return a, b


def _interior_pairs(faces: np.ndarray, n_vertices: int):
    """Pairs of opposite halfedges (h1: a->b, h2: b->a) over edges used by exactly two faces."""
    a, b = _halfedges(faces)
    lo = np.minimum(a, b).astype(np.int64)
    hi = np.maximum(a, b).astype(np.int64)
    key = lo * n_vertices + hi
    order = np.argsort(key, kind="stable")
    k = key[order]
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    counts = np.diff(np.r_[starts, len(k)])
    two = starts[counts == 2]
    h1, h2 = order[two], order[two + 1]
    opposite = a[h1] == b[h2]  # consistently oriented pair
    return h1[opposite], h2[opposite]


def split_nonmanifold_vertices(mesh: Mesh) -> tuple[Mesh, int]:
    """Give each edge-connected fan of faces around a vertex its own vertex.

    Parameters
    ----------
    mesh : Mesh
        Every edge used by at most two faces, consistently oriented (edges that are
        not are treated as boundaries between fans).

    Returns
    -------
    mesh : Mesh
        Same faces and positions; vertices with more than one fan are duplicated
        (copies appended after the original vertices).
    n_split : int
        Number of vertex copies added.
    """
    faces = np.asarray(mesh.faces, dtype=np.int64)
    n_f = len(faces)
    if n_f == 0:
        return mesh, 0
    h1, h2 = _interior_pairs(faces, mesh.n_vertices)
    # corner c = 3 f + i holds vertex faces[f, i]; halfedge h = 3 f + i runs from corner h to
    # corner next(h).  Across an interior edge a->b (h1) / b->a (h2): a's corners are h1 and
    # next(h2); b's corners are next(h1) and h2.
    nxt = lambda h: h - h % 3 + (h % 3 + 1) % 3  # noqa: E731
    rows = np.concatenate([h1, nxt(h1)])
    cols = np.concatenate([nxt(h2), h2])
    n_c = 3 * n_f
    graph = coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n_c, n_c))
    _, fan = connected_components(graph, directed=False)
    vertex = faces.reshape(-1)
    # one output vertex per distinct (vertex, fan), as one int64 key sorted by vertex, then fan;
    # the first fan of each vertex keeps its index
    n_fans = int(fan.max()) + 1
    keys, inverse = np.unique(vertex * n_fans + fan, return_inverse=True)
    pair_vertex = keys // n_fans
    first = np.r_[True, pair_vertex[1:] != pair_vertex[:-1]]
    extra = np.flatnonzero(~first)
    if len(extra) == 0:
        return mesh, 0
    new_index = np.empty(len(keys), dtype=np.int64)
    new_index[first] = pair_vertex[first]
    new_index[extra] = mesh.n_vertices + np.arange(len(extra))
    vertices = np.concatenate([np.asarray(mesh.vertices), np.asarray(mesh.vertices)[pair_vertex[extra]]])
    return Mesh(vertices, new_index[inverse.reshape(-1)].reshape(-1, 3)), int(len(extra))


def trim_unsupported(mesh: Mesh, points: np.ndarray, radius: float) -> tuple[Mesh, dict]:
    """Remove the flaps that extend open boundaries beyond the data.

    Parameters
    ----------
    mesh : Mesh
        A reconstruction (oriented manifold, as marching cubes gives).
    points : (N, 3) float64
        The samples it was reconstructed from.
    radius : float
        A vertex is supported when a sample lies within ``radius`` of it.

    Returns
    -------
    mesh : Mesh
        Without the unsupported faces connected to the boundary; unreferenced vertices
        removed, non-manifold vertices split.
    info : dict
        ``faces_removed``, ``vertices_split``, ``radius``.
    """
    from scipy.spatial import cKDTree

    faces = np.asarray(mesh.faces, dtype=np.int64)
    info = {"faces_removed": 0, "vertices_split": 0, "radius": float(radius)}
    if len(faces) == 0:
        return mesh, info
    a, b = _halfedges(faces)
    h1, h2 = _interior_pairs(faces, mesh.n_vertices)
    paired = np.zeros(len(a), dtype=bool)
    paired[h1] = paired[h2] = True
    if paired.all():
        return mesh, info  # closed: nothing to trim
    d = cKDTree(points).query(np.asarray(mesh.vertices), workers=-1)[0]
    unsupported_face = (d[faces] > radius).all(axis=1)
    # seeds: unsupported faces with a boundary edge; grow through shared edges of unsupported faces
    seed = np.zeros(len(faces), dtype=bool)
    seed[np.flatnonzero(~paired) // 3] = True
    seed &= unsupported_face
    if not seed.any():
        return mesh, info
    f1, f2 = h1 // 3, h2 // 3
    both = unsupported_face[f1] & unsupported_face[f2]
    n = len(faces)
    graph = coo_matrix((np.ones(int(both.sum()), dtype=np.int8), (f1[both], f2[both])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    flap_labels = np.unique(label[seed])
    remove = unsupported_face & np.isin(label, flap_labels)
    kept = faces[~remove]
    used = np.zeros(mesh.n_vertices, dtype=bool)
    used[kept.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    trimmed = Mesh(np.asarray(mesh.vertices)[used], remap[kept])
    trimmed, n_split = split_nonmanifold_vertices(trimmed)
    info.update(faces_removed=int(remove.sum()), vertices_split=n_split)
    return trimmed, info
