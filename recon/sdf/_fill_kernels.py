"""Numba kernels of hole closing (:mod:`recon.sdf.fill`): restriction, prolongation, relaxation,
the normal splat of the inside/outside indicator and the carving of lines of sight.

Grids are flat C-order arrays with their shape passed alongside.  Every parallel loop writes
disjoint entries (or the same value), so the results do not depend on the thread count.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(cache=True, parallel=True)
def restrict_band(values, nx, ny, nz, f, cx, cy, cz, out, fixed):
    """Mean of the finite fine values nearest to each level node (block of ``f`` per axis).

    Fine point ``i`` belongs to node ``(i + f // 2) // f``.  A node whose block holds a finite
    value gets their mean in ``out`` and ``fixed = True``; the others are left untouched.
    """
    half = f // 2
    for ci in prange(cx):
        i0 = max(ci * f - half, 0)
        i1 = min(ci * f - half + f, nx)
        for cj in range(cy):
            j0 = max(cj * f - half, 0)
            j1 = min(cj * f - half + f, ny)
            for ck in range(cz):
                k0 = max(ck * f - half, 0)
                k1 = min(ck * f - half + f, nz)
                s = 0.0
                n = 0
                for i in range(i0, i1):
                    for j in range(j0, j1):
                        base = (i * ny + j) * nz
                        for k in range(k0, k1):
                            v = values[base + k]
                            if v == v:
                                s += v
                                n += 1
                if n > 0:
                    c = (ci * cy + cj) * cz + ck
                    out[c] = s / n
                    fixed[c] = True


@njit(cache=True, parallel=True)
def prolong(coarse, cx, cy, cz, f, fine, nx, ny, nz):
    """Trilinear interpolation of the level-``f`` field ``coarse`` at every free (NaN) fine node.

    Fine node ``i`` sits at ``i / f`` in the coarse lattice (coarse node ``c`` at fine ``c * f``).
    """
    inv = 1.0 / f
    for i in prange(nx):
        x = i * inv
        i0 = min(int(x), cx - 2)
        tx = x - i0
        for j in range(ny):
            y = j * inv
            j0 = min(int(y), cy - 2)
            ty = y - j0
            base = (i * ny + j) * nz
            for k in range(nz):
                p = base + k
                if fine[p] == fine[p]:
                    continue  # fixed (NaN marks the free nodes)
                z = k * inv
                k0 = min(int(z), cz - 2)
                tz = z - k0
                c000 = (i0 * cy + j0) * cz + k0
                c100 = c000 + cy * cz
                c010 = c000 + cz
                c110 = c100 + cz
                a = (coarse[c000] * (1 - tz) + coarse[c000 + 1] * tz) * (1 - ty) \
                    + (coarse[c010] * (1 - tz) + coarse[c010 + 1] * tz) * ty
                b = (coarse[c100] * (1 - tz) + coarse[c100 + 1] * tz) * (1 - ty) \
                    + (coarse[c110] * (1 - tz) + coarse[c110 + 1] * tz) * ty
                fine[p] = a * (1 - tx) + b * tx


@njit(cache=True, parallel=True)
def sign_change_seeds(u, fixed, nx, ny, nz, dist):
    """``dist = 0`` at free nodes with a 6-neighbour of the other sign (or zero), else 65535;
    an empty ``fixed`` counts every node as free."""
    for i in prange(nx):
        for j in range(ny):
            base = (i * ny + j) * nz
            for k in range(nz):
                p = base + k
                dist[p] = 65535
                if fixed.size and fixed[p]:
                    continue
                v = u[p]
                seed = False
                if i > 0 and u[p - ny * nz] * v <= 0:
                    seed = True
                elif i < nx - 1 and u[p + ny * nz] * v <= 0:
                    seed = True
                elif j > 0 and u[p - nz] * v <= 0:
                    seed = True
                elif j < ny - 1 and u[p + nz] * v <= 0:
                    seed = True
                elif k > 0 and u[p - 1] * v <= 0:
                    seed = True
                elif k < nz - 1 and u[p + 1] * v <= 0:
                    seed = True
                if seed:
                    dist[p] = 0


@njit(cache=True)
def zone_indices(dist, fixed, r, nx, ny, nz):
    """Free nodes within ``r`` (taxicab) of a seed, off the lattice's border, split by colour
    ``(i + j + k) % 2``."""
    n = dist.size
    red = np.empty(n, dtype=np.int64)
    black = np.empty(n, dtype=np.int64)
    nr = 0
    nb = 0
    for i in range(1, nx - 1):
        for j in range(1, ny - 1):
            base = (i * ny + j) * nz
            for k in range(1, nz - 1):
                p = base + k
                if dist[p] <= r and not fixed[p]:
                    if (i + j + k) % 2 == 0:
                        red[nr] = p
                        nr += 1
                    else:
                        black[nb] = p
                        nb += 1
    return red[:nr].copy(), black[:nb].copy()


@njit(cache=True)
def within(dist, r):
    """Flat indices with ``dist <= r``, increasing."""
    n = 0
    for p in range(dist.size):
        if dist[p] <= r:
            n += 1
    out = np.empty(n, dtype=np.int64)
    n = 0
    for p in range(dist.size):
        if dist[p] <= r:
            out[n] = p
            n += 1
    return out


@njit(cache=True)
def _relax_colour(u, idx, sx, sy, omega):
    w = omega / 6.0
    for t in range(idx.size):
        p = idx[t]
        s = u[p - sx] + u[p + sx] + u[p - sy] + u[p + sy] + u[p - 1] + u[p + 1]
        u[p] = u[p] + w * (s - 6.0 * u[p])


@njit(cache=True)
def relax(u, red, black, nx, ny, nz, sweeps, omega):
    """Red-black Gauss-Seidel (SOR ``omega``) of Laplace's equation at the interior nodes
    ``red``/``black`` (sequential: the same result on any number of threads)."""
    sx = ny * nz
    for _ in range(sweeps):
        _relax_colour(u, red, sx, nz, omega)
        _relax_colour(u, black, sx, nz, omega)


@njit(cache=True)
def splat_normals(points, an, origin, H, pad, mx, my, mz, vx, vy, vz):
    """Add each sample's area-weighted normal ``an[i]`` to the staggered edge fields, trilinearly.

    ``vx`` holds x-components at the x-edge midpoints ``(q + 1/2, j, k)`` ((mx-1)*my*mz), and
    so on; node ``q`` of the padded grid lies at ``origin + (q - pad) * H``.  Sequential, so the
    sums are taken in the samples' order.
    """
    for a in range(3):
        if a == 0:
            v = vx
            sx, sy, sz = mx - 1, my, mz
        elif a == 1:
            v = vy
            sx, sy, sz = mx, my - 1, mz
        else:
            v = vz
            sx, sy, sz = mx, my, mz - 1
        for t in range(points.shape[0]):
            g0 = (points[t, 0] - origin[0]) / H + pad - (0.5 if a == 0 else 0.0)
            g1 = (points[t, 1] - origin[1]) / H + pad - (0.5 if a == 1 else 0.0)
            g2 = (points[t, 2] - origin[2]) / H + pad - (0.5 if a == 2 else 0.0)
            i0 = int(math.floor(g0))
            j0 = int(math.floor(g1))
            k0 = int(math.floor(g2))
            if i0 < 0 or j0 < 0 or k0 < 0 or i0 + 1 >= sx or j0 + 1 >= sy or k0 + 1 >= sz:
                continue
            tx = g0 - i0
            ty = g1 - j0
            tz = g2 - k0
            w = an[t, a]
            for di in range(2):
                wx = tx if di else 1.0 - tx
                for dj in range(2):
                    wy = ty if dj else 1.0 - ty
                    for dk in range(2):
                        wz = tz if dk else 1.0 - tz
                        v[((i0 + di) * sy + j0 + dj) * sz + k0 + dk] += w * wx * wy * wz


@njit(cache=True, parallel=True)
def carve(points, dirs, lengths, origin, H, cx, cy, cz, start, carved):
    """Mark the level nodes on each sample's line of sight, from ``start`` along ``dirs[i]``.

    A ray runs to ``lengths[i]`` (the sensor; infinite for a direction) or out of the grid,
    whichever comes first; it marks the node nearest to every half-step.  ``carved`` (uint8) only ever receives 1, so
    concurrent writes agree.
    """
    step = 0.5 * H
    ext = H * (cx + cy + cz)
    for t in prange(points.shape[0]):
        d0 = dirs[t, 0]
        d1 = dirs[t, 1]
        d2 = dirs[t, 2]
        end = min(lengths[t], ext)
        s = start
        while s < end:
            g0 = (points[t, 0] + s * d0 - origin[0]) / H
            g1 = (points[t, 1] + s * d1 - origin[1]) / H
            g2 = (points[t, 2] + s * d2 - origin[2]) / H
            i = int(math.floor(g0 + 0.5))
            j = int(math.floor(g1 + 0.5))
            k = int(math.floor(g2 + 0.5))
            if i < 0 or j < 0 or k < 0 or i >= cx or j >= cy or k >= cz:
                break  # a ray leaves a box once
            carved[(i * cy + j) * cz + k] = 1
            s += step


@njit(cache=True)
def restrict_indices(flat, values, nx, ny, nz, f, cx, cy, cz, out, fixed):
    """:func:`restrict_band` over the finite points ``flat`` only (sorted flat indices).

    Sequential, in ``flat``'s order, so the sums do not depend on the thread count; the cost
    follows the band, not the grid.
    """
    half = f // 2
    acc = np.zeros(cx * cy * cz)
    cnt = np.zeros(cx * cy * cz, dtype=np.int64)
    for t in range(flat.size):
        p = flat[t]
        k = p % nz
        j = (p // nz) % ny
        i = p // (ny * nz)
        c = (((i + half) // f) * cy + (j + half) // f) * cz + (k + half) // f
        acc[c] += values[p]
        cnt[c] += 1
    for c in range(acc.size):
        if cnt[c] > 0:
            out[c] = acc[c] / cnt[c]
            fixed[c] = True


@njit(cache=True)
def child_zone(zone, cy, cz, values, nx, ny, nz):
    """The undefined (NaN) interior grid points whose nearest node of the factor-2 lattice is
    in ``zone`` (that lattice's flat indices), as one sorted array."""
    out = np.empty(zone.size * 8, dtype=np.int64)
    n = 0
    for t in range(zone.size):
        c = zone[t]
        ck = c % cz
        cj = (c // cz) % cy
        ci = c // (cy * cz)
        for i in range(2 * ci - 1, 2 * ci + 1):
            if i < 1 or i > nx - 2:
                continue
            for j in range(2 * cj - 1, 2 * cj + 1):
                if j < 1 or j > ny - 2:
                    continue
                for k in range(2 * ck - 1, 2 * ck + 1):
                    if k < 1 or k > nz - 2:
                        continue
                    p = (i * ny + j) * nz + k
                    if values[p] != values[p]:
                        out[n] = p
                        n += 1
    return np.sort(out[:n])


@njit(cache=True)
def split_colours(idx, ny, nz):
    """``idx`` (sorted flat indices) split by colour ``(i + j + k) % 2``."""
    red = np.empty(idx.size, dtype=np.int64)
    black = np.empty(idx.size, dtype=np.int64)
    nr = 0
    nb = 0
    for t in range(idx.size):
        p = idx[t]
        if (p % nz + (p // nz) % ny + p // (ny * nz)) % 2 == 0:
            red[nr] = p
            nr += 1
        else:
            black[nb] = p
            nb += 1
    return red[:nr].copy(), black[:nb].copy()
