"""The trim of a tiled run, tile by tile: :func:`recon.mesh.trim.trim_unsupported` on the stitched
mesh, bit for bit, without the untrimmed mesh stitched anywhere (this process unites the tiles'
parts and stitches the trimmed pieces; the tiles cut them).

The trim's decisions are global: the flap is the components of unsupported vertices (joined by
edges between two of them) that hold a *seed*, an unsupported vertex starting a boundary
halfedge; the fragments are the open vertex-connected pieces of the cut mesh smaller than an
area.  Each is made here from per-tile parts united across tile faces by the vertices' global
names (``recon.jobs.tiles._global_vertices``):

1. :func:`trim_prep` (in each tile's extract task): the tile's unsupported components, its
   seeds, and the halfedges whose two ends a neighbouring tile may hold too (*border*
   halfedges: an edge with an end no other tile has cannot be used there);
2. :func:`tile_flaps` (this process): the border halfedges paired across tiles (an edge counts
   as interior when exactly two halfedges of all the tiles lie on it, in opposite directions),
   the seeds they add, the components united by shared vertices: each tile's flap labels;
3. :func:`trim_tile` (a task per tile): the cut (:func:`recon.mesh.trim.clip_flap`, its new
   vertices named by their edge's two global names) and the cut tile's pieces with their areas;
4. :func:`stitch_trimmed` (this process): the pieces united across tiles, the small open ones
   dropped, the tiles' faces in the whole mesh's order (kept whole by cell, then the clipped
   faces' pieces by cell), the vertices in its order (the old ones by name, then the new ones
   by their edges' names).

The whole mesh's trim also splits vertices whose faces form several fans, which a manifold
input never needs (every kept vertex keeps all its faces, in part).  So the tiles' parts serve
only when the stitched mesh is an oriented manifold (every edge with one halfedge or two
opposite ones, every vertex with one fan of faces: checked here across tiles), and when every
fragment's area is clearly above or below the limit (a piece's area summed in another order
could round across it); otherwise :func:`tile_flaps` or :func:`stitch_trimmed` returns None and
the caller trims the stitched mesh as the untiled run does.
"""

from __future__ import annotations

import numpy as np

from recon._arrays import argsort_stable, take_rows, unique_pairs
from recon._unionfind import label_components
from recon.mesh._kernels import compact_faces_in_place, face_areas, label_corner_fans, label_face_pieces
from recon.mesh.trim import _halfedge_dtype, _interior_pairs, clip_flap


BIG_MARGIN = 1e-6
"""A tile's piece with an area past ``min_area * (1 + BIG_MARGIN)`` is too big to be a fragment,
whatever it joins and whatever order its area is summed in (the rounding is ~F * 1e-16 of it)."""


def shared_vertices(keys: np.ndarray, shape, p0, c1) -> np.ndarray:
    """(V,) bool: the tile's vertices another tile may hold too, from their global names.

    A vertex lies on a grid edge (its name: ``(((i * ny + j) * 3 + axis) * nz + k) * 2 + copy``); the
    cells around that edge are the four beside it across the two other axes; it is shared when one
    of them exists in the grid and lies outside the tile's cells ``[p0, c1)``.
    """
    ny, nz = int(shape[1]), int(shape[2])
    k = np.asarray(keys, dtype=np.int64) // 2
    g2 = k % nz
    k = k // nz
    axis = k % 3
    k = k // 3
    g = (k // ny, k % ny, g2)
    out = np.zeros(len(keys), dtype=bool)
    for b in range(3):
        below = (g[b] >= 1) & (g[b] - 1 < int(p0[b]))  # cell g - 1 exists and is not the tile's
        above = (g[b] <= int(shape[b]) - 2) & (g[b] >= int(c1[b]))  # cell g exists and is not
        out |= (axis != b) & (below | above)
    return out


def _next(h):
    return h - h % 3 + (h % 3 + 1) % 3


def _pairs_of(mask_of_corners):
    """The halfedges ``3 f + i`` (corner i -> i + 1 of face f) whose two corners are both marked, from a
    (F, 3) bool array of the corners."""
    return np.flatnonzero((mask_of_corners & np.roll(mask_of_corners, -1, axis=1)).reshape(-1))


def _out_labels(faces, n_v, out):
    """The unsupported vertices' components over edges between two of them (-1 elsewhere), as
    :func:`recon.mesh.trim.trim_unsupported` joins them."""
    both = _pairs_of(out[faces])
    flat = faces.reshape(-1)
    return label_components(n_v, flat[both], flat[_next(both)], out)


def trim_prep(faces: np.ndarray, keys: np.ndarray, excess: np.ndarray, shared: np.ndarray) -> dict:
    """A tile's part of the trim's global decisions (step 1 of the module docstring).

    Returns arrays: ``n_labels``; ``seeded`` (labels of components holding a seed found here: an
    unsupported vertex starting a halfedge that no face here pairs and no other tile can);
    ``bh_a``, ``bh_b`` (the border halfedges' ends, by name), ``bh_fa``, ``bh_fb`` (the fans of
    their two corners), ``bh_label`` (their first end's component, -1 when supported); ``sv_key``,
    ``sv_fan`` (each fan of a shared vertex); ``so_key``, ``so_label`` (each unsupported shared
    vertex's component); ``ok`` (no edge here used other than once or twice oppositely, no vertex of
    this tile alone with two fans).
    """
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    n_v = len(keys)
    out = np.asarray(excess) > 0
    a = faces.reshape(-1)
    border = np.zeros(3 * len(faces), dtype=bool)
    border[_pairs_of(shared[faces])] = True
    h1, h2 = _interior_pairs(faces, n_v)
    paired = np.zeros(3 * len(faces), dtype=bool)
    paired[h1] = paired[h2] = True
    n_labels, label = _out_labels(faces, n_v, out)
    loose = ~paired & ~border  # boundary halfedges, final here
    seeded = np.unique(label[a[loose & out[a]]])
    # an edge of this tile alone used once or twice oppositely: the loose halfedges on one edge
    lh = np.flatnonzero(loose)
    lo, hi = np.minimum(a[lh], a[_next(lh)]), np.maximum(a[lh], a[_next(lh)])
    ek = np.sort(lo * np.int64(n_v) + hi)
    ok = not bool(np.any(ek[1:] == ek[:-1]))
    n_fans, fan = label_corner_fans(h1, h2, np.arange(3 * len(faces), dtype=_halfedge_dtype(len(faces))))
    fan = np.asarray(fan, dtype=np.int64)
    alone = ~shared[a]
    if ok and alone.any():  # one fan a vertex: as many distinct fans as distinct vertices
        fans = np.zeros(int(n_fans), dtype=bool)
        fans[fan[alone]] = True
        verts = np.zeros(n_v, dtype=bool)
        verts[a[alone]] = True
        ok = int(np.count_nonzero(fans)) == int(np.count_nonzero(verts))
    sc = np.flatnonzero(~alone)
    sk, sf = keys[a[sc]], fan[sc]
    order, starts = _runs(sk, sf)  # each (shared vertex, fan) once
    sk, sf = sk[order[starts]], sf[order[starts]]
    bh = np.flatnonzero(border)
    so = np.flatnonzero(shared & out & (label >= 0))
    return {"n_labels": np.int64(n_labels), "seeded": seeded.astype(np.int64),
            "bh_a": keys[a[bh]], "bh_b": keys[a[_next(bh)]], "bh_fa": fan[bh], "bh_fb": fan[_next(bh)],
            "bh_label": label[a[bh]].astype(np.int64), "sv_key": sk, "sv_fan": sf,
            "so_key": keys[so], "so_label": label[so].astype(np.int64), "ok": np.bool_(ok)}


def no_prep() -> dict:
    """The :func:`trim_prep` of a tile without faces."""
    e = np.zeros(0, np.int64)
    return {"n_labels": np.int64(0), "seeded": e, "bh_a": e, "bh_b": e, "bh_fa": e, "bh_fb": e, "bh_label": e,
            "sv_key": e, "sv_fan": e, "so_key": e, "so_label": e, "ok": np.bool_(True)}


def _components(n: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Labels of the graph on ``n`` nodes with edges ``(i, j)``."""
    return label_components(int(n), np.asarray(i, np.int64), np.asarray(j, np.int64), np.ones(int(n), bool))[1]


def _runs(*cols):
    """The order sorting rows by ``cols`` (the first most significant) and the start of each run of
    equal rows in it."""
    order = np.lexsort(cols[::-1])
    s = [c[order] for c in cols]
    new = np.ones(len(order), dtype=bool)
    if len(order):
        new[1:] = np.any([x[1:] != x[:-1] for x in s], axis=0)
    return order, np.flatnonzero(new)


def _joined(tiles: list):
    """``(cat, tile_of)``: ``cat(k)`` the tiles' arrays ``k`` end to end, ``tile_of(k)`` the tile of
    each of their rows."""
    def cat(k):
        return np.concatenate([np.asarray(p[k]) for p in tiles]) if tiles else np.zeros(0, np.int64)

    def tile_of(k):
        return np.repeat(np.arange(len(tiles)), [len(p[k]) for p in tiles])

    return cat, tile_of


def _same_run_links(order, starts):
    """The rows to join so that each run of equal rows (:func:`_runs`) is one component: every row of a
    run after its first, with the row before it, as ``(i, j)``."""
    same = np.ones(len(order), dtype=bool)
    same[starts] = False
    nxt = np.flatnonzero(same)
    return order[nxt - 1], order[nxt]


def _pair_border(a1, a2, b1, b2):
    """Pair the border halfedges of all tiles by their ends' names ``(a1, a2) -> (b1, b2)``:
    ``(x, y, unpaired, bad)``: the pairs (indices), the halfedges on no pair, and whether an edge
    holds more than two halfedges or two in one direction."""
    swap = (a1 > b1) | ((a1 == b1) & (a2 > b2))
    l1, l2 = np.where(swap, b1, a1), np.where(swap, b2, a2)
    u1, u2 = np.where(swap, a1, b1), np.where(swap, a2, b2)
    order, starts = _runs(l1, l2, u1, u2)
    size = np.diff(np.r_[starts, len(order)])
    two = starts[size == 2]
    x, y = order[two], order[two + 1]
    opposite = swap[x] != swap[y]
    bad = bool(np.any(size > 2) or not opposite.all())
    single = np.ones(len(order), dtype=bool)
    single[x[opposite]] = single[y[opposite]] = False
    return x[opposite], y[opposite], np.flatnonzero(single), bad


def tile_flaps(preps: list) -> list | None:
    """Each tile's flap labels from the tiles' :func:`trim_prep` (step 2), or None where the stitched
    mesh is not an oriented manifold (then the whole mesh's trim decides, splitting fans)."""
    n_t = len(preps)
    cat, tile_of = _joined(preps)
    bt = tile_of("bh_a")
    bh_a, bh_b, bh_label = cat("bh_a"), cat("bh_b"), cat("bh_label")
    z = np.full(len(bh_a), -1, np.int64)
    x, y, single, bad = _pair_border(bh_a, z, bh_b, z)
    # the components of unsupported vertices: (tile, label) nodes joined by the vertices they share
    n_lab = np.array([int(p["n_labels"]) for p in preps], np.int64)
    off = np.r_[0, np.cumsum(n_lab)]
    so_t = tile_of("so_key")
    so_key, so_node = cat("so_key"), off[so_t] + cat("so_label")
    i, j = _same_run_links(*_runs(so_key))
    label = _components(int(off[-1]), so_node[i], so_node[j])
    seeds = np.concatenate([off[t] + np.asarray(p["seeded"], np.int64) for t, p in enumerate(preps)]
                           + [off[bt[single]][bh_label[single] >= 0] + bh_label[single][bh_label[single] >= 0]])
    if len(seeds) == 0:
        return [np.zeros(0, np.int64) for _ in preps]  # no flap: nothing is cut, no fan is split
    if bad or not all(bool(p["ok"]) for p in preps):
        return None
    # one fan a shared vertex: the tiles' fans of it joined across the pairs between two tiles
    sv_t = tile_of("sv_key")
    sv_key, sv_fan = cat("sv_key"), cat("sv_fan")
    node, inv = np.unique(np.column_stack([sv_t, sv_fan]), axis=0, return_inverse=True)
    inv = inv.reshape(-1)

    def fan_node(t, f):
        return np.searchsorted(node[:, 0] * (int(node[:, 1].max(initial=0)) + 1) + node[:, 1],
                               t * (int(node[:, 1].max(initial=0)) + 1) + f)

    fa, fb = cat("bh_fa"), cat("bh_fb")
    cross = bt[x] != bt[y]
    xs, ys = x[cross], y[cross]
    i = np.concatenate([fan_node(bt[xs], fa[xs]), fan_node(bt[xs], fb[xs])])
    j = np.concatenate([fan_node(bt[ys], fb[ys]), fan_node(bt[ys], fa[ys])])
    root = _components(len(node), i, j)[inv]
    o, st = _runs(sv_key)
    r = root[o]
    lo_r = np.minimum.reduceat(r, st) if len(r) else r
    hi_r = np.maximum.reduceat(r, st) if len(r) else r
    if np.any(lo_r != hi_r):
        return None
    flap = np.zeros(int(off[-1]), dtype=bool)
    flap[np.isin(label, np.unique(label[seeds]))] = True
    return [np.flatnonzero(flap[off[t]:off[t + 1]]) for t in range(n_t)]


def trim_tile(verts, faces, keys, excess, shared, cells, flap_labels, n_cells: int, min_area: float) -> dict:
    """Step 3: the tile's faces cut by its flap, named for the stitch, with its pieces for the
    fragments.

    Returns the cut tile: ``verts`` (used ones), ``k1``, ``k2`` (their names: an old vertex's
    global name and -1, a new one's edge's two names, lower first), ``faces`` (into ``verts``),
    ``order`` (each face's place key: its group times ``n_cells`` plus its source face's cell),
    ``removed``, ``clipped``; with ``min_area > 0`` also ``piece`` (each face's piece), the pieces'
    ``area``, ``n_faces`` and ``open`` (a boundary halfedge here), and the border halfedges' ends
    ``ba1``, ``ba2``, ``bb1``, ``bb2`` and pieces ``bpiece``, and the shared vertices' ``s1``, ``s2``,
    ``spiece``.
    """
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    verts = np.ascontiguousarray(verts, dtype=np.float64)
    n_v = len(verts)
    out = np.asarray(excess) > 0
    _, label = _out_labels(faces, n_v, out)
    flap = out & np.isin(label, np.asarray(flap_labels, np.int64))
    kept, new_v, ends, (src, group), (removed, clipped) = clip_flap(faces, verts, excess, flap, rank=keys,
                                                                    with_source=True)
    k1 = np.concatenate([keys, keys[ends[:, 0]]])
    k2 = np.concatenate([np.full(n_v, -1, np.int64), keys[ends[:, 1]]])
    sh = np.concatenate([shared, shared[ends[:, 0]] & shared[ends[:, 1]]])
    used = compact_faces_in_place(kept, n_v + len(new_v))
    rows = np.flatnonzero(used)
    pos = np.concatenate([take_rows(verts, rows[rows < n_v]), np.ascontiguousarray(new_v)[used[n_v:]]])
    k1, k2, sh = k1[rows], k2[rows], sh[rows]
    res = {"verts": pos, "k1": k1, "k2": k2, "faces": kept.astype(np.int32 if len(rows) < 2**31 else np.int64),
           "order": group.astype(np.int64) * np.int64(n_cells) + np.asarray(cells, np.int64)[src],
           "removed": np.int64(removed), "clipped": np.int64(clipped)}
    if not min_area > 0:
        return res
    n_p, vlab = label_face_pieces(kept, len(rows))
    piece = vlab[kept[:, 0]] if len(kept) else np.zeros(0, np.int64)
    area = np.bincount(piece, weights=face_areas(pos, kept), minlength=n_p)
    border = np.zeros(3 * len(kept), dtype=bool)
    border[_pairs_of(sh[kept])] = True
    # whether a piece has a boundary here matters only where its whole (with the other tiles'
    # pieces it joins) can be small: not for a piece already past the limit here, whose faces
    # (the main surface's) need no pairing; an edge's faces are all in one piece
    small = area < min_area * (1.0 + BIG_MARGIN)
    fs = np.flatnonzero(small[piece])
    is_open = np.zeros(n_p, dtype=bool)
    if len(fs):
        sub = take_rows(kept, fs)
        h1, h2 = _interior_pairs(sub, len(rows))
        loose = ~border.reshape(-1, 3)[fs].reshape(-1)
        loose[h1] = loose[h2] = False
        is_open[piece[fs[np.flatnonzero(loose) // 3]]] = True
        del sub, loose, h1, h2
    bh = np.flatnonzero(border)
    a, b = kept.reshape(-1)[bh], kept.reshape(-1)[_next(bh)]
    sv = np.flatnonzero(sh)
    res.update(piece=piece, area=area, n_faces=np.bincount(piece, minlength=n_p), open=is_open,
               ba1=k1[a], ba2=k2[a], bb1=k1[b], bb2=k2[b], bpiece=piece[bh // 3],
               s1=k1[sv], s2=k2[sv], spiece=vlab[sv])
    return res


def stitch_trimmed(parts: list, min_area: float):
    """Step 4: ``(vertices, faces, n_fragments, n_fragment_faces)`` of the trimmed whole mesh from the
    tiles' :func:`trim_tile`, or None where a fragment's area is too near ``min_area`` to decide
    from sums in another order than the whole mesh's."""
    n_t = len(parts)
    drop = [None] * n_t
    n_frag = n_frag_faces = 0
    if min_area > 0:
        n_p = np.array([len(p["area"]) for p in parts], np.int64)
        off = np.r_[0, np.cumsum(n_p)]
        cat, tile_of = _joined(parts)
        s_node = off[tile_of("s1")] + cat("spiece")
        i, j = _same_run_links(*_runs(cat("s1"), cat("s2")))
        b_node = off[tile_of("ba1")] + cat("bpiece")
        x, y, single, _ = _pair_border(cat("ba1"), cat("ba2"), cat("bb1"), cat("bb2"))
        label = _components(int(off[-1]), s_node[i], s_node[j])
        n_lab = int(label.max()) + 1 if len(label) else 0
        is_open = np.zeros(n_lab, dtype=bool)
        is_open[label[np.flatnonzero(cat("open"))]] = True
        is_open[label[b_node[single]]] = True
        area = np.bincount(label, weights=cat("area"), minlength=n_lab)
        nf = np.bincount(label, weights=cat("n_faces"), minlength=n_lab)
        # summed in another order than the whole mesh's, each area is within nf * eps of its sum there
        near = np.abs(area - min_area) <= 4.0 * np.finfo(np.float64).eps * nf * np.maximum(area, min_area)
        if np.any(is_open & near):
            return None
        small = is_open & (area < min_area)
        n_frag, n_frag_faces = int(small.sum()), int(nf[small].sum())
        drop = [small[label[off[t]:off[t + 1]]][np.asarray(p["piece"])] for t, p in enumerate(parts)]
    k1 = np.concatenate([p["k1"] for p in parts])
    k2 = np.concatenate([p["k2"] for p in parts])
    gid = np.empty(len(k1), np.int64)
    firsts = []
    at = 0
    for rows in (np.flatnonzero(k2 < 0), np.flatnonzero(k2 >= 0)):  # the old vertices by name, then the new
        first, inv = unique_pairs(k1[rows], k2[rows])
        gid[rows] = at + inv
        firsts.append(rows[first])
        at += len(first)
    del k1, k2
    pos = np.concatenate([p["verts"] for p in parts])
    v = np.ascontiguousarray(pos[np.concatenate(firsts)])
    if len(pos) and not np.array_equal(pos.view(np.uint64), v[gid].view(np.uint64)):  # pragma: no cover
        raise RuntimeError("tiles disagree on a shared vertex of the trimmed mesh")
    del pos
    vb = np.r_[0, np.cumsum([len(p["k1"]) for p in parts])]
    faces, keys = [], []
    for t, p in enumerate(parts):
        f = np.ascontiguousarray(p["faces"])
        o = np.asarray(p["order"])
        if drop[t] is not None and drop[t].any():
            keep = np.flatnonzero(~drop[t])
            f, o = take_rows(f, keep), o[keep]
        faces.append(gid[vb[t] + f.astype(np.int64)])
        keys.append(o)
    faces = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    faces = take_rows(faces, argsort_stable(np.concatenate(keys)))
    used = compact_faces_in_place(faces, len(v))
    return take_rows(v, np.flatnonzero(used)), faces, n_frag, n_frag_faces
