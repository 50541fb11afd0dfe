"""Band-limited signed distance to oriented samples, on a regular grid.

The field is evaluated only at grid points within a *data-proximity band* of
the samples; farther away it is undefined (NaN) unless the sign of the
undefined region can be told from its surroundings.  So no surface can appear
away from the data (the phantom sheets of Hoppe-style reconstructions that
evaluate the whole volume), and the cost grows with the sampled surface, not
the grid volume.

Steps of :func:`sample_sdf`:

1. *Spacing* ``s`` of the samples: ``sqrt(pi / k)`` times the median distance to
   the k-th nearest neighbour, which is ``1 / sqrt(density)`` for samples on a
   surface (the mean distance between neighbouring samples).
2. *Band*: ``band_factor * s + band_voxels * h`` unless given.  A grid cell the
   surface crosses has its corners within ``sqrt(3) h`` of the surface, and a
   surface point lies within about ``2 s`` of a sample where the data has no
   hole, so the defaults (2.5, 2.0) keep every such cell fully defined.
3. *Geometry* (:func:`grid_geometry`): the padding is ``ceil(band / h) + 2``
   voxels, so the grid border lies at least two layers beyond the band.
4. *Evaluation*: the grid is cut into bricks of 32 points a side, evaluated in
   parallel; in each brick every sample whose band ball meets it scatters into
   the brick's points inside the ball, which finds each such point's nearest
   sample, then the chosen ``method`` gives the value (``_kernels.evaluate_window``,
   the octree's kernel too).  Scratch is per brick: the only grid-sized array
   the evaluation allocates is ``values``.
5. *Sign elsewhere* (:func:`resolve_sign`): the undefined points are split into
   face-connected components.  A component whose defined neighbours are
   (nearly) all negative is inside, one whose neighbours are positive or that
   touches the grid border is outside; it is filled with ``-band`` or
   ``+band``.  A component bordered by both signs is where inside and outside
   meet through a hole in the data wider than the band: it stays NaN, so the
   mesh stays open there, and ``info['open_regions']`` counts it.
6. *Holes* (``close_holes=True``): instead of step 5, every undefined point gets a value by
   diffusion from the band (:mod:`recon.sdf.fill`): the zero set then continues the data's
   surface across every hole as a membrane, and the far field is signed by lines of sight and
   the samples' inside/outside indicator.  The lattice is the same with and without, so where
   data exists the mesh is the open run's to the bit.

Sign convention: positive outside (the side the normals point to), negative
inside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from recon._arrays import argsort_stable, bounds, nan_filled, neighbour_distances, nonfinite_rows, take_rows, unit_rows
from recon.errors import InvalidInputError, ResourceLimitError
from recon.sdf import _kernels

METHODS = ("hoppe", "imls", "simls")
"""Field definitions :func:`sample_sdf` accepts (see its ``method`` argument)."""

MIN_RESOLUTION = 8
MAX_RESOLUTION = 2048
_SPACING_SUBSET = 20000  # samples used to estimate the spacing (a median needs few)
_BRICK = 32  # grid points per side of an evaluation window: its scratch (~0.5 MB) stays in cache
_METHOD_CODE = {"hoppe": 0, "imls": 1, "simls": 2}
# The memory model (predict_memory), bytes: one copy, used by sample_sdf's refusals and by
# recon.jobs.sweep's predictions.  Fitted on the whole process's peak (VmHWM) of pipeline runs
# (tests/test_numerics_hostile.py measures it at several resolutions) and rounded up, so the
# prediction bounds the peak.
_BYTES_PER_POINT = 12  # values (4 B), the sign runs, marching cubes' sign bits, allocator slack
_BYTES_PER_POINT_CLOSE_HOLES = 4  # on top of _BYTES_PER_POINT: the fill's lattices and masks, the evaluated bits
_LID_FACES = 1.0  # with close_holes, lids may add as many faces again as the data (bounded: a closed hull)
_BYTES_PER_SAMPLE = 400  # sorted copies, widths, brick pairs
_BYTES_PER_BAND_POINT = 8  # the band's flat indices
_BYTES_PER_FACE = 600  # the mesh, scikit-image's for the cross-check, trim's and the topology's tables
_FACES_PER_CELL_AREA = 4.0  # marching cubes makes ~2.9 faces per h**2 of surface (measured); rounded up
_BYTES_FIXED = 64 * 2**20  # thread scratch, modules the later stages import, first-call allocations
# The scale the samplers accept (check_scale).  The kernels keep squared distances in float32
# (evaluate_window's d2 and band**2): at an extent of 1e20 they overflow to inf, at 1e-25 they
# underflow to 0 and a weight divides by zero.  Within these bounds a band (at least a cell
# diagonal, a cell at least extent / MAX_RESOLUTION) squares to a normal float32 and the
# grid's squared diagonal stays far below float32's largest.
MIN_EXTENT = 1e-12
MAX_EXTENT = 1e12
MIN_RELATIVE_EXTENT = 1e-9
"""Smallest extent / largest |coordinate|: float64 positions then resolve 1e-7 of the extent."""


@dataclass(frozen=True, eq=False)
class SDFGrid:
    """A signed distance field sampled on a regular grid.

    Attributes
    ----------
    values : (nx, ny, nz) float32
        Signed distance at grid point ``(i, j, k)``, positive outside; NaN where
        it is undefined (far from the data and its sign not resolved).
    origin : (3,) float64
        World position of grid point ``(0, 0, 0)``.
    voxel_size : float
        Grid spacing ``h``, world units; grid point ``(i, j, k)`` is at
        ``origin + h * (i, j, k)``.
    resolution : int
        Cells along the longest side (``max(values.shape) - 1``).
    info : dict
        What the run did: ``points_evaluated`` (grid points where the distance
        to the samples was computed), ``band`` (world units), ``spacing``,
        ``sigma``, ``method``, ``padding`` (voxels), ``defined`` (finite values),
        ``sign_resolved`` (points outside the band given a sign), ``components``,
        ``inside_regions``, ``outside_regions``, ``open_regions`` (undefined
        regions bordered by both signs: holes in the data wider than the band),
        ``open_region_points``, ``fill_dropped``, ``close_holes``, ``holes_closed``
        and, with hole closing, the ``fill_*`` figures of :func:`recon.sdf.fill.fill_undefined`.
    """

    values: np.ndarray
    origin: np.ndarray
    voxel_size: float
    resolution: int
    info: dict = field(default_factory=dict)
    evaluated_bits: np.ndarray | None = field(default=None, repr=False)
    """With hole closing, ``np.packbits`` of the points where the distance was evaluated (the
    data's band); the rest was filled.  None without."""
    sample_sigma: np.ndarray | None = field(default=None, repr=False)
    """(N,) float64: the Gaussian width the field gave each sample, in the order the samples were
    given (``recon.mesh.attributes.field_weights`` weighs with them); None where not kept."""

    def evaluated_at(self, flat_index) -> np.ndarray:
        """Whether the points ``flat_index`` (C order) hold evaluated values, not filled ones."""
        idx = np.asarray(flat_index, dtype=np.int64)
        if self.evaluated_bits is None:
            return np.isfinite(self.values.reshape(-1)[idx])
        return ((self.evaluated_bits[idx >> 3] >> (7 - (idx & 7))) & 1).astype(bool)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.values.shape)


def _as_points(points, name: str) -> np.ndarray:
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be an (N, 3) array of numbers: {exc}") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidInputError(f"{name} must have shape (N, 3), got {arr.shape}")
    arr = np.ascontiguousarray(arr)
    n_bad, bad = nonfinite_rows(arr)
    if n_bad:
        raise InvalidInputError(f"{name} must be finite; row {bad} is {arr[bad].tolist()}")
    return arr


def check_scale(points, name="points"):
    """Refuse a cloud whose size or position the samplers cannot represent; return its extent.

    The longest side of the bounding box must lie in ``[MIN_EXTENT, MAX_EXTENT]`` (world units),
    and be at least ``MIN_RELATIVE_EXTENT`` of the largest coordinate's magnitude (a 1 m object
    1e12 m from the origin: float64 positions there cannot place a grid point).  ``name`` starts
    the message (e.g. the file's path).

    Raises
    ------
    InvalidInputError
        With the figures.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return 0.0
    lo, hi = bounds(pts)
    with np.errstate(over="ignore", invalid="ignore"):
        longest = float((hi - lo).max())
    magnitude = float(max(np.abs(lo).max(), np.abs(hi).max()))
    if not math.isfinite(longest) or longest > MAX_EXTENT:
        raise InvalidInputError(
            f"{name}: the bounding box is {longest:.3g} units across (coordinates up to {magnitude:.3g}); "
            f"at most {MAX_EXTENT:g} is supported: rescale the coordinates (e.g. to metres)"
        )
    if longest == 0.0:
        raise InvalidInputError(f"{name}: all {len(pts)} points coincide (duplicates): no surface to sample")
    if longest < MIN_EXTENT:
        raise InvalidInputError(
            f"{name}: the bounding box is only {longest:.3g} units across; "
            f"at least {MIN_EXTENT:g} is needed: rescale the coordinates"
        )
    if longest < MIN_RELATIVE_EXTENT * magnitude:
        raise InvalidInputError(
            f"{name}: the bounding box is {longest:.3g} units across but lies {magnitude:.3g} from the origin "
            f"(ratio {longest / magnitude:.2g}, at least {MIN_RELATIVE_EXTENT:g} needed): positions cannot be "
            "resolved at that offset; subtract an offset from the coordinates"
        )
    return longest


def expected_faces(n_samples: int, spacing: float, h: float) -> float:
    """Faces marching cubes will make, at most about: ``n_samples`` at ``spacing`` cover about
    ``n_samples * spacing**2`` of surface, and each ``h**2`` of it gets ~2.9 faces (4 assumed)."""
    return _FACES_PER_CELL_AREA * float(n_samples) * (float(spacing) / float(h)) ** 2


def predict_memory(shape, n_samples: int, n_faces: float, *, n_band: float = 0, close_holes: bool = False) -> int:
    """Bytes a pipeline run adds, from the start of sampling to its end, above what is resident then.

    ``_BYTES_FIXED + 12 B * grid points (+ 4 B a point and as many faces again for the lids with
    close_holes) + 400 B * samples + 8 B * band points + 600 B * faces``: the dense values and
    their per-point companions, the samples' sorted copies, the band's indices, and every stage
    after sampling (extraction, the scikit-image cross-check, trim, topology), which keeps the
    values alive.  A sum over stages, hence an upper bound of their peak; measured on synthetic
    scans at resolutions 64-256 (with and without close_holes) the whole process's peak RSS is
    0.5-0.9 of ``resident + prediction``.

    Parameters
    ----------
    shape : (3,) int
        Grid points per axis.
    n_samples : int
    n_faces : float
        Expected faces (:func:`expected_faces`).
    n_band : float, default: 0
        Grid points in the band, once known.
    close_holes : bool, default: False
    """
    n_grid = float(np.prod([float(n) for n in shape]))
    need = _BYTES_FIXED + _BYTES_PER_POINT * n_grid + _BYTES_PER_SAMPLE * float(n_samples) \
        + _BYTES_PER_BAND_POINT * float(n_band) + _BYTES_PER_FACE * float(n_faces)
    if close_holes:
        need += _BYTES_PER_POINT_CLOSE_HOLES * n_grid + _LID_FACES * _BYTES_PER_FACE * float(n_faces)
    return int(need)


def resident_memory() -> int:
    """Resident memory of this process now, bytes (Linux ``VmRSS``; psutil elsewhere)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    import psutil

    return int(psutil.Process().memory_info().rss)


def grid_geometry(points, *, resolution=None, voxel_size=None, padding=4, max_cells=MAX_RESOLUTION):
    """Place a regular grid around ``points``.

    Parameters
    ----------
    points : (N, 3) float64
    resolution : int, optional
        Cells along the longest side of the *padded* bounding box.  Exactly one
        of ``resolution`` and ``voxel_size`` must be given.
    voxel_size : float, optional
        Grid spacing, world units.
    padding : int, default: 4
        Grid layers (voxels) between the bounding box of the points and the
        grid border, on every side (at least; the box is centred).
    max_cells : int, default: MAX_RESOLUTION
        Most cells a ``voxel_size`` may give along the points' extent.  A whole grid in one
        process keeps the default; the tiled run's global lattice (only its tiles' boxes are
        ever allocated) allows :data:`recon.jobs.tiles.TILED_MAX_CELLS`.

    Returns
    -------
    origin : (3,) float64
        World position of grid point ``(0, 0, 0)``.
    voxel_size : float
    shape : tuple of 3 int
        Grid points along x, y, z; the longest is ``resolution + 1``.
    """
    pts = _as_points(points, "points")
    if len(pts) == 0:
        raise InvalidInputError("points is empty: no grid can be placed around nothing")
    if (resolution is None) == (voxel_size is None):
        raise InvalidInputError(
            f"give exactly one of resolution and voxel_size, got resolution={resolution!r}, "
            f"voxel_size={voxel_size!r}"
        )
    padding = int(padding)
    if padding < 0:
        raise InvalidInputError(f"padding must be >= 0 voxels, got {padding}")
    lo, hi = bounds(pts)
    extent = hi - lo
    longest = float(extent.max())
    if voxel_size is not None:
        h = float(voxel_size)
        if not (math.isfinite(h) and h > 0):
            raise InvalidInputError(f"voxel_size must be a positive number, got {voxel_size!r}")
        if h > longest:
            raise InvalidInputError(
                f"voxel_size {h:g} is larger than the points' extent {longest:g}: the surface would fit "
                "inside one cell"
            )
        with np.errstate(over="ignore"):
            cells_needed = longest / h
        if not cells_needed <= max_cells:
            raise InvalidInputError(
                f"voxel_size {h:g} gives {cells_needed:.3g} cells along the points' extent {longest:g}; "
                f"at most {max_cells} are allowed"
            )
    else:
        n = _check_resolution(resolution)
        if n <= 2 * padding:
            raise InvalidInputError(
                f"resolution must exceed twice the padding ({2 * padding} voxels), got {n}"
            )
        if longest <= 0:
            raise InvalidInputError("points all coincide: the bounding box has no extent to divide")
        h = longest / (n - 2 * padding)
    cells = np.ceil(extent / h * (1 - 1e-12)).astype(np.int64) + 2 * padding
    if resolution is not None:
        cells[int(np.argmax(extent))] = int(resolution)
    shape = tuple(int(c) + 1 for c in cells)
    origin = (lo + hi) / 2.0 - cells * h / 2.0
    return origin.astype(np.float64), h, shape


def _check_resolution(resolution) -> int:
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        raise InvalidInputError(f"resolution must be an integer, got {resolution!r}")
    n = int(resolution)
    if not MIN_RESOLUTION <= n <= MAX_RESOLUTION:
        raise InvalidInputError(
            f"resolution must be between {MIN_RESOLUTION} and {MAX_RESOLUTION} cells, got {n}"
        )
    return n


def estimate_spacing(points, k: int = 8, *, local: bool = False, neighbors=None):
    """Mean distance between neighbouring samples of a surface.

    ``sqrt(pi / k)`` times the median distance to the k-th nearest neighbour
    (over a fixed subset of at most 20,000 samples): for samples of density
    ``rho`` per unit area that is ``1 / sqrt(rho)``.

    Parameters
    ----------
    points : (N, 3) float64
    k : int, default: 8
    local : bool, default: False
        Also return every sample's own spacing, the same formula on its own k-th
        neighbour distance averaged over its k neighbours (one tree serves both).
    neighbors : (N, m) int, m > k, optional
        Each point's nearest points, itself first, nearest first (``recon.normals.estimate.knn``
        with at least ``k`` neighbours, e.g. the normals' own): used instead of a new search.
        The figures are the same (distances to the k-th neighbour do not depend on tie order).

    Returns
    -------
    spacing : float
    local_spacing : (N,) float64
        Only with ``local``.
    """
    pts = _as_points(points, "points")
    if len(pts) <= k:
        raise InvalidInputError(f"need more than k={k} points to estimate their spacing, got {len(pts)}")
    pick = np.linspace(0, len(pts) - 1, _SPACING_SUBSET).astype(np.int64) if len(pts) > _SPACING_SUBSET else None
    idx = None
    if neighbors is not None:
        from recon.normals.estimate import check_neighbors

        idx = check_neighbors(neighbors, len(pts), k + 1, at_least=True)
        kth = neighbour_distances(pts, idx, k)
    elif local:
        from scipy.spatial import cKDTree  # lazily: the default path never builds a tree

        dist, idx = cKDTree(pts).query(pts, k=k + 1, workers=-1)
        kth = dist[:, k]
    else:  # the subset only
        from scipy.spatial import cKDTree

        kth = cKDTree(pts).query(pts[pick] if pick is not None else pts, k=k + 1)[0][:, k]
        pick = None
    rk = float(np.median(kth[pick] if pick is not None else kth))
    if rk <= 0:
        raise InvalidInputError(
            f"points are mostly duplicates: the median distance to the {k}-th neighbour is 0"
        )
    scale = math.sqrt(math.pi / k)
    if not local:
        return rk * scale
    if k + 1 <= 128:  # (neighbour_means' exact copy of numpy's summation)
        return rk * scale, _kernels.neighbour_means(kth * scale, idx, k)
    return rk * scale, (kth * scale)[idx[:, :k + 1]].mean(axis=1)


def sample_widths(spacing, sigma_factor, local_spacing=None):
    """Gaussian width of every sample for ``"imls"``/``"simls"``, world units.

    ``sigma_factor * max(spacing, s_i)`` with ``s_i`` the local spacing at sample
    ``i`` (``estimate_spacing(..., local=True)``): where a scan is sparse (grazing
    angles, the rims of its coverage) the average then takes in as many samples
    as elsewhere, instead of following the nearest one's noise.  Never narrower
    than the global width, so densely sampled detail is kept.

    Parameters
    ----------
    spacing, sigma_factor : float
    local_spacing : (N,) float64
        In the order the kernels will see the samples (after :func:`block_order`).

    Returns
    -------
    (N,) float64, C-contiguous
    """
    sigma = float(sigma_factor) * float(spacing)
    return np.ascontiguousarray(np.maximum(sigma, float(sigma_factor) * np.asarray(local_spacing, dtype=np.float64)))


def sample_sigmas(n, spacing, sigma_factor, local_spacing=None):
    """(n,) Gaussian widths: ``sigma_factor * spacing`` for every sample, or :func:`sample_widths`
    of the local spacings when given (the samplers' and the tiled run's one rule)."""
    if local_spacing is None:
        return np.full(int(n), float(sigma_factor) * float(spacing))
    return sample_widths(spacing, sigma_factor, local_spacing)


def sampler_spacing(pts, k, adaptive, neighbors=None):
    """``(spacing, local spacing or None)``: one kNN query serves both (shared by both samplers)."""
    if adaptive:
        return estimate_spacing(pts, k=int(k), local=True, neighbors=neighbors)
    return estimate_spacing(pts, k=int(k), neighbors=neighbors), None


def order_samples(pts, nrm, origin, h, band, shape, spacing, sigma_factor, local):
    """Samples, normals and their Gaussian widths in :func:`block_order` (shared by both samplers)."""
    if local is None:
        pts, nrm = block_order(pts, nrm, origin, h, band, shape)
    else:
        pts, nrm, local = block_order(pts, nrm, origin, h, band, shape, local)
    return pts, nrm, sample_sigmas(len(pts), spacing, sigma_factor, local)


def check_sampler_inputs(points, normals, *, method, k, band, band_factor, band_voxels, sigma_factor):
    """Validate the arguments the samplers share; return contiguous points and unit normals.

    Used by :func:`sample_sdf` and :func:`recon.sdf.octree.sample_sdf_octree`, so that
    both refuse the same inputs with the same messages.
    """
    pts = _as_points(points, "points")
    check_scale(pts)
    nrm = _as_points(normals, "normals")
    if nrm.shape != pts.shape:
        raise InvalidInputError(f"normals must match points' shape {pts.shape}, got {nrm.shape}")
    unit, length = unit_rows(nrm)
    if len(length) and not (length > 1e-12).all():
        bad = int(np.flatnonzero(length <= 1e-12)[0])
        raise InvalidInputError(f"normals must be non-zero; row {bad} is {nrm[bad].tolist()}")
    nrm = unit
    if method not in METHODS:
        raise InvalidInputError(f"method must be one of {METHODS}, got {method!r}")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise InvalidInputError(f"k must be a positive integer, got {k!r}")
    for name, val in (("band_factor", band_factor), ("band_voxels", band_voxels), ("sigma_factor", sigma_factor)):
        if not (isinstance(val, (int, float, np.floating, np.integer)) and math.isfinite(val) and val >= 0):
            raise InvalidInputError(f"{name} must be a finite number >= 0, got {val!r}")
    if not sigma_factor > 0:
        raise InvalidInputError(f"sigma_factor must be > 0, got {sigma_factor!r}")
    if band is not None and not (math.isfinite(float(band)) and float(band) > 0):
        raise InvalidInputError(f"band must be a positive number of world units, got {band!r}")
    return pts, nrm


def fit_band(pts, spacing, *, resolution, voxel_size, band, band_factor, band_voxels, room=1.0,
             max_cells=MAX_RESOLUTION):
    """The grid and the band together: ``(origin, h, shape, band, padding)``.

    The padding depends on the band, which may depend on ``h``, which depends on the padding;
    iterate until the grid border lies two layers beyond ``room`` times the band.  Shared by the
    dense grid and the octree, so both lay the same grid and band to the last bit.

    Raises
    ------
    InvalidInputError
        The band is thinner than a cell diagonal (crossed cells would lose corners), or does
        not fit.
    """
    padding = 4
    for _ in range(8):
        origin, h, shape = grid_geometry(pts, resolution=resolution, voxel_size=voxel_size, padding=padding,
                                         max_cells=max_cells)
        bw = float(band) if band is not None else band_factor * spacing + band_voxels * h
        reach = bw * room / h
        if not reach < MAX_RESOLUTION:  # also keeps the padding's integer small
            raise InvalidInputError(
                f"band {bw:g} is {reach:.3g} voxels of {h:g} wide: the grid's padding would exceed "
                f"{MAX_RESOLUTION} cells; give a narrower band (the points' extent is "
                f"{float((pts.max(axis=0) - pts.min(axis=0)).max()):g})"
            )
        need = int(math.ceil(reach)) + 2
        if need <= padding:
            break
        if resolution is not None and 2 * need >= int(resolution):
            raise InvalidInputError(
                f"band {bw:g} needs a padding of {need} voxels on each side, which resolution {resolution} "
                f"cannot hold; give a narrower band or a higher resolution"
            )
        padding = need
    else:  # pragma: no cover - the iteration converges in two or three steps
        raise InvalidInputError(f"could not fit a band of {bw:g} into the grid")
    if bw < h * math.sqrt(3):
        raise InvalidInputError(
            f"band must be at least a cell diagonal (sqrt(3) * voxel size = {h * math.sqrt(3):g}), got {bw:g}"
        )
    return origin, h, shape, bw, padding


def block_order(pts, nrm, origin, h, band, shape, *extra):
    """Samples (and normals, and any ``extra`` per-sample arrays) sorted into blocks about a band wide, stably.

    Neighbouring samples then scatter into the same cache lines (3-4x faster than arbitrary
    order); the order also fixes the summation order, so the dense grid and the octree must
    both take it from here.
    """
    block = h * max(1, int(math.ceil(band / h)))
    keys = _kernels.block_keys(pts, np.asarray(origin, dtype=np.float64), float(block), int(shape[1] + 1),
                               int(shape[2] + 1))
    order = argsort_stable(keys)
    return tuple(take_rows(np.ascontiguousarray(a), order) for a in (pts, nrm, *extra))


def sample_sdf(
    points,
    normals,
    *,
    resolution=128,
    voxel_size=None,
    k=8,
    method="simls",
    band=None,
    band_factor=2.5,
    band_voxels=2.0,
    sigma_factor=1.0,
    adaptive_sigma=True,
    neighbors=None,
    close_holes=False,
    view_directions=None,
    viewpoints=None,
    sign_tolerance=0.05,
    max_memory=None,
):
    """Signed distance to oriented samples on a regular grid, defined near the data only.

    Parameters
    ----------
    points : (N, 3) float64
        Samples of the surface.
    normals : (N, 3) float64
        Their outward normals (normalised here; must not be zero).
    resolution : int, default: 128
        Cells along the longest side of the padded bounding box.  Ignored when
        ``voxel_size`` is given.
    voxel_size : float, optional
        Grid spacing, world units.
    k : int, default: 8
        Neighbours used to estimate the sample spacing (see
        :func:`estimate_spacing`).
    method : {"simls", "hoppe", "imls"}, default: "simls"
        ``"hoppe"``: ``(g - o_i) . n_i`` with ``o_i`` the nearest sample (Hoppe
        et al. 1992); piecewise, with steps between samples' planes.
        ``"imls"``: Kolluri's implicit MLS, the average of ``(g - o_i) . n_i``
        over the samples within the band with weights
        ``exp(-|g - o_i|**2 / sigma**2)``; smooth, averages noise, but biased
        inward by about ``H sigma**2 / 2`` where the mean curvature is ``H``.
        ``"simls"``: the same average of ``(g - o_i) . (n_i + n_bar) / 2``, with
        ``n_bar`` the weighted mean normal at ``g``, which cancels that bias to
        second order (chords of a smooth surface are perpendicular to the mean
        of their end normals).  The default: it meets the accuracy target of
        issue 4 (see ``benchmarks/bench_sdf.py``).
    band : float, optional
        Data-proximity band, world units: the field is evaluated at grid points
        within ``band`` of a sample.  Default ``band_factor * spacing +
        band_voxels * h``.
    band_factor, band_voxels : float, default: 2.5, 2.0
        See ``band``.
    sigma_factor : float, default: 1.0
        Gaussian width of ``"imls"``/``"simls"`` in units of the spacing.
    adaptive_sigma : bool, default: True
        Widen each sample's Gaussian where the local spacing is larger than the
        global one (see :func:`sample_widths`).
    neighbors : (N, m) int, m > k, optional
        The points' kNN when the caller has it (e.g. from the normal estimation); saves the
        spacing's own search, same result (see :func:`estimate_spacing`).
    close_holes : bool, default: False
        Fill every undefined point by diffusion from the band, so the zero set is closed
        (module docstring, step 6).
    view_directions, viewpoints : (N, 3) float64, optional
        Each sample's line of sight (unit, toward the sensor) or sensor position: with
        ``close_holes`` the space between sensor and sample is known empty
        (:func:`recon.sdf.fill.lines_of_sight`).
    sign_tolerance : float, default: 0.05
        An undefined region takes a sign when at most this fraction of its
        defined neighbours has the other sign (stray samples); beyond it the
        region is open.
    max_memory : int, optional
        Bytes; refuse with :class:`~recon.errors.ResourceLimitError` a run
        predicted to need more.

    Returns
    -------
    SDFGrid

    Raises
    ------
    InvalidInputError
        Bad arrays or arguments; the message names the argument.
    ResourceLimitError
        The predicted memory exceeds ``max_memory``.
    """
    pts, nrm = check_sampler_inputs(points, normals, method=method, k=k, band=band, band_factor=band_factor,
                                    band_voxels=band_voxels, sigma_factor=sigma_factor)
    if not 0 <= float(sign_tolerance) < 0.5:
        raise InvalidInputError(f"sign_tolerance must be in [0, 0.5), got {sign_tolerance!r}")
    if voxel_size is None:
        resolution = _check_resolution(resolution)

    spacing, local = sampler_spacing(pts, k, adaptive_sigma and method != "hoppe", neighbors)
    sigma = float(sigma_factor) * spacing

    # the same lattice with and without close_holes, so the data's part of the mesh is the same
    origin, h, shape, bw, padding = fit_band(
        pts, spacing, resolution=None if voxel_size else resolution, voxel_size=voxel_size, band=band,
        band_factor=band_factor, band_voxels=band_voxels,
    )
    n_grid = int(np.prod(shape, dtype=np.int64))
    if voxel_size is not None and max(shape) - 1 > MAX_RESOLUTION:
        raise InvalidInputError(
            f"voxel_size {voxel_size:g} gives {max(shape) - 1} cells along the longest side; "
            f"at most {MAX_RESOLUTION} are allowed"
        )
    # The whole run's peak from here on: what is resident now plus the model (predict_memory).
    resident = resident_memory()
    faces = expected_faces(len(pts), spacing, h)
    need = resident + predict_memory(shape, len(pts), faces, close_holes=close_holes)
    if max_memory is not None and need > max_memory:
        raise ResourceLimitError(
            f"a {shape[0]}x{shape[1]}x{shape[2]} grid needs about {need / 2**20:.0f} MiB (this process holds "
            f"{resident / 2**20:.0f} MiB of it already), over max_memory={max_memory / 2**20:.0f} MiB; "
            "lower the resolution"
        )

    src_pts, src_nrm, src_local = pts, nrm, local  # the caller's order: the fill's sums take it
    if close_holes:
        view_directions, viewpoints = _check_views(view_directions, viewpoints, len(pts))
    pts, nrm, widths = order_samples(pts, nrm, origin, h, bw, shape, spacing, sigma_factor, local)

    info = {
        "method": method,
        "spacing": spacing,
        "sigma": sigma,
        "sigma_adaptive": local is not None,
        "sigma_p99": float(np.percentile(widths, 99)) if len(widths) else sigma,
        "band": bw,
        "padding": padding,
        "k": int(k),
        "close_holes": bool(close_holes),
    }
    values = nan_filled(shape)
    n_band = _evaluate(pts, nrm, origin, h, shape, bw, method, widths, values)
    # the field is finite at every band point (the nearest sample's weight is ~1), so the band is where it is
    vflat = values.reshape(-1)
    flat = _kernels.defined_indices(vflat)
    _check_band(flat, n_band)
    info["points_evaluated"] = n_band
    need = resident + predict_memory(shape, len(pts), faces, n_band=len(flat), close_holes=close_holes)
    info["predicted_memory_mb"] = round(need / 2**20, 1)
    if max_memory is not None:
        if need > max_memory:
            raise ResourceLimitError(
                f"the band holds {len(flat)} grid points; the field needs about {need / 2**20:.0f} MiB, "
                f"over max_memory={max_memory / 2**20:.0f} MiB; lower the resolution or the band"
            )

    if close_holes:
        from recon.sdf.fill import fill_undefined

        # each sample stands for its local spacing squared of surface (overlapping scans: less each)
        areas = (np.full(len(src_pts), spacing) if src_local is None else np.maximum(src_local, 1e-3 * spacing)) ** 2
        evaluated_bits = np.packbits(np.isfinite(vflat))
        info.update(fill_undefined(values, origin, h, bw, src_pts, src_nrm, areas, flat=flat,
                                   view_directions=view_directions, viewpoints=viewpoints))
        info["holes_closed"] = True
    else:
        evaluated_bits = None
        sign, runs, is_open = _resolve_sign(values, bw, flat, sign_tolerance)
        del runs
        info.update(sign)
        info["holes_closed"] = False
    del flat
    info["defined"] = int(_kernels.count_finite(vflat))
    sample_sigma = sample_sigmas(len(src_pts), spacing, sigma_factor, src_local)
    return SDFGrid(values=values, origin=origin, voxel_size=float(h), resolution=int(max(shape) - 1), info=info,
                   evaluated_bits=evaluated_bits, sample_sigma=sample_sigma)


def _check_views(view_directions, viewpoints, n):
    out = []
    for name, arr in (("view_directions", view_directions), ("viewpoints", viewpoints)):
        if arr is not None:
            arr = _as_points(arr, name)
            if len(arr) != n:
                raise InvalidInputError(f"{name} must have one row per point ({n}), got {len(arr)}")
        out.append(arr)
    if out[0] is not None and out[1] is not None:
        out[1] = None  # a direction per sample is the finer statement
    return out


def brick_pairs(pts, origin, h, band, bsize, shape, *, closed):
    """The bricks of the grid that samples' band balls meet, and which samples meet each.

    Brick ``q`` (per axis) holds the grid points ``[q * bsize, (q + 1) * bsize)``
    (``closed=False``: disjoint, the dense grid's windows) or
    ``[q * bsize, (q + 1) * bsize]`` (``closed=True``: neighbours share a face,
    the octree's bricks).  Bricks no ball meets are left out.

    Parameters
    ----------
    pts : (N, 3) float64
    origin : (3,) float64
    h, band : float
    bsize : int
        Cells (grid steps) per brick side.
    shape : tuple of 3 int
        Grid points per axis.
    closed : bool

    Returns
    -------
    brick_ids : (nb,) int64
        Flat ids of the bricks met, increasing (C order over ``nb_axes``).
    brick_lo : (nb, 3) int64
        Their lowest grid points.
    start : (nb + 1,) int64, samples : (P,) int64
        Brick ``b`` is met by ``samples[start[b]:start[b + 1]]``, increasing: the
        order every grid point's sums are taken in, whatever brick holds it.
    nb_axes : (3,) int64
        Bricks per axis.
    """
    if closed:
        nb_axes = np.array([max(1, -(-(n - 1) // bsize)) for n in shape], dtype=np.int64)
    else:
        nb_axes = np.array([-(-n // bsize) for n in shape], dtype=np.int64)
    # the ball holds the points [c - rb, c + rb] (c = (p - origin) / h, rb = band / h); point x lies
    # in the bricks ceil(x / B) - 1 <= q <= floor(x / B) (closed) or q = floor(x / B) (half-open)
    lo = np.empty((len(pts), 3), np.int32)  # brick coordinates (< 2**31): half the memory of int64
    hi = np.empty((len(pts), 3), np.int32)
    _kernels.brick_ranges(np.ascontiguousarray(pts, dtype=np.float64), np.asarray(origin, dtype=np.float64),
                          float(h), float(band / h), int(bsize), bool(closed), nb_axes, lo, hi)
    brick_ids, start, smp = _kernels.brick_lists(lo, hi,
                                                 int(nb_axes[1]), int(nb_axes[2]), int(np.prod(nb_axes)))
    q = np.stack([brick_ids // (nb_axes[1] * nb_axes[2]), (brick_ids // nb_axes[2]) % nb_axes[1],
                  brick_ids % nb_axes[2]], axis=1)
    brick_lo = np.ascontiguousarray(q * bsize, dtype=np.int64)
    return brick_ids, brick_lo, start, smp, nb_axes


def _evaluate(pts, nrm, origin, h, shape, band, method, sigma, values, mask=None):
    """Write the field at the grid points within ``band`` of a sample (and in ``mask``) into ``values``.

    Parameters
    ----------
    sigma : (N,) float64
        Per-sample Gaussian widths (:func:`sample_widths`).
    values : (nx, ny, nz) float32, C-contiguous, in/out
        Points outside the band (or the mask) are not touched.
    mask : (nx * ny * nz,) bool, optional
        Where to write; bricks without a point of it are not evaluated.

    Returns
    -------
    int
        Points written.
    """
    nx, ny, nz = shape
    _, brick_lo, start, samples, _ = brick_pairs(pts, origin, h, band, _BRICK, shape, closed=False)
    mask = np.zeros(0, dtype=bool) if mask is None else np.ascontiguousarray(mask, dtype=bool)
    n_written = np.zeros(len(brick_lo), dtype=np.int64)
    # bricks differ widely in work: hand them to the threads one at a time, not in equal runs
    old_chunk = numba.set_parallel_chunksize(1)
    try:
        _kernels.evaluate_grid(pts, nrm, origin, float(h), nx, ny, nz, float(band), sigma,
                               _METHOD_CODE[method], _BRICK, brick_lo, start, samples, mask, values.reshape(-1),
                               n_written)
    finally:
        numba.set_parallel_chunksize(old_chunk)
    return int(n_written.sum())


def evaluate_box(pts, nrm, origin, h, shape, band, method, sigma, lo, hi):
    """The field on the box of grid points ``[lo, hi)`` (per axis) of the grid ``(origin, h, shape)``.

    ``pts``, ``nrm``, ``sigma`` as :func:`_evaluate` sees them (unit normals, :func:`order_samples`'
    order); every sample whose band ball meets the box must be among them.  Each value is the
    one :func:`sample_sdf` computes at that grid point, bit for bit (the tiles of ``recon.jobs.tiles``
    rely on it); NaN outside the band.

    Returns
    -------
    values : (hi - lo) float32, C order
    n_band : int
        Points of the box within the band.
    """
    lo = np.asarray(lo, dtype=np.int64)
    box = tuple(int(b - a) for a, b in zip(lo, hi))
    values = nan_filled(box)
    if len(pts) == 0 or min(box) <= 0:
        return values, 0
    _, brick_lo, start, samples, _ = brick_pairs(pts, origin, h, band, _BRICK, shape, closed=False)
    n_written = np.zeros(len(brick_lo), dtype=np.int64)
    old_chunk = numba.set_parallel_chunksize(1)
    try:
        _kernels.evaluate_grid_box(pts, nrm, np.asarray(origin, dtype=np.float64), float(h), lo, *box, float(band),
                                   sigma, _METHOD_CODE[method], _BRICK, brick_lo, start, samples, values.reshape(-1),
                                   n_written)
    finally:
        numba.set_parallel_chunksize(old_chunk)
    return values, int(n_written.sum())


def _check_band(flat, expected):
    if len(flat) != expected:  # pragma: no cover - would mean a NaN field value inside the band
        raise RuntimeError(f"{expected} band points were evaluated but {len(flat)} hold a value")


def resolve_sign(values, band, flat, *, tolerance=0.05):
    """Give a sign to the undefined points whose side of the surface is unambiguous; in place.

    Parameters
    ----------
    values : (nx, ny, nz) float32, C-contiguous
        NaN where undefined, evaluated distance elsewhere; modified in place.
    band : float
        Magnitude of the fill value.
    flat : (M,) int64
        Flat indices of the evaluated (finite) points.
    tolerance : float, default: 0.05
        Fraction of other-sign neighbours a region may have and still take a sign.

    Returns
    -------
    dict
        ``components``, ``inside_regions``, ``outside_regions``,
        ``open_regions``, ``open_region_points``, ``sign_resolved``,
        ``fill_dropped``; plus ``open_mask`` ((nx, ny, nz) bool, the open
        regions) and ``evaluated`` ((M,) float64, the values at ``flat``) for
        hole closing.
    """
    if not (isinstance(values, np.ndarray) and values.dtype == np.float32 and values.ndim == 3
            and values.flags.c_contiguous):
        raise InvalidInputError(
            f"values must be a C-contiguous (nx, ny, nz) float32 array (filled in place), got "
            f"{getattr(values, 'dtype', type(values).__name__)} of shape {np.shape(values)}"
        )
    flat = np.ascontiguousarray(flat, dtype=np.int64)
    out, runs, is_open = _resolve_sign(values, band, flat, tolerance)
    open_mask = np.zeros(values.shape, dtype=bool)
    if is_open.any():
        _kernels.runs_mask(*runs, is_open, values.shape[2], open_mask.reshape(-1))
    out["open_mask"] = open_mask
    out["evaluated"] = values.reshape(-1)[flat].astype(np.float64)
    return out


def _resolve_sign(values, band, flat, tolerance):
    """:func:`resolve_sign` without its hole-closing extras.

    Works on the runs of undefined points (``_kernels.nan_runs``), never on a
    grid-sized label array: besides ``values`` it allocates memory in proportion
    to the grid rows and the components only.

    Returns
    -------
    out : dict
        The counts of :func:`resolve_sign`.
    runs : tuple
        ``(row_start, run_k0, run_k1, run_label)`` of the points that were
        undefined on entry.
    is_open : (components + 1,) bool
        The open components (index 0 unused).
    """
    nx, ny, nz = values.shape
    vflat = values.reshape(-1)
    row_start, run_k0, run_k1 = _kernels.nan_runs(vflat, nx, ny, nz)
    run_label, n_comp = _kernels.label_runs(row_start, run_k0, run_k1, nx, ny)
    runs = (row_start, run_k0, run_k1, run_label)
    out = {"components": int(n_comp), "inside_regions": 0, "outside_regions": 0, "open_regions": 0,
           "open_region_points": 0, "sign_resolved": 0, "fill_dropped": 0}
    if n_comp == 0:
        return out, runs, np.zeros(1, dtype=bool)
    votes = _kernels.count_votes(vflat, flat, row_start, run_k0, run_label, nx, ny, nz, n_comp)
    sizes, border = _kernels.component_sizes(row_start, run_k0, run_k1, run_label, nx, ny, nz, n_comp)
    pos = votes[:, 0].astype(np.float64)
    neg = votes[:, 1].astype(np.float64)
    total = np.maximum(pos + neg, 1.0)
    neg_frac = neg / total
    inside = (~border) & (neg_frac >= 1.0 - tolerance) & (neg > 0)
    outside = (border & (neg_frac <= tolerance)) | ((~border) & (neg_frac <= tolerance))
    fill = np.full(n_comp + 1, np.nan, dtype=np.float32)
    fill[outside] = band
    fill[inside] = -band
    fill[0] = np.nan
    is_open = ~(inside | outside)
    is_open[0] = False
    # mark the fills that would contradict the data first (they are still NaN), then fill
    dropped = _kernels.drop_contradicting_fill(vflat, row_start, run_k0, run_k1, run_label, fill, nx, ny, nz)
    _kernels.fill_runs(vflat, row_start, run_k0, run_k1, run_label, fill, nz)
    out.update(
        inside_regions=int(inside[1:].sum()),
        outside_regions=int(outside[1:].sum()),
        open_regions=int(is_open.sum()),
        open_region_points=int(sizes[is_open].sum()),
        sign_resolved=int(sizes[1:][(inside | outside)[1:]].sum()) - int(dropped),
        fill_dropped=int(dropped),
    )
    return out, runs, is_open
