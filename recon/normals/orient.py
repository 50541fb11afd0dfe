"""Consistent normal orientation: toward known viewpoints, or by propagation over a neighbour graph.

Without a viewpoint (Hoppe et al. 1992): build the kNN graph, weight each edge ``1 - |n_i . n_j|``
(plus a small distance term so that equal weights on flat parts are broken toward near neighbours),
take its minimum spanning forest (Kruskal's forest over 32-bit weight keys, found in numba by
contracting Boruvka rounds over the edges in spatial order: scipy's ``minimum_spanning_tree`` spends most of its
time in a float64 argsort, and Kruskal's union-find in weight order in cache misses), and walk each tree
breadth first from its first point in Morton order, flipping each child to agree with its parent.  The walk
visits each point once: it cannot loop, whatever the input (flat, coplanar, duplicated).

Then each connected component gets the sign that makes its normals point *out of the volume it
encloses*.  The test: for 26 directions ``d`` (cube faces, edges, corners), the component's point
farthest along ``d`` lies on its convex hull, where a closed surface's outward normal is close to
``d``; the component is flipped when the sum of ``n . d`` over those extreme points is negative.
Unlike ``sum n . (p - centroid)`` this holds for non-convex shapes (the hull points are always
outside-facing); for an open scan it picks the side facing away from the scan's bulk, which is
the scanner's side for the usual convex-ish views, but an open patch has no inside, so pass
viewpoints when the scanner pose is known.
"""

from __future__ import annotations

import numba
import numpy as np

from recon._arrays import neighbour_distances, put_rows, take_rows, unit_rows
from recon.errors import InvalidInputError, ResourceLimitError
from recon.normals import _kernels
from recon.normals.estimate import _as_points, check_neighbors, knn, spatial_order

# cube faces, edges and corners, normalised: the directions of the outward test
_DIRS = np.array([(x, y, z) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1) if (x, y, z) != (0, 0, 0)],
                 dtype=np.float64)
_DIRS /= np.linalg.norm(_DIRS, axis=1, keepdims=True)

_DIST_WEIGHT = 1e-3  # weight of the (distance / median distance) tie-breaker against 1 - |cos|


def _unit_normals(normals, n, who):
    """Unit copies of ``normals`` (N, 3), refused when one is zero or not finite."""
    nrm = np.asarray(normals, dtype=np.float64)
    if nrm.shape != (n, 3):
        raise InvalidInputError(f"{who}: normals must be ({n}, 3) like points, got {nrm.shape}")
    out, length = unit_rows(nrm)  # np.linalg.norm's lengths and the division, bit for bit, in one pass
    bad = ~(np.isfinite(length) & (length > 1e-12))
    if bad.any():
        raise InvalidInputError(
            f"{who}: {int(bad.sum())} normals are zero or non-finite (first: row {int(np.argmax(bad))}); "
            f"fill them with recon.normals.estimate.complete_normals"
        )
    return out


#: |cos| of the angle between a normal and its view direction below which the viewpoint's sign is not
#: trusted (about 78.5 degrees off the view): the normal takes its confident neighbours' sign instead
GRAZING_COS = 0.2
_GRAZING_LAYERS = 8  # neighbour layers the confident signs spread into a grazing strip (then left as seen)


def _conflicts(normals, nbr) -> int:
    """Undirected kNN edges whose normals disagree (dot < 0)."""
    return int(_kernels.count_conflicts(normals, nbr))


def orient_normals(points, normals, *, k: int = 16, viewpoints=None, view_directions=None, neighbors=None,
                   morton=None, return_components: bool = False):
    """Orient normals consistently.

    Parameters
    ----------
    points : (N, 3) float64
    normals : (N, 3) float
        Unoriented normals, nonzero and finite (any length; they are normalised).
    k : int, default: 16
        Neighbours per point of the propagation graph (also used for ``conflicting_edges``).
    viewpoints : (3,) or (N, 3) float, optional
        Sensor positions: each normal is flipped so that ``n . (vp - p) >= 0``, except at
        grazing angles (``|cos| < GRAZING_COS`` to the view), where the sign is a coin toss:
        those take the sign of the sum of their already oriented kNN neighbours, layer by layer
        from the confident ones (up to 8 layers; farther ones keep the viewpoint's sign).
    view_directions : (N, 3) float, optional
        Unit vectors from the surface toward the sensor: flipped so that ``n . d >= 0``.
        Used when ``viewpoints`` is None.
    neighbors : (N, k + 1) int, optional
        ``knn(points, k)`` when the caller has it (``estimate_normals(...,
        return_neighbors=True)``); the result is the same, the search is saved.
    morton : (order, sorted_neighbors), optional
        What ``estimate_normals(points, k=k, return_morton=True)`` gives (without a ``frame``): the
        points' Morton order and their kNN in it.  The propagation works in that order; given, it
        is not sorted again (the same result).
    return_components : bool, default: False
        Also return the kNN graph's connected components as the propagation found them:
        ``(count, labels)``, labels in the propagation's Morton order (``morton``'s when given),
        numbered by each component's first point there (what
        ``recon._unionfind.label_knn_components`` gives on the sorted kNN); None for the
        viewpoint methods.

    Returns
    -------
    normals : (N, 3) float64
        Unit length.
    info : dict
        ``method`` ("viewpoint" | "view_direction" | "mst"), ``components`` (connected parts of
        the kNN graph; 1 for the viewpoint methods), ``flips`` (normals whose sign changed versus
        the input), ``conflicting_edges`` (undirected kNN edges with ``n_i . n_j < 0`` after
        orientation), ``component_flips`` (components whose propagated sign the outward test
        reversed; mst only), ``grazing`` and ``grazing_resigned`` (normals seen at a grazing
        angle, and those of them whose sign their neighbours reversed; viewpoint methods only).
    """
    pts = _as_points(points, k, "orient_normals")
    n = len(pts)
    nrm = _unit_normals(normals, n, "orient_normals")
    if neighbors is not None:
        neighbors = check_neighbors(neighbors, n, k + 1, name="orient_normals: neighbors")
    info: dict = {}
    if viewpoints is not None or view_directions is not None:
        nbr = knn(pts, k) if neighbors is None else neighbors  # only for conflicting_edges
        if viewpoints is not None:
            vp = np.asarray(viewpoints, dtype=np.float64)
            if vp.shape not in ((3,), (n, 3)):
                raise InvalidInputError(f"orient_normals: viewpoints must be (3,) or ({n}, 3), got {vp.shape}")
            toward = vp - pts
            info["method"] = "viewpoint"
        else:
            toward = np.asarray(view_directions, dtype=np.float64)
            if toward.shape != (n, 3):
                raise InvalidInputError(f"orient_normals: view_directions must be ({n}, 3), got {toward.shape}")
            info["method"] = "view_direction"
        if not np.isfinite(toward).all():
            raise InvalidInputError(f"orient_normals: {info['method']}s contain NaN or infinite values")
        dot = np.einsum("ij,ij->i", nrm, toward)
        flip = dot < 0
        out = np.where(flip[:, None], -nrm, nrm)
        # At grazing angles the sign test is a coin toss (noise tips a normal across the
        # perpendicular): such normals take the sign of their confidently oriented neighbours.
        cos = np.abs(dot) / np.maximum(np.linalg.norm(toward, axis=1), 1e-300)
        # Layer by layer from the confident ones inward, so a wide grazing strip is reached too.
        trusted = cos >= GRAZING_COS
        pending = np.flatnonzero(~trusted)
        info["grazing"] = int(len(pending))
        n_resigned = 0
        for _ in range(_GRAZING_LAYERS):
            nb = nbr[pending, 1:]
            reached = trusted[nb].any(axis=1)
            if not reached.any():
                break
            now, nb = pending[reached], nb[reached]
            ref = np.where(trusted[nb][..., None], out[nb], 0.0).sum(axis=1)
            resign = now[np.einsum("ij,ij->i", out[now], ref) < 0]
            out[resign] *= -1
            flip[resign] = ~flip[resign]
            n_resigned += len(resign)
            trusted[now] = True
            pending = pending[~reached]
        info["grazing_resigned"] = int(n_resigned)
        info.update(components=1, flips=int(flip.sum()), conflicting_edges=_conflicts(out, nbr))
        return (out, info, None) if return_components else (out, info)

    # Hoppe's minimum spanning tree over the kNN graph, worked in Morton order for locality
    if morton is not None:
        order, nbr = morton
        if np.shape(order) != (n,) or np.shape(nbr) != (n, k + 1):
            raise InvalidInputError(f"orient_normals: morton must be ((N,), (N, k + 1)) arrays for N = {n}, "
                                    f"k = {k}; got {np.shape(order)} and {np.shape(nbr)}")
        pts, nrm = take_rows(pts, order), take_rows(nrm, order)
    else:
        order = spatial_order(pts)
        pts, nrm = take_rows(pts, order), take_rows(nrm, order)
        if neighbors is None:
            nbr = knn(pts, k)
        else:  # the same rows in Morton order, as knn(pts[order]) would give them
            rank = np.empty(n, dtype=np.int32)
            rank[order] = np.arange(n, dtype=np.int32)
            nbr = rank[neighbors[order]]
    out, minfo, components = orient_on_graph(pts, nrm, *mst_graph(pts, nrm, nbr), return_components=True)
    info.update(minfo)
    out = put_rows(out, order)
    return (out, info, components) if return_components else (out, info)


def orient_sorted(points, normals, nbr):
    """Hoppe's propagation on points already in Morton order (what :func:`orient_normals` does
    after sorting them): ``points`` (N, 3) float64, ``normals`` (N, 3) unit float64, ``nbr``
    (N, k + 1) int32, each point's kNN (itself first) as row numbers of that order.  Returns the
    oriented normals (in that order) and the info's ``method``, ``components``,
    ``component_flips``, ``flips`` and ``conflicting_edges``; ``normals`` are oriented in place.
    A caller that fills these rows itself (the tiled run, :mod:`recon.jobs.tiles`) calls the two
    halves, :func:`mst_graph` and :func:`orient_on_graph`, and drops ``nbr`` between them."""
    return orient_on_graph(points, normals, *mst_graph(points, normals, nbr))


def mst_graph(points, normals, nbr):
    """The propagation's graph: the undirected kNN edges (CSR ``indptr``, ``indices``) and their
    32-bit weight keys, the distance term scaled by the median distance to the first neighbour."""
    n = len(points)
    med = float(np.median(neighbour_distances(points, nbr, 1)))
    med = med if med > 0 else 1.0
    indptr, indices, keys = _kernels.knn_graph_keys(points, normals, nbr, _DIST_WEIGHT / med)
    if max(n, len(indices)) >= 2**31:  # the forest holds rows and edge numbers as int32
        raise ResourceLimitError(f"orient_normals: {n} points with {len(indices)} kNN edges; at most 2**31 - 1 "
                                 "of each can be oriented by propagation (give viewpoints, or use --tiles)")
    return indptr, indices, keys


def orient_on_graph(points, normals, indptr, indices, keys, *, return_components: bool = False):
    """:func:`orient_sorted` on the graph :func:`mst_graph` built: the spanning forest, the walk,
    the outward test.  ``normals`` (float64, C order) are oriented in place and returned (no copy:
    0.1 GiB less at 4M points); with ``return_components`` also the graph's components, ``(count,
    labels)`` numbered by first point (the walk's roots)."""
    n = len(points)
    out = normals
    if out.dtype != np.float64 or not out.flags.c_contiguous or not out.flags.writeable:
        raise InvalidInputError("orient_on_graph: normals must be a writeable C-ordered float64 array")
    # a row is flipped exactly when its first component's sign bit is (the walk and the outward
    # test negate whole rows, and negation flips the sign bit of every float, 0.0 included)
    before = np.signbit(out[:, 0])
    # parallel scans of the edges, each with its own table of 8 bytes a point (at most 4)
    tree_ptr, tree_idx = _kernels.kruskal_forest_keys(n, indptr, indices, keys, min(4, numba.get_num_threads()))
    label, ncomp = _kernels.propagate_signs(out, tree_ptr, tree_idx)
    del tree_ptr, tree_idx
    votes = _kernels.extreme_votes(points, out, label, ncomp, _DIRS)
    comp_flip = votes < 0
    out[comp_flip[label]] *= -1
    flips = int(np.count_nonzero(np.signbit(out[:, 0]) != before))
    info = dict(method="mst", components=int(ncomp), component_flips=int(comp_flip.sum()), flips=flips,
                conflicting_edges=int(_kernels.count_conflicts_csr(out, indptr, indices)))
    return (out, info, (int(ncomp), label)) if return_components else (out, info)


def forest_candidates(indptr, indices, keys, mine, chunks: int = 1) -> np.ndarray:
    """The edges of one part of a graph that can be in the whole graph's minimum spanning forest
    (:func:`recon.normals._kernels.kruskal_forest_keys`' strict order: key, then edge number).

    ``mine`` (n,) bool marks the part's points; only the edges stored in their rows are looked at.
    An edge between two of them that is not in the forest of such edges is the heaviest of a cycle
    among them, so of none of the whole graph's forest either; the others are candidates, and so is
    every edge to a point outside the part.  The whole graph's forest is the forest of every part's
    candidates, taken in the same order (how the tiled run orients a cloud no process holds whole).
    Returns the candidates' edge numbers, ascending (int64)."""
    from recon.normals import _kernels as nk

    n = len(indptr) - 1
    ptr, in_idx, in_key, inner, outer = nk.split_part_edges(
        np.ascontiguousarray(indptr, dtype=np.int64), np.ascontiguousarray(indices), np.ascontiguousarray(keys),
        np.ascontiguousarray(mine, dtype=np.bool_))
    chosen = nk.forest_edges(n, ptr, in_idx, in_key, chunks)
    del in_idx, in_key
    return np.sort(np.concatenate([inner[chosen], outer]))


#: share of the kNN edges whose normals disagree above which given normals count as inconsistent
#: (not oriented at all) and are oriented anew; a clean oriented scan has well under 1%
INCONSISTENT_SHARE = 0.1


def check_outward(points, normals, *, k: int = 16, neighbors=None):
    """Check normals that came oriented (from a file): flip the parts that point inward.

    The same outward test as :func:`orient_normals` applies to each connected part of the kNN
    graph (the extreme points along 26 directions vote): a part whose normals point into the
    volume it encloses is flipped whole.  Normals that disagree on more than
    ``INCONSISTENT_SHARE`` of the kNN edges are not an orientation to keep: they are oriented
    anew by propagation (``orient_normals``, "mst").

    Parameters
    ----------
    points : (N, 3) float64
    normals : (N, 3) float
        Nonzero and finite (normalised here).
    k : int, default: 16
    neighbors : (N, k + 1) int, optional
        ``knn(points, k)`` when the caller has it.

    Returns
    -------
    normals : (N, 3) float64
        Unit length.
    info : dict
        ``file_normals_flipped`` (bool: some part pointed inward and was flipped),
        ``file_normals_flipped_points``, ``file_normals_components`` (parts of the kNN graph)
        and ``file_normals_components_flipped``, ``file_normals_conflicting_share`` (kNN edges
        disagreeing as given, counted once each, over ``N * k``), ``file_normals_reoriented`` (bool: inconsistent, oriented anew;
        then ``orient_normals``' info keys too).
    """
    from recon._unionfind import label_knn_components

    pts = _as_points(points, k, "check_outward")
    n = len(pts)
    nrm = _unit_normals(normals, n, "check_outward")
    nbr = knn(pts, k) if neighbors is None else check_neighbors(neighbors, n, k + 1, name="check_outward: neighbors")
    n_edges = max(1, n * k)
    share = _conflicts(nrm, nbr) / n_edges
    info: dict = {"file_normals_conflicting_share": float(share)}
    if share > INCONSISTENT_SHARE:
        out, oinfo = orient_normals(pts, nrm, k=k, neighbors=nbr)
        info.update(oinfo)
        info.update(file_normals_reoriented=True, file_normals_flipped=False, file_normals_flipped_points=0)
        return out, info
    ncomp, label = label_knn_components(np.ascontiguousarray(nbr))
    votes = _kernels.extreme_votes(pts, nrm, label, int(ncomp), _DIRS)
    comp_flip = votes < 0
    flip = comp_flip[label]
    out = np.where(flip[:, None], -nrm, nrm)
    info.update(file_normals_reoriented=False, file_normals_flipped=bool(flip.any()),
                file_normals_flipped_points=int(flip.sum()), file_normals_components=int(ncomp),
                file_normals_components_flipped=int(comp_flip.sum()))
    return out, info
