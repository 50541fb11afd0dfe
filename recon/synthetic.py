"""Analytic shapes and a virtual range scanner, for inputs whose true surface is known.

Shapes give their signed distance (``sdf``, negative inside), the unit outward
normal (``normal``, the gradient of ``sdf``), bounds, area and uniform samples
of their surface.  :func:`scan` casts rays from sensor positions, keeps the
first hit of each (self-occlusion), and can add noise along the ray and cut a
hole in the data.  Everything takes a seed and is deterministic.

The CSG combinations (:class:`Difference`, :class:`Union`) use ``max``/``min``
of their operands' distances: exact on the surface and in sign, a lower bound
of the distance elsewhere, which is all sphere tracing needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from recon.errors import InvalidInputError


def _rows(p) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InvalidInputError(f"points must have shape (N, 3), got {p.shape}")
    return p


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


class Shape:
    """Interface of the analytic shapes."""

    def sdf(self, p) -> np.ndarray:  # (N, 3) -> (N,)
        raise NotImplementedError

    def normal(self, p) -> np.ndarray:  # (N, 3) -> (N, 3), unit
        raise NotImplementedError

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    @property
    def area(self) -> float:
        raise NotImplementedError

    def _sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    @property
    def diagonal(self) -> float:
        lo, hi = self.bounds()
        return float(np.linalg.norm(hi - lo))


@dataclass(frozen=True)
class Sphere(Shape):
    radius: float = 1.0
    center: tuple = (0.0, 0.0, 0.0)

    def sdf(self, p):
        return np.linalg.norm(_rows(p) - self.center, axis=1) - self.radius

    def normal(self, p):
        return _unit(_rows(p) - self.center)

    def bounds(self):
        c = np.asarray(self.center, float)
        return c - self.radius, c + self.radius

    @property
    def area(self):
        return 4.0 * math.pi * self.radius**2

    def _sample(self, n, rng):
        d = _unit(rng.standard_normal((n, 3)))
        return np.asarray(self.center) + self.radius * d, d


@dataclass(frozen=True)
class Torus(Shape):
    """Torus around the z axis: ``major`` from the axis to the tube's centre, tube radius ``minor``."""

    major: float = 1.0
    minor: float = 0.4
    center: tuple = (0.0, 0.0, 0.0)

    def _parts(self, p):
        q = _rows(p) - self.center
        rho = np.hypot(q[:, 0], q[:, 1])
        return q, rho

    def sdf(self, p):
        q, rho = self._parts(p)
        return np.hypot(rho - self.major, q[:, 2]) - self.minor

    def normal(self, p):
        q, rho = self._parts(p)
        safe = np.where(rho > 0, rho, 1.0)
        ring = np.stack([q[:, 0] / safe * self.major, q[:, 1] / safe * self.major, np.zeros(len(q))], axis=1)
        return _unit(q - ring)

    def bounds(self):
        c = np.asarray(self.center, float)
        r = self.major + self.minor
        return c - (r, r, self.minor), c + (r, r, self.minor)

    @property
    def area(self):
        return 4.0 * math.pi**2 * self.major * self.minor

    def _sample(self, n, rng):
        # Uniform on the area: the angle around the tube is drawn with density
        # proportional to the local ring radius major + minor * cos(v).
        u = rng.uniform(0, 2 * math.pi, n)
        v = np.empty(n)
        filled = 0
        while filled < n:
            cand = rng.uniform(0, 2 * math.pi, 2 * (n - filled))
            keep = rng.uniform(0, self.major + self.minor, len(cand)) < self.major + self.minor * np.cos(cand)
            cand = cand[keep][: n - filled]
            v[filled : filled + len(cand)] = cand
            filled += len(cand)
        nrm = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], axis=1)
        ring = np.stack([self.major * np.cos(u), self.major * np.sin(u), np.zeros(n)], axis=1)
        return np.asarray(self.center) + ring + self.minor * nrm, nrm


@dataclass(frozen=True)
class Box(Shape):
    half: tuple = (1.0, 1.0, 1.0)
    center: tuple = (0.0, 0.0, 0.0)

    def sdf(self, p):
        q = np.abs(_rows(p) - self.center) - self.half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        return outside + np.minimum(q.max(axis=1), 0.0)

    def normal(self, p):
        d = _rows(p) - self.center
        q = np.abs(d) - self.half
        out = np.maximum(q, 0.0) * np.sign(d)
        inside = (q <= 0).all(axis=1)
        axis = np.argmax(q, axis=1)
        face = np.zeros_like(d)
        face[np.arange(len(d)), axis] = np.sign(d[np.arange(len(d)), axis])
        return _unit(np.where(inside[:, None], face, out))

    def bounds(self):
        c = np.asarray(self.center, float)
        return c - self.half, c + self.half

    @property
    def area(self):
        a, b, c = (2 * x for x in self.half)
        return 2 * (a * b + b * c + a * c)

    def _sample(self, n, rng):
        a = np.asarray(self.half, float)
        face_area = np.array([a[1] * a[2], a[1] * a[2], a[0] * a[2], a[0] * a[2], a[0] * a[1], a[0] * a[1]])
        face = rng.choice(6, size=n, p=face_area / face_area.sum())
        p = rng.uniform(-1, 1, (n, 3)) * a
        axis = face // 2
        side = np.where(face % 2 == 0, -1.0, 1.0)
        p[np.arange(n), axis] = side * a[axis]
        nrm = np.zeros((n, 3))
        nrm[np.arange(n), axis] = side
        return p + self.center, nrm


@dataclass(frozen=True)
class Cylinder(Shape):
    """Capped cylinder along the z axis."""

    radius: float = 0.5
    half_height: float = 1.0
    center: tuple = (0.0, 0.0, 0.0)

    def sdf(self, p):
        q = _rows(p) - self.center
        d = np.stack([np.hypot(q[:, 0], q[:, 1]) - self.radius, np.abs(q[:, 2]) - self.half_height], axis=1)
        return np.minimum(d.max(axis=1), 0.0) + np.linalg.norm(np.maximum(d, 0.0), axis=1)

    def normal(self, p):
        q = _rows(p) - self.center
        rho = np.hypot(q[:, 0], q[:, 1])
        safe = np.where(rho > 0, rho, 1.0)
        radial = np.stack([q[:, 0] / safe, q[:, 1] / safe, np.zeros(len(q))], axis=1)
        axial = np.stack([np.zeros(len(q)), np.zeros(len(q)), np.sign(q[:, 2])], axis=1)
        dr = rho - self.radius
        dz = np.abs(q[:, 2]) - self.half_height
        both = (dr > 0) & (dz > 0)
        corner = radial * np.maximum(dr, 0)[:, None] + axial * np.maximum(dz, 0)[:, None]
        pick = np.where((dr > dz)[:, None], radial, axial)
        return _unit(np.where(both[:, None], corner, pick))

    def bounds(self):
        c = np.asarray(self.center, float)
        r = (self.radius, self.radius, self.half_height)
        return c - r, c + r

    @property
    def area(self):
        return 2 * math.pi * self.radius * (self.radius + 2 * self.half_height)

    def _sample(self, n, rng):
        side = 2 * math.pi * self.radius * 2 * self.half_height
        on_side = rng.uniform(0, self.area, n) < side
        u = rng.uniform(0, 2 * math.pi, n)
        z = rng.uniform(-self.half_height, self.half_height, n)
        r = self.radius * np.sqrt(rng.uniform(0, 1, n))
        top = np.where(rng.uniform(0, 1, n) < 0.5, -1.0, 1.0)
        p = np.where(
            on_side[:, None],
            np.stack([self.radius * np.cos(u), self.radius * np.sin(u), z], axis=1),
            np.stack([r * np.cos(u), r * np.sin(u), top * self.half_height], axis=1),
        )
        nrm = np.where(
            on_side[:, None],
            np.stack([np.cos(u), np.sin(u), np.zeros(n)], axis=1),
            np.stack([np.zeros(n), np.zeros(n), top], axis=1),
        )
        return p + self.center, nrm


@dataclass(frozen=True)
class Difference(Shape):
    """``a`` minus ``b``."""

    a: Shape
    b: Shape

    def sdf(self, p):
        return np.maximum(self.a.sdf(p), -self.b.sdf(p))

    def normal(self, p):
        fa = self.a.sdf(p)
        fb = -self.b.sdf(p)
        return np.where((fa >= fb)[:, None], self.a.normal(p), -self.b.normal(p))

    def bounds(self):
        return self.a.bounds()

    def _pieces(self):
        return ((self.a, 1.0, lambda q: self.b.sdf(q) > 0), (self.b, -1.0, lambda q: self.a.sdf(q) < 0))

    @property
    def area(self):
        return _csg_area(self)

    def _sample(self, n, rng):
        return _csg_sample(self, n, rng)


@dataclass(frozen=True)
class Union(Shape):
    a: Shape
    b: Shape

    def sdf(self, p):
        return np.minimum(self.a.sdf(p), self.b.sdf(p))

    def normal(self, p):
        fa = self.a.sdf(p)
        fb = self.b.sdf(p)
        return np.where((fa <= fb)[:, None], self.a.normal(p), self.b.normal(p))

    def bounds(self):
        la, ha = self.a.bounds()
        lb, hb = self.b.bounds()
        return np.minimum(la, lb), np.maximum(ha, hb)

    def _pieces(self):
        return ((self.a, 1.0, lambda q: self.b.sdf(q) > 0), (self.b, 1.0, lambda q: self.a.sdf(q) > 0))

    @property
    def area(self):
        return _csg_area(self)

    def _sample(self, n, rng):
        return _csg_sample(self, n, rng)


_AREA_PROBE = 200000


def _csg_area(shape) -> float:
    # Monte Carlo with a fixed seed: the surviving fraction of each operand's surface.
    rng = np.random.default_rng(12345)
    total = 0.0
    for piece, _, keep in shape._pieces():
        p, _ = piece._sample(_AREA_PROBE, rng)
        total += piece.area * float(keep(p).mean())
    return total


def _csg_sample(shape, n, rng):
    # Each operand sampled at one common density, then cut to the part on the boundary.
    density = 1.25 * n / shape.area
    pts, nrms = [], []
    for piece, flip, keep in shape._pieces():
        m = int(math.ceil(density * piece.area))
        p, q = piece._sample(m, rng)
        k = keep(p)
        pts.append(p[k])
        nrms.append(flip * q[k])
    p = np.concatenate(pts)
    q = np.concatenate(nrms)
    while len(p) < n:  # rare: the Monte Carlo area was high; top up at the same density
        more_p, more_q = _csg_sample(shape, n - len(p), rng)
        p, q = np.concatenate([p, more_p]), np.concatenate([q, more_q])
    pick = np.sort(rng.permutation(len(p))[:n])
    return p[pick], q[pick]


def bracket_with_hole() -> Shape:
    """A box with a cylindrical bore through it and a sphere on top: non-convex, genus 1, self-occluding."""
    block = Difference(Box(half=(1.0, 0.6, 0.5)), Cylinder(radius=0.3, half_height=1.0, center=(0.35, 0.0, 0.0)))
    return Union(block, Sphere(radius=0.45, center=(-0.45, 0.0, 0.5)))


def sample_surface(shape: Shape, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` samples of the surface, uniform in area, with exact outward normals.

    Parameters
    ----------
    shape : Shape
    n : int
    seed : int, default: 0

    Returns
    -------
    points : (n, 3) float64
    normals : (n, 3) float64, unit
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InvalidInputError(f"n must be a positive integer, got {n!r}")
    rng = np.random.default_rng(seed)
    p, q = shape._sample(int(n), rng)
    return np.ascontiguousarray(p, dtype=np.float64), np.ascontiguousarray(q, dtype=np.float64)


def viewpoints(shape: Shape, n_views: int, *, distance: float = 3.0, seed: int = 0) -> np.ndarray:
    """Sensor positions spread over a sphere around the shape (a Fibonacci lattice, rotated by ``seed``).

    Parameters
    ----------
    distance : float, default: 3.0
        Radius of the sphere of sensors, in units of the shape's bounding radius.

    Returns
    -------
    (n_views, 3) float64
    """
    lo, hi = shape.bounds()
    centre = (lo + hi) / 2
    radius = np.linalg.norm(hi - lo) / 2
    i = np.arange(n_views) + 0.5
    z = 1 - 2 * i / n_views
    phi = i * math.pi * (3 - math.sqrt(5)) + np.random.default_rng(seed).uniform(0, 2 * math.pi)
    r = np.sqrt(1 - z * z)
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    return centre + distance * radius * d


def _trace(shape: Shape, origins, dirs, t0, t1, eps, max_steps=400):
    """Sphere tracing: first ``t`` in [t0, t1] where the shape's sdf vanishes along each ray; NaN for misses."""
    t = t0.copy()
    active = np.ones(len(t), dtype=bool)
    hit = np.zeros(len(t), dtype=bool)
    for _ in range(max_steps):
        idx = np.flatnonzero(active)
        if len(idx) == 0:
            break
        d = shape.sdf(origins[idx] + t[idx, None] * dirs[idx])
        done = d < eps
        hit[idx[done]] = True
        t[idx[~done]] += d[~done]
        gone = t[idx] > t1[idx]
        active[idx[done | gone]] = False
    t = np.where(hit, t, np.nan)
    # Two Newton steps along the ray put the hit on the surface to rounding.
    ok = np.flatnonzero(hit)
    for _ in range(2):
        p = origins[ok] + t[ok, None] * dirs[ok]
        slope = np.einsum("ij,ij->i", shape.normal(p), dirs[ok])
        step = np.where(np.abs(slope) > 1e-3, shape.sdf(p) / np.where(slope == 0, 1, slope), 0.0)
        t[ok] -= np.clip(step, -10 * eps, 10 * eps)
    return t


def scan(
    shape: Shape,
    sensors,
    *,
    rays: int = 128,
    noise: float = 0.0,
    max_incidence: float = 80.0,
    hole: tuple | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Virtual range scan: the first hit of each ray of a pinhole sensor aimed at the shape.

    Parameters
    ----------
    shape : Shape
    sensors : (S, 3) float64
        Sensor positions; each looks at the centre of the shape's bounds with a
        square field of view just covering its bounding sphere.
    rays : int, default: 128
        Rays per side of each sensor's image (``rays**2`` per sensor).
    noise : float, default: 0.0
        Standard deviation of the range error along the ray, world units.
    max_incidence : float, default: 80.0
        Degrees; hits seen more obliquely than this are dropped, as real
        scanners do.
    hole : (centre (3,), radius) or None
        Drop the hits within ``radius`` of ``centre``: a region the scanner
        never saw.
    seed : int, default: 0

    Returns
    -------
    points : (N, 3) float64
    normals : (N, 3) float64
        Exact outward normal of the true surface at the (noise-free) hit.
    sensor : (N,) int64
        Which sensor saw each point.
    """
    sensors = _rows(sensors)
    if isinstance(rays, bool) or not isinstance(rays, (int, np.integer)) or rays < 2:
        raise InvalidInputError(f"rays must be an integer >= 2, got {rays!r}")
    if not (noise >= 0 and math.isfinite(noise)):
        raise InvalidInputError(f"noise must be a finite number >= 0, got {noise!r}")
    rng = np.random.default_rng(seed)
    lo, hi = shape.bounds()
    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo) / 2)
    eps = 1e-7 * radius
    cos_max = math.cos(math.radians(max_incidence))
    pts, nrms, who = [], [], []
    u = np.linspace(-1, 1, rays)
    for s, eye in enumerate(sensors):
        fwd = centre - eye
        dist = float(np.linalg.norm(fwd))
        if dist <= radius:
            raise InvalidInputError(f"sensor {s} at {eye.tolist()} is inside the shape's bounding sphere")
        fwd = fwd / dist
        helper = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        right = np.cross(fwd, helper)
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        half = radius / math.sqrt(dist * dist - radius * radius)  # tan of the half field of view
        a, b = np.meshgrid(u * half, u * half, indexing="ij")
        dirs = fwd + a.reshape(-1, 1) * right + b.reshape(-1, 1) * up
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        origins = np.broadcast_to(eye, dirs.shape)
        t0 = np.full(len(dirs), max(dist - radius, 0.0))
        t1 = np.full(len(dirs), dist + radius)
        t = _trace(shape, origins, dirs, t0, t1, eps)
        ok = np.isfinite(t)
        p = eye + t[ok, None] * dirs[ok]
        n = shape.normal(p)
        facing = -np.einsum("ij,ij->i", n, dirs[ok])
        keep = facing > cos_max
        p, n, d = p[keep], n[keep], dirs[ok][keep]
        if noise > 0:
            p = p + rng.normal(0.0, noise, len(p))[:, None] * d
        pts.append(p)
        nrms.append(n)
        who.append(np.full(len(p), s, dtype=np.int64))
    p = np.concatenate(pts)
    n = np.concatenate(nrms)
    w = np.concatenate(who)
    if hole is not None:
        c, r = hole
        keep = np.linalg.norm(p - np.asarray(c, float), axis=1) > float(r)
        p, n, w = p[keep], n[keep], w[keep]
    return p, n, w
