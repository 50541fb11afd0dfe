"""Unoriented normals by PCA over the k nearest neighbours.

For each point, the neighbourhood is the point itself and its ``k`` nearest other points (so
``k + 1`` points; Open3D's ``KDTreeSearchParamKNN(k + 1)`` is the same neighbourhood).  The normal
is the eigenvector of the smallest eigenvalue of the neighbourhood's covariance, found by a closed
form symmetric 3x3 solver in a numba kernel (`_kernels.pca_normals`), on the points in Morton
order for memory locality.  The exact kNN (`knn`) is a numba search over the cells of one Morton
level, each cell a run of the sorted points (`_kernels.grid_knn`): 1.5-1.8x faster than scipy's
cKDTree on the same cores (bunny scans, 100k-360k points).  cKDTree answers only the points the
grid cannot settle (isolated ones).
"""

from __future__ import annotations

import numba
import numpy as np

from recon._arrays import argsort_stable, bounds, nonfinite_rows, put_rows, take_rows
from recon.errors import InvalidInputError
from recon.normals import _kernels

CHUNK = 1 << 20  # points per cKDTree query or remap: bounds the (chunk, k+1) int64/float64 scratch
CELL_POINTS = 12.0  # aimed-at points per occupied cell of the kNN grid (measured best between 7 and 27)
MAX_RING = 2  # the kNN grid searches at most the 5x5x5 cells around a point's cell before cKDTree
BRUTE_PAIRS = 1 << 26  # the unsettled rows times the points below which they are scanned, not treed
MAX_CELL_POINTS = 4096  # more points in one cell (coincident piles): cKDTree instead of the grid


def _as_points(points, k: int, who: str) -> np.ndarray:
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InvalidInputError(f"{who}: points must be (N, 3), got shape {pts.shape}")
    if not isinstance(k, (int, np.integer)) or k < 2:
        raise InvalidInputError(f"{who}: k must be an integer >= 2, got {k!r}")
    if pts.shape[0] < k + 1:
        raise InvalidInputError(f"{who}: need at least k + 1 = {k + 1} points, got {pts.shape[0]}")
    n_bad, first = nonfinite_rows(pts)
    if n_bad:
        raise InvalidInputError(
            f"{who}: {n_bad} of {len(pts)} points are NaN or infinite (first: row {first}); "
            f"drop them first (recon.clean_points)"
        )
    return pts


def _check_not_degenerate(pts: np.ndarray, who: str) -> None:
    """Refuse clouds whose points all lie on one line (or one point): no normal is defined."""
    c = pts[:: max(1, len(pts) // 100_000)] - pts.mean(axis=0)  # (the full array is not copied)
    s = np.linalg.svd(c, compute_uv=False)
    if s[0] == 0 or s[1] <= 1e-9 * s[0]:
        what = "identical" if s[0] == 0 else "collinear"
        raise InvalidInputError(f"{who}: all {len(pts)} points are {what}: a surface normal is not defined")


def _morton_frame(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Lower corner and scale of the 2^21-per-axis quantisation of `_kernels.morton_codes`."""
    lo, hi = bounds(points)
    extent = float((hi - lo).max())
    return lo, ((1 << 21) - 1) / extent if extent > 0 else 0.0


def spatial_order(points: np.ndarray) -> np.ndarray:
    """(N,) int64 permutation putting points in Morton (z-curve) order, ties by index.

    Working on points in this order keeps neighbours close in memory: the kNN queries and the
    per-neighbour kernels then hit the cache instead of main memory (scans usually arrive in
    scan-line order, but a shuffled or merged cloud does not).
    """
    lo, scale = _morton_frame(points)
    return argsort_stable(_kernels.morton_codes(points, lo, scale))


def _knn_sorted(points: np.ndarray, codes: np.ndarray, scale: float, lo: np.ndarray, k: int) -> np.ndarray:
    """`knn` of points already in Morton order, ``codes`` their (ascending) Morton codes."""
    n = len(points)
    kk = k + 1
    nbr = np.empty((n, kk), np.int32)
    # the cell level: about CELL_POINTS points per occupied cell (one pass over the codes)
    counts = _kernels.cell_counts_by_level(codes)
    level = int(np.argmin(np.abs(np.log(n / counts[1:]) - np.log(CELL_POINTS)))) + 1
    keys, starts = _kernels.cell_runs(codes, 3 * (21 - level))
    if scale == 0.0 or np.diff(starts).max() > MAX_CELL_POINTS:
        # piles of (nearly) coincident points: a cell search would be quadratic in the pile
        unsettled = np.ones(n, np.uint8)
    else:
        slot_key, slot_val = _kernels.cell_table(keys)
        cell_size = (1 << (21 - level)) / scale
        extent = ((1 << 21) - 1) / scale
        unsettled = np.empty(n, np.uint8)
        # blocks of cells handed out a few at a time, not split evenly up front: a thread slowed by
        # other load then does less (each point's result does not depend on who computes it)
        with numba.parallel_chunksize(4):
            _kernels.grid_knn(points, keys, starts, slot_key, slot_val, level, lo, cell_size, 1e-9 * extent, kk,
                              MAX_RING, nbr, unsettled)
    rows = np.flatnonzero(unsettled)
    if len(rows) and len(rows) * n <= BRUTE_PAIRS:
        # a few isolated points (88 of the bunny scans' 110k): a scan of all the points is faster
        # than a tree, and a command need not import scipy.spatial (~0.3 s) for it
        _kernels.brute_knn_rows(points, rows.astype(np.int64), kk, nbr)
    elif len(rows):
        from scipy.spatial import cKDTree  # lazily: its import is ~0.3 s of a command's start

        tree = cKDTree(points, balanced_tree=False)
        for s in range(0, len(rows), CHUNK):
            r = rows[s:s + CHUNK]
            _, idx = tree.query(points[r], k=kk, workers=-1)
            nbr[r] = _self_first(idx, r)
    return nbr


def _self_first(idx: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """kNN rows with each query point moved to the front (cKDTree may list a duplicate first)."""
    at = idx == rows[:, None]
    has = at.any(axis=1)
    wrong = np.flatnonzero(idx[:, 0] != rows)
    for w in wrong:  # only where the point has exact duplicates among its neighbours
        if has[w]:
            p = int(np.argmax(at[w]))
            idx[w, 0], idx[w, p] = idx[w, p], idx[w, 0]
        else:
            idx[w, 1:] = idx[w, :-1].copy()
            idx[w, 0] = rows[w]
    return idx


def check_neighbors(neighbors, n_points: int, columns: int, *, at_least: bool = False, name: str = "neighbors"):
    """Validate a kNN array as :func:`knn` returns it; return it as an array.

    ``(n_points, columns)`` (``columns`` or more with ``at_least``) integer indices into the points.

    Raises
    ------
    InvalidInputError
        Naming ``name``, the expected and the given shape and dtype.
    """
    nb = np.asarray(neighbors)
    cols_ok = nb.ndim == 2 and (nb.shape[1] >= columns if at_least else nb.shape[1] == columns)
    if not (cols_ok and nb.shape[0] == n_points and nb.dtype.kind in "iu") or \
            (nb.size and (nb.min() < 0 or nb.max() >= n_points)):
        want = f"({n_points}, {'>= ' if at_least else ''}{columns})"
        raise InvalidInputError(f"{name} must be {want} indices into the points, got {nb.shape} {nb.dtype}")
    return nb


def knn(points: np.ndarray, k: int) -> np.ndarray:
    """(N, k + 1) int32 indices of each point's k + 1 nearest points (itself first), nearest first.

    Exact (up to the order of ties at equal distance).  The points are put in Morton order
    (skipped when they already are) and binned in the cells of one Morton level, each cell a run
    of the sorted points; each point's neighbours are searched in the 3x3x3 cells around its own
    (5x5x5 where its k-th distance reaches past the 3x3x3 block), nearest cells first, cells farther
    than the k-th found skipped.  The few points that even the larger block cannot settle (isolated
    ones) are found by a scan of all the points (or, when they are many, queried in scipy's
    cKDTree).  Ties go to the lower index in Morton order, so the result
    does not depend on the number of threads.
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    lo, scale = _morton_frame(pts)
    codes = _kernels.morton_codes(pts, lo, scale)
    if np.all(codes[1:] >= codes[:-1]):
        return _knn_sorted(pts, codes, scale, lo, k)
    order = argsort_stable(codes)
    return _unsort_neighbors(_knn_sorted(take_rows(pts, order), codes[order], scale, lo, k), order)


def estimate_normals(points, *, k: int = 16, return_planarity: bool = False, return_neighbors: bool = False,
                     frame=None, return_morton: bool = False):
    """Unit normals (unoriented) by PCA over each point's k nearest neighbours.

    Parameters
    ----------
    points : (N, 3) float64
        Finite, N >= k + 1, not all on one line.
    k : int, default: 16
        Neighbours per point besides the point itself.
    return_planarity : bool, default: False
    return_neighbors : bool, default: False
        Also return the kNN it used (what :func:`knn` gives), for
        :func:`recon.normals.orient.orient_normals` to reuse.
    frame : (lo, hi), optional
        Bounds of a larger cloud these points are part of (``recon.jobs.tiles``: the whole scan): the
        Morton order, which breaks the ties between equally near neighbours, is then that cloud's,
        so each point gets the neighbours and the normal it gets in the whole cloud, bit for bit.
    return_morton : bool, default: False
        Also return ``(order, sorted_neighbors)``: the Morton order it worked in (what
        :func:`spatial_order` gives when ``frame`` is None) and the kNN in that order (rows and
        indices of ``points[order]``), for :func:`recon.normals.orient.orient_normals` to work in
        without sorting again.

    Returns
    -------
    normals : (N, 3) float64
        Unit length; sign arbitrary (see `recon.normals.orient.orient_normals`).
    planarity : (N,) float64, only if ``return_planarity``
        ``1 - l0 / l1`` with ``l0 <= l1 <= l2`` the covariance eigenvalues: 1 on a plane,
        near 1 on a smooth surface sampled finer than it bends, 0 for a line, a single point or an isotropic blob (where the normal is
        undefined).  Usable as a confidence.

    Raises
    ------
    InvalidInputError
        Wrong shape, non-finite points, fewer than k + 1 points, all points collinear.
    """
    pts = _as_points(points, k, "estimate_normals")
    _check_not_degenerate(pts, "estimate_normals")
    lo, scale = _morton_frame(pts if frame is None else np.asarray(frame, dtype=np.float64))
    codes = _kernels.morton_codes(pts, lo, scale)
    order = argsort_stable(codes)
    sorted_pts = take_rows(pts, order)
    n = len(pts)
    normals = np.empty((n, 3))
    planarity = np.empty(n)
    nbr = _knn_sorted(sorted_pts, codes[order], scale, lo, k)
    del codes
    _kernels.pca_normals(sorted_pts, nbr, normals, planarity)
    out = [put_rows(normals, order)]
    if return_planarity:
        out.append(put_rows(planarity, order))
    if return_neighbors:
        out.append(_unsort_neighbors(nbr, order))
    if return_morton:
        out.append((order, nbr))
    return out[0] if len(out) == 1 else tuple(out)


def unsorted_neighbors(morton) -> np.ndarray:
    """The kNN in the input's rows and indices (what :func:`knn` gives) from ``(order,
    sorted_neighbors)`` as :func:`estimate_normals` returns them with ``return_morton``."""
    order, nbr = morton
    return _unsort_neighbors(np.asarray(nbr), np.asarray(order))


def _unsort_neighbors(nbr: np.ndarray, order: np.ndarray) -> np.ndarray:
    """kNN rows of points in ``order`` back in the input's indices and rows (as :func:`knn` returns them)."""
    out = np.empty_like(nbr)
    _kernels.unsort_neighbors(nbr, order, out)
    return out


def complete_normals(points, normals, *, k: int = 16, reestimate: bool = False, return_neighbors: bool = False):
    """Keep given normals, re-estimating the zero or non-finite ones (all of them if ``reestimate``).

    Parameters
    ----------
    points : (N, 3) float64
    normals : (N, 3) float or None
        None re-estimates every normal.
    k : int, default: 16
    reestimate : bool, default: False
    return_neighbors : bool, default: False
        Also return ``knn(points, k)`` when every normal was re-estimated (None otherwise).

    Returns
    -------
    normals : (N, 3) float64
        Unit length.  Kept normals are renormalised, not re-signed.
    n_reestimated : int
    neighbors : (N, k + 1) int32 or None, only if ``return_neighbors``
    """
    pts = _as_points(points, k, "complete_normals")
    nrm = None
    if normals is not None and not reestimate:
        nrm = np.array(normals, dtype=np.float64)
        if nrm.shape != pts.shape:
            raise InvalidInputError(f"complete_normals: normals must be {pts.shape} like points, got {nrm.shape}")
        length = np.linalg.norm(nrm, axis=1)
        bad = ~(np.isfinite(length) & (length > 1e-12))
        nbad = int(bad.sum())
    if nrm is None or nbad == len(pts):  # nothing to keep: the full estimation (grid kNN)
        est, nbr = estimate_normals(pts, k=k, return_neighbors=True)
        return (est, len(pts), nbr) if return_neighbors else (est, len(pts))
    good = ~bad
    nrm[good] /= length[good, None]
    if nbad:
        _check_not_degenerate(pts, "complete_normals")
        from scipy.spatial import cKDTree

        tree = cKDTree(pts)
        where = np.flatnonzero(bad)
        _, idx = tree.query(pts[where], k=k + 1, workers=-1)
        out = np.empty((nbad, 3))
        _kernels.pca_normals(pts, np.ascontiguousarray(idx, dtype=np.int32), out, np.empty(nbad))
        nrm[where] = out
        # give re-estimated normals the sign of their kept neighbours where there are any
        nb = idx[:, 1:]
        ref = np.where(good[nb][..., None], nrm[nb], 0.0).sum(axis=1)
        flip = np.einsum("ij,ij->i", ref, out) < 0
        nrm[where[flip]] *= -1
    return (nrm, nbad, None) if return_neighbors else (nrm, nbad)
