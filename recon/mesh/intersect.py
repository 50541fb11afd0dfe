"""Self-intersections of a triangle mesh: which pairs of faces cross each other.

Rules (the kernel is :func:`recon.mesh._intersect_kernels.tri_tri`)

* Two faces *intersect* when their common part, beyond the corners they share, extends more than
  ``tol`` (a length) and reaches the interior of at least one of them: touching at a point, or
  edge on edge (a T-junction), is not counted; a face standing on another's interior is.  A pair
  1e-6 apart never counts, whatever ``tol`` below 1e-6.
* Corners are *shared* when their coordinates are equal (so a triangle soup with unmerged
  vertices is judged like the welded mesh).
* 3 shared corners: not counted (a duplicated face; :func:`recon.mesh.topology.check_mesh`
  reports it as such).
* 2 shared corners (an edge): counted only when the two faces are coplanar within ``tol`` and
  *folded over*, their third corners on the same side of the edge by more than ``tol`` (they then
  overlap in area).  Non-coplanar faces on one edge meet only along it.
* 1 shared corner: counted only for a real crossing beyond that corner.
* A face thinner than ``tol`` (twice its area over its longest edge) is degenerate and not
  tested; ``check_mesh`` reports degenerate faces.

Predicates: float64.  Each corner's signed distance from the other face's plane is snapped to 0
within ``tol``; if one face lies within ``tol`` of the other's plane the pair is *coplanar* and is
decided in that plane (proper edge crossings, a corner or the centroid strictly inside the other,
each by more than ``tol``); otherwise the two segments where each face meets the other's plane
(both on the planes' common line) must overlap by more than ``tol``.  The default ``tol`` is
``DEFAULT_RELATIVE_TOL`` (1e-12) times the diagonal of the mesh's bounding box: above float64
rounding (1e-16 relative, amplified up to ~1e3 by sliver normals), which is what makes exactly
coplanar neighbours read as coplanar after a rotation, and small because snapping is not free: a
corner snapped onto a plane it misses by more than rounding can turn a near-coplanar sliver that
only touches its neighbour at a shared corner into a reported crossing (1e-9 did so on 16 pairs of
a 1.5M-face marching-cubes sphere; 1e-12 gives none).

Broad phase: a uniform grid whose cell is about the mean face box (doubled until the faces cover
at most 16 cells each on average); each face is put in every cell its box overlaps, cells are
bucketed by a hash, and each pair sharing a cell is decided once, in the cell of the low corner
of their boxes' overlap.  Buckets are decided in parallel; the output is sorted, so it does not
depend on the thread count.  Cost is linear in the faces for meshes of similar-sized faces (a few
huge faces among many small ones crowd the cells).
"""

from __future__ import annotations

import math

import numpy as np

from recon.errors import InvalidInputError
from recon.mesh import _intersect_kernels as _k
from recon.mesh.mesh import Mesh
from recon.normals.estimate import spatial_order

#: default ``tol`` as a fraction of the mesh's bounding-box diagonal
DEFAULT_RELATIVE_TOL = 1e-12

_MAX_CELLS_PER_FACE = 16  # average cells per face box the grid allows before it coarsens


def default_tol(vertices) -> float:
    """``DEFAULT_RELATIVE_TOL`` times the bounding-box diagonal of ``vertices`` (N, 3); 0 when empty."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0:
        return 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        extent = v.max(axis=0) - v.min(axis=0)
        diagonal = float(np.linalg.norm(extent))
    if not np.isfinite(diagonal):
        raise InvalidInputError(
            "self_intersections: the mesh's extent is not finite in float64 (coordinates beyond about 1e150, or not "
            "finite): its triangles cannot be tested"
        )
    return DEFAULT_RELATIVE_TOL * diagonal


def _triangle(t, name) -> np.ndarray:
    a = np.ascontiguousarray(t, dtype=np.float64)
    if a.shape != (3, 3):
        raise InvalidInputError(f"triangles_intersect: {name} must be (3, 3) corner rows, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise InvalidInputError(f"triangles_intersect: {name} has non-finite coordinates")
    return a


def triangles_intersect(a, b, *, tol: float | None = None) -> bool:
    """Whether triangles ``a`` and ``b`` ((3, 3) corner rows) intersect, by the rules of this module.

    ``tol`` (a length) defaults to ``DEFAULT_RELATIVE_TOL`` times the diagonal of the two
    triangles' common bounding box; to judge a pair of a mesh as :func:`self_intersections`
    does, pass ``default_tol(mesh.vertices)``.
    """
    A = _triangle(a, "a")
    B = _triangle(b, "b")
    if tol is None:
        tol = default_tol(np.vstack([A, B]))
    if not (tol >= 0.0 and math.isfinite(tol)):
        raise InvalidInputError(f"triangles_intersect: tol must be a finite length >= 0, got {tol}")
    return bool(_k.tri_tri(np.stack([A, B]), float(tol)))


def self_intersections(vertices, faces, *, tol: float | None = None) -> np.ndarray:
    """The pairs of faces that intersect, ``(P, 2)`` int64, ``i < j``, sorted lexicographically.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    tol : float, optional
        Length below which a crossing or a distance is not resolved (see the module docstring);
        default ``default_tol(vertices)``.

    Raises
    ------
    InvalidInputError
        Non-finite vertices, out-of-range face indices, or a bad ``tol``.
    """
    from recon.mesh.topology import validate_mesh

    try:
        mesh = Mesh(np.asarray(vertices), np.asarray(faces))
    except ValueError as exc:
        raise InvalidInputError(f"self_intersections: {exc}") from None
    validate_mesh(mesh)
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    if tol is None:
        tol = default_tol(v)
    if not (tol >= 0.0 and math.isfinite(tol)):
        raise InvalidInputError(f"self_intersections: tol must be a finite length >= 0, got {tol}")
    if len(f) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    if len(f) >= 2**31:
        raise InvalidInputError(f"self_intersections: {len(f)} faces, at most 2**31 - 1 supported")
    order = spatial_order(v[f[:, 0]])  # faces in Morton order: a cell's faces sit together in memory
    tri = np.ascontiguousarray(v[f[order]])  # (F, 3, 3)
    lo, hi = _k.face_boxes(tri)
    origin = lo.min(axis=0)
    extent = float((hi.max(axis=0) - origin).max())
    if extent == 0.0:
        return np.zeros((0, 2), dtype=np.int64)  # every corner at one point: all faces degenerate
    h = max(float((hi - lo).max(axis=1).mean()), extent * 2.0**-20)
    while (n_cells := _k.count_cells(lo, hi, origin, h)) > _MAX_CELLS_PER_FACE * len(f):
        h *= 2.0
    dims = (np.floor((hi.max(axis=0) - origin) / h) + 1).astype(np.int64)
    nbits = max(1, int(math.ceil(math.log2(max(n_cells / 32, 2)))))  # 64-cell blocks: ~2 buckets per entry
    start, cell_key, face = _k.bin_faces(lo, hi, origin, h, dims, nbits)
    pairs = _k.grid_pairs(start, cell_key, face, tri, lo, hi, origin, h, dims, float(tol))
    pairs = np.sort(order[pairs], axis=1)
    if len(pairs):
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    return pairs


def intersecting_faces(pairs: np.ndarray) -> np.ndarray:
    """The faces taking part in ``pairs`` (from :func:`self_intersections`), (k,) int64, sorted."""
    return np.unique(np.asarray(pairs, dtype=np.int64).ravel())
