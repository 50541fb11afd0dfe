"""Marching cubes over a regular grid: validation, then the numba kernels.

See :mod:`recon.extract.tables` for the case table and its ambiguous-face rule,
and :mod:`recon.extract._kernels` for the passes over packed sign bits (with
the cells' keep bits too when there is a mask or a non-finite value; one
driver, so both number the output alike).
"""

from __future__ import annotations

import numbers

import numpy as np

from recon.errors import InvalidInputError, NoSurfaceError
from recon.extract import _kernels
from recon.extract.tables import case_table
from recon.mesh.mesh import Mesh


def _vector3(value, name: str, *, positive: bool) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be 3 numbers, got {value!r}") from None
    if arr.shape != (3,):
        raise InvalidInputError(f"{name} must be 3 numbers (one per axis), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be finite, got {tuple(arr.tolist())}")
    if positive and not np.all(arr > 0):
        raise InvalidInputError(f"{name} must be positive along every axis, got {tuple(arr.tolist())}")
    return arr


def _validate_volume(volume) -> np.ndarray:
    if not isinstance(volume, np.ndarray):
        try:
            volume = np.asarray(volume)
        except Exception as exc:  # ragged lists and the like
            raise InvalidInputError(f"volume must be a 3-D numeric array, got {type(volume).__name__}: {exc}") from None
    if volume.ndim != 3:
        raise InvalidInputError(f"volume must be 3-D, got {volume.ndim}-D with shape {volume.shape}")
    if min(volume.shape) < 2:
        raise InvalidInputError(f"volume must be at least 2 points along every axis, got shape {volume.shape}")
    kind = volume.dtype.kind
    if kind not in "iuf":
        raise InvalidInputError(f"volume must be real numbers (integer or float), got dtype {volume.dtype}")
    if kind == "f" and volume.dtype.itemsize >= 4 and volume.dtype.itemsize <= 8:
        return np.ascontiguousarray(volume)
    # integers and float16 are widened; float32 / float64 are used as they are
    target = np.float32 if volume.dtype == np.float16 else np.float64
    return np.ascontiguousarray(volume, dtype=target)


def _validate_level(level) -> float:
    if isinstance(level, (bool, np.bool_)) or not isinstance(level, numbers.Real):
        raise InvalidInputError(f"level must be a real number, got {type(level).__name__} {level!r}")
    level = float(level)
    if not np.isfinite(level):
        raise InvalidInputError(f"level must be finite, got {level}")
    return level + 0.0  # -0.0 -> 0.0 (the same level; keeps printed messages tidy)


def marching_cubes(volume, level=0.0, *, spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0), mask=None) -> Mesh:
    """Extract the ``level`` isosurface of a regular grid as a closed, oriented mesh.

    Parameters
    ----------
    volume : (n0, n1, n2) float32 or float64 array
        Grid values; each side at least 2.  Integer and float16 grids are
        widened (float64 / float32).  Non-finite values (NaN, +-inf) count as
        masked.
    level : float, default: 0.0
        Isovalue.  A point is *inside* when its value is strictly below
        ``level``; a value equal to the level (or ``-0.0`` against ``0.0``) is
        outside, so its vertices may land exactly on grid points (zero-area
        triangles are then possible; connectivity stays manifold because
        vertices are identified by grid edge, never by position).
    spacing : (3,) float, default: (1, 1, 1)
        Grid step along axes 0, 1, 2; positive.
    origin : (3,) float, default: (0, 0, 0)
        World position of grid point (0, 0, 0).  Grid point ``(i, j, k)`` is at
        ``origin + (i, j, k) * spacing`` (scikit-image's convention, plus origin).
    mask : (n0, n1, n2) bool array, optional
        Per grid point, True = keep.  A *cell* is used only when all 8 of its
        corners are kept and finite; dropped cells leave open boundaries.
        Where only two diagonally opposite cells around a grid edge are kept,
        that edge gets one vertex per cell (same position) so the mesh has no
        pinched vertex.

    Returns
    -------
    Mesh
        ``vertices`` (V, 3) float64, one per crossing grid edge (two at the
        pinches above), linearly interpolated from the edge's two values;
        ``faces`` (F, 3) int64 with ``(b - a) x (c - a)`` pointing toward
        increasing values (outward for a distance positive outside, as
        scikit-image's default ``gradient_direction='descent'``).  On a grid
        whose border points are all outside and without mask, the mesh is a
        closed, consistently oriented 2-manifold.

    Raises
    ------
    InvalidInputError
        ``volume`` not 3-D, a side shorter than 2, not real-valued; ``level``
        not a finite number or outside the range of the finite unmasked
        values; bad ``spacing``, ``origin`` or ``mask``.
    NoSurfaceError
        No kept cell crosses the level.

    Notes
    -----
    Memory: besides the output, int64 tables of ``n0 * n1 * 4`` entries and
    the sign and finite bits, ``n0 * n1 * (n2 // 64 + 1)`` uint64 each (about
    one bit per grid point); with a mask or non-finite values also the cells'
    keep bits, ``(n0 + 2) * (n1 + 2) * (n2 // 64 + 2)`` uint64.  A band-limited
    grid (NaN outside a band) runs at about the speed of the same grid filled.
    """
    vol = _validate_volume(volume)
    level = _validate_level(level)
    spacing = _vector3(spacing, "spacing", positive=True)
    origin = _vector3(origin, "origin", positive=False)
    use_mask = mask is not None
    if use_mask:
        mask = np.asarray(mask)
        if mask.shape != vol.shape:
            raise InvalidInputError(f"mask must have the volume's shape {vol.shape}, got {mask.shape}")
        if mask.dtype != np.bool_:
            raise InvalidInputError(f"mask must be a bool array (True = keep), got dtype {mask.dtype}")
        mask = np.ascontiguousarray(mask)

    n0, n1, n2 = vol.shape
    # pass 1: sign and finite bits; it also tells whether every value is finite
    thr = _threshold(level, vol.dtype)
    words = n2 // 64 + 1
    signs = np.empty((n0, n1, words), dtype=np.uint64)
    finite = np.empty((n0, n1, words), dtype=np.uint64)
    snonfinite = np.empty(n0, dtype=np.int64)
    _kernels.classify_signs(vol, thr, signs, finite, snonfinite)
    if not use_mask and not snonfinite.any():
        del finite
        kept = np.zeros((1, 1, 1), dtype=np.uint64)
        active = np.zeros((1, 1), dtype=np.uint8)
        use_kept = False
    else:
        if use_mask:
            _kernels.mask_finite(mask, finite)
        kept = np.empty((n0 + 2, n1 + 2, words + 1), dtype=np.uint64)
        active = np.empty((n0 + 2, n1 + 2), dtype=np.uint8)
        _kernels.keep_cells(finite, kept, active)
        del finite
        use_kept = True
    return _extract(vol, level, spacing, origin, signs, kept, active, use_kept, mask)


def _threshold(level: float, dtype) -> np.generic:
    """The value ``thr`` of ``dtype`` with ``v < thr`` exactly when ``v < level``
    (``level`` is float64; for float32 the smallest float32 not below it)."""
    with np.errstate(over="ignore"):
        thr = dtype.type(level)
    if float(thr) < level:
        thr = np.nextafter(thr, dtype.type(np.inf))
    return thr


def _extract(vol, level, spacing, origin, signs, kept, active, use_kept, mask) -> Mesh:
    """Passes 2-4 over the bits of pass 1 (``kept``: the cells' keep bits when ``use_kept``)."""
    case_ntri, case_tris = case_table()
    n0, n1, n2 = vol.shape
    vcount = np.empty((n0, n1, 3), dtype=np.int64)
    tcount = np.empty((n0 - 1, n1 - 1), dtype=np.int64)
    _kernels.count_signs(signs, kept, active, use_kept, n2, case_ntri, vcount, tcount)
    n_vertices = _kernels.exclusive_cumsum(vcount)
    n_faces = _kernels.exclusive_cumsum(tcount)
    if n_faces == 0:
        _refuse_empty(vol, level, mask, use_kept)
    verts = np.empty((n_vertices + n0, 3), dtype=np.float64)  # + one scratch row per slab
    faces = np.empty((n_faces, 3), dtype=np.int64)
    _kernels.emit_signs(
        vol, signs, kept, active, use_kept, level, case_ntri, case_tris, vcount, tcount, spacing, origin, verts, faces
    )
    return Mesh(verts[:n_vertices], faces)


def _refuse_empty(vol, level, mask, use_kept):
    """No triangle: say why (no kept finite value, the level outside their range, or no crossing)."""
    if use_kept:
        # the data range over kept finite values, by numpy (only on this error path)
        sel = vol[mask] if mask is not None else vol.ravel()
        sel = sel[np.isfinite(sel)]
        if sel.size == 0:
            what = "unmasked finite" if mask is not None else "finite"
            raise InvalidInputError(f"volume has no {what} values")
    else:
        sel = vol
    lo, hi = float(sel.min()), float(sel.max())
    if not lo <= level <= hi:
        raise InvalidInputError(f"level must lie within the data range [{lo:g}, {hi:g}], got {level:g}")
    raise NoSurfaceError(f"no surface found at level {level:g}")
