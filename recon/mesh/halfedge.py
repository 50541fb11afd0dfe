"""Halfedge connectivity as flat arrays, face sets, and the connectivity validator.

Layout (pmp-library's implicit twin, geometry-central's flat arrays)

* The undirected edges are sorted lexicographically as ``lo < hi`` vertex
  pairs; edge ``e`` owns halfedges ``2 e`` (``lo -> hi``) and ``2 e + 1``
  (``hi -> lo``), so ``twin(h) = h ^ 1`` and ``edge(h) = h >> 1``.
* ``he_vertex[h]`` is the vertex ``h`` points to; its origin is
  ``he_vertex[h ^ 1]``.
* ``he_face[h]`` is the face on the left of ``h`` (faces are counter-clockwise),
  -1 for a boundary halfedge.
* ``he_next[h]`` is the next halfedge around the face, or, for a boundary
  halfedge, the boundary halfedge leaving its target vertex.
* ``vertex_halfedge[v]`` is an outgoing halfedge of ``v``, the boundary one
  when ``v`` is on the boundary; -1 for a vertex no face uses.
* ``face_halfedge[f]`` is the halfedge ``faces[f, 0] -> faces[f, 1]``.

What cannot be represented is refused: the structure is built only from a
mesh that is edge-manifold (at most two faces per edge), consistently
oriented, vertex-manifold (one fan per vertex) and free of faces that repeat a
vertex.  :func:`HalfedgeMesh.from_mesh` names the first offending edge, vertex
or face.  The checks of :mod:`recon.mesh.topology` do not need this structure
and work on any face array.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.errors import InvalidInputError
from recon.mesh.mesh import Mesh
from recon.mesh.topology import build_edge_table, collapsed_faces, halfedge_endpoints, validate_mesh


@dataclass(frozen=True, eq=False)
class HalfedgeMesh:
    """Halfedge connectivity of a manifold, oriented triangle mesh (see the module docstring).

    Attributes
    ----------
    vertices : (V, 3) float
    edges : (E, 2) int64
        ``lo < hi``, sorted; edge ``e`` owns halfedges ``2 e`` and ``2 e + 1``.
    he_next, he_vertex, he_face : (2E,) int64
    vertex_halfedge : (V,) int64
    face_halfedge : (F,) int64
    """

    vertices: np.ndarray
    edges: np.ndarray
    he_next: np.ndarray
    he_vertex: np.ndarray
    he_face: np.ndarray
    vertex_halfedge: np.ndarray
    face_halfedge: np.ndarray

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_mesh(cls, mesh: Mesh) -> "HalfedgeMesh":
        """Build the halfedge structure of ``mesh``.

        Raises
        ------
        InvalidInputError
            The mesh has a face repeating a vertex, an edge with more than two
            faces, an edge two faces use in the same direction, or a vertex whose
            faces form more than one fan; the message names it.
        """
        validate_mesh(mesh)
        faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
        nv, nf = mesh.n_vertices, mesh.n_faces
        col = collapsed_faces(faces)
        if col.any():
            f = int(np.flatnonzero(col)[0])
            raise InvalidInputError(f"cannot build a halfedge mesh: face {f} {faces[f].tolist()} repeats a vertex")
        et = build_edge_table(faces, nv, ~col)
        nm = np.flatnonzero(et.count > 2)
        if nm.size:
            e = int(nm[0])
            raise InvalidInputError(
                f"cannot build a halfedge mesh: edge {et.edges[e].tolist()} has {int(et.count[e])} faces "
                f"(non-manifold edge; expected at most 2); {nm.size} such edges"
            )
        inc = np.flatnonzero((et.n_forward > 1) | (et.count - et.n_forward > 1))
        if inc.size:
            e = int(inc[0])
            raise InvalidInputError(
                f"cannot build a halfedge mesh: edge {et.edges[e].tolist()} is used twice in the same direction "
                f"(inconsistent orientation, e.g. a flipped face); {inc.size} such edges"
            )
        ne = et.edges.shape[0]
        src, dst = halfedge_endpoints(faces)
        # corner halfedge 3 f + k -> its place 2 e + (from > to)
        place = 2 * et.he_edge + (src > dst)
        he_vertex = np.empty(2 * ne, dtype=np.int64)
        he_vertex[0::2] = et.edges[:, 1]
        he_vertex[1::2] = et.edges[:, 0]
        he_face = np.full(2 * ne, -1, dtype=np.int64)
        he_face[place] = np.repeat(np.arange(nf, dtype=np.int64), 3)
        he_next = np.full(2 * ne, -1, dtype=np.int64)
        nxt_corner = place.reshape(-1, 3)[:, [1, 2, 0]].reshape(-1)
        he_next[place] = nxt_corner

        origin = he_vertex[np.arange(2 * ne) ^ 1]
        bnd = np.flatnonzero(he_face < 0)
        n_out_bnd = np.bincount(origin[bnd], minlength=nv)
        pinch = np.flatnonzero(n_out_bnd > 1)
        if pinch.size:
            v = int(pinch[0])
            raise InvalidInputError(
                f"cannot build a halfedge mesh: vertex {v} has {int(n_out_bnd[v])} boundary fans "
                f"(non-manifold vertex, a bowtie); {pinch.size} such vertices"
            )
        out_bnd = np.full(nv, -1, dtype=np.int64)
        out_bnd[origin[bnd]] = bnd
        he_next[bnd] = out_bnd[he_vertex[bnd]]

        # an outgoing halfedge per vertex, the boundary one first, then the smallest index
        vh = np.full(nv, -1, dtype=np.int64)
        h_all = np.arange(2 * ne, dtype=np.int64)
        o = np.lexsort((h_all, he_face >= 0, origin))
        first = np.ones(o.shape[0], dtype=bool)
        first[1:] = origin[o[1:]] != origin[o[:-1]]
        vh[origin[o[first]]] = o[first]

        hm = cls(
            vertices=mesh.vertices,
            edges=et.edges,
            he_next=he_next,
            he_vertex=he_vertex,
            he_face=he_face,
            vertex_halfedge=vh,
            face_halfedge=place[0::3].copy(),
        )
        fans = hm._fans_per_vertex()
        bad = np.flatnonzero(fans > 1)
        if bad.size:
            v = int(bad[0])
            raise InvalidInputError(
                f"cannot build a halfedge mesh: vertex {v} has {int(fans[v])} separate fans of faces "
                f"(non-manifold vertex, imagine an hourglass); {bad.size} such vertices"
            )
        return hm

    # ------------------------------------------------------------------ sizes

    @property
    def n_vertices(self) -> int:
        return int(self.vertex_halfedge.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    @property
    def n_halfedges(self) -> int:
        return int(self.he_vertex.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.face_halfedge.shape[0])

    def __repr__(self) -> str:
        return (
            f"HalfedgeMesh(n_vertices={self.n_vertices}, n_edges={self.n_edges}, "
            f"n_faces={self.n_faces}, n_boundary_halfedges={int(self.is_boundary_halfedge.sum())})"
        )

    # ------------------------------------------------------------------ whole-mesh arrays

    @property
    def is_boundary_halfedge(self) -> np.ndarray:
        """(2E,) bool: halfedges with no face."""
        return self.he_face < 0

    @property
    def he_origin(self) -> np.ndarray:
        """(2E,) int64: the vertex each halfedge leaves."""
        return self.he_vertex[np.arange(self.n_halfedges) ^ 1]

    @property
    def he_prev(self) -> np.ndarray:
        """(2E,) int64: inverse of ``he_next``."""
        prev = np.empty_like(self.he_next)
        prev[self.he_next] = np.arange(self.n_halfedges)
        return prev

    @property
    def is_boundary_vertex(self) -> np.ndarray:
        """(V,) bool: vertices with an outgoing boundary halfedge."""
        vh = self.vertex_halfedge
        out = np.zeros(self.n_vertices, dtype=bool)
        ok = vh >= 0
        out[ok] = self.he_face[vh[ok]] < 0
        return out

    def faces(self) -> np.ndarray:
        """(F, 3) int64: the face array, exactly as the mesh was built from."""
        h0 = self.face_halfedge
        h1 = self.he_next[h0]
        return np.stack([self.he_vertex[h0 ^ 1], self.he_vertex[h0], self.he_vertex[h1]], axis=1)

    def to_mesh(self) -> Mesh:
        return Mesh(self.vertices, self.faces())

    def valences(self) -> np.ndarray:
        """(V,) int64: number of edges at each vertex."""
        return np.bincount(self.edges.ravel(), minlength=self.n_vertices).astype(np.int64)

    def _fans_per_vertex(self) -> np.ndarray:
        # cycles of the rotation h -> twin(prev(h)) over outgoing halfedges: one per fan
        n = self.n_halfedges
        if n == 0:
            return np.zeros(self.n_vertices, dtype=np.int64)
        from scipy.sparse import coo_matrix  # lazily: scipy.sparse is ~0.3 s of a command's start
        from scipy.sparse.csgraph import connected_components

        rot = self.he_prev ^ 1
        g = coo_matrix((np.ones(n, np.int8), (np.arange(n), rot)), shape=(n, n)).tocsr()
        k, lab = connected_components(g, directed=False)
        cyc_vertex = np.zeros(k, dtype=np.int64)
        cyc_vertex[lab] = self.he_origin
        return np.bincount(cyc_vertex, minlength=self.n_vertices).astype(np.int64)

    # ------------------------------------------------------------------ local queries

    def face_vertices(self, f: int) -> np.ndarray:
        """(3,) int64: the vertices of face ``f``, in its winding."""
        h0 = int(self.face_halfedge[f])
        h1 = int(self.he_next[h0])
        return np.array([self.he_vertex[h0 ^ 1], self.he_vertex[h0], self.he_vertex[h1]], dtype=np.int64)

    def outgoing_halfedges(self, v: int) -> np.ndarray:
        """(k,) int64: halfedges leaving ``v``, counter-clockwise seen from outside.

        On the boundary the first leads to the boundary neighbour that follows
        the gap, the last to the one before it (the faces lie between them).
        """
        h0 = int(self.vertex_halfedge[v])
        if h0 < 0:
            return np.zeros(0, dtype=np.int64)
        prev = self.he_prev
        if self.he_face[h0] < 0:
            h0 = int(prev[h0]) ^ 1
        out = [h0]
        h = int(prev[h0]) ^ 1
        while h != h0:
            out.append(h)
            h = int(prev[h]) ^ 1
            if len(out) > self.n_halfedges:  # pragma: no cover - only on a corrupted structure
                raise InvalidInputError(f"the rotation around vertex {v} does not close")
        return np.array(out, dtype=np.int64)

    def vertex_one_ring(self, v: int) -> np.ndarray:
        """(k,) int64: neighbours of ``v`` in counter-clockwise order (see :meth:`outgoing_halfedges`)."""
        return self.he_vertex[self.outgoing_halfedges(v)]

    def vertex_edges(self, v: int) -> np.ndarray:
        """(k,) int64: edge indices at ``v``, in one-ring order."""
        return self.outgoing_halfedges(v) >> 1

    def vertex_faces(self, v: int) -> np.ndarray:
        """(k,) int64: faces around ``v``, counter-clockwise."""
        f = self.he_face[self.outgoing_halfedges(v)]
        return f[f >= 0]

    def find_halfedge(self, u: int, v: int) -> int:
        """The halfedge ``u -> v``, or -1 when ``u`` and ``v`` share no edge."""
        lo, hi = (u, v) if u < v else (v, u)
        nv = max(self.n_vertices, 1)
        keys = self.edges[:, 0] * nv + self.edges[:, 1]
        k = lo * nv + hi
        e = int(np.searchsorted(keys, k))
        if e < keys.shape[0] and keys[e] == k and u != v:
            return 2 * e + (1 if u > v else 0)
        return -1

    def are_adjacent(self, u: int, v: int) -> bool:
        """Whether ``u`` and ``v`` share an edge."""
        return self.find_halfedge(u, v) >= 0

    def edge_faces(self, u: int, v: int) -> np.ndarray:
        """(k,) int64, k in {0, 1, 2}: faces on the edge ``{u, v}`` (the face left of ``u -> v`` first)."""
        h = self.find_halfedge(u, v)
        if h < 0:
            return np.zeros(0, dtype=np.int64)
        f = self.he_face[[h, h ^ 1]]
        return f[f >= 0]


# --------------------------------------------------------------------------- validator


def _fail(msg: str) -> None:
    raise InvalidInputError("connectivity invariant broken: " + msg)


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def validate_connectivity(obj, *, require_manifold: bool = False) -> None:
    """Check the invariants of a :class:`Mesh` or a :class:`HalfedgeMesh`; raise naming the broken one.

    For a :class:`Mesh`: vertices ``(V, 3)`` finite floats, faces ``(F, 3)``
    int64 with ``0 <= index < V``, no face repeating a vertex; when the mesh is
    manifold and oriented its halfedge structure is built and checked too (so a
    manifold mesh that fails to convert is an error).  ``require_manifold``
    also refuses a mesh that is not (edge/vertex manifold, oriented).

    For a :class:`HalfedgeMesh`: ``he_next`` a permutation; no halfedge from a
    vertex to itself; ``origin(next(h)) == target(h)``; ``he_face`` constant
    along next-cycles, every face a 3-cycle and ``face_halfedge[f]`` on face
    ``f``; no edge without a face; boundary halfedges chained to boundary
    halfedges; ``vertex_halfedge[v]`` leaves ``v``, is a boundary one when ``v``
    has one, and -1 only for unused vertices; one fan per vertex; the edge table
    sorted, unique and matching ``he_vertex``.

    Raises
    ------
    InvalidInputError
        Naming the invariant and the first element that breaks it.
    """
    if isinstance(obj, Mesh):
        validate_mesh(obj)
        f = obj.faces
        if f.dtype != np.int64:
            _fail(f"faces dtype is {f.dtype}, expected int64")
        col = collapsed_faces(f)
        if col.any():
            i = _first(col)
            _fail(f"face {i} {f[i].tolist()} repeats a vertex")
        try:
            hm = HalfedgeMesh.from_mesh(obj)
        except InvalidInputError:
            if require_manifold:
                raise
            return
        validate_connectivity(hm)
        if not np.array_equal(hm.faces(), f):
            _fail("the halfedge structure does not give back the face array")
        return
    if not isinstance(obj, HalfedgeMesh):
        raise InvalidInputError(f"validate_connectivity expects a Mesh or HalfedgeMesh, got {type(obj).__name__}")

    hm = obj
    n, nv, nf, ne = hm.n_halfedges, hm.n_vertices, hm.n_faces, hm.n_edges
    for name in ("he_next", "he_vertex", "he_face"):
        a = getattr(hm, name)
        if a.shape != (n,):
            _fail(f"{name} has shape {a.shape}, expected ({n},)")
    if n != 2 * ne:
        _fail(f"{n} halfedges for {ne} edges, expected {2 * ne}")
    if n == 0:
        return
    nxt = hm.he_next
    if nxt.min() < 0 or nxt.max() >= n or np.bincount(nxt, minlength=n).max() != 1:
        _fail("he_next is not a permutation of the halfedges")
    if hm.he_vertex.min() < 0 or hm.he_vertex.max() >= nv:
        _fail("he_vertex has an index outside the vertices")
    origin = hm.he_origin
    loop = origin == hm.he_vertex
    if loop.any():
        _fail(f"halfedge {_first(loop)} goes from a vertex to itself")
    cont = origin[nxt] != hm.he_vertex
    if cont.any():
        h = _first(cont)
        _fail(f"origin(next({h})) = {int(origin[nxt[h]])} but target({h}) = {int(hm.he_vertex[h])}")
    fc = hm.he_face[nxt] != hm.he_face
    if fc.any():
        h = _first(fc)
        _fail(f"halfedge {h} is on face {int(hm.he_face[h])} but next({h}) is on face {int(hm.he_face[nxt[h]])}")
    interior = hm.he_face >= 0
    tri = nxt[nxt[nxt]] != np.arange(n)
    if (tri & interior).any():
        _fail(f"face {int(hm.he_face[_first(tri & interior)])} is not a triangle (next^3 != identity)")
    if hm.he_face.max() >= nf:
        _fail("he_face has an index outside the faces")
    per_face = np.bincount(hm.he_face[interior], minlength=nf)
    if nf and (per_face != 3).any():
        fbad = _first(per_face != 3)
        _fail(f"face {fbad} has {int(per_face[fbad])} halfedges, expected 3")
    if nf and (hm.he_face[hm.face_halfedge] != np.arange(nf)).any():
        _fail(f"face_halfedge[{_first(hm.he_face[hm.face_halfedge] != np.arange(nf))}] is not on that face")
    floating = ~interior[0::2] & ~interior[1::2]
    if floating.any():
        _fail(f"edge {_first(floating)} has no face on either side")
    vh = hm.vertex_halfedge
    used = np.zeros(nv, dtype=bool)
    used[origin] = True
    if ((vh < 0) & used).any():
        _fail(f"vertex {_first((vh < 0) & used)} has edges but vertex_halfedge -1")
    if ((vh >= 0) & ~used).any():
        _fail(f"vertex {_first((vh >= 0) & ~used)} has no edge but a vertex_halfedge")
    ok = vh >= 0
    wrong = np.zeros(nv, dtype=bool)
    wrong[ok] = origin[vh[ok]] != np.flatnonzero(ok)
    if wrong.any():
        v = _first(wrong)
        _fail(f"vertex_halfedge[{v}] = {int(vh[v])} leaves vertex {int(origin[vh[v]])}, not {v}")
    has_bnd = np.zeros(nv, dtype=bool)
    has_bnd[origin[~interior]] = True
    not_bnd = np.zeros(nv, dtype=bool)
    not_bnd[ok] = interior[vh[ok]]
    if (has_bnd & not_bnd).any():
        _fail(f"vertex {_first(has_bnd & not_bnd)} is on the boundary but vertex_halfedge is not a boundary halfedge")
    fans = hm._fans_per_vertex()
    if (fans > 1).any():
        v = _first(fans > 1)
        _fail(f"vertex {v} has {int(fans[v])} fans (non-manifold vertex)")
    e = hm.edges
    if e.shape != (ne, 2) or (e[:, 0] >= e[:, 1]).any():
        _fail("edges are not (E, 2) with lo < hi")
    if ne > 1:
        key = e[:, 0] * nv + e[:, 1]
        if (np.diff(key) <= 0).any():
            _fail(f"edges are not sorted and unique (at edge {_first(np.diff(key) <= 0) + 1})")
    if (hm.he_vertex[0::2] != e[:, 1]).any() or (hm.he_vertex[1::2] != e[:, 0]).any():
        _fail("he_vertex does not match the edge table (2e: lo -> hi, 2e + 1: hi -> lo)")


# --------------------------------------------------------------------------- face sets


def to_face_set(mesh: Mesh) -> np.ndarray:
    """(F, 3, 3) float: the corner coordinates of every face (a polygon soup, as in STL)."""
    validate_mesh(mesh)
    return np.asarray(mesh.vertices)[mesh.faces]


def from_face_set(triangles: np.ndarray) -> Mesh:
    """Weld a polygon soup into an indexed face set, merging exactly equal coordinates only.

    Parameters
    ----------
    triangles : (F, 3, 3) float
        Corner coordinates of each face.

    Returns
    -------
    Mesh
        Vertices in order of first appearance; ``-0.0`` and ``0.0`` are the same
        coordinate.  No tolerance: corners that differ in the last bit stay apart.
    """
    t = np.asarray(triangles)
    if t.ndim != 3 or t.shape[1:] != (3, 3):
        raise InvalidInputError(f"a face set must be (F, 3, 3), got shape {t.shape}")
    if not np.issubdtype(t.dtype, np.floating):
        t = t.astype(np.float64)
    corners = t.reshape(-1, 3) + 0.0  # -0.0 -> 0.0, so equal numbers weld
    bad = ~np.isfinite(corners).all(axis=1)
    if bad.any():
        i = _first(bad)
        raise InvalidInputError(f"face set: face {i // 3} corner {i % 3} is not finite ({corners[i].tolist()})")
    if corners.shape[0] == 0:
        return Mesh(np.zeros((0, 3), dtype=t.dtype), np.zeros((0, 3), dtype=np.int64))
    c = np.ascontiguousarray(corners)
    rows = c.view(np.dtype((np.void, c.dtype.itemsize * 3))).ravel()
    _, first, inv = np.unique(rows, return_index=True, return_inverse=True)
    rank = np.empty(first.shape[0], dtype=np.int64)
    by_first = np.argsort(first, kind="stable")
    rank[by_first] = np.arange(first.shape[0])
    return Mesh(c[first[by_first]], rank[inv.ravel()].reshape(-1, 3))


def representation_bytes(
    n_vertices: int, n_faces: int, n_edges: int | None = None, *, float_bytes: int = 4, index_bytes: int = 4
) -> dict:
    """Memory of each representation, in total and per vertex.

    ``face_set``: 9 coordinates per face.  ``indexed_face_set``: 3 coordinates
    per vertex and 3 indices per face.  ``halfedge``: per vertex 3 coordinates
    and an outgoing halfedge, per halfedge next, vertex and face, per face one
    halfedge (twins implicit; the edge table is not counted, it can be recomputed
    from ``he_vertex``).  ``n_edges`` defaults to the closed-mesh value ``3F / 2``.
    With ``F ~ 2V``, ``E ~ 3V`` and 4-byte numbers: 72, 36 and 96 bytes per vertex.
    """
    if n_edges is None:
        n_edges = (3 * n_faces) // 2
    fs = 9 * n_faces * float_bytes
    ifs = 3 * n_vertices * float_bytes + 3 * n_faces * index_bytes
    he = n_vertices * (3 * float_bytes + index_bytes) + 2 * n_edges * 3 * index_bytes + n_faces * index_bytes
    per = max(n_vertices, 1)
    return {
        "face_set": fs,
        "indexed_face_set": ifs,
        "halfedge": he,
        "per_vertex": {"face_set": fs / per, "indexed_face_set": ifs / per, "halfedge": he / per},
    }
