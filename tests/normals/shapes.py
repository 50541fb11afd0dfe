"""Virtual scans of closed shapes with known outward normals (withheld from the code under test)."""

from __future__ import annotations

import numpy as np


def sphere(n, rng, radius=1.0):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return radius * d, d.copy()


def torus(n, rng, big=1.0, small=0.4):
    # area-uniform: accept v with probability proportional to the local ring radius
    u = rng.uniform(0, 2 * np.pi, 3 * n)
    v = rng.uniform(0, 2 * np.pi, 3 * n)
    keep = rng.uniform(0, big + small, 3 * n) < big + small * np.cos(v)
    u, v = u[keep][:n], v[keep][:n]
    ring = np.stack([np.cos(u), np.sin(u), np.zeros_like(u)], axis=1)
    nrm = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], axis=1)
    return big * ring + small * nrm, nrm


BOXES = [(np.array([0.0, 0.0, 0.0]), np.array([2.0, 1.0, 1.0])),
         (np.array([0.5, 0.25, 0.5]), np.array([1.5, 1.5, 2.0]))]


def box_union(n, rng, boxes=BOXES):
    """Surface of a union of axis-aligned boxes: non-convex, with sharp convex and concave edges."""
    total = sum(2 * ((h - l)[0] * (h - l)[1] + (h - l)[1] * (h - l)[2] + (h - l)[0] * (h - l)[2]) for l, h in boxes)
    pts, nrm = [], []
    for lo, hi in boxes:
        ext = hi - lo
        for ax in range(3):
            a, b = [i for i in range(3) if i != ax]
            m = int(n * ext[a] * ext[b] / total)
            for side in (0, 1):
                p = np.empty((m, 3))
                p[:, a] = rng.uniform(lo[a], hi[a], m)
                p[:, b] = rng.uniform(lo[b], hi[b], m)
                p[:, ax] = hi[ax] if side else lo[ax]
                q = np.zeros((m, 3))
                q[:, ax] = 1.0 if side else -1.0
                pts.append(p)
                nrm.append(q)
    p, q = np.concatenate(pts), np.concatenate(nrm)
    inside = np.zeros(len(p), bool)
    for lo, hi in boxes:
        inside |= np.all((p > lo + 1e-9) & (p < hi - 1e-9), axis=1)
    return p[~inside], q[~inside]


def star_blob(n, rng):
    """A smooth non-convex star-shaped body r(d) = 1 + 0.35 * (d_x^3 - 0.6 d_y d_z) etc., with analytic normals."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)

    def radius(u):
        return 1.0 + 0.3 * np.cos(3 * np.arctan2(u[:, 1], u[:, 0])) * (1 - u[:, 2] ** 2) + 0.2 * u[:, 2] ** 3

    r = radius(d)
    p = d * r[:, None]
    # normal of the level set F(p) = |p| - radius(p / |p|) = 0, by central differences
    h = 1e-6
    grad = np.empty_like(p)
    for ax in range(3):
        e = np.zeros(3)
        e[ax] = h

        def F(x):
            nx = np.linalg.norm(x, axis=1)
            return nx - radius(x / nx[:, None])

        grad[:, ax] = (F(p + e) - F(p - e)) / (2 * h)
    return p, grad / np.linalg.norm(grad, axis=1, keepdims=True)
