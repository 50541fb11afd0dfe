"""Meshes with known topology and their exact expected counts, in one place.

Each builder returns a :class:`recon.mesh.Mesh`; :data:`EXPECTED` gives, per
fixture name, the values :func:`recon.mesh.topology.analyze_mesh` must report
(worked out by hand from the construction; see the comment on each).  Other
test modules import from here (``from tests.mesh_fixtures import FIXTURES``).
"""

from __future__ import annotations

import numpy as np

from recon.mesh.mesh import Mesh


def tetrahedron() -> Mesh:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)
    return Mesh(v, f)


def cube() -> Mesh:
    """Unit cube [0, 1]^3, 8 vertices, 12 outward triangles."""
    return voxel_surface(np.ones((1, 1, 1), dtype=bool))


def voxel_surface(mask: np.ndarray) -> Mesh:
    """The boundary of a union of unit voxels, two outward triangles per exposed voxel face.

    Corners are welded by their integer coordinates.  Manifold as long as no two
    filled voxels touch only along an edge or at a corner.
    """
    mask = np.asarray(mask, dtype=bool)
    pad = np.pad(mask, 1)
    quads, normals = [], []
    for axis in range(3):
        for sign in (-1, 1):
            nb = np.roll(pad, -sign, axis=axis)
            cells = np.argwhere(pad & ~nb)  # filled, neighbour in this direction empty
            if cells.size == 0:
                continue
            u, w = [a for a in range(3) if a != axis]
            base = cells.astype(np.int64).copy()
            if sign > 0:
                base[:, axis] += 1
            c0 = base.copy()
            c1 = base.copy()
            c1[:, u] += 1
            c2 = c1.copy()
            c2[:, w] += 1
            c3 = base.copy()
            c3[:, w] += 1
            quads.append(np.stack([c0, c1, c2, c3], axis=1))
            n = np.zeros(3)
            n[axis] = sign
            normals.append(np.repeat(n[None], cells.shape[0], axis=0))
    q = np.concatenate(quads)  # (Q, 4, 3)
    n = np.concatenate(normals)
    # make each quad counter-clockwise seen from outside
    cr = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
    flip = (cr * n).sum(axis=1) < 0
    q[flip] = q[flip][:, ::-1]
    corners = q.reshape(-1, 3)
    uniq, inv = np.unique(corners, axis=0, return_inverse=True)
    idx = inv.reshape(-1, 4)
    tris = np.concatenate([idx[:, [0, 1, 2]], idx[:, [0, 2, 3]]])
    return Mesh((uniq - 1).astype(np.float64), tris.astype(np.int64))


def icosphere(level: int = 2, radius: float = 1.0) -> Mesh:
    """Subdivided icosahedron on a sphere: ``20 * 4**level`` faces, ``10 * 4**level + 2`` vertices."""
    t = (1 + 5**0.5) / 2
    v = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
        dtype=np.float64,
    )
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        dtype=np.int64,
    )
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(level):
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        e.sort(axis=1)
        ue, inv = np.unique(e, axis=0, return_inverse=True)
        mid = v[ue[:, 0]] + v[ue[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inv.reshape(3, -1).T + v.shape[0]  # midpoints of edges 01, 12, 20
        v = np.concatenate([v, mid])
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        m01, m12, m20 = m[:, 0], m[:, 1], m[:, 2]
        f = np.concatenate(
            [np.stack(x, axis=1) for x in ((a, m01, m20), (b, m12, m01), (c, m20, m12), (m01, m12, m20))]
        )
    return Mesh(v * radius, f)


def torus(n_major: int = 24, n_minor: int = 12, R: float = 2.0, r: float = 0.5) -> Mesh:
    """Parametric torus around z, outward triangles; genus 1."""
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    u = 2 * np.pi * i.ravel() / n_major
    w = 2 * np.pi * j.ravel() / n_minor
    v = np.stack([(R + r * np.cos(w)) * np.cos(u), (R + r * np.cos(w)) * np.sin(u), r * np.sin(w)], axis=1)
    idx = lambda a, b: (a % n_major) * n_minor + (b % n_minor)  # noqa: E731
    a, b = i.ravel(), j.ravel()
    q = np.stack([idx(a, b), idx(a + 1, b), idx(a + 1, b + 1), idx(a, b + 1)], axis=1)
    f = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    return Mesh(v, f.astype(np.int64))


def double_torus() -> Mesh:
    """A 3 x 5 x 1 slab of voxels with two holes: genus 2."""
    m = np.ones((3, 5, 1), dtype=bool)
    m[1, 1, 0] = m[1, 3, 0] = False
    return voxel_surface(m)


def open_cone(n: int = 8) -> Mesh:
    """Apex over a ring of ``n`` vertices, no base: one boundary loop of ``n`` edges."""
    a = 2 * np.pi * np.arange(n) / n
    v = np.concatenate([[[0.0, 0.0, 1.0]], np.stack([np.cos(a), np.sin(a), np.zeros(n)], axis=1)])
    ring = np.arange(n) + 1
    f = np.stack([np.zeros(n, np.int64), ring, np.roll(ring, -1)], axis=1)
    return Mesh(v, f)


def bowtie() -> Mesh:
    """Two triangles sharing only vertex 0."""
    v = np.array([[0, 0, 0], [1, 1, 0], [1, -1, 0], [-1, 1, 0], [-1, -1, 0]], dtype=np.float64)
    return Mesh(v, np.array([[0, 2, 1], [0, 3, 4]], dtype=np.int64))


def tetrahedra_touching() -> Mesh:
    """Two closed tetrahedra sharing one vertex (a closed bowtie)."""
    t = tetrahedron()
    v2 = -t.vertices[1:]  # mirror through the shared vertex 0
    f2 = t.faces.copy()
    f2 = np.where(f2 == 0, 0, f2 + 3)
    f2 = f2[:, ::-1]  # mirroring flips the orientation; undo it
    return Mesh(np.concatenate([t.vertices, v2]), np.concatenate([t.faces, f2]))


def flipped_face() -> Mesh:
    t = tetrahedron()
    f = t.faces.copy()
    f[3] = f[3, ::-1]
    return Mesh(t.vertices, f)


def three_faces_on_edge() -> Mesh:
    """Three triangles on edge (0, 1), fins pointing in three directions."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1]], dtype=np.float64)
    return Mesh(v, np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]], dtype=np.int64))


def duplicated_face() -> Mesh:
    t = tetrahedron()
    return Mesh(t.vertices, np.concatenate([t.faces, t.faces[:1]]))


def isolated_vertex() -> Mesh:
    t = tetrahedron()
    return Mesh(np.concatenate([t.vertices, [[5.0, 5.0, 5.0]]]), t.faces)


def degenerate_face() -> Mesh:
    """Tetrahedron plus a face that repeats a vertex, plus a zero-area sliver on new collinear vertices."""
    t = tetrahedron()
    v = np.concatenate([t.vertices, [[2.0, 0, 0], [3.0, 0, 0], [4.0, 0, 0]]])
    f = np.concatenate([t.faces, [[1, 1, 2], [4, 5, 6]]])
    return Mesh(v, f)


def mobius() -> Mesh:
    """A Möbius strip of 8 quads: one boundary loop, not orientable."""
    n = 8
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    top = np.stack([np.cos(t) * (1 + 0.3 * np.cos(t / 2)), np.sin(t) * (1 + 0.3 * np.cos(t / 2)), 0.3 * np.sin(t / 2)], 1)
    bot = np.stack([np.cos(t) * (1 - 0.3 * np.cos(t / 2)), np.sin(t) * (1 - 0.3 * np.cos(t / 2)), -0.3 * np.sin(t / 2)], 1)
    v = np.concatenate([top, bot])  # i: top, n + i: bottom
    faces = []
    for i in range(n):
        a, b = i, n + i
        if i < n - 1:
            c, d = i + 1, n + i + 1
        else:  # the half twist: top meets bottom
            c, d = n, 0
        faces += [[a, b, d], [a, d, c]]
    return Mesh(v, np.array(faces, dtype=np.int64))


def empty() -> Mesh:
    return Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))


FIXTURES = {
    "tetrahedron": tetrahedron,
    "cube": cube,
    "sphere": lambda: icosphere(2),
    "torus": torus,
    "double_torus": double_torus,
    "open_cone": open_cone,
    "bowtie": bowtie,
    "tetrahedra_touching": tetrahedra_touching,
    "flipped_face": flipped_face,
    "three_faces_on_edge": three_faces_on_edge,
    "duplicated_face": duplicated_face,
    "isolated_vertex": isolated_vertex,
    "degenerate_face": degenerate_face,
    "mobius": mobius,
    "empty": empty,
}

_CLOSED = dict(boundary_edges=0, boundary_loops=0, nonmanifold_edges=0, nonmanifold_vertices=0,
               inconsistent_edges=0, oriented=True, orientable=True, degenerate_faces=0,
               duplicated_faces=0, unreferenced_vertices=0, components=1)

EXPECTED = {
    # V - E + F = 4 - 6 + 4
    "tetrahedron": dict(_CLOSED, watertight=True, n_vertices=4, n_edges=6, n_faces=4, euler=2, genus=0, volume_sign=1),
    "cube": dict(_CLOSED, watertight=True, n_vertices=8, n_edges=18, n_faces=12, euler=2, genus=0, volume_sign=1),
    # 10 * 16 + 2, 30 * 16, 20 * 16
    "sphere": dict(_CLOSED, watertight=True, n_vertices=162, n_edges=480, n_faces=320, euler=2, genus=0, volume_sign=1),
    # 24 * 12 quads, each 2 faces and 3 edges
    "torus": dict(_CLOSED, watertight=True, n_vertices=288, n_edges=864, n_faces=576, euler=0, genus=1, volume_sign=1),
    # 13 voxels: 26 top/bottom + 24 side quads; two layers of 4 x 6 grid points
    "double_torus": dict(_CLOSED, watertight=True, n_vertices=48, n_edges=150, n_faces=100, euler=-2, genus=2,
                         volume_sign=1),
    # apex + 8: V 9, E 16, F 8
    "open_cone": dict(_CLOSED, watertight=False, n_vertices=9, n_edges=16, n_faces=8, boundary_edges=8,
                      boundary_loops=1, boundary_loop_lengths=[8], euler=1, genus=None),
    "bowtie": dict(_CLOSED, watertight=False, n_vertices=5, n_edges=6, n_faces=2, boundary_edges=6,
                   boundary_loops=1, nonmanifold_vertices=1, components=2, euler=1, genus=None, where_nonmanifold_vertices=[0]),
    "tetrahedra_touching": dict(_CLOSED, watertight=False, n_vertices=7, n_edges=12, n_faces=8,
                                nonmanifold_vertices=1, components=2, euler=3, genus=None, volume_sign=1,
                                where_nonmanifold_vertices=[0]),
    "flipped_face": dict(_CLOSED, watertight=False, n_vertices=4, n_edges=6, n_faces=4, inconsistent_edges=3,
                         oriented=False, euler=2, genus=0),
    # edge (0, 1) has 3 faces; directed 0 -> 1 is used by faces 0 and 2
    "three_faces_on_edge": dict(_CLOSED, watertight=False, n_vertices=5, n_edges=7, n_faces=3, boundary_edges=6,
                                boundary_loops=1, nonmanifold_edges=1, inconsistent_edges=1, oriented=False,
                                orientable=None, euler=1, genus=None,
                                where_nonmanifold_edges=[[0, 1]]),
    # each edge of face 0 now has 3 faces, two of them in the same direction
    "duplicated_face": dict(_CLOSED, watertight=False, n_vertices=4, n_edges=6, n_faces=5, nonmanifold_edges=3,
                            inconsistent_edges=3, oriented=False, orientable=None, duplicated_faces=1,
                            euler=3, genus=None, where_duplicated_faces=[4]),
    "isolated_vertex": dict(_CLOSED, watertight=True, n_vertices=5, n_edges=6, n_faces=4, unreferenced_vertices=1,
                            euler=2, genus=0, volume_sign=1, where_unreferenced_vertices=[4]),
    # face 4 collapsed (left out of the counts); face 5 zero area, open (3 boundary edges)
    "degenerate_face": dict(_CLOSED, watertight=False, n_vertices=7, n_edges=9, n_faces=6, degenerate_faces=2,
                            boundary_edges=3, boundary_loops=1, components=2, euler=3, genus=None, where_degenerate_faces=[4, 5]),
    # 8 rungs + 16 rails + 8 diagonals; the rung where the strip closes is used twice in one direction
    "mobius": dict(_CLOSED, watertight=False, n_vertices=16, n_edges=32, n_faces=16, boundary_edges=16,
                   boundary_loops=1, boundary_loop_lengths=[16], orientable=False, oriented=False,
                   inconsistent_edges=1, euler=0, genus=None),
    "empty": dict(_CLOSED, watertight=False, n_vertices=0, n_edges=0, n_faces=0, orientable=True, components=0,
                  euler=0, genus=None, volume_sign=0),
}
