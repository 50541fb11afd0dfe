"""Trimming a reconstruction back to where the data supports it, keeping it a manifold.

Where a scan is open, the band-limited signed distance extrapolates the last
samples' tangent planes up to the band's edge, so the mesh ends in a *flap*
that no sample supports.  :func:`trim_unsupported` cuts those flaps off where
the support ends: at ``radius`` from the nearest sample, clipping the faces
the cut crosses.  Only what is reached from the mesh boundary through
unsupported vertices goes, so unsupported pockets enclosed by supported
surface stay, a closed part of the mesh stays closed, and a mesh without
boundary is returned as it is.

On a manifold input the cut cannot leave a vertex whose faces form two fans (a
bowtie: every kept vertex keeps all its faces, in part); for other inputs
:func:`split_nonmanifold_vertices` gives each fan its own copy of the vertex,
so the result is an oriented 2-manifold with boundary either way.  The cut can
leave small islands around a few samples where a scan thins out;
:func:`drop_fragments` removes open pieces below an area.
"""

from __future__ import annotations

import numpy as np
from recon._arrays import take_rows, unique_pairs
from recon._unionfind import label_components
from recon.mesh._kernels import (compact_faces_in_place, faces_touching, interior_pairs_into, label_corner_fans,
                                 label_face_pieces, used_vertices)
from recon.mesh.mesh import Mesh
from recon.mesh.stats import face_areas


def _halfedges(faces: np.ndarray):
    """Directed edges a -> b of every face corner, with the corner's face and local index."""
    a = faces.reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    return a, b


def _halfedge_dtype(n_faces: int):
    """int32 for halfedge (and corner) numbers where 3F fits it, else int64."""
    return np.int32 if 3 * int(n_faces) < 2**31 else np.int64


def _interior_pairs(faces: np.ndarray, n_vertices: int):
    """Pairs of opposite halfedges (h1: a->b, h2: b->a) over edges used by exactly two faces
    (:func:`recon.mesh._kernels.interior_pairs_into`), as int32 where 3F fits it."""
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    n_h = 3 * len(faces)
    ix = _halfedge_dtype(len(faces))
    h1, h2 = np.empty(n_h // 2, ix), np.empty(n_h // 2, ix)
    far = np.empty(n_h, np.int32 if n_vertices < 2**31 else np.int64)  # the halfedges' larger ends
    m = interior_pairs_into(faces, int(n_vertices), np.empty(n_h, ix), far, h1, h2)  # the sort is dropped here
    del far
    if m < len(h1) // 2:  # mostly boundary: not half the buffers held for nothing
        return h1[:m].copy(), h2[:m].copy()
    return h1[:m], h2[:m]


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
    return _split_fans(mesh, _interior_pairs(mesh.faces, mesh.n_vertices))


def _split_fans(mesh: Mesh, pairs) -> tuple[Mesh, int]:
    """:func:`split_nonmanifold_vertices` given the mesh's :func:`_interior_pairs`."""
    faces = np.asarray(mesh.faces, dtype=np.int64)
    n_f = len(faces)
    if n_f == 0:
        return mesh, 0
    h1, h2 = pairs
    # corner c = 3 f + i holds vertex faces[f, i]; across an interior edge a->b (h1) / b->a (h2),
    # a's corners are h1 and next(h2), b's corners are next(h1) and h2 (label_corner_fans)
    n_fans, fan = label_corner_fans(h1, h2, np.arange(3 * n_f, dtype=_halfedge_dtype(n_f)))
    n_fans = int(n_fans)
    # a fan's corners hold one vertex, and every used vertex has a fan: as many fans as used
    # vertices means one each (the usual case), nothing to split
    if n_fans == int(np.count_nonzero(used_vertices(faces, np.ones(n_f, dtype=bool), mesh.n_vertices))):
        return mesh, 0
    vertex = faces.reshape(-1)
    # one output vertex per distinct (vertex, fan), as one int64 key sorted by vertex, then fan;
    # the first fan of each vertex keeps its index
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


def drop_fragments(mesh: Mesh, min_area: float) -> tuple[Mesh, int, int]:
    """Remove the open pieces (components with a boundary) smaller than ``min_area``.

    Where a scan thins out, cutting the flaps at the support's edge can leave small islands
    of surface around a few samples, cut off from the rest: debris, not surface.  Closed pieces
    are kept whatever their size.

    Returns
    -------
    mesh : Mesh
        Without those pieces (unreferenced vertices removed); the input itself when none.
    n_fragments, n_faces : int
        Pieces and faces removed.
    """
    if mesh.n_faces == 0 or not min_area > 0:
        return mesh, 0, 0
    return _drop_open_pieces(mesh, min_area, _paired(_interior_pairs(mesh.faces, mesh.n_vertices), mesh.n_faces))


def _paired(pairs, n_faces: int) -> np.ndarray:
    """(3F,) bool: the halfedges in ``pairs`` (:func:`_interior_pairs`), i.e. not on a boundary."""
    h1, h2 = pairs
    paired = np.zeros(3 * int(n_faces), dtype=bool)
    paired[h1] = paired[h2] = True
    return paired


def _drop_open_pieces(mesh: Mesh, min_area: float, paired) -> tuple[Mesh, int, int]:
    """:func:`drop_fragments` given the mesh's paired halfedges (:func:`_paired`)."""
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0 or not min_area > 0:
        return mesh, 0, 0
    if paired.all():
        return mesh, 0, 0  # closed: no open piece
    face_label = _face_pieces(faces, mesh.n_vertices)
    n_labels = int(face_label.max()) + 1
    is_open = np.zeros(n_labels, dtype=bool)
    is_open[face_label[np.flatnonzero(~paired) // 3]] = True
    del paired
    v = np.asarray(mesh.vertices, dtype=np.float64)
    piece_area = np.bincount(face_label, weights=face_areas(v, faces), minlength=n_labels)
    small = is_open & (piece_area < float(min_area))
    drop = small[face_label]
    del face_label, piece_area  # before the copy of the faces kept
    if not drop.any():
        return mesh, 0, 0
    return _without_faces(v, faces, drop), int(small.sum()), int(drop.sum())  # (only pieces with faces are open)


def _face_pieces(faces, n_vertices) -> np.ndarray:
    """(F,) the connected piece (vertex-connected, numbered from 0) of every face."""
    _, label = label_face_pieces(np.ascontiguousarray(faces, dtype=np.int64), int(n_vertices))
    return label[faces[:, 0]]


def _without_faces(vertices, faces, drop) -> Mesh:
    """The mesh without the faces ``drop`` (bool) and the vertices only they used."""
    # a copy of its own, renumbered in place (row gathers: numpy's boolean index is slower)
    kept = take_rows(np.ascontiguousarray(faces, dtype=np.int64), np.flatnonzero(~drop))
    used = compact_faces_in_place(kept, len(vertices))
    return Mesh(take_rows(np.ascontiguousarray(vertices), np.flatnonzero(used)), kept)


def trim_unsupported(mesh: Mesh, points: np.ndarray, radius: float, *,
                     min_fragment_area: float = 0.0, tree=None, distances=None) -> tuple[Mesh, dict]:
    """Cut away the flaps that extend open boundaries beyond the data, at ``radius`` from it.

    A vertex is *unsupported* when no sample lies within ``radius`` of it; the flap is
    the set of unsupported vertices joined, through edges between unsupported
    vertices, to an unsupported vertex of the mesh boundary.  Faces with all three
    corners in the flap are removed; a face with one or two is clipped along the
    line where the distance to the data, interpolated linearly along its edges,
    equals ``radius`` (one new vertex per cut edge, shared by the faces on both
    sides).  So the new boundary follows the support's edge instead of stopping at
    whole faces up to a voxel beyond it.  Vertices outside the flap keep every face
    around them (in part), so no vertex loses a fan: the mesh stays a manifold, and
    unsupported pockets enclosed by supported surface are not touched.

    Parameters
    ----------
    mesh : Mesh
        A reconstruction (oriented manifold, as marching cubes gives).
    points : (N, 3) float64
        The samples it was reconstructed from.
    radius : float
        A vertex is supported when a sample lies within ``radius`` of it.
    min_fragment_area : float, default: 0
        Then drop the open pieces smaller than this (world units squared; see
        :func:`drop_fragments`).
    tree : scipy.spatial.cKDTree, optional
        A tree of ``points`` the caller already has (the pipeline shares one with the attributes).
    distances : (V,) float64, optional
        Each vertex's distance to its nearest sample, computed by the caller (the tiled run's
        tiles do it for their vertices); then ``points`` and ``tree`` are not used.  It must be
        exact up to ``radius`` plus the longest edge; beyond that any value above it (inf) gives
        the same mesh.

    Returns
    -------
    mesh : Mesh
        Without the flap; unreferenced vertices removed (and, as a safeguard,
        non-manifold vertices split).  A mesh without boundary is returned as it is.
    info : dict
        ``faces_removed`` (faces of the input removed or clipped), ``faces_clipped``,
        ``vertices_split``, ``radius``, ``fragments_removed``, ``fragment_faces_removed``.
    """
    faces = np.asarray(mesh.faces, dtype=np.int64)
    info = {"faces_removed": 0, "faces_clipped": 0, "vertices_split": 0, "radius": float(radius),
            "fragments_removed": 0, "fragment_faces_removed": 0}
    if len(faces) == 0:
        return mesh, info
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    n_v = len(vertices)
    if distances is None:
        if tree is None:
            from scipy.spatial import cKDTree  # here only: the pipeline passes the distances

            tree = cKDTree(points)
        distances = tree.query(vertices, workers=-1)[0]
    excess = np.asarray(distances, dtype=np.float64) - float(radius)  # > 0: unsupported
    out = excess > 0
    # Every decision of the cut is made on the faces with an unsupported corner (the candidates):
    # an edge with an unsupported end has all its faces there, so whether an unsupported vertex
    # starts an unpaired halfedge (a seed), and every edge between two unsupported vertices (the
    # flap's components), are the same there as in the whole mesh.  The rest is kept as it is.
    cand = np.flatnonzero(faces_touching(faces, out)) if out.any() else np.zeros(0, np.int64)
    cf = faces[cand]
    a, b = _halfedges(cf)
    h1, h2 = _interior_pairs(cf, n_v)
    paired = np.zeros(3 * len(cf), dtype=bool)
    paired[h1] = paired[h2] = True
    boundary = np.zeros(n_v, dtype=bool)
    boundary[a[~paired]] = True
    seed = boundary & out
    if not seed.any():  # no flap (a closed mesh among them: its pieces are closed, none is dropped)
        return _drop_fragments_into(mesh, min_fragment_area, info, _paired(_interior_pairs(faces, n_v), len(faces)))
    # the flap: components of unsupported vertices (over edges between two of them) with a seed
    both = out[a] & out[b]
    _, label = label_components(n_v, a[both], b[both], np.ones(n_v, dtype=bool))
    flap = np.isin(label, np.unique(label[seed])) & out
    kept, new_vertices, _, _, counts = clip_flap(faces, vertices, excess, flap, cand=cand, flap_cand=flap[cf])
    info["faces_removed"], info["faces_clipped"] = counts
    # what the cut held goes before the trimmed mesh's pairs (at 1.9M faces: ~90 MB)
    del cand, cf, a, b, h1, h2, paired, label, flap
    all_vertices = np.concatenate([vertices, new_vertices])
    used = compact_faces_in_place(kept, len(all_vertices))
    trimmed = Mesh(take_rows(all_vertices, np.flatnonzero(used)), kept)
    del all_vertices, used, kept
    # the trimmed mesh's halfedge pairs serve the split and, when it changes nothing, the fragments
    pairs = _interior_pairs(trimmed.faces, trimmed.n_vertices)
    trimmed, n_split = _split_fans(trimmed, pairs)
    info["vertices_split"] = n_split
    if n_split:
        pairs = _interior_pairs(trimmed.faces, trimmed.n_vertices)
    paired = _paired(pairs, trimmed.n_faces)
    del pairs  # before the fragments' arrays
    return _drop_fragments_into(trimmed, min_fragment_area, info, paired)


def clip_flap(faces: np.ndarray, vertices: np.ndarray, excess: np.ndarray, flap: np.ndarray, *, rank=None,
              cand=None, flap_cand=None, with_source: bool = False):
    """The cut of :func:`trim_unsupported` once its flap is known: the faces kept and the new vertices.

    Faces with three flap corners go; a face with one or two is clipped along the line where
    ``excess`` (distance to the data minus the radius), interpolated along its edges, is zero: one
    new vertex per cut edge, shared by the faces on both sides.

    Parameters
    ----------
    faces : (F, 3) int64
    vertices : (V, 3) float64
    excess : (V,) float64
        ``> 0`` where unsupported; exact on the cut edges' ends.
    flap : (V,) bool
        The vertices to cut away (unsupported, every one).
    rank : (V,) int64, optional
        The order the new vertices follow (by their edge's two ends, lower rank first, as ``(rank,
        rank)`` pairs): by default the vertex numbers; a tile of ``recon.jobs.tiles`` gives its
        vertices' global names, so that its new vertices sort as the whole mesh's do.
    cand, flap_cand : optional
        The faces with an unsupported corner and their corners' ``flap`` (what the caller has).
    with_source : bool, default: False
        Also return, per kept face, its source face and its group (0 kept whole, 1 and 2 the two
        triangles of a face with one flap corner, 3 the triangle of a face with two).

    Returns
    -------
    kept : (K, 3) int64
        The faces kept whole, in order, then the clipped faces' pieces (group by group, each in
        face order); new vertex ``i`` is ``V + i``.
    new_vertices : (M, 3) float64
    cut_ends : (M, 2) int64
        Each new vertex's edge, by its two ends, lower rank first.
    source : (K,) int64 and group : (K,) int8, or None (without ``with_source``)
    counts : (faces removed or clipped, faces clipped)
    """
    n_v = len(vertices)
    if cand is None:
        cand = np.flatnonzero(faces_touching(faces, flap)) if flap.any() else np.zeros(0, np.int64)
        flap_cand = flap[faces[cand]]
    n_in = np.zeros(len(faces), dtype=np.int8)  # flap corners of each face (0 to 3)
    n_in[cand] = flap_cand.sum(axis=1)
    kept_whole = n_in == 0
    cut = np.flatnonzero((n_in == 1) | (n_in == 2))
    counts = (int((n_in == 3).sum() + len(cut)), int(len(cut)))
    pieces = []
    new_vertices = np.empty((0, 3))
    cut_ends = np.zeros((0, 2), np.int64)
    groups = []
    if len(cut):
        cf = faces[cut]
        cin = flap[cf]
        # roll each clipped face so that corner 0 is the odd one out: the only flap corner
        # (one in the flap) or the only kept corner (two in the flap); orientation is kept
        odd = np.where(cin.sum(axis=1) == 1, np.argmax(cin, axis=1), np.argmin(cin, axis=1))
        roll = (odd[:, None] + np.arange(3)[None, :]) % 3
        f = np.take_along_axis(cf, roll, axis=1)
        one_out = cin.sum(axis=1) == 1
        # the cut edges are (f0, f1) and (f2, f0), each with its lower-ranked end first; one new
        # vertex per distinct edge, in the order of the (rank, rank) pairs
        pair = np.concatenate([f[:, [0, 1]], f[:, [2, 0]]])
        r = pair.copy() if rank is None else rank[pair]
        swap = r[:, 0] > r[:, 1]
        pair[swap] = pair[swap][:, ::-1]
        r[swap] = r[swap][:, ::-1]
        first, inv = unique_pairs(r[:, 0], r[:, 1])
        lo, hi = pair[first, 0], pair[first, 1]
        cut_ends = np.column_stack([lo, hi])
        p_out = np.where(flap[lo], lo, hi)
        p_in = np.where(flap[lo], hi, lo)
        t = excess[p_out] / (excess[p_out] - excess[p_in])  # excess[p_in] <= 0 < excess[p_out]
        t = np.clip(t, 0.0, 0.99)[:, None]  # never on the kept corner: no zero-length edge
        new_vertices = vertices[p_out] + t * (vertices[p_in] - vertices[p_out])
        x01 = n_v + inv[: len(f)]
        x20 = n_v + inv[len(f):]
        # one flap corner (f0): keep the quad f1 f2 x20 x01 as two triangles
        q = one_out
        pieces.append(np.column_stack([x01[q], f[q, 1], f[q, 2]]))
        pieces.append(np.column_stack([x01[q], f[q, 2], x20[q]]))
        # one kept corner (f0): keep the triangle f0 x01 x20
        r_ = ~one_out
        pieces.append(np.column_stack([f[r_, 0], x01[r_], x20[r_]]))
        if with_source:
            groups = [cut[q], cut[q], cut[r_]]
    # the faces kept whole, then the clipped faces' pieces, in one array (no second copy of the faces)
    whole = np.flatnonzero(kept_whole)
    n_keep = len(whole)
    kept = np.empty((n_keep + sum(len(p) for p in pieces), 3), np.int64)
    # (np.compress and np.take in mode 'raise' would buffer ``out``: a second copy of the faces)
    np.take(faces, whole, axis=0, out=kept[:n_keep], mode="clip")
    at = n_keep
    for p in pieces:
        kept[at:at + len(p)] = p
        at += len(p)
    source = group = None
    if with_source:
        source = np.concatenate([whole] + groups) if groups else whole
        group = np.concatenate([np.zeros(n_keep, np.int8)]
                               + [np.full(len(g), i + 1, np.int8) for i, g in enumerate(groups)])
    return kept, new_vertices, cut_ends, (source, group), counts


def _drop_fragments_into(mesh: Mesh, min_area: float, info: dict, paired) -> tuple[Mesh, dict]:
    mesh, n_pieces, n_faces = _drop_open_pieces(mesh, min_area, paired)
    info.update(fragments_removed=n_pieces, fragment_faces_removed=n_faces)
    return mesh, info


def drop_small_parts(mesh: Mesh, min_share: float) -> tuple[Mesh, int, int]:
    """Remove the connected pieces whose area is below ``min_share`` of the whole mesh's, open or closed.

    For closed reconstructions (hole closing), where the pieces a few stray samples make are
    closed too and :func:`drop_fragments` keeps them.  Returns ``(mesh, pieces removed, faces
    removed)``; the input itself when none goes.
    """
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0 or not min_share > 0:
        return mesh, 0, 0
    face_label = _face_pieces(faces, mesh.n_vertices)
    area = np.bincount(face_label, weights=face_areas(np.asarray(mesh.vertices, dtype=np.float64), faces))
    small = area < float(min_share) * float(area.sum())
    drop = small[face_label]
    if not drop.any():
        return mesh, 0, 0
    return _without_faces(mesh.vertices, faces, drop), int(small.sum()), int(drop.sum())
