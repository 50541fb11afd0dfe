"""Per-vertex attributes of a reconstruction: colours, normals and how well the data supports it.

Each is computed on the final mesh (after the trim) from the samples and the sampled field:

* **colours** (:func:`vertex_colors`): the samples' colours averaged with the distance field's
  own neighbourhood weights (:class:`SampleWeights`: Gaussian ``exp(-d**2 / sigma_i**2)`` with
  each sample's width, over the samples within the band, as ``recon.sdf._kernels.evaluate_window``
  weighs their tangent planes), not the nearest sample's colour, which leaves speckles;
* **normals** (:func:`vertex_normals`): the regular grid's field gradient (central differences
  at the grid points, interpolated along the vertex's edge), outward and unit; the octree keeps no
  dense field, so there the samples' own (oriented) normals averaged with the same weights; where
  neither is defined (an undefined grid corner, no sample within the band), the area-weighted
  normal of the faces around the vertex;
* **quality** (:func:`sample_quality`): ``sample_distance``, the distance to the nearest sample,
  and ``sample_density``, the samples per unit area around the vertex (those within ``rho`` of it,
  divided by ``pi rho**2``; ``rho = 2.5`` sampling spacings, at most the band).

:func:`compute_attributes` runs them as the pipeline's ``attributes`` stage (one nearest-sample
query, one weighted pass) and returns the mesh with ``vertex_attributes`` set.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from recon._arrays import argsort_stable, bounds, put_rows, take_rows
from recon.errors import InvalidInputError
from recon.mesh import _attribute_kernels as _k
from recon.mesh.mesh import Mesh

DENSITY_RADIUS = 2.5
"""``sample_density`` counts the samples within this many sampling spacings (at most the band)."""

MAX_CLASSES = 8
"""Width classes of :func:`sample_weights` (each doubles the last; wider samples join the last)."""

_CELLS_PER_SAMPLE = 8
"""A class's cell grid has at most this many cells per sample (plus 2**16): coarser cells beyond."""


@dataclass(frozen=True, eq=False)
class SampleWeights:
    """The samples with the Gaussian widths the distance field gave them, binned for neighbour search.

    Attributes
    ----------
    points : (N, 3) float64
    sigma : (N,) float64
        Gaussian width of each sample, world units.
    order : (N,) int64
        The binned order (``recon.mesh._attribute_kernels``): sample ``order[t]`` is the t-th.
    rank : (N,) int64
        Its inverse: sample ``i`` is the ``rank[i]``-th.
    binned_points, binned_inv_sigma2
        ``points[order]``, ``1 / sigma[order]**2``.
    band : float
        Samples farther than this from a point take no part in its average.
    rho : float
        Radius of the density count.
    tree : scipy.spatial.cKDTree or None
        Of ``points``, when the caller has one (for the vertices farther than ``band`` from every sample).
    cls_origin, cls_cell, cls_dims, cls_offset, cls_sigma, start
        The width classes and their cell grids (``recon.mesh._attribute_kernels``).
    """

    points: np.ndarray
    sigma: np.ndarray
    order: np.ndarray
    rank: np.ndarray
    binned_points: np.ndarray
    binned_inv_sigma2: np.ndarray
    band: float
    rho: float
    tree: Any
    cls_origin: np.ndarray
    cls_cell: np.ndarray
    cls_dims: np.ndarray
    cls_offset: np.ndarray
    cls_sigma: np.ndarray
    start: np.ndarray


def width_classes(sigma, s_min: float) -> np.ndarray:
    """Each sample's width class: ``ceil(log2(sigma / s_min))``, at most ``MAX_CLASSES - 1``."""
    return np.minimum(np.ceil(np.log2(sigma / s_min) - 1e-9), MAX_CLASSES - 1).clip(0).astype(np.int64)


@dataclass(frozen=True, eq=False)
class WeightFrame:
    """The width classes and their cell grids of a whole set of samples (:func:`weight_frame`).

    The blend visits the cells and their samples in these grids' order, so a caller holding a
    subset of the samples (a tile of a tiled run) passes the whole set's frame to
    :func:`sample_weights` and gets the whole set's sums at its vertices, bit for bit."""

    s_min: float
    present: np.ndarray  # (K,) the classes that have samples
    origins: np.ndarray  # (K, 3)
    cells: np.ndarray  # (K,)
    dims: np.ndarray  # (K, 3)
    widths: np.ndarray  # (K,) the widest Gaussian of each class


def class_stats(points, sigma, s_min: float) -> dict[str, np.ndarray]:
    """Per width class (all ``MAX_CLASSES``): ``count``, bounds ``lo``/``hi`` and widest ``width``
    of the samples; merged over parts by :func:`merge_class_stats` (exact: counts, minima, maxima)."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    sig = np.ascontiguousarray(sigma, dtype=np.float64)
    out = {"count": np.zeros(MAX_CLASSES, np.int64), "lo": np.full((MAX_CLASSES, 3), np.inf),
           "hi": np.full((MAX_CLASSES, 3), -np.inf), "width": np.zeros(MAX_CLASSES)}
    if len(pts) == 0:
        return out
    cls = width_classes(sig, s_min)
    present = np.flatnonzero(np.bincount(cls, minlength=MAX_CLASSES))
    for c in present:
        if len(present) == 1:  # one class (one width): no copy of the points
            sub, w = pts, sig
        else:
            sel = cls == c
            sub, w = pts[sel], sig[sel]
        out["count"][c] = len(sub)
        out["lo"][c], out["hi"][c] = bounds(sub)
        out["width"][c] = float(w.max())
    return out


def merge_class_stats(a: dict, b: dict) -> dict:
    return {"count": a["count"] + b["count"], "lo": np.minimum(a["lo"], b["lo"]), "hi": np.maximum(a["hi"], b["hi"]),
            "width": np.maximum(a["width"], b["width"])}


def weight_frame(stats: dict, s_min: float, band: float) -> WeightFrame:
    """The frame :func:`sample_weights` would lay for the whole set whose :func:`class_stats` these are."""
    present = np.flatnonzero(stats["count"])
    frames = [class_frame(stats["lo"][c], stats["hi"][c], int(stats["count"][c]), float(stats["width"][c]), float(band))
              for c in present]
    return WeightFrame(s_min=float(s_min), present=present,
                       origins=np.ascontiguousarray([f[0] for f in frames], dtype=np.float64).reshape(-1, 3),
                       cells=np.asarray([f[1] for f in frames], dtype=np.float64),
                       dims=np.ascontiguousarray([f[2] for f in frames], dtype=np.int64).reshape(-1, 3),
                       widths=np.asarray([float(stats["width"][c]) for c in present], dtype=np.float64))


def class_frame(lo, hi, n: int, width: float, band: float) -> tuple[np.ndarray, float, np.ndarray]:
    """``(origin, cell, dims)`` of one width class's cell grid: ``n`` samples within the bounds
    ``lo``, ``hi``, the widest Gaussian ``width``."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    # as wide as the widest Gaussian's reach (a third of it visits fewer samples, no faster: measured)
    cell = max(min(math.sqrt(_k._WEIGHT_CUTOFF) * float(width), float(band)), 1e-300)
    limit = _CELLS_PER_SAMPLE * int(n) + 2**16
    while np.prod(np.floor((hi - lo) / cell) + 1) > limit:  # a sparse spread: coarser cells
        cell *= 2.0
    return lo, cell, (np.floor((hi - lo) / cell) + 1).astype(np.int64)


def sample_weights(points, sigma, band: float, *, rho: float | None = None, tree=None,
                   frame=None) -> SampleWeights:
    """Bin ``points`` by their Gaussian width ``sigma`` for :func:`blend_samples`.

    Parameters
    ----------
    points : (N, 3) float64
    sigma : (N,) float64, positive
    band : float
        Samples farther than ``band`` from a vertex are not averaged there.
    rho : float, default: ``min(DENSITY_RADIUS * min(sigma), band)``
        Radius of the density count.
    tree : scipy.spatial.cKDTree, optional
        A tree of ``points`` the caller already has.
    frame : WeightFrame, optional
        :func:`weight_frame` of the whole set when ``points`` are a subset of it: the classes,
        cell grids and (without ``rho``) the density radius are the whole set's.
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    sig = np.ascontiguousarray(sigma, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InvalidInputError(f"sample_weights: points must be (N, 3) with N > 0, got {pts.shape}")
    if sig.shape != (len(pts),) or not (np.isfinite(sig).all() and (sig > 0).all()):
        raise InvalidInputError(f"sample_weights: sigma must be ({len(pts)},) positive and finite")
    band = float(band)
    if not (band > 0 and math.isfinite(band)):
        raise InvalidInputError(f"sample_weights: band must be positive and finite, got {band!r}")
    s_min = float(sig.min()) if frame is None else frame.s_min
    rho = min(DENSITY_RADIUS * s_min, band) if rho is None else min(float(rho), band)
    given = frame is not None
    if not given:  # the whole set is these samples
        frame = weight_frame(class_stats(pts, sig, s_min), s_min, band)
    cls = _class_numbers(sig, s_min, frame.present, given)
    origins, cells, dims, widths = frame.origins, frame.cells, frame.dims, frame.widths
    dims = np.ascontiguousarray(dims, dtype=np.int64)
    n_cells = np.prod(dims, axis=1)
    offsets = np.concatenate([[0], np.cumsum(n_cells)[:-1]]).astype(np.int64)
    origins = np.ascontiguousarray(origins, dtype=np.float64)
    cells = np.asarray(cells, dtype=np.float64)
    # sorted by class and cell, stably (a cell's samples in increasing id): a counting sort's
    # result, by the packed sort (the counting sort's scatter missed the cache at every sample)
    key = np.empty(len(pts), np.int64)
    _k.sample_cells(pts, cls, origins, cells, dims, offsets, key)
    del cls
    # int32 indices where they fit (4 bytes a point or cell less each, held to the end of the attributes)
    idx_type = np.int32 if len(pts) < 2**31 else np.int64
    order = argsort_stable(key).astype(idx_type)
    start = np.zeros(int(n_cells.sum()) + 1, idx_type)
    _k.cell_starts(key, start)
    del key
    rank = put_rows(np.arange(len(order), dtype=idx_type), order)
    return SampleWeights(
        points=pts, sigma=sig, order=order, rank=rank, binned_points=take_rows(pts, order),
        binned_inv_sigma2=_inverse_squares(take_rows(sig, order)), band=band, rho=float(rho), tree=tree,
        cls_origin=origins, cls_cell=cells, cls_dims=dims, cls_offset=offsets,
        cls_sigma=np.asarray(widths, dtype=np.float64), start=start,
    )


_CLASS_BLOCK = 1 << 20  # samples a block of :func:`_class_numbers` (its temporaries: 8 MB each)


def _class_numbers(sig: np.ndarray, s_min: float, present: np.ndarray, given: bool) -> np.ndarray:
    """Each sample's width class as its position in ``present`` (numbered 0.. without gaps), int64;
    computed in blocks, so the temporaries of :func:`width_classes` are a block's, not the whole
    set's (~96 MB less at 4M samples).  ``given``: ``present`` is a given frame's, which must hold
    every sample's class."""
    out = np.empty(len(sig), np.int64)
    for s in range(0, len(sig), _CLASS_BLOCK):
        cls = width_classes(sig[s:s + _CLASS_BLOCK], s_min)
        at = np.searchsorted(present, cls)
        if given and (np.any(at >= len(present)) or np.any(present[np.minimum(at, len(present) - 1)] != cls)):
            raise InvalidInputError("sample_weights: a sample's width class is not in the given frame")
        out[s:s + _CLASS_BLOCK] = at
    return out


def _inverse_squares(x: np.ndarray) -> np.ndarray:
    """``1.0 / x ** 2``, in place (no temporaries; the same values)."""
    np.square(x, out=x)
    return np.divide(1.0, x, out=x)


def field_weights(points, grid, *, neighbors=None, tree=None) -> SampleWeights:
    """:func:`sample_weights` with the widths and band the sampler of ``grid`` used for ``points``.

    ``grid`` is an :class:`~recon.sdf.grid.SDFGrid` or :class:`~recon.sdf.octree.Octree` sampled from
    ``points`` (its ``info``: ``spacing``, ``sigma``, ``sigma_adaptive``, ``k``, ``band``); the
    per-sample widths are the grid's own (``sample_sigma``, the regular grid keeps them), else
    recomputed as the sampler did (``recon.sdf.grid.sample_widths``), from ``neighbors`` when given
    (the points' kNN, e.g. the normals' own: the same figures, no search).
    """
    from recon.sdf.grid import estimate_spacing, sample_widths

    info = grid.info
    spacing = float(info["spacing"])
    factor = float(info["sigma"]) / spacing
    pts = np.ascontiguousarray(points, dtype=np.float64)
    kept = getattr(grid, "sample_sigma", None)
    if kept is not None and len(kept) == len(pts):
        sigma = kept
    elif info.get("sigma_adaptive"):
        k = int(info["k"])
        if neighbors is not None and np.asarray(neighbors).shape[1] <= k:
            neighbors = None
        _, local = estimate_spacing(pts, k=k, local=True, neighbors=neighbors)
        sigma = sample_widths(spacing, factor, local)
    else:
        sigma = np.full(len(pts), factor * spacing)
    return sample_weights(pts, sigma, float(info["band"]), rho=DENSITY_RADIUS * spacing, tree=tree)


def _search_cells(v: np.ndarray, weights: SampleWeights, rho: float):
    """``(near, d2, count)`` of :func:`_k.nearest_and_count` for the vertices ``v`` (float64, C order):
    the nearest sample within the band (its place in the binned order, -1 where none), its squared
    distance, and the samples within ``rho`` (0: no count)."""
    near = np.empty(len(v), np.int64)
    d2 = np.empty(len(v), np.float64)
    n_near = np.zeros(len(v), np.int64)
    if len(v):
        # most vertices lie within a sampling spacing of a sample: search that far first
        _k.nearest_and_count(v, weights.binned_points, weights.band, float(weights.sigma.min()), rho,
                             weights.cls_origin, weights.cls_cell, weights.cls_dims, weights.cls_offset,
                             weights.start, _k.max_rows(weights.band, weights.cls_cell, weights.cls_dims),
                             near, d2, n_near)
    return near, d2, n_near


def nearest_samples(vertices, weights: SampleWeights, *, count: bool = True
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(index, distance, count)``: each vertex's nearest sample, the distance to it, and (with
    ``count``) the samples within ``weights.rho`` of it.  Searched in the weights' cells (a vertex
    farther than the band from every sample: in a tree of the samples)."""
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    near, d2, n_near = _search_cells(v, weights, weights.rho if count else 0.0)
    far = near < 0
    index = weights.order[np.maximum(near, 0)]
    dist = np.sqrt(d2)
    if far.any():
        from scipy.spatial import cKDTree  # here only: the trimmed mesh has no such vertex

        tree = weights.tree if weights.tree is not None else cKDTree(weights.points)
        dist[far], index[far] = tree.query(v[far], workers=-1)
    return index, dist, (n_near if count else None)


def blend_samples(vertices, weights: SampleWeights, values, nearest=None) -> tuple[np.ndarray, np.ndarray]:
    """``(mean, count)``: the weighted mean (V, C) float64 of per-sample ``values`` (N, C) at each
    vertex (a vertex farther than the band from every sample takes its nearest sample's values),
    and the samples within ``weights.rho`` (V,) int64.  ``nearest``: :func:`nearest_samples`'
    ``(index, distance)`` when the caller has them."""
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    vals = np.ascontiguousarray(values, dtype=np.float64)
    if vals.ndim != 2 or vals.shape[0] != len(weights.points):
        raise InvalidInputError(f"blend_samples: values must be ({len(weights.points)}, C), got {vals.shape}")
    index, dist = (nearest if nearest is not None else nearest_samples(v, weights, count=False))[:2]
    out = vals[index]  # kept where no sample lies within the band
    count = np.zeros(len(v), np.int64)
    if len(v):
        far = dist > weights.band
        _k.gaussian_blend(v, weights.binned_points, weights.binned_inv_sigma2, np.ascontiguousarray(vals[weights.order]),
                          np.where(far, -1, weights.rank[index]), np.ascontiguousarray(dist * dist), weights.band,
                          weights.rho, weights.cls_origin, weights.cls_cell, weights.cls_dims, weights.cls_offset,
                          weights.cls_sigma, weights.start, _k.max_rows(weights.band, weights.cls_cell, weights.cls_dims),
                          out, count)
    return out, count


def vertex_colors(vertices, colors, weights: SampleWeights, nearest=None) -> np.ndarray:
    """(V, 3) float32 colours in 0..1: the samples' ``colors`` (N, 3) with the field's weights."""
    mean, _ = blend_samples(vertices, weights, colors, nearest)
    return np.clip(mean, 0.0, 1.0).astype(np.float32)


def face_normals_at_vertices(mesh: Mesh) -> np.ndarray:
    """(V, 3) float64 area-weighted mean of the normals of each vertex's faces, unit (zero where none)."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    out = np.zeros((len(v), 3))
    if len(f):
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # |n| = 2 x area: area-weighted
        for d in range(3):
            out[:, d] = np.bincount(f.ravel(), np.repeat(n[:, d], 3), minlength=len(v))
    return _unit(out)


def _unit(n: np.ndarray) -> np.ndarray:
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)


def gradient_normals(mesh: Mesh, grid) -> np.ndarray:
    """(V, 3) float64 unit field gradients of a regular ``grid`` at the vertices; NaN rows where undefined."""
    values = np.ascontiguousarray(grid.values)
    return unit_gradients(field_gradients(mesh.vertices, values, np.zeros(3, np.int64), values.shape,
                                          grid.origin, float(grid.voxel_size)))


def field_gradients(vertices, values, offset, shape, origin, h: float) -> np.ndarray:
    """(V, 3) float64 field gradients at ``vertices`` (:func:`recon.mesh._attribute_kernels.grid_gradients`:
    ``values`` is the grid, or its box from grid point ``offset``, of a grid of ``shape`` points)."""
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    out = np.empty((len(v), 3))
    if len(v):
        _k.grid_gradients(np.ascontiguousarray(values), np.asarray(offset, dtype=np.int64),
                          np.asarray(shape, dtype=np.int64), np.asarray(origin, dtype=np.float64), float(h), v, out)
    return out


def unit_gradients(g: np.ndarray) -> np.ndarray:
    """Rows of ``g`` scaled to unit length; NaN rows where a gradient is zero or undefined."""
    ln = np.linalg.norm(g, axis=1, keepdims=True)
    with np.errstate(invalid="ignore"):
        return np.where(ln > 0, g / np.where(ln > 0, ln, 1.0), np.nan)


def vertex_normals(mesh: Mesh, grid=None, *, weights: SampleWeights | None = None, sample_normals=None,
                   nearest=None) -> tuple[np.ndarray, dict]:
    """Outward unit normals (V, 3) float32 and ``{"source": ..., "fallback": n}``.

    With a regular ``grid`` (it has ``values``): the field gradient (:func:`gradient_normals`).
    Otherwise (the octree) the oriented ``sample_normals`` (N, 3) averaged with ``weights``.
    ``fallback`` vertices where that is undefined take :func:`face_normals_at_vertices`.
    """
    if grid is not None and hasattr(grid, "values"):
        n = gradient_normals(mesh, grid)
        source = "field gradient"
    elif weights is not None and sample_normals is not None:
        mean, _ = blend_samples(mesh.vertices, weights, sample_normals, nearest)
        n = _unit(mean)
        n[~(np.linalg.norm(n, axis=1) > 0)] = np.nan
        source = "weighted sample normals"
    else:
        raise InvalidInputError("vertex_normals: give a regular grid, or the sample weights and normals")
    bad = ~np.isfinite(n).all(axis=1)
    if bad.any():
        n[bad] = face_normals_at_vertices(mesh)[bad]
    return n.astype(np.float32), {"source": source, "fallback": int(bad.sum())}


def sample_quality(distance, count, rho: float) -> dict[str, np.ndarray]:
    """``sample_distance`` (the nearest sample's distance) and ``sample_density`` (``count`` samples
    within ``rho``, per unit area: ``count / (pi rho**2)``), (V,) float32 each."""
    return {"sample_distance": np.asarray(distance, dtype=np.float32),
            "sample_density": (np.asarray(count, dtype=np.float64) / (math.pi * rho * rho)).astype(np.float32)}


def quantiles(a: np.ndarray) -> dict[str, float | None]:
    """``p5``, ``p50``, ``p95`` and ``max`` of ``a`` (None for an empty array), for the report."""
    a = np.asarray(a, dtype=np.float64)
    if a.size == 0:
        return {"p5": None, "p50": None, "p95": None, "max": None}
    p = np.percentile(a, [5, 50, 95])
    return {"p5": float(p[0]), "p50": float(p[1]), "p95": float(p[2]), "max": float(a.max())}


def attribute_weights(points, grid, *, colors=None, normals: bool = True, neighbors=None,
                      tree=None) -> SampleWeights:
    """The binned samples :func:`compute_attributes` searches and blends in, for the same arguments.

    Blending (colours, or the octree's normals) needs the field's own Gaussian widths
    (:func:`field_weights`); the nearest sample and the density count alone do not: one width,
    one class, cheaper to bin.
    """
    if colors is not None or (normals and not hasattr(grid, "values")):
        return field_weights(points, grid, neighbors=neighbors, tree=tree)
    spacing = float(grid.info["spacing"])
    return sample_weights(points, np.full(len(points), float(grid.info["sigma"])), float(grid.info["band"]),
                          rho=DENSITY_RADIUS * spacing, tree=tree)


def support_distances(vertices, weights: SampleWeights, reach: float) -> np.ndarray:
    """Each vertex's distance to its nearest sample, exact up to ``reach`` (above it: any larger
    value, inf), as :func:`recon.mesh.trim.trim_unsupported` takes them.

    Searched in the weights' cells, which hold the exact nearest sample within their band; a
    vertex with none there is farther than the band, so it gets inf when ``reach`` lies within
    the band, else its exact distance from a tree of the samples.  The distances are those
    scipy's cKDTree gives, bit for bit (the same sum of squares, then the square root).
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    near, d2, _ = _search_cells(v, weights, 0.0)
    dist = np.sqrt(d2)
    far = near < 0
    if far.any():
        if reach <= weights.band:
            dist[far] = np.inf
        else:
            from scipy.spatial import cKDTree  # here only: ~0.4 s to import, and rarely needed

            tree = weights.tree if weights.tree is not None else cKDTree(weights.points)
            dist[far] = tree.query(v[far], workers=-1)[0]
    return dist


def compute_attributes(mesh: Mesh, points, grid, *, colors=None, sample_normals=None, normals: bool = True,
                       quality: bool = True, neighbors=None, tree=None,
                       weights: SampleWeights | None = None) -> tuple[Mesh, dict]:
    """The mesh with its vertex attributes, and what the report says of them.

    Parameters
    ----------
    mesh : Mesh
        The final mesh (after any trim).
    points : (N, 3) float64
        The samples ``grid`` was sampled from.
    grid : SDFGrid or Octree
    colors : (N, 3) float in 0..1, optional
        The samples' colours; ``None``: no ``colors`` attribute.
    sample_normals : (N, 3) float64, optional
        The samples' oriented normals (the octree's normals come from them).
    normals, quality : bool, default: True
        Compute ``normals``; ``sample_distance`` and ``sample_density``.
    neighbors : (N, m) int, optional
        The points' kNN (the widths of the adaptive Gaussians come from it without a search).
    tree : scipy.spatial.cKDTree, optional
        Of ``points``, when the caller has one.
    weights : SampleWeights, optional
        :func:`attribute_weights` of the same ``points``, ``grid``, ``colors`` and ``normals``, when
        the caller has them (the pipeline's trim searched in them); else built here.

    Returns
    -------
    mesh : Mesh
    info : dict
        ``computed`` (the names), ``normals`` (source, fallback count), and the quantiles
        (``p5``, ``p50``, ``p95``, ``max``) of each quality, world units (density: per unit area).
    """
    info: dict[str, Any] = {"computed": []}
    want_colors = colors is not None
    octree_normals = normals and not hasattr(grid, "values")
    if octree_normals and sample_normals is None:
        raise InvalidInputError("compute_attributes: the octree's normals need the samples' normals")
    if not (want_colors or normals or quality) or mesh.n_vertices == 0:
        return mesh, info
    attrs: dict[str, np.ndarray] = {}
    blend = want_colors or octree_normals
    if blend or quality:
        if weights is None:
            weights = attribute_weights(points, grid, colors=colors, normals=normals, neighbors=neighbors, tree=tree)
        nearest = nearest_samples(mesh.vertices, weights, count=not blend)  # the blend counts on its way
        count = nearest[2]
    if blend:
        columns = ([np.asarray(colors, dtype=np.float64)] if want_colors else []) + \
                  ([np.asarray(sample_normals, dtype=np.float64)] if octree_normals else [])
        mean, count = blend_samples(mesh.vertices, weights, np.hstack(columns), nearest)
        if want_colors:
            attrs["colors"] = np.clip(mean[:, :3], 0.0, 1.0).astype(np.float32)
    if normals:
        if octree_normals:
            n = _unit(mean[:, 3 * want_colors:3 * want_colors + 3])
            bad = ~(np.linalg.norm(n, axis=1) > 0)
            if bad.any():
                n[bad] = face_normals_at_vertices(mesh)[bad]
            attrs["normals"], info["normals"] = n.astype(np.float32), {"source": "weighted sample normals",
                                                                       "fallback": int(bad.sum())}
        else:
            attrs["normals"], info["normals"] = vertex_normals(mesh, grid)
    if quality:
        q = sample_quality(nearest[1], count, weights.rho)
        attrs.update(q)
        info["density_radius"] = weights.rho
        for name, a in q.items():
            info[name] = quantiles(a)
    info["computed"] = list(attrs)
    return mesh.with_attributes(**attrs), info
