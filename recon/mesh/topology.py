"""Manifold and watertight checks of a triangle mesh, counted and located.

Every check is computed from one sorted table of the mesh's halfedges (face
corners), so it works on *any* face array: non-manifold edges, bowties,
flipped faces and duplicated faces are reported, never refused.  The halfedge
structure of :mod:`recon.mesh.halfedge` is not needed (it refuses such meshes).

Definitions (all indices refer to the input arrays)

* halfedge ``3 * f + k`` goes from ``faces[f, k]`` to ``faces[f, (k + 1) % 3]``.
* *degenerate face*: a face that repeats a vertex index (collapsed) or whose
  three distinct corners span exactly zero area.  Collapsed faces are left out
  of every edge, vertex and component count below (they have no proper edges);
  zero-area faces with distinct indices take part like any other face.
* *boundary edge*: an undirected edge used by exactly one face.
* *non-manifold edge*: an undirected edge used by more than two faces.
* *inconsistent edge*: an edge that some directed halfedge ``u -> v`` uses more
  than once (two faces on it disagree on orientation, or a face is duplicated
  with the same winding).
* *non-manifold vertex*: the faces around the vertex form more than one fan,
  fans being connected through edges incident to the vertex (a bowtie).
  Endpoints of non-manifold edges are not counted again.
* *boundary loop*: a connected set of boundary edges (loops that touch at a
  vertex count as one).
* *component*: faces connected through shared edges (not through a lone vertex).
* *duplicated face*: a face with the same vertex set as an earlier face (any
  winding); the later copies are counted and located.
* *unreferenced vertex*: a vertex used by no face.  Reported; it does not break
  watertightness.
* *Euler characteristic*: ``V - E + F`` with ``V`` the referenced vertices,
  ``E`` the distinct undirected edges and ``F`` the non-collapsed faces.
* *genus*: per component, ``(2 - chi) / 2`` where the component is closed (no
  boundary edge), edge- and vertex-manifold and orientable; otherwise None.
  The report's ``genus`` is the sum over components when every component has
  one, else None.
* *orientable*: each component can be consistently oriented by flipping faces,
  judged through the edges shared by exactly two faces; None when the mesh has
  a non-manifold edge (orientation is then not defined).
* *oriented*: no inconsistent edge.
* *watertight*: at least one face, no boundary edge, no non-manifold edge or
  vertex, no inconsistent edge, no degenerate or duplicated face.

The volume sign is that of ``sum(a . (b x c)) / 6`` over the faces, positive
when the faces are counter-clockwise seen from outside.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from recon._arrays import bounds
from recon._unionfind import label_components
from recon.mesh._kernels import (adjacency_labels, any_face_of_edges, edge_table, face_geometry, later_copies,
                                 fan_vertices_and_components, used_vertices)
from recon.errors import InvalidInputError
from recon.mesh.mesh import Mesh

#: how many located indices of each defect :meth:`TopologyReport.to_dict` keeps
MAX_EXAMPLES = 8


def validate_mesh(mesh: Mesh, name: str = "mesh") -> None:
    """Refuse a mesh whose arrays cannot be analysed.

    Raises
    ------
    InvalidInputError
        Non-finite vertex coordinates, or face indices that are negative or not
        below ``n_vertices``; the message names the first offending vertex or face.
    """
    if not isinstance(mesh, Mesh):
        raise InvalidInputError(f"{name} must be a recon Mesh, got {type(mesh).__name__}")
    v = mesh.vertices
    if not np.issubdtype(v.dtype, np.floating) and v.size:
        raise InvalidInputError(f"{name}.vertices must be floating point, got dtype {v.dtype}")
    finite = np.isfinite(v).all(axis=1) if v.size and not np.isfinite(v.min() + v.max()) else None
    if finite is not None and not finite.all():
        i = int(np.flatnonzero(~finite)[0])
        raise InvalidInputError(
            f"{name}: vertex {i} is not finite ({v[i].tolist()}); "
            f"{int((~finite).sum())} non-finite vertices in all"
        )
    f = mesh.faces
    if f.size and (f.min() < 0 or f.max() >= mesh.n_vertices):
        bad = (f < 0) | (f >= mesh.n_vertices)
        if bad.any():
            fi, k = (int(x) for x in np.argwhere(bad)[0])
            raise InvalidInputError(
                f"{name}: face {fi} has vertex index {int(f[fi, k])}, expected 0 <= index < "
                f"{mesh.n_vertices} (n_vertices); {int(bad.any(axis=1).sum())} such faces in all"
            )


# --------------------------------------------------------------------------- edge table


@dataclass(frozen=True)
class EdgeTable:
    """The undirected edges of a face array, from one sort of its halfedges.

    Attributes
    ----------
    edges : (E, 2) int64
        ``lo < hi`` vertex pairs, sorted lexicographically.
    count : (E,) int64
        How many halfedges (faces) use each edge.
    n_forward : (E,) int64
        How many of them go ``lo -> hi``.
    he_edge : (3F,) int64
        Edge of halfedge ``3 f + k``; -1 for halfedges of collapsed faces (empty where
        :func:`build_edge_table` was not asked for it).
    order : (H,) int64
        The valid halfedges sorted by edge (stable), ``H = 3 * n_valid_faces``.
    """

    edges: np.ndarray
    count: np.ndarray
    n_forward: np.ndarray
    he_edge: np.ndarray
    order: np.ndarray


def halfedge_endpoints(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(from, to)`` of halfedge ``3 f + k``: ``faces[f, k] -> faces[f, (k + 1) % 3]``, each (3F,) int64."""
    return faces.reshape(-1), faces[:, [1, 2, 0]].reshape(-1)


def collapsed_faces(faces: np.ndarray) -> np.ndarray:
    """(F,) bool: faces that repeat a vertex index."""
    return (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])


def build_edge_table(faces: np.ndarray, n_vertices: int, valid: np.ndarray | None = None, *,
                     he_edge: bool = True) -> EdgeTable:
    """Sort the halfedges of ``faces`` (those of ``valid`` faces) by undirected edge.

    Parameters
    ----------
    faces : (F, 3) int64
    n_vertices : int
    valid : (F,) bool, optional
        Faces to include; default: those that do not repeat a vertex index.
    he_edge : bool, default: True
        Fill ``he_edge``; False leaves it empty (0,), for callers that walk each edge's run of
        ``order`` (``count[g]`` halfedges each, edge by edge) instead: 24 bytes a face less.
    """
    faces = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):  # the kernel indexes by them unchecked
        raise InvalidInputError(f"face indices must lie in [0, {n_vertices}), "
                                f"found {faces.min()}..{faces.max()}")
    valid = ~collapsed_faces(faces) if valid is None else np.ascontiguousarray(valid, dtype=bool)
    if valid.shape != (faces.shape[0],):
        raise InvalidInputError(f"valid must be ({faces.shape[0]},) bools, one per face, got {valid.shape}")
    far = np.empty(3 * int(np.count_nonzero(valid)), np.int32 if n_vertices < 2**31 else np.int64)
    edges, count, n_forward, he, order = edge_table(faces, int(n_vertices), valid, far, bool(he_edge))
    return EdgeTable(edges=edges, count=count, n_forward=n_forward, he_edge=he, order=order)


def _components(n: int, i: np.ndarray, j: np.ndarray, keep: np.ndarray | None = None) -> tuple[int, np.ndarray]:
    """Components of the graph on ``n`` nodes with edges ``(i, j)``: ``(count, labels)``.

    Nodes in ``keep`` (default: all) are numbered ``0..count-1`` in order of their component's
    first node; the others get -1.
    """
    if n == 0:
        return 0, np.zeros(0, dtype=np.int64)
    keep = np.ones(n, dtype=bool) if keep is None else np.ascontiguousarray(keep, dtype=bool)
    count, labels = label_components(int(n), np.ascontiguousarray(i, dtype=np.int64),
                                     np.ascontiguousarray(j, dtype=np.int64), keep)
    return int(count), labels


# --------------------------------------------------------------------------- the report


@dataclass
class TopologyReport:
    """Every check of :func:`check_mesh`, with full index arrays.

    Array attributes hold *all* located defects (indices into the input);
    :meth:`to_dict` keeps counts and the first few of each.
    """

    n_vertices: int
    n_faces: int
    n_edges: int
    boundary_edges: np.ndarray  # (k, 2) vertex pairs
    boundary_loop_lengths: np.ndarray  # (L,) edges per loop, longest first
    nonmanifold_edges: np.ndarray  # (k, 2)
    nonmanifold_edge_face_counts: np.ndarray  # (k,)
    nonmanifold_vertices: np.ndarray  # (k,)
    inconsistent_edges: np.ndarray  # (k, 2)
    degenerate_faces: np.ndarray  # (k,) face indices, collapsed or zero area
    collapsed_faces: np.ndarray  # (k,) the subset that repeats an index
    duplicated_faces: np.ndarray  # (k,) later copies
    unreferenced_vertices: np.ndarray  # (k,)
    face_component: np.ndarray  # (F,) component of each face, -1 for collapsed faces
    component_n_faces: np.ndarray  # (C,)
    component_euler: np.ndarray  # (C,)
    component_closed: np.ndarray  # (C,) bool
    component_orientable: np.ndarray  # (C,) bool
    component_genus: list  # (C,) int or None
    euler: int
    orientable: bool | None
    signed_volume: float
    volume_sign: int
    self_intersecting_faces: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    @property
    def n_components(self) -> int:
        return int(self.component_n_faces.shape[0])

    @property
    def oriented(self) -> bool:
        return self.inconsistent_edges.shape[0] == 0

    @property
    def is_edge_manifold(self) -> bool:
        return self.nonmanifold_edges.shape[0] == 0

    @property
    def is_vertex_manifold(self) -> bool:
        return self.nonmanifold_vertices.shape[0] == 0

    @property
    def genus(self) -> int | None:
        if not self.component_genus or any(g is None for g in self.component_genus):
            return None
        return int(sum(self.component_genus))

    @property
    def watertight(self) -> bool:
        ok = (
            self.n_faces > 0
            and self.boundary_edges.shape[0] == 0
            and self.is_edge_manifold
            and self.is_vertex_manifold
            and self.oriented
            and self.degenerate_faces.shape[0] == 0
            and self.duplicated_faces.shape[0] == 0
        )
        if self.self_intersecting_faces is not None:
            ok = ok and self.self_intersecting_faces.shape[0] == 0
        return bool(ok)

    def to_dict(self, max_examples: int = MAX_EXAMPLES) -> dict:
        """JSON-ready counts, flags and the first ``max_examples`` located indices of each defect."""

        def ex(a):
            return np.asarray(a)[:max_examples].tolist()

        d = {
            "watertight": self.watertight,
            "n_vertices": self.n_vertices,
            "n_edges": self.n_edges,
            "n_faces": self.n_faces,
            "boundary_edges": int(self.boundary_edges.shape[0]),
            "boundary_loops": int(self.boundary_loop_lengths.shape[0]),
            "boundary_loop_lengths": ex(self.boundary_loop_lengths),
            "nonmanifold_edges": int(self.nonmanifold_edges.shape[0]),
            "nonmanifold_vertices": int(self.nonmanifold_vertices.shape[0]),
            "inconsistent_edges": int(self.inconsistent_edges.shape[0]),
            "oriented": self.oriented,
            "orientable": self.orientable,
            "degenerate_faces": int(self.degenerate_faces.shape[0]),
            "duplicated_faces": int(self.duplicated_faces.shape[0]),
            "unreferenced_vertices": int(self.unreferenced_vertices.shape[0]),
            "components": self.n_components,
            "euler": int(self.euler),
            "genus": self.genus,
            "component_genus": list(self.component_genus[:max_examples]),
            "signed_volume": float(self.signed_volume),
            "volume_sign": int(self.volume_sign),
            "self_intersecting_faces": (
                None if self.self_intersecting_faces is None else int(self.self_intersecting_faces.shape[0])
            ),
            "where": {
                "boundary_edges": ex(self.boundary_edges),
                "nonmanifold_edges": ex(self.nonmanifold_edges),
                "nonmanifold_vertices": ex(self.nonmanifold_vertices),
                "inconsistent_edges": ex(self.inconsistent_edges),
                "degenerate_faces": ex(self.degenerate_faces),
                "duplicated_faces": ex(self.duplicated_faces),
                "unreferenced_vertices": ex(self.unreferenced_vertices),
            },
        }
        if self.self_intersecting_faces is not None:
            d["where"]["self_intersecting_faces"] = ex(self.self_intersecting_faces)
        return d


def check_mesh(mesh: Mesh, *, self_intersections: bool = False) -> TopologyReport:
    """Run every topology check on ``mesh``; works on any face array.

    Parameters
    ----------
    mesh : Mesh
        ``vertices (V, 3) float``, ``faces (F, 3) int64``.
    self_intersections : bool, default: False
        Also look for pairs of faces that intersect beyond what they share
        (:mod:`recon.mesh.intersect`); a self-intersecting mesh is then not watertight.

    Returns
    -------
    TopologyReport

    Raises
    ------
    InvalidInputError
        Non-finite vertices or out-of-range face indices (see :func:`validate_mesh`).
    """
    validate_mesh(mesh)
    faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    nv, nf = mesh.n_vertices, mesh.n_faces

    collapsed = collapsed_faces(faces)
    valid = ~collapsed
    ref_valid = used_vertices(faces, valid, nv)
    # every vertex used, as a reconstruction's are: the vertices themselves, not a copy of them
    # (the same values in the same C order as the copy: the same centroid and extent, bit for bit)
    used = np.ascontiguousarray(verts) if ref_valid.all() else verts[ref_valid]
    if len(used):  # the extent, for the volume's tolerance below (np.ptp's figures, in one pass)
        lo, hi = bounds(used)
        ext = float((hi - lo).max())
    else:
        ext = 0.0
    # zero area (exact, so that the verdict does not depend on a tolerance) and the signed
    # volume about the centroid of the used vertices (for accuracy), in one pass
    centroid = used.mean(axis=0) if len(used) else np.zeros(3)
    del used
    zero_area = np.zeros(nf, dtype=bool)
    vol = float(face_geometry(np.ascontiguousarray(verts), faces, valid, centroid, zero_area)) if nf else 0.0
    degenerate = np.flatnonzero(collapsed | zero_area)

    et = build_edge_table(faces, nv, valid, he_edge=False)  # the walks go by each edge's run
    edges, count, o = et.edges, et.count, et.order
    boundary = count == 1
    nonmanifold = count > 2
    inconsistent = (et.n_forward > 1) | (count - et.n_forward > 1)
    del et  # each array goes when done with: the walk below is the peak (~120 bytes a face)
    # what the report keeps of the edges, so that they go before the walk
    n_edges = int(edges.shape[0])
    bedges = edges[boundary]
    nonmanifold_edges, nonmanifold_counts = edges[nonmanifold], count[nonmanifold]
    inconsistent_edges = edges[inconsistent]
    del edges

    # consecutive halfedges of one edge in sorted order: their faces are adjacent.  One walk over
    # them labels the components (faces through shared edges), the orientability (a face and its
    # flipped copy as two nodes: orientable iff no face ends up with its own flip) and the fans
    # (corners linked across each shared edge, on both of its endpoints)
    flips = bool(inconsistent[count == 2].any())  # else each component is oriented as it stands
    n_comp, face_comp, olab, n_fans, fan_of_corner = adjacency_labels(faces, valid, o, count, flips)
    n_comp, n_fans = int(n_comp), int(n_fans)
    comp_orientable = np.ones(n_comp, dtype=bool)
    if nf and flips:
        bad_face = valid & (olab[:nf] == olab[nf:])
        comp_orientable[face_comp[bad_face]] = False
    del olab
    orientable = None if nonmanifold.any() else bool(comp_orientable.all())
    fan_vertex = np.zeros(n_fans, dtype=np.int64)
    fan_comp = np.zeros(n_fans, dtype=np.int64)
    fan_vertices_and_components(faces, valid, fan_of_corner, face_comp, fan_vertex, fan_comp)
    del fan_of_corner
    fans_per_vertex = np.bincount(fan_vertex, minlength=nv)
    on_nm_edge = np.zeros(nv, dtype=bool)
    on_nm_edge[nonmanifold_edges.ravel()] = True
    nm_vertices = np.flatnonzero((fans_per_vertex > 1) & ~on_nm_edge)

    # boundary loops: connected sets of boundary edges
    _, vlab = _components(nv, bedges[:, 0], bedges[:, 1])
    if bedges.shape[0]:
        loop_of_edge = vlab[bedges[:, 0]]
        _, loop_of_edge = np.unique(loop_of_edge, return_inverse=True)
        loop_lengths = np.sort(np.bincount(loop_of_edge))[::-1].astype(np.int64)
    else:
        loop_lengths = np.zeros(0, dtype=np.int64)
    del vlab

    # per component: V (fans), E, F, closedness
    edge_face = np.zeros(n_edges, dtype=np.int64)
    any_face_of_edges(o, count, edge_face)
    # duplicated faces: the same vertex set as a face of lower index (they meet in their edges' runs)
    dup_mask = np.zeros(nf, dtype=bool)
    later_copies(faces, o, count, dup_mask)
    duplicated = np.flatnonzero(dup_mask)
    del o, dup_mask
    edge_comp = face_comp[edge_face] if nf else np.zeros(0, np.int64)
    del edge_face
    comp_f = np.bincount(face_comp[valid], minlength=n_comp)
    comp_e = np.bincount(edge_comp, minlength=n_comp)
    comp_v = np.bincount(fan_comp, minlength=n_comp)
    comp_chi = (comp_v - comp_e + comp_f).astype(np.int64)
    comp_open = np.zeros(n_comp, dtype=bool)
    comp_open[edge_comp[boundary | nonmanifold]] = True
    nm_vmask = np.zeros(nv, dtype=bool)
    nm_vmask[fans_per_vertex > 1] = True  # includes pinches between components
    comp_open[fan_comp[nm_vmask[fan_vertex]]] = True
    comp_genus = [
        (int((2 - comp_chi[c]) // 2) if (not comp_open[c] and comp_orientable[c]) else None)
        for c in range(n_comp)
    ]

    referenced = ref_valid if valid.all() else used_vertices(faces, np.ones(nf, dtype=bool), nv)
    euler = int(ref_valid.sum()) - n_edges + int(valid.sum())
    del count, edge_comp, boundary, nonmanifold, inconsistent, fan_vertex, fan_comp, nm_vmask

    if nf and valid.any():
        vsign = 0 if abs(vol) <= 1e-12 * ext**3 else (1 if vol > 0 else -1)
    else:
        vol, vsign = 0.0, 0

    report = TopologyReport(
        n_vertices=nv,
        n_faces=nf,
        n_edges=n_edges,
        boundary_edges=bedges,
        boundary_loop_lengths=loop_lengths,
        nonmanifold_edges=nonmanifold_edges,
        nonmanifold_edge_face_counts=nonmanifold_counts,
        nonmanifold_vertices=nm_vertices,
        inconsistent_edges=inconsistent_edges,
        degenerate_faces=degenerate,
        collapsed_faces=np.flatnonzero(collapsed),
        duplicated_faces=duplicated,
        unreferenced_vertices=np.flatnonzero(~referenced),
        face_component=face_comp,
        component_n_faces=comp_f.astype(np.int64),
        component_euler=comp_chi,
        component_closed=~comp_open,
        component_orientable=comp_orientable,
        component_genus=comp_genus,
        euler=euler,
        orientable=orientable,
        signed_volume=vol,
        volume_sign=vsign,
    )
    if self_intersections:
        report.self_intersecting_faces = find_self_intersections(mesh)
    return report


def analyze_mesh(mesh: Mesh, *, self_intersections: bool = False, max_examples: int = MAX_EXAMPLES) -> dict:
    """The topology report of ``mesh`` as a small JSON-ready dict.

    Keys: ``watertight``, ``n_vertices``, ``n_edges``, ``n_faces``, ``boundary_edges``,
    ``boundary_loops``, ``boundary_loop_lengths``, ``nonmanifold_edges``,
    ``nonmanifold_vertices``, ``inconsistent_edges``, ``oriented``, ``orientable``,
    ``degenerate_faces``, ``duplicated_faces``, ``unreferenced_vertices``,
    ``components``, ``euler``, ``genus`` (sum over components, None unless every
    component is a closed orientable manifold), ``component_genus``,
    ``signed_volume``, ``volume_sign``, ``self_intersecting_faces`` (None unless
    asked) and ``where`` (the first ``max_examples`` located indices of each
    defect).  Definitions: see the module docstring; the full index arrays are in
    :func:`check_mesh`'s :class:`TopologyReport`.
    """
    return check_mesh(mesh, self_intersections=self_intersections).to_dict(max_examples)


def is_watertight(mesh: Mesh) -> bool:
    """``check_mesh(mesh).watertight`` (without the self-intersection test)."""
    return check_mesh(mesh).watertight


def find_self_intersections(mesh: Mesh) -> np.ndarray:
    """Indices of faces that intersect another face of ``mesh``, (k,) int64, sorted.

    :func:`recon.mesh.intersect.self_intersections` (our own test, float64 predicates with the
    tolerance documented there): faces sharing an edge count only when folded flat over it, faces
    sharing a vertex only when they cross beyond it.
    """
    from recon.mesh.intersect import intersecting_faces, self_intersections

    return intersecting_faces(self_intersections(mesh.vertices, mesh.faces))


# --------------------------------------------------------------------------- peers


def _edge_keys(e: np.ndarray, n: int) -> np.ndarray:
    return e[:, 0].astype(np.int64) * max(n, 1) + e[:, 1]


def _span(d: np.ndarray) -> str:
    lo, hi = float(d.min()), float(d.max())
    return f"{lo:.1g} apart" if lo == hi else f"{lo:.1g} to {hi:.1g} apart"


def verify_intersecting_pairs(mesh: Mesh, pairs: np.ndarray) -> dict:
    """Test a peer's claim that the face ``pairs`` (k, 2) intersect, with recon's exact predicates.

    Returns ``{"claimed", "tested", "intersect", "apart", "share_edge", "degenerate",
    "example", "min_distance", "max_distance", "summary"}``: counts by verdict
    (:func:`recon.mesh._tritri.triangle_pairs_intersect`), the first really
    intersecting pair, the distance range of the pairs that are apart, and one
    sentence saying whether the claim holds.
    """
    from recon.mesh import _tritri as tt

    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    st = tt.triangle_pairs_intersect(mesh.vertices, mesh.faces, pairs)
    apart = st == tt.APART
    d = tt.triangle_pair_distance(mesh.vertices, mesh.faces, pairs[apart], st[apart])
    n_hit = int((st == tt.INTERSECT).sum())
    res = {
        "tested": int(pairs.shape[0]),
        "intersect": n_hit,
        "apart": int(apart.sum()),
        "share_edge": int((st == tt.SHARE_EDGE).sum()),
        "degenerate": int((st == tt.DEGENERATE).sum()),
        "example": pairs[st == tt.INTERSECT][0].tolist() if n_hit else None,
        "min_distance": float(d.min()) if d.size else None,
        "max_distance": float(d.max()) if d.size else None,
    }
    parts = []
    if n_hit:
        parts.append(f"{n_hit} intersect (e.g. faces {res['example'][0]} and {res['example'][1]})")
    if d.size:
        parts.append(("none intersects: all are " if not n_hit and d.size == pairs.shape[0] else
                      f"{d.size} do not intersect: ") + _span(d))
    if res["share_edge"]:
        parts.append(f"{res['share_edge']} share an edge (not a self-intersection)")
    if res["degenerate"]:
        parts.append(f"{res['degenerate']} involve a zero-area face (not tested)")
    res["summary"] = "; ".join(parts) if parts else "no pair to test"
    return res


def cross_check(mesh: Mesh, report: TopologyReport | None = None, *, timeout: float | None = None,
                recon_seconds: float | None = None) -> dict:
    """Run Open3D's and trimesh's checks on ``mesh`` in child processes and explain every disagreement.

    Open3D: ``is_edge_manifold`` (with and without boundary edges),
    ``get_non_manifold_edges``, ``is_vertex_manifold``,
    ``get_non_manifold_vertices``, ``is_orientable``,
    ``euler_poincare_characteristic``, ``get_self_intersecting_triangles`` and
    ``is_watertight`` (its definition: closed edge manifold, vertex manifold and
    no self-intersecting pair; taken from those calls, so the all-pairs test runs
    once).  Faces that repeat a vertex are left out of what Open3D sees (its
    vertex-manifold test crashes on them; recon leaves them out of its counts
    too).  trimesh (``process=False``, nothing merged): ``is_watertight``,
    ``is_winding_consistent``, ``euler_number``.

    Every peer runs in its own child process (:mod:`recon.mesh.peers`) within
    ``timeout`` seconds (default :func:`recon.mesh.peers.default_peer_timeout` of
    ``recon_seconds``, recon's own check time); a crash or a timeout is reported
    in ``peers`` and changes nothing else.  Open3D's all-pairs self-intersection
    test is skipped when it cannot finish in time (``skipped`` says so).  Pairs it
    reports are tested by recon's exact predicates (``open3d_pairs``), and an
    explanation that rests on them says what that test found.

    Returns
    -------
    dict
        ``{"peers": [{"peer", "status", "seconds"}], "skipped": [...],
        "open3d": {...}, "trimesh": {...}, "open3d_pairs": {...} or None,
        "comparisons": [...]}``; each comparison has ``quantity``, ``peer``,
        ``recon``, ``theirs``, ``agree`` and, where they differ, ``why``: reasons
        backed by recon's located defects or its test of the peer's claim, or the
        word "unexplained".  Quantities a peer did not deliver are not compared.
    """
    from recon.mesh import peers as _peers

    if report is None:
        import time

        t0 = time.perf_counter()
        report = check_mesh(mesh)
        recon_seconds = time.perf_counter() - t0 if recon_seconds is None else recon_seconds
    r = report
    if timeout is None:
        timeout = _peers.default_peer_timeout(recon_seconds or 0.0)
    nv = mesh.n_vertices
    faces = np.asarray(mesh.faces, dtype=np.int64)
    kept = np.flatnonzero(~collapsed_faces(faces)) if faces.size else np.zeros(0, np.int64)
    tasks, skipped = _peers.peer_tasks(int(kept.shape[0]), float(timeout))
    runs = _peers.run_peers(mesh.vertices, {"open3d": faces[kept], "trimesh": faces}, tasks, float(timeout))
    peer_list = [{"peer": p, "status": x["status"], "seconds": x["seconds"], "task_seconds": x["task_seconds"]}
                 for p, x in runs.items()]
    for p, x in runs.items():
        for task, err in x["errors"].items():
            peer_list.append({"peer": p, "status": f"{task} failed: {err}", "seconds": x["seconds"], "task_seconds": {}})
    ov, tv = runs["open3d"]["values"], runs["trimesh"]["values"]
    nmv = ov.get("non_manifold_vertices")
    o = {
        "is_edge_manifold": ov.get("is_edge_manifold"),
        "non_manifold_edges": ov.get("non_manifold_edges"),
        "is_edge_manifold_closed": ov.get("is_edge_manifold_closed"),
        "is_vertex_manifold": ov.get("is_vertex_manifold"),
        "non_manifold_vertices": nmv["vertices"] if nmv else None,
        "is_orientable": ov.get("is_orientable"),
        "euler": ov.get("euler"),
        "self_intersecting_pairs": ov["self_intersecting_pairs"]["count"] if "self_intersecting_pairs" in ov else None,
        "is_watertight": ov.get("is_watertight"),
    }
    if kept.shape[0] < faces.shape[0]:
        o["faces_left_out"] = int(faces.shape[0] - kept.shape[0])
    tm = {
        "is_watertight": tv.get("is_watertight"),
        "is_winding_consistent": tv.get("is_winding_consistent"),
        "euler_number": tv.get("euler_number"),
    }
    verified = None
    if o["self_intersecting_pairs"]:
        claimed = kept[np.asarray(ov["self_intersecting_pairs"]["pairs"], dtype=np.int64).reshape(-1, 2)]
        verified = verify_intersecting_pairs(mesh, claimed)
        verified["claimed"] = int(o["self_intersecting_pairs"])
        more = verified["claimed"] - verified["tested"]
        verified["summary"] = (
            f"Open3D reports {verified['claimed']} intersecting pairs"
            + (f" ({verified['tested']} tested)" if more else "") + "; recon's exact test: " + verified["summary"]
        )

    n_col = int(r.collapsed_faces.shape[0])
    col_note = (
        f"{n_col} faces repeat a vertex (e.g. face {int(r.collapsed_faces[0])}); recon leaves them out of the "
        "edge counts and reports them as degenerate, the peer counts their edges"
        if n_col
        else None
    )
    nm_keys = _edge_keys(r.nonmanifold_edges, nv)
    inc_keys = _edge_keys(r.inconsistent_edges, nv)
    inc_on_nm = int(np.isin(inc_keys, nm_keys).sum())
    nm_endpoints = set(np.unique(r.nonmanifold_edges).tolist())
    comps = []

    def add(quantity, peer, ours, theirs, reasons):
        if theirs is None:
            return  # not delivered (crash, timeout, skipped): nothing to compare
        agree = ours == theirs
        item = {"quantity": quantity, "peer": peer, "recon": ours, "theirs": theirs, "agree": bool(agree)}
        if not agree:
            reasons = [x for x in reasons if x]
            item["why"] = "; ".join(reasons) if reasons else "unexplained"
        comps.append(item)

    add("edge manifold", "open3d", r.is_edge_manifold, o["is_edge_manifold"], [])
    add("non-manifold edges", "open3d", int(r.nonmanifold_edges.shape[0]), o["non_manifold_edges"], [])
    ours_v = set(r.nonmanifold_vertices.tolist())
    extra = [v for v in (o["non_manifold_vertices"] or []) if v not in ours_v]
    add(
        "vertex manifold",
        "open3d",
        r.is_vertex_manifold,
        o["is_vertex_manifold"],
        [
            (
                f"Open3D also flags {len(extra)} endpoints of non-manifold edges (e.g. vertex {extra[0]}), "
                "which recon counts as non-manifold edges only"
            )
            if extra and all(v in nm_endpoints for v in extra)
            else None,
        ],
    )
    add(
        "orientable",
        "open3d",
        r.orientable,
        o["is_orientable"],
        [
            (
                f"the mesh has {int(r.nonmanifold_edges.shape[0])} non-manifold edges, where recon leaves "
                "orientability undefined (None); Open3D answers from its own traversal"
            )
            if r.orientable is None
            else None,
        ],
    )
    n_used = int(np.unique(faces[kept]).shape[0]) if kept.size else 0
    add(
        "euler characteristic",
        "open3d",
        r.euler,
        o["euler"],
        [
            (
                f"Open3D counts all {nv} vertices, recon only the {n_used} used by a face with three distinct "
                f"corners ({int(r.unreferenced_vertices.shape[0])} unreferenced)"
                if n_used < nv and o["euler"] is not None and o["euler"] - r.euler == nv - n_used
                else None
            ),
        ],
    )
    # recon's own located defects that a peer's watertightness does not look at
    ours_defects = []
    if r.n_faces == 0:
        ours_defects.append("the mesh has no faces: recon calls it not watertight")
    if r.inconsistent_edges.shape[0]:
        ours_defects.append(
            f"recon finds {int(r.inconsistent_edges.shape[0])} edges used twice in one direction "
            "(orientation); the peer's watertightness ignores orientation"
        )
    if r.nonmanifold_vertices.shape[0]:
        ours_defects.append(
            f"recon finds {int(r.nonmanifold_vertices.shape[0])} non-manifold vertices (e.g. vertex "
            f"{int(r.nonmanifold_vertices[0])})"
        )
    if r.degenerate_faces.shape[0]:
        ours_defects.append(
            f"recon finds {int(r.degenerate_faces.shape[0])} degenerate faces (e.g. face {int(r.degenerate_faces[0])})"
        )
    if r.duplicated_faces.shape[0]:
        ours_defects.append(f"recon finds {int(r.duplicated_faces.shape[0])} duplicated faces")
    if r.self_intersecting_faces is not None and r.self_intersecting_faces.shape[0]:
        ours_defects.append(f"recon finds {int(r.self_intersecting_faces.shape[0])} self-intersecting faces")
    o3d_why = []
    if r.watertight and o["is_watertight"] is False:
        # the peer says no: which part of its definition failed, as far as recon can check it
        if verified is not None and o["is_edge_manifold_closed"] and o["is_vertex_manifold"]:
            if verified["intersect"]:
                o3d_why.append(
                    "Open3D's is_watertight also requires no self-intersection; " + verified["summary"]
                    + "; recon's verdict looks for self-intersections only with --self-intersections"
                )
            elif verified["apart"] == verified["tested"]:
                o3d_why.append(
                    "Open3D's is_watertight also requires no self-intersection; " + verified["summary"]
                    + " (Open3D's floating-point triangle test misjudges slivers and near-coplanar pairs)"
                )
            else:
                o3d_why.append(verified["summary"])
    elif not r.watertight and o["is_watertight"]:
        o3d_why += ours_defects
    add("watertight", "open3d", r.watertight, o["is_watertight"], o3d_why)
    add(
        "watertight",
        "trimesh",
        r.watertight,
        tm["is_watertight"],
        (["trimesh's is_watertight = every edge shared by exactly two faces"] + ours_defects + [col_note])
        if not r.watertight and tm["is_watertight"] else [col_note],
    )
    add(
        "consistently oriented",
        "trimesh",
        r.oriented,
        tm["is_winding_consistent"],
        [
            (
                f"{inc_on_nm} of the {int(inc_keys.shape[0])} inconsistent edges are non-manifold edges, which "
                "trimesh does not judge (it looks only at edges with exactly two faces)"
            )
            if inc_on_nm
            else None,
            "trimesh answers False for a mesh without faces" if r.n_faces == 0 else None,
            col_note,
        ],
    )
    add("euler characteristic", "trimesh", r.euler, tm["euler_number"], [col_note])
    return {"peers": peer_list, "skipped": skipped, "open3d": o, "trimesh": tm, "open3d_pairs": verified,
            "timeout": float(timeout), "recon_seconds": recon_seconds, "comparisons": comps}
