"""Closing holes: the band-limited distance extended through the space no scanner saw.

:func:`sample_sdf` defines the signed distance only within a band of the samples.  Where the
scans missed part of the surface (the base of an object on a turntable, deep folds, the back a
few views did not reach) the band has a hole, and the zero set an open boundary.  With
``close_holes`` the undefined grid points get values from :func:`fill_undefined`, in the manner
of Davis, Marschner, Garr and Levoy ("Filling holes in complex surfaces using volumetric
diffusion", 3DPVT 2002): the band's values stay fixed and the field is extended through the
rest of the grid as a solution of Laplace's equation, so its zero set continues the data's
surface across every hole as a membrane (smooth, and free of floating debris: a harmonic
function has no extremum away from its fixed values, so every piece of the zero set it adds
leans on the data).

What is fixed, besides the band, is decided on a coarse lattice (``coarse_cells`` cells along
the longest side at most), far from the data only (``free_margin`` coarse nodes):

* *lines of sight*: where the scanner's position (a PCD's VIEWPOINT) or viewing direction (a
  ``.conf``'s scans, looking along +z of each scan's frame) is known, the space between the
  sensor and each sample is empty (space carving, as in Curless and Levoy's VRIP, 1996):
  those nodes are outside;
* elsewhere the *inside/outside indicator* of the oriented samples: the solution of
  ``lap(chi) = -div(V)`` for the field ``V`` of area-weighted normals, with ``chi = 0`` far
  beyond the grid (Kazhdan's indicator; the free-space solution is the generalized winding
  number of Barill et al. 2018, which its padded Dirichlet solve approximates): well above its
  median at the samples is inside (1/2 for a closed surface, less for a scan open on a side:
  Poisson reconstruction's iso-value), well below outside.  Within ``CHI_MARGIN`` of that
  level it fixes nothing: where a wall is unseen (a bore, the back of a fold) the coarse
  indicator only ramps across the gap, its level set sits anywhere in it, and pinning nodes
  there pulled the membrane off the data; the diffusion decides those nodes;
* the grid's border is outside, so the zero set is closed even for an open scan (a terrain,
  one view of a room), which the report then shows as mostly lid.

The solve runs coarse to fine (a cascade): the far field's lattice and coarser ones relax
everywhere, from a few cells up, then on each finer lattice the coarser solution interpolated and relaxed
(red-black Gauss-Seidel) in a zone around its zero crossings, down to the grid itself, where
only undefined points change.  Sign convention as the grid's: positive outside.
"""

from __future__ import annotations

import math

import numpy as np

from recon.errors import InvalidInputError
from recon.sdf import _fill_kernels as _fk
from recon.sdf import _kernels

COARSE_CELLS = 64
"""Cells along the longest side of the coarsest lattice at most."""
FREE_MARGIN = 3
"""Coarse nodes nearer than this to the data's band take no inside/outside constraint."""
CARVE_MARGIN = 2
"""Coarse nodes nearer than this to the band are not carved by lines of sight."""
CHI_MARGIN = 0.35
"""Indicator values within this of its level fix nothing (the diffusion decides there).  Chosen on
the virtual bracket and cup of ``benchmarks/bench_close_holes.py`` at 256 cells (two-sided mean
distance / diagonal, Poisson depth 8: 9.7e-4 and 1.18e-2): bracket 2.0e-3 at 0, 1.29e-3 at 0.25,
1.07e-3 at 0.3, 8.8e-4 at 0.35; cup 5.6e-3, 5.0e-3, 5.4e-3, 7.4e-3.  Only 0.35 puts both below
Poisson; the cup pays for the bracket's bore."""
ZONE = 4
"""Nodes (of each lattice) within this taxicab distance of a sign change are relaxed."""
SWEEPS = 12
OMEGA = 1.6


def level_shape(shape, f: int) -> tuple[int, int, int]:
    """Nodes per axis of the lattice of every ``f``-th grid point, covering the grid."""
    return tuple(int(-(-(n - 1) // f)) + 1 for n in shape)


def coarsest_factor(shape, coarse_cells: int = COARSE_CELLS) -> int:
    """The smallest power of two ``F >= 2`` with ``(max(shape) - 1) / F <= coarse_cells``."""
    f = 2
    while (max(shape) - 1) / f > coarse_cells:
        f *= 2
    return f


def indicator(points, area_normals, origin, H, shape, pad=None) -> np.ndarray:
    """Inside/outside indicator of oriented samples on the lattice ``origin + H * (i, j, k)``.

    Solves ``lap(chi) = -div(V)``, ``V`` the samples' area-weighted normals splatted on the
    staggered edges of the lattice padded by ``pad`` nodes a side (default a quarter of its
    largest side, at least 8), with ``chi = 0`` beyond the padding (a sine transform solves it
    exactly).  About 1 inside a closed surface, 0 outside, 1/2 across a hole's mouth.

    Parameters
    ----------
    points : (N, 3) float64
    area_normals : (N, 3) float64
        Outward normals times the area each sample stands for.
    origin : (3,) float64
    H : float
    shape : tuple of 3 int
        Lattice nodes per axis.

    Returns
    -------
    (nx, ny, nz) float64
    """
    from scipy.fft import dstn, idstn

    pad = int(pad if pad is not None else max(8, max(shape) // 4))
    mx, my, mz = (int(n) + 2 * pad for n in shape)
    vx = np.zeros((mx - 1) * my * mz)
    vy = np.zeros(mx * (my - 1) * mz)
    vz = np.zeros(mx * my * (mz - 1))
    _fk.splat_normals(np.ascontiguousarray(points, dtype=np.float64),
                      np.ascontiguousarray(area_normals, dtype=np.float64),
                      np.asarray(origin, dtype=np.float64), float(H), pad, mx, my, mz, vx, vy, vz)
    vx = vx.reshape(mx - 1, my, mz)
    vy = vy.reshape(mx, my - 1, mz)
    vz = vz.reshape(mx, my, mz - 1)
    # divergence at the nodes of the flux densities (per volume H**3) through the edges
    div = np.zeros((mx, my, mz))
    div[:-1] += vx
    div[1:] -= vx
    div[:, :-1] += vy
    div[:, 1:] -= vy
    div[:, :, :-1] += vz
    div[:, :, 1:] -= vz
    div /= H**4
    lam = [(2.0 * np.cos(np.pi * np.arange(1, m + 1) / (m + 1)) - 2.0) / H**2 for m in (mx, my, mz)]
    denom = lam[0][:, None, None] + lam[1][None, :, None] + lam[2][None, None, :]
    chi = idstn(dstn(-div, type=1) / denom, type=1)
    nx, ny, nz = (int(n) for n in shape)
    return np.ascontiguousarray(chi[pad:pad + nx, pad:pad + ny, pad:pad + nz])


def lines_of_sight(points, origin, H, shape, start, *, view_directions=None, viewpoints=None) -> np.ndarray:
    """Lattice nodes some sample's line of sight crosses, from ``start`` (world units) beyond it.

    ``view_directions`` (unit, from the surface toward the sensor: rays run out of the grid) or
    ``viewpoints`` (sensor positions: rays end there), one row per sample.

    Returns
    -------
    (nx, ny, nz) bool
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if view_directions is not None:
        d = np.asarray(view_directions, dtype=np.float64)
        length = np.full(len(pts), np.inf)
    else:
        d = np.asarray(viewpoints, dtype=np.float64) - pts
        length = np.linalg.norm(d, axis=1)
    norm = np.linalg.norm(d, axis=1)
    ok = norm > 0
    d = np.where(ok[:, None], d / np.where(ok, norm, 1.0)[:, None], 0.0)
    length = np.where(ok, length, 0.0)
    carved = np.zeros(int(np.prod(shape)), dtype=np.uint8)
    nx, ny, nz = (int(n) for n in shape)
    _fk.carve(pts, np.ascontiguousarray(d), np.ascontiguousarray(length), np.asarray(origin, dtype=np.float64),
              float(H), nx, ny, nz, float(start), carved)
    return carved.reshape(shape).astype(bool)


def _border_outside(u, shape, grid_shape, f, B):
    """Set the lattice's border nodes, and nodes beyond the grid, to ``B`` where still free (NaN)."""
    border = np.zeros(shape, dtype=bool)
    border[[0, -1], :, :] = True
    border[:, [0, -1], :] = True
    border[:, :, [0, -1]] = True
    beyond = [np.arange(n) * f > m - 1 for n, m in zip(shape, grid_shape)]
    border[beyond[0], :, :] = True
    border[:, beyond[1], :] = True
    border[:, :, beyond[2]] = True
    border = border.reshape(-1) & np.isnan(u)
    u[border] = B


def _relax_where_changing(u, free, shape, zone, sweeps):
    """Relax the free nodes within ``zone`` of a sign change of ``u``; the count relaxed."""
    nx, ny, nz = shape
    dist = np.empty(u.size, dtype=np.uint16)
    _fk.sign_change_seeds(u, free, nx, ny, nz, dist)
    _kernels.taxicab_distance(dist, nx, ny, nz)
    red, black = _fk.zone_indices(dist, ~free, int(zone), nx, ny, nz)
    _fk.relax(u, red, black, nx, ny, nz, int(sweeps), OMEGA)
    return len(red) + len(black)


def fill_undefined(values, origin, h, band, points, normals, areas, *, view_directions=None, viewpoints=None,
                   flat=None, coarse_cells=COARSE_CELLS, free_margin=FREE_MARGIN, zone=ZONE, sweeps=SWEEPS):
    """Give every undefined (NaN) grid point a value by diffusion from the band; in place.

    Parameters
    ----------
    values : (nx, ny, nz) float32, C-contiguous
        The band-limited distance, NaN outside the band; on return finite everywhere.
    origin : (3,) float64
    h : float
        Grid spacing.
    band : float
        Magnitude of the fixed far-field values (the band's width: the band's own extremes).
    points, normals : (N, 3) float64
        The samples and their outward unit normals.
    areas : (N,) float64
        Area each sample stands for (its local spacing squared).
    view_directions, viewpoints : (N, 3) float64, optional
        Lines of sight (see :func:`lines_of_sight`).
    flat : (M,) int64, optional
        The finite points' flat indices, increasing, when the caller has them.

    Returns
    -------
    dict
        ``fill_levels`` (lattice factors, coarsest first), ``fill_coarse_shape``,
        ``filled_points``, ``fill_fixed_inside`` / ``fill_fixed_outside`` (coarse nodes fixed by
        the indicator or the lines of sight), ``fill_carved`` (coarse nodes a line of sight
        crossed), ``fill_relaxed`` (nodes relaxed, all lattices), ``lines_of_sight``.
    """
    if not (isinstance(values, np.ndarray) and values.dtype == np.float32 and values.ndim == 3
            and values.flags.c_contiguous):
        raise InvalidInputError("values must be a C-contiguous (nx, ny, nz) float32 array (filled in place)")
    shape = tuple(int(n) for n in values.shape)
    nx, ny, nz = shape
    vflat = values.reshape(-1)
    B = float(band)
    flat = _kernels.defined_indices(vflat) if flat is None else np.ascontiguousarray(flat, dtype=np.int64)
    F = coarsest_factor(shape, coarse_cells)
    info = {"filled_points": int(vflat.size - len(flat)), "fill_fixed_inside": 0, "fill_fixed_outside": 0,
            "fill_carved": 0, "fill_relaxed": 0, "fill_nudged": 0,
            "lines_of_sight": "directions" if view_directions is not None else
            ("viewpoints" if viewpoints is not None else "none")}
    if info["filled_points"] == 0:
        info.update(fill_levels=[1], fill_coarse_shape=list(shape))
        return info

    # The lattices from the grid's (factor 1) to the coarsest, NaN at their free nodes: each holds
    # the band's means near its nodes and, outside, its border; the coarsest also the far field.
    lattices = {}
    f = 2
    while f <= F:
        lshape = level_shape(shape, f)
        u = np.full(int(np.prod(lshape)), np.nan)
        fixed = np.zeros(u.size, dtype=bool)
        _fk.restrict_indices(flat, vflat, nx, ny, nz, f, *lshape, u, fixed)
        _border_outside(u, lshape, shape, f, B)
        lattices[f] = (u, lshape)
        f *= 2
    if F > 1:
        u, lshape = lattices[F]
        band_fixed = fixed
        info["fill_coarse_shape"] = list(lshape)
        _constrain_far_field(u, band_fixed, lshape, origin, h * F, B, points, normals, areas,
                             view_directions, viewpoints, free_margin, info)
    # Coarser still, down to a few cells, by the same means, for the solve's start.
    top = F
    while max(lattices[top][1]) > 9:
        cu, cs = lattices[top]
        lshape = level_shape(cs, 2)
        u = np.full(int(np.prod(lshape)), np.nan)
        _fk.restrict_band(cu, *cs, 2, *lshape, u, np.zeros(u.size, dtype=bool))
        _border_outside(u, lshape, cs, 2, B)
        top *= 2
        lattices[top] = (u, lshape)
    levels = sorted(lattices, reverse=True) + [1]
    info["fill_levels"] = levels

    prev = None
    for f in levels:
        if f == 1:
            # the grid itself: only its undefined points near the factor-2 solution's zero set move
            u2, s2 = prev
            dist = np.empty(u2.size, dtype=np.uint16)
            _fk.sign_change_seeds(u2, np.zeros(0, dtype=bool), *s2, dist)
            _kernels.taxicab_distance(dist, *s2)
            near = _fk.within(dist, max(1, (int(zone) + 1) // 2))
            del dist
            red, black = _fk.split_colours(_fk.child_zone(near, s2[1], s2[2], vflat, nx, ny, nz), ny, nz)
            _fk.prolong(u2, *s2, 2, vflat, nx, ny, nz)
            _fk.relax(vflat, red, black, nx, ny, nz, int(sweeps), OMEGA)
            info["fill_relaxed"] += len(red) + len(black)
            # A filled value exactly at the level (symmetric shapes make them: the mean of +B and
            # -B) would put marching cubes' vertices on grid points, i.e. zero-area faces: nudge
            # it outward by far less than a voxel.  Evaluated values are the data's and stay.
            zero = np.flatnonzero(vflat == 0)
            if len(zero):
                at = np.minimum(np.searchsorted(flat, zero), len(flat) - 1)
                nudge = zero[flat[at] != zero] if len(flat) else zero
                vflat[nudge] = np.float32(1e-4 * h)
                info["fill_nudged"] = int(len(nudge))
            break
        u, lshape = lattices[f]
        free = np.isnan(u)
        if prev is None:
            u[free] = 0.0
        else:
            _fk.prolong(prev[0], *prev[1], 2, u, *lshape)
        if f >= F:  # the coarse lattices relax everywhere (a cascade from the coarsest)
            red, black = _fk.zone_indices(np.zeros(u.size, dtype=np.uint16), ~free, 0, *lshape)  # all free nodes
            _fk.relax(u, red, black, *lshape, int(sweeps) * (4 if prev is None else 2), OMEGA)
            info["fill_relaxed"] += len(red) + len(black)
        else:
            info["fill_relaxed"] += _relax_where_changing(u, free, lshape, zone, sweeps)
        prev = (u, lshape)
        del lattices[f]
    return info


def _constrain_far_field(u, band_fixed, shape, origin, H, B, points, normals, areas, view_directions,
                         viewpoints, free_margin, info):
    """Fix the free (NaN) coarse nodes far from the band: outside where a line of sight crossed or
    the indicator is well below its level, inside where it is well above; nodes near the band,
    and where the indicator is undecided, stay free."""
    nx, ny, nz = shape
    dist = np.where(band_fixed, np.uint16(0), np.uint16(_kernels._FAR))
    _kernels.taxicab_distance(dist, nx, ny, nz)
    chi = indicator(points, normals * np.asarray(areas, dtype=np.float64)[:, None], origin, H, shape).reshape(-1)
    free = np.isnan(u)
    outside = np.zeros(u.size, dtype=bool)
    if view_directions is not None or viewpoints is not None:
        carved = lines_of_sight(points, origin, H, shape, start=(CARVE_MARGIN + 0.5) * H,
                                view_directions=view_directions, viewpoints=viewpoints).reshape(-1)
        info["fill_carved"] = int(carved.sum())
        outside |= carved & (dist >= CARVE_MARGIN)
    # The level is the indicator's median at the samples (Kazhdan's choice of iso-value, with
    # the median for robustness): 1/2 for a closed surface, less for a scan open on a side.
    from scipy.ndimage import map_coordinates

    at_samples = map_coordinates(chi.reshape(shape), ((np.asarray(points) - origin) / H).T, order=1, mode="nearest")
    level = float(np.clip(np.median(at_samples), 0.05, 0.95))
    far = dist >= int(free_margin)
    inside = free & far & ~outside & (chi > level + CHI_MARGIN)
    outside = free & (outside | (far & (chi <= level - CHI_MARGIN)))
    u[inside] = -B
    u[outside] = B
    info["fill_fixed_inside"] = int(inside.sum())
    info["fill_fixed_outside"] = int(outside.sum())
    info["indicator_range"] = [float(chi.min()), float(chi.max())]
    info["indicator_level"] = level
