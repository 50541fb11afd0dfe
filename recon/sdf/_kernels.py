"""Numba kernels of the band-limited signed distance.

Contiguous typed arrays in, arrays out: no validation, no configuration, no I/O
(the public wrappers in ``grid.py`` and ``octree.py`` do that).  Every result is
independent of the thread count: the parallel kernels split the work into fixed
pieces (bricks of the grid, rows, x-slabs, fixed chunks of an array) that write
disjoint points, each piece done alone in a fixed order, and integer counts are
summed exactly.

Grid convention (shared with ``grid.py``): grid point ``(i, j, k)`` sits at
``origin + h * (i, j, k)``; its flat index is ``(i * ny + j) * nz + k`` (C order).

:func:`evaluate_window` is the one copy of the field's arithmetic: the dense
grid (:func:`evaluate_grid`) and the octree (``_octree_kernels.evaluate_blocks``)
both call it per window.  A grid point's value depends only on the samples
whose band ball holds it, visited in increasing sample index, with global
coordinates; so it is the same whichever window holds the point, bit for bit.
The work is ``n_samples * (band / h)**3``: it grows with the sampled surface,
not with the grid volume.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from recon._unionfind import find_root

# Weights below exp(-12) (6e-6 of the nearest sample's) are dropped: they change
# no value by more than rounding, and skipping them halves the work.
_WEIGHT_CUTOFF = 12.0


@njit(cache=True, inline="always")
def _ball_range(c, r, lo, hi):
    """Index range [a, b] of grid coordinates within ``r`` of continuous coordinate ``c``, clipped to [lo, hi]."""
    a = int(math.ceil(c - r))
    b = int(math.floor(c + r))
    if a < lo:
        a = lo
    if b > hi:
        b = hi
    return a, b


@njit(cache=True)
def evaluate_window(points, normals, origin, h, band, sigma, method, bx, by, bz, lx, ly, lz,
                    samples, d2, nearest, slot, val):
    """Field at the grid points of one window within ``band`` of a sample.

    The window is the box of ``lx * ly * lz`` grid points from global
    ``(bx, by, bz)``; local point ``(i, j, k)`` is entry ``(i * ly + j) * lz + k``
    of the scratch arrays.  Two passes over ``samples``, each visiting the
    window's points inside the sample's band ball:

    1. nearest sample and squared distance ``dmin**2`` (ties keep the earlier
       sample: replaced only on ``<``);
    2. (``method`` 1, 2) Gaussian-weighted sums of the tangent-plane terms, the
       weight of sample ``i`` at ``g`` being
       ``exp(-(|g - o_i|**2 / sigma_i**2 - ref))`` with ``ref`` the smallest
       ``|g - o_j|**2 / sigma_j**2`` met so far (starting from the nearest
       sample's, and the sums rescaled when a wider sample lowers it): so the
       largest weight is 1, nothing overflows or underflows however wide the
       band is, and the constant factor cancels in every ratio taken.  Weights
       below ``exp(-12)`` relative to the reference are skipped.

    Then ``hoppe`` (0) is ``(g - o) . n`` of the nearest sample, ``imls`` (1)
    and ``simls`` (2) come from :func:`weighted_values`; clipped to
    ``[-band, band]`` and stored as float32.

    Parameters
    ----------
    points, normals : (N, 3) float64
        All samples; normals of unit length.
    origin : (3,) float64
    h, band : float
        Grid spacing and band, world units.
    sigma : (N,) float64
        Gaussian width of each sample, world units (``recon.sdf.grid.sample_widths``).
    method : int
        0 hoppe, 1 imls, 2 simls.
    bx, by, bz, lx, ly, lz : int
        The window (inside the grid).
    samples : (S,) int64
        Indices of the samples whose band ball may meet the window, increasing
        (the order every grid point's sums are taken in; others are harmless).
    d2 : (lx * ly * lz,) float32, scratch
    nearest : (lx * ly * lz,) int32, scratch
    slot : (lx * ly * lz,) int32, out
        Compact index of each band point, -1 elsewhere.
    val : (lx * ly * lz,) float32, out
        The field; NaN outside the band.

    Returns
    -------
    int
        Band points in the window.
    """
    n_loc = lx * ly * lz
    for t in range(n_loc):
        d2[t] = np.inf
        nearest[t] = -1
        slot[t] = -1
        val[t] = np.nan
    rb = band / h
    rb2 = rb * rb
    for q in range(samples.shape[0]):
        s = samples[q]
        cx = (points[s, 0] - origin[0]) / h
        cy = (points[s, 1] - origin[1]) / h
        cz = (points[s, 2] - origin[2]) / h
        i0, i1 = _ball_range(cx, rb, bx, bx + lx - 1)
        for i in range(i0, i1 + 1):
            dx = i - cx
            rx = rb2 - dx * dx
            if rx < 0.0:
                continue
            j0, j1 = _ball_range(cy, math.sqrt(rx), by, by + ly - 1)
            for j in range(j0, j1 + 1):
                dy = j - cy
                ry = rx - dy * dy
                if ry < 0.0:
                    continue
                k0, k1 = _ball_range(cz, math.sqrt(ry), bz, bz + lz - 1)
                base = ((i - bx) * ly + (j - by)) * lz - bz
                for k in range(k0, k1 + 1):
                    dz = k - cz
                    dd = (dx * dx + dy * dy + dz * dz) * h * h
                    f = base + k
                    if dd < d2[f]:
                        d2[f] = dd
                        nearest[f] = s
    cut = np.float32(band * band)
    m = 0
    for t in range(n_loc):
        if d2[t] <= cut:
            slot[t] = m
            m += 1
    if m == 0:
        return 0
    hop = np.empty(m, np.float64)
    d2min = np.empty(m, np.float64)
    for t in range(n_loc):
        u = slot[t]
        if u >= 0:
            i = bx + t // (ly * lz)
            j = by + (t // lz) % ly
            k = bz + t % lz
            s = nearest[t]
            gx = origin[0] + h * i - points[s, 0]
            gy = origin[1] + h * j - points[s, 1]
            gz = origin[2] + h * k - points[s, 2]
            hop[u] = gx * normals[s, 0] + gy * normals[s, 1] + gz * normals[s, 2]
            d2min[u] = np.float64(d2[t]) / (sigma[s] * sigma[s])
    if method == 0:
        vals = hop
    else:
        acc = np.zeros((m, 8), np.float64)
        for q in range(samples.shape[0]):
            s = samples[q]
            px = points[s, 0]
            py = points[s, 1]
            pz = points[s, 2]
            n0 = normals[s, 0]
            n1 = normals[s, 1]
            n2 = normals[s, 2]
            inv_s2 = 1.0 / (sigma[s] * sigma[s])
            cx = (px - origin[0]) / h
            cy = (py - origin[1]) / h
            cz = (pz - origin[2]) / h
            i0, i1 = _ball_range(cx, rb, bx, bx + lx - 1)
            for i in range(i0, i1 + 1):
                dxv = i - cx
                rx = rb2 - dxv * dxv
                if rx < 0.0:
                    continue
                j0, j1 = _ball_range(cy, math.sqrt(rx), by, by + ly - 1)
                for j in range(j0, j1 + 1):
                    dyv = j - cy
                    ry = rx - dyv * dyv
                    if ry < 0.0:
                        continue
                    k0, k1 = _ball_range(cz, math.sqrt(ry), bz, bz + lz - 1)
                    base = ((i - bx) * ly + (j - by)) * lz - bz
                    for k in range(k0, k1 + 1):
                        t = slot[base + k]
                        if t < 0:
                            continue
                        gx = origin[0] + h * i - px
                        gy = origin[1] + h * j - py
                        gz = origin[2] + h * k - pz
                        arg = (gx * gx + gy * gy + gz * gz) * inv_s2 - d2min[t]
                        if arg > _WEIGHT_CUTOFF:
                            continue
                        if arg < 0.0:
                            # a wider sample outweighs the nearest: rescale the sums to it
                            # (streaming log-sum-exp), so no weight overflows
                            scale = math.exp(arg)
                            for c in range(8):
                                acc[t, c] *= scale
                            d2min[t] += arg
                            arg = 0.0
                        w = math.exp(-arg)
                        acc[t, 0] += w
                        acc[t, 1] += w * (gx * n0 + gy * n1 + gz * n2)
                        acc[t, 2] += w * n0
                        acc[t, 3] += w * n1
                        acc[t, 4] += w * n2
                        acc[t, 5] += w * gx
                        acc[t, 6] += w * gy
                        acc[t, 7] += w * gz
        vals = weighted_values(acc, method == 2, hop)
    for t in range(n_loc):
        u = slot[t]
        if u >= 0:
            v = vals[u]
            if v < -band:
                v = -band
            if v > band:
                v = band
            val[t] = np.float32(v)
    return m


@njit(cache=True)
def _any_in_box(mask, ny, nz, bx, by, bz, lx, ly, lz):
    for i in range(bx, bx + lx):
        for j in range(by, by + ly):
            base = (i * ny + j) * nz
            for k in range(bz, bz + lz):
                if mask[base + k]:
                    return True
    return False


@njit(cache=True)
def _evaluate_brick(points, normals, origin, h, band, sigma, method, bx, by, bz, lx, ly, lz, samples):
    """:func:`evaluate_window` with its scratch allocated here: ``(m, slot, val)``."""
    n_loc = lx * ly * lz
    d2 = np.empty(n_loc, np.float32)
    nearest = np.empty(n_loc, np.int32)
    slot = np.empty(n_loc, np.int32)
    val = np.empty(n_loc, np.float32)
    m = evaluate_window(points, normals, origin, h, band, sigma, method, bx, by, bz, lx, ly, lz,
                        samples, d2, nearest, slot, val)
    return m, slot, val


@njit(cache=True, parallel=True)
def evaluate_grid(points, normals, origin, h, nx, ny, nz, band, sigma, method, bsize,
                  brick_lo, pair_start, pair_sample, mask, values, n_written):
    """Evaluate the dense grid brick by brick, in parallel; write the field into ``values``.

    Bricks are disjoint windows of ``bsize`` points a side (fewer at the grid's
    far faces), so each grid point is written by exactly one brick: no races,
    and the result does not depend on the thread count.  Scratch is per brick.

    Parameters
    ----------
    points, normals, origin, h, band, sigma, method
        As :func:`evaluate_window`.
    nx, ny, nz : int
        Grid points per axis.
    bsize : int
    brick_lo : (nb, 3) int64
        Lowest grid point of each brick.
    pair_start : (nb + 1,) int64, pair_sample : (P,) int64
        Samples meeting brick ``b``: ``pair_sample[pair_start[b]:pair_start[b + 1]]``, increasing.
    mask : (nx * ny * nz,) bool, or (0,) bool
        Write only where true (bricks without such a point are skipped); empty: everywhere.
    values : (nx * ny * nz,) float32, in/out
        Band points (where ``mask``) get the field; the others are not touched.
    n_written : (nb,) int64, out
        Points written per brick.

    Bricks differ widely in work: call with ``numba.set_parallel_chunksize(1)``
    so that they are handed out one at a time (the wrapper does).
    """
    nb = brick_lo.shape[0]
    masked = mask.shape[0] > 0
    for b in prange(nb):
        bx = brick_lo[b, 0]
        by = brick_lo[b, 1]
        bz = brick_lo[b, 2]
        lx = min(bsize, nx - bx)
        ly = min(bsize, ny - by)
        lz = min(bsize, nz - bz)
        n_written[b] = 0
        if masked and not _any_in_box(mask, ny, nz, bx, by, bz, lx, ly, lz):
            continue
        n_loc = lx * ly * lz
        m, slot, val = _evaluate_brick(points, normals, origin, h, band, sigma, method, bx, by, bz, lx, ly, lz,
                                       pair_sample[pair_start[b]:pair_start[b + 1]])
        if m == 0:
            continue
        count = 0
        for t in range(n_loc):
            if slot[t] >= 0:
                g = ((bx + t // (ly * lz)) * ny + (by + (t // lz) % ly)) * nz + (bz + t % lz)
                if not masked or mask[g]:
                    values[g] = val[t]
                    count += 1
        n_written[b] = count


@njit(cache=True, parallel=True)
def evaluate_grid_box(points, normals, origin, h, box_lo, mx, my, mz, band, sigma, method, bsize,
                      brick_lo, pair_start, pair_sample, values, n_written):
    """:func:`evaluate_grid` on the box of ``mx * my * mz`` grid points from global ``box_lo``.

    The bricks are the whole grid's (``brick_lo`` global), each cut to the box; ``values`` is the
    box's own ``(mx * my * mz,)`` float32 array.  A point's value is what :func:`evaluate_grid`
    writes there, bit for bit (:func:`evaluate_window` works in global coordinates), so boxes
    evaluated apart (the tiles of ``recon.jobs.tiles``) agree with the whole grid and with each other.
    """
    nb = brick_lo.shape[0]
    for b in prange(nb):
        n_written[b] = 0
        x0 = max(brick_lo[b, 0], box_lo[0])
        y0 = max(brick_lo[b, 1], box_lo[1])
        z0 = max(brick_lo[b, 2], box_lo[2])
        lx = min(brick_lo[b, 0] + bsize, box_lo[0] + mx) - x0
        ly = min(brick_lo[b, 1] + bsize, box_lo[1] + my) - y0
        lz = min(brick_lo[b, 2] + bsize, box_lo[2] + mz) - z0
        if lx <= 0 or ly <= 0 or lz <= 0:
            continue
        m, slot, val = _evaluate_brick(points, normals, origin, h, band, sigma, method, x0, y0, z0, lx, ly, lz,
                                       pair_sample[pair_start[b]:pair_start[b + 1]])
        n_written[b] = m
        for t in range(slot.shape[0] if m else 0):  # box-local flat index of each band point
            if slot[t] >= 0:
                g = ((x0 - box_lo[0] + t // (ly * lz)) * my + (y0 - box_lo[1] + (t // lz) % ly)) * mz \
                    + (z0 - box_lo[2] + t % lz)
                values[g] = val[t]


@njit(cache=True, parallel=True)
def neighbour_means(vals, nbr, k):
    """``vals[nbr[:, :k + 1]].mean(axis=1)``, bit for bit: numpy sums a row of up to 128 values
    in eight interleaved partial sums, combined pairwise, then the rest in order (the caller
    keeps ``k + 1 <= 128``)."""
    n = nbr.shape[0]
    m = k + 1
    out = np.empty(n)
    for i in prange(n):
        if m < 8:
            s = 0.0
            for t in range(m):
                s += vals[nbr[i, t]]
        else:
            r0 = vals[nbr[i, 0]]
            r1 = vals[nbr[i, 1]]
            r2 = vals[nbr[i, 2]]
            r3 = vals[nbr[i, 3]]
            r4 = vals[nbr[i, 4]]
            r5 = vals[nbr[i, 5]]
            r6 = vals[nbr[i, 6]]
            r7 = vals[nbr[i, 7]]
            t = 8
            while t + 8 <= m:
                r0 += vals[nbr[i, t]]
                r1 += vals[nbr[i, t + 1]]
                r2 += vals[nbr[i, t + 2]]
                r3 += vals[nbr[i, t + 3]]
                r4 += vals[nbr[i, t + 4]]
                r5 += vals[nbr[i, t + 5]]
                r6 += vals[nbr[i, t + 6]]
                r7 += vals[nbr[i, t + 7]]
                t += 8
            s = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
            while t < m:
                s += vals[nbr[i, t]]
                t += 1
        out[i] = s / m
    return out


@njit(cache=True, parallel=True)
def block_keys(points, origin, block, s1, s2):
    """``(c0 * s1 + c1) * s2 + c2`` with ``c = floor((p - origin) / block)`` per sample, int64 (as
    numpy computes it: the same IEEE operations)."""
    n = points.shape[0]
    out = np.empty(n, np.int64)
    for i in prange(n):
        c0 = np.int64(math.floor((points[i, 0] - origin[0]) / block))
        c1 = np.int64(math.floor((points[i, 1] - origin[1]) / block))
        c2 = np.int64(math.floor((points[i, 2] - origin[2]) / block))
        out[i] = (c0 * s1 + c1) * s2 + c2
    return out


@njit(cache=True, parallel=True)
def brick_ranges(points, origin, h, rb, bsize, closed, nb_axes, lo, hi):
    """Per sample and axis, the first and last brick its band ball (radius ``rb`` grid steps) meets,
    clipped to the bricks: :func:`recon.sdf.grid.brick_pairs`' arithmetic, in one pass."""
    for i in prange(points.shape[0]):
        for a in range(3):
            c = (points[i, a] - origin[a]) / h
            if closed:
                q0 = np.int64(math.ceil((c - rb) / bsize)) - 1
            else:
                q0 = np.int64(math.floor((c - rb) / bsize))
            q1 = np.int64(math.floor((c + rb) / bsize))
            top = nb_axes[a] - 1
            lo[i, a] = min(max(q0, 0), top)
            hi[i, a] = min(max(q1, 0), top)


@njit(cache=True)
def weighted_values(acc, symmetric, fallback):
    """Field values from the weighted sums of :func:`evaluate_window` (its ``acc``).

    ``symmetric=False``: Kolluri's IMLS, ``sum w (g - o_i) . n_i / sum w``.
    ``symmetric=True``: the mean of that and ``(g - o_bar) . n_bar`` with
    ``o_bar`` the weighted mean sample and ``n_bar`` the normalised weighted mean
    normal; equal to ``sum w (g - o_i) . (n_i + n_bar) / 2 / sum w``.  On a smooth
    surface ``(p - o) . (n_p + n_o) / 2`` vanishes to second order in ``|p - o|``,
    so the curvature bias of plain IMLS (``H sigma**2 / 2`` for mean curvature
    ``H``) cancels.  Where the normals cancel (``|sum w n_i|`` below 1e-3 of
    ``sum w``, e.g. between two sheets) the slot takes ``fallback``.
    """
    m = acc.shape[0]
    out = np.empty(m, np.float64)
    for t in range(m):
        sw = acc[t, 0]
        f_imls = acc[t, 1] / sw
        if not symmetric:
            out[t] = f_imls
            continue
        nx = acc[t, 2]
        ny = acc[t, 3]
        nz = acc[t, 4]
        nn = math.sqrt(nx * nx + ny * ny + nz * nz)
        if nn < 1e-3 * sw:
            out[t] = fallback[t]
            continue
        f_plane = (acc[t, 5] * nx + acc[t, 6] * ny + acc[t, 7] * nz) / (nn * sw)
        out[t] = 0.5 * (f_imls + f_plane)
    return out


# Sign resolution works on the undefined (NaN) points as *runs*: maximal stretches of
# consecutive undefined points along the last axis (z) of one grid row (i, j).  Row
# r = i * ny + j holds runs row_start[r]:row_start[r + 1], increasing in z; run t covers
# z in [run_k0[t], run_k1[t]).  Runs are numbered in C (raster) order, so they cost
# memory in proportion to the rows and the surface crossings, not the grid volume.


@njit(cache=True, parallel=True)
def defined_indices(values):
    """Flat indices of the finite entries of ``values``, increasing (``np.flatnonzero(np.isfinite(values))``).

    Parameters
    ----------
    values : (n,) float32

    Returns
    -------
    (m,) int64
    """
    n = values.shape[0]
    n_chunks = max(1, min(256, n // 65536))
    step = -(-n // n_chunks)
    count = np.zeros(n_chunks + 1, np.int64)
    for c in prange(n_chunks):
        m = 0
        for f in range(c * step, min(n, (c + 1) * step)):
            if np.isfinite(values[f]):
                m += 1
        count[c + 1] = m
    for c in range(n_chunks):
        count[c + 1] += count[c]
    out = np.empty(count[n_chunks], np.int64)
    for c in prange(n_chunks):
        m = count[c]
        for f in range(c * step, min(n, (c + 1) * step)):
            if np.isfinite(values[f]):
                out[m] = f
                m += 1
    return out


@njit(cache=True, parallel=True)
def nan_runs(values, nx, ny, nz):
    """The runs of NaN points of the grid, row by row (see the comment above).

    Parameters
    ----------
    values : (nx * ny * nz,) float32

    Returns
    -------
    row_start : (nx * ny + 1,) int64
    run_k0, run_k1 : (R,) int32
        First and one-past-last z of each run.
    """
    n_rows = nx * ny
    row_start = np.zeros(n_rows + 1, np.int64)
    for r in prange(n_rows):
        base = r * nz
        m = 0
        prev = False
        for k in range(nz):
            cur = np.isnan(values[base + k])
            if cur and not prev:
                m += 1
            prev = cur
        row_start[r + 1] = m
    for r in range(n_rows):
        row_start[r + 1] += row_start[r]
    n_runs = row_start[n_rows]
    run_k0 = np.empty(n_runs, np.int32)
    run_k1 = np.empty(n_runs, np.int32)
    for r in prange(n_rows):
        base = r * nz
        t = row_start[r]
        prev = False
        for k in range(nz):
            cur = np.isnan(values[base + k])
            if cur and not prev:
                run_k0[t] = k
            elif prev and not cur:
                run_k1[t] = k
                t += 1
            prev = cur
        if prev:
            run_k1[t] = nz
    return row_start, run_k0, run_k1


@njit(cache=True)
def _union_rows(parent, run_k0, run_k1, a0, a1, b0, b1):
    """Join the overlapping runs of two neighbouring rows (runs a0:a1 and b0:b1, each increasing in z)."""
    a = a0
    b = b0
    while a < a1 and b < b1:
        if run_k0[a] < run_k1[b] and run_k0[b] < run_k1[a]:
            ra = find_root(parent, a)
            rb = find_root(parent, b)
            # the smaller run index becomes the root: a component's root is its first run in C order
            if ra < rb:
                parent[rb] = ra
            elif rb < ra:
                parent[ra] = rb
        # step past whichever run ends first
        if run_k1[a] <= run_k1[b]:
            a += 1
        else:
            b += 1


@njit(cache=True)
def label_runs(row_start, run_k0, run_k1, nx, ny):
    """Face-connected components of the NaN points, labelled through their runs.

    Union-find over the runs: a run joins the runs it overlaps in z in rows
    ``(i, j - 1)`` and ``(i - 1, j)``, which are all the face contacts between
    runs (contacts along z are inside a run).  Components are numbered 1, 2, ...
    in the C order of their first point, as :func:`scipy.ndimage.label` numbers
    them; the partition is the same as its (default, face-connected) one.

    Returns
    -------
    run_label : (R,) int32
        Component of each run, 1-based.
    n_components : int
    """
    n_runs = run_k0.shape[0]
    parent = np.arange(n_runs).astype(np.int32)
    for i in range(nx):
        for j in range(ny):
            r = i * ny + j
            a0 = row_start[r]
            a1 = row_start[r + 1]
            if a0 == a1:
                continue
            if j > 0:
                _union_rows(parent, run_k0, run_k1, a0, a1, row_start[r - 1], row_start[r])
            if i > 0:
                _union_rows(parent, run_k0, run_k1, a0, a1, row_start[r - ny], row_start[r - ny + 1])
    run_label = np.empty(n_runs, np.int32)
    n = 0
    for t in range(n_runs):
        root = find_root(parent, t)
        if root == t:
            n += 1
            run_label[t] = n
        else:
            run_label[t] = run_label[root]  # root < t: labelled already
    return run_label, n


@njit(cache=True)
def component_sizes(row_start, run_k0, run_k1, run_label, nx, ny, nz, n_labels):
    """Points per component and whether it touches the grid border.

    Returns
    -------
    sizes : (n_labels + 1,) int64
        ``sizes[c]`` points of component ``c``; ``sizes[0]`` is 0.
    border : (n_labels + 1,) bool
    """
    sizes = np.zeros(n_labels + 1, np.int64)
    border = np.zeros(n_labels + 1, np.bool_)
    for i in range(nx):
        for j in range(ny):
            r = i * ny + j
            edge_row = i == 0 or i == nx - 1 or j == 0 or j == ny - 1
            for t in range(row_start[r], row_start[r + 1]):
                c = run_label[t]
                sizes[c] += run_k1[t] - run_k0[t]
                if edge_row or run_k0[t] == 0 or run_k1[t] == nz:
                    border[c] = True
    return sizes, border


@njit(cache=True, inline="always")
def _label_at(row_start, run_k0, run_label, r, k):
    """Component of NaN point ``k`` of row ``r``: the last run of the row starting at or before ``k``."""
    lo = row_start[r]
    hi = row_start[r + 1] - 1
    while lo < hi:
        mid = (lo + hi + 1) >> 1
        if run_k0[mid] <= k:
            lo = mid
        else:
            hi = mid - 1
    return run_label[lo]


@njit(cache=True)
def count_votes(values, flat, row_start, run_k0, run_label, nx, ny, nz, n_labels):
    """Count, per undefined component, the defined face-neighbours of each sign.

    Parameters
    ----------
    values : (nx * ny * nz,) float32
        Field; NaN exactly at the undefined points (the runs).
    flat : (M,) int64
        Flat indices of the defined points.
    row_start, run_k0, run_label
        The runs (:func:`nan_runs`) and their components (:func:`label_runs`).

    Returns
    -------
    votes : (n_labels + 1, 2) int64
        ``votes[c, 0]`` positive neighbours (``>= 0``), ``votes[c, 1]`` negative ones;
        a defined point beside ``c`` across several faces votes once per face.
    """
    votes = np.zeros((n_labels + 1, 2), np.int64)
    sx = ny * nz
    for t in range(flat.shape[0]):
        f = flat[t]
        col = 0 if values[f] >= 0.0 else 1
        k = f % nz
        r = f // nz  # row i * ny + j
        j = r % ny
        i = r // ny
        if i > 0 and np.isnan(values[f - sx]):
            votes[_label_at(row_start, run_k0, run_label, r - ny, k), col] += 1
        if i < nx - 1 and np.isnan(values[f + sx]):
            votes[_label_at(row_start, run_k0, run_label, r + ny, k), col] += 1
        if j > 0 and np.isnan(values[f - nz]):
            votes[_label_at(row_start, run_k0, run_label, r - 1, k), col] += 1
        if j < ny - 1 and np.isnan(values[f + nz]):
            votes[_label_at(row_start, run_k0, run_label, r + 1, k), col] += 1
        if k > 0 and np.isnan(values[f - 1]):
            votes[_label_at(row_start, run_k0, run_label, r, k - 1), col] += 1
        if k < nz - 1 and np.isnan(values[f + 1]):
            votes[_label_at(row_start, run_k0, run_label, r, k + 1), col] += 1
    return votes


@njit(cache=True)
def _drop_in_row(values, row_start, run_k0, run_k1, run_label, fill, r, nx, ny, nz):
    """Mark the points of row ``r``'s runs that contradict a defined 26-neighbour; return how many."""
    i = r // ny
    j = r % ny
    base = r * nz
    marked = 0
    for t in range(row_start[r], row_start[r + 1]):
        w = fill[run_label[t]]
        if not (w == w):
            continue
        w_pos = w >= 0.0
        a = run_k0[t]
        b = run_k1[t]
        lo = max(a - 1, 0)
        hi = min(b, nz - 1)  # the defined points that can touch the run lie in z [lo, hi]
        for ii in range(max(i - 1, 0), min(i + 2, nx)):
            for jj in range(max(j - 1, 0), min(j + 2, ny)):
                rr = ii * ny + jj
                e = row_start[rr + 1]
                # first run of row rr ending after lo
                p = row_start[rr]
                q = e
                while p < q:
                    mid = (p + q) >> 1
                    if run_k1[mid] <= lo:
                        p = mid + 1
                    else:
                        q = mid
                pos = lo
                while pos <= hi:
                    if p < e and run_k0[p] <= pos:
                        pos = run_k1[p]  # skip the undefined stretch
                        p += 1
                        continue
                    end = hi if p >= e else min(hi, run_k0[p] - 1)
                    # pos..end: defined points of row rr (never written here: marks go into runs)
                    for d in range(pos, end + 1):
                        v = values[rr * nz + d]
                        if (v >= 0.0) != w_pos:
                            for kk in range(max(d - 1, a), min(d + 2, b)):
                                if np.isnan(values[base + kk]):
                                    values[base + kk] = 0.0
                                    marked += 1
                    pos = end + 1
    return marked


@njit(cache=True, parallel=True)
def drop_contradicting_fill(values, row_start, run_k0, run_k1, run_label, fill, nx, ny, nz):
    """Mark every undefined point whose fill would share a cell with a defined point of the other sign.

    A filled value (``+-band``, away from the data) next to an evaluated value
    of the other sign would put a zero crossing where no sample is: a phantom
    piece of surface.  Leaving the point undefined excludes those cells instead.

    Runs before :func:`fill_runs`: a marked point gets the value 0 (any number
    would do: undefined points are NaN until the fill, so a number there is a
    mark), which :func:`fill_runs` turns back into NaN.  Each run is checked
    against the defined points of the 9 rows around it within one step of its
    z range, found as the gaps between those rows' runs: the work follows the
    band's boundary, not its volume.  In parallel over rows: a row's marks go
    into its own runs and the defined points read are never marked, so the
    result and its count do not depend on the thread count.

    Parameters
    ----------
    values : (nx * ny * nz,) float32, in/out
        NaN exactly at the runs' points.
    row_start, run_k0, run_k1, run_label
        The runs and their components.
    fill : (n_labels + 1,) float32
        Each component's fill; NaN: none.

    Returns
    -------
    int
        Points marked.
    """
    n_rows = nx * ny
    per_row = np.zeros(n_rows, np.int64)
    for r in prange(n_rows):
        if row_start[r + 1] > row_start[r]:
            per_row[r] = _drop_in_row(values, row_start, run_k0, run_k1, run_label, fill, r, nx, ny, nz)
    return per_row.sum()


@njit(cache=True, parallel=True)
def fill_runs(values, row_start, run_k0, run_k1, run_label, fill, nz):
    """Write each component's fill into its points, in parallel over rows; in place.

    Points marked by :func:`drop_contradicting_fill` (a number where the runs
    hold NaN) become NaN instead.  Components whose fill is NaN are left as
    they are.
    """
    n_rows = row_start.shape[0] - 1
    for r in prange(n_rows):
        base = r * nz
        for t in range(row_start[r], row_start[r + 1]):
            w = fill[run_label[t]]
            if not (w == w):
                continue
            for k in range(base + run_k0[t], base + run_k1[t]):
                values[k] = w if np.isnan(values[k]) else np.float32(np.nan)


@njit(cache=True, parallel=True)
def runs_mask(row_start, run_k0, run_k1, run_label, select, nz, out):
    """Set ``out`` true at the points of the runs whose component ``c`` has ``select[c]``; others untouched."""
    n_rows = row_start.shape[0] - 1
    for r in prange(n_rows):
        base = r * nz
        for t in range(row_start[r], row_start[r + 1]):
            if select[run_label[t]]:
                for k in range(base + run_k0[t], base + run_k1[t]):
                    out[k] = True


@njit(cache=True, parallel=True)
def count_finite(values):
    """Number of finite entries of ``values`` ((n,) float32)."""
    m = 0
    for f in prange(values.shape[0]):
        if np.isfinite(values[f]):
            m += 1
    return m


# Taxicab distances (hole closing's zones, recon.sdf.fill) in
# uint16 (a grid of at most 2049 points a side is at most 6144 steps across), _FAR where
# no source is reachable.
_FAR = 65535


@njit(cache=True, parallel=True)
def taxicab_distance(dist, nx, ny, nz):
    """Taxicab (L1) distance to the nearest 0 entry, in place: exact, one axis after the other.

    The L1 distance is separable (the nearest source's offsets add), so three
    1-D passes (forward and backward along z, then y, then x) give it exactly,
    as ``scipy.ndimage.distance_transform_cdt(..., metric="taxicab")`` does.

    Parameters
    ----------
    dist : (nx * ny * nz,) uint16, in/out
        0 at the sources, 65535 elsewhere on entry; the distance on return
        (65535 where there is no source).
    """
    for i in prange(nx):
        for j in range(ny):
            base = (i * ny + j) * nz
            for k in range(1, nz):
                d = min(dist[base + k - 1], _FAR - 1) + 1
                if d < dist[base + k]:
                    dist[base + k] = d
            for k in range(nz - 2, -1, -1):
                d = min(dist[base + k + 1], _FAR - 1) + 1
                if d < dist[base + k]:
                    dist[base + k] = d
        for j in range(1, ny):
            base = (i * ny + j) * nz
            for k in range(nz):
                d = min(dist[base - nz + k], _FAR - 1) + 1
                if d < dist[base + k]:
                    dist[base + k] = d
        for j in range(ny - 2, -1, -1):
            base = (i * ny + j) * nz
            for k in range(nz):
                d = min(dist[base + nz + k], _FAR - 1) + 1
                if d < dist[base + k]:
                    dist[base + k] = d
    sx = ny * nz
    for j in prange(ny):
        for i in range(1, nx):
            base = (i * ny + j) * nz
            for k in range(nz):
                d = min(dist[base - sx + k], _FAR - 1) + 1
                if d < dist[base + k]:
                    dist[base + k] = d
        for i in range(nx - 2, -1, -1):
            base = (i * ny + j) * nz
            for k in range(nz):
                d = min(dist[base + sx + k], _FAR - 1) + 1
                if d < dist[base + k]:
                    dist[base + k] = d


@njit(cache=True)
def brick_lists(lo, hi, nb_y, nb_z, n_bricks):
    """Which samples meet which bricks, grouped by brick: a counting sort, no comparison sort.

    Sample ``s`` meets the bricks ``lo[s] <= q <= hi[s]`` (per axis; flat id
    ``(qx * nb_y + qy) * nb_z + qz`` of ``n_bricks``).  Returns ``(brick_ids, start, samples)``:
    the bricks met, increasing, and brick ``b``'s samples ``samples[start[b]:start[b + 1]]``,
    increasing (the samples are visited in order, so each list fills in order).
    """
    n = lo.shape[0]
    count = np.zeros(n_bricks + 1, np.int64)
    for s in range(n):
        for qx in range(lo[s, 0], hi[s, 0] + 1):
            for qy in range(lo[s, 1], hi[s, 1] + 1):
                for qz in range(lo[s, 2], hi[s, 2] + 1):
                    count[(qx * nb_y + qy) * nb_z + qz] += 1
    n_met = 0
    for b in range(n_bricks):
        if count[b] > 0:
            n_met += 1
    brick_ids = np.empty(n_met, np.int64)
    start = np.empty(n_met + 1, np.int64)
    slot = np.full(n_bricks, -1, np.int64)  # where each met brick's next sample goes
    total = 0
    j = 0
    for b in range(n_bricks):
        if count[b] > 0:
            brick_ids[j] = b
            start[j] = total
            slot[b] = total
            total += count[b]
            j += 1
    start[n_met] = total
    samples = np.empty(total, np.int64)
    for s in range(n):
        for qx in range(lo[s, 0], hi[s, 0] + 1):
            for qy in range(lo[s, 1], hi[s, 1] + 1):
                for qz in range(lo[s, 2], hi[s, 2] + 1):
                    b = (qx * nb_y + qy) * nb_z + qz
                    samples[slot[b]] = s
                    slot[b] += 1
    return brick_ids, start, samples
