"""Distances between surfaces: points to a mesh, and mesh to mesh both ways.

Point-to-mesh distances are exact point-to-triangle distances (the closest point
over every triangle, found with Open3D's BVH, ``RaycastingScene.compute_distance``),
not distances to the nearest vertex.  A mesh-to-mesh distance samples each mesh's
surface area-uniformly (plus its vertices, for the maximum) and measures the
samples against the other mesh exactly, in both directions.

Every summary is a JSON-ready dict with the same keys::

    mean, p99, hausdorff           world units
    mean_rel, p99_rel, hausdorff_rel   the same divided by ``diagonal``
    diagonal                       the length they are relative to (the bounding-box
                                   diagonal of the reference unless given)
    n                              how many distances were measured

Open3D computes in float32.  Both surfaces are shifted by one common float64
origin first, so a scan far from the origin (UTM coordinates, say) keeps the
precision of its own extent: distances are good to ~1e-7 of that extent.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from recon.errors import InvalidInputError
from recon.mesh.mesh import Mesh
from recon.mesh.stats import face_areas

DEFAULT_SAMPLES = 100_000


def _check_mesh(mesh: Mesh, name: str) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(mesh, Mesh):
        raise InvalidInputError(f"{name}: expected a recon.mesh.Mesh, got {type(mesh).__name__}")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if f.shape[0] == 0:
        raise InvalidInputError(f"{name}: the mesh has no faces; a distance to it is undefined")
    if not np.isfinite(v).all():
        raise InvalidInputError(f"{name}: {int((~np.isfinite(v)).any(axis=1).sum())} vertices are not finite")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise InvalidInputError(
            f"{name}: face indices must lie in [0, {v.shape[0] - 1}], got [{int(f.min())}, {int(f.max())}]"
        )
    return v, f


def _check_points(points, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InvalidInputError(f"{name}: expected an (N, 3) array of points, got shape {p.shape}")
    if p.shape[0] == 0:
        raise InvalidInputError(f"{name}: no points")
    if not np.isfinite(p).all():
        raise InvalidInputError(f"{name}: {int((~np.isfinite(p)).any(axis=1).sum())} points are not finite")
    return p


def bounding_box_diagonal(points) -> float:
    """Length of the diagonal of the axis-aligned bounding box of ``points : (N, 3)``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] == 0:
        return 0.0
    return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))


class _Scene:
    """Open3D's BVH over one mesh, shifted by ``origin``; built once, queried many times."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray):
        import open3d as o3d

        self._o3d = o3d
        self.origin = origin
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices - origin, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)),
        )

    def distance(self, points: np.ndarray) -> np.ndarray:
        query = self._o3d.core.Tensor(np.ascontiguousarray(points - self.origin, dtype=np.float32))
        return self.scene.compute_distance(query).numpy().astype(np.float64)


def unsigned_distance(points, mesh: Mesh) -> np.ndarray:
    """Exact unsigned distance from each point to the nearest point of the mesh's triangles.

    Parameters
    ----------
    points : (N, 3) float array
    mesh : Mesh
        At least one face.

    Returns
    -------
    (N,) float64
        Distances in world units (computed in float32 about a common origin; see the module notes).
    """
    p = _check_points(points, "points")
    v, f = _check_mesh(mesh, "mesh")
    origin = 0.5 * (v.min(axis=0) + v.max(axis=0))
    return _Scene(v, f, origin).distance(p)


def _segment_distance(p, u, w):
    d = w - u
    dd = np.einsum("ij,ij->i", d, d)
    t = np.clip(np.einsum("ij,ij->i", p - u, d) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    return np.linalg.norm(p - (u + t[:, None] * d), axis=1)


def _point_triangle_distance(p, a, b, c):
    """Row-wise exact distance from ``p`` to triangle ``(a, b, c)``: the interior projection when
    it falls inside, else the nearest of the three edges (all arrays (M, 3) float64)."""
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n, axis=1)
    ok = nn > 0
    n = n / np.where(ok, nn, 1.0)[:, None]
    dist_plane = np.einsum("ij,ij->i", p - a, n)
    q = p - dist_plane[:, None] * n
    v0, v1, v2 = b - a, c - a, q - a
    d00, d01, d11 = (np.einsum("ij,ij->i", x, y) for x, y in ((v0, v0), (v0, v1), (v1, v1)))
    d20, d21 = np.einsum("ij,ij->i", v2, v0), np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(den != 0, den, 1.0)
    bv = (d11 * d20 - d01 * d21) / den
    bw = (d00 * d21 - d01 * d20) / den
    inside = ok & (bv >= 0) & (bw >= 0) & (bv + bw <= 1)
    interior = np.where(inside, np.abs(dist_plane), np.inf)
    return np.minimum.reduce([interior, _segment_distance(p, a, b), _segment_distance(p, b, c),
                              _segment_distance(p, c, a)])


def local_distance(points, mesh: Mesh, bound, *, tree=None, longest_edge=None) -> np.ndarray:
    """Exact distance from a few points to a mesh, given an upper bound of each (no Open3D).

    For points already known to lie within ``bound`` of the mesh (e.g. their distance to its
    nearest vertex): the nearest triangle then has a vertex within ``bound`` plus the longest
    edge, so only the triangles around those vertices are measured, in numpy.  Meant for
    hundreds of points, where loading :func:`unsigned_distance`'s BVH costs more than it saves.

    Parameters
    ----------
    points : (N, 3) float
    mesh : Mesh
    bound : float or (N,) float
        An upper bound of each point's distance to the mesh.
    tree : scipy.spatial.cKDTree, optional
        Of the mesh's vertices, when the caller has one.
    longest_edge : float, optional
        An upper bound of the mesh's edge lengths when the caller knows one (a marching-cubes
        mesh: the cell diagonal); default: measured.

    Returns
    -------
    (N,) float64
    """
    from scipy.spatial import cKDTree

    pts = _check_points(points, "points")
    v, f = _check_mesh(mesh, "mesh")
    bound = np.broadcast_to(np.asarray(bound, dtype=np.float64), (len(pts),))
    if len(pts) == 0:
        return np.zeros(0)
    if longest_edge is not None:
        longest = float(longest_edge)
    else:
        edges = v[f] - v[f[:, [1, 2, 0]]]
        longest = float(np.sqrt(np.einsum("ijk,ijk->ij", edges, edges).max())) if len(f) else 0.0
    near = (tree if tree is not None else cKDTree(v)).query_ball_point(pts, bound + longest * (1 + 1e-9) + 1e-12)
    # faces incident to each near vertex, as CSR over the candidate faces only (those touching one);
    # then every (point, face) pair once, all in numpy (no loop over the points)
    counts = np.fromiter((len(vs) for vs in near), dtype=np.int64, count=len(near))
    pv = np.fromiter((x for vs in near for x in vs), dtype=np.int64, count=int(counts.sum()))
    pp = np.repeat(np.arange(len(pts), dtype=np.int64), counts)
    mark = np.zeros(len(v), dtype=bool)
    mark[pv] = True
    cand = np.flatnonzero(mark[f].any(axis=1))
    corner_vertex = f[cand].reshape(-1)
    order = np.argsort(corner_vertex, kind="stable")
    sorted_vertex = corner_vertex[order]
    lo, hi = np.searchsorted(sorted_vertex, pv), np.searchsorted(sorted_vertex, pv, side="right")
    n_each = hi - lo
    pair_point = np.repeat(pp, n_each)
    first = np.repeat(lo - np.concatenate([[0], np.cumsum(n_each)[:-1]]), n_each) if len(n_each) else n_each
    pair_face = cand[order[np.arange(len(pair_point)) + first] // 3]
    key = np.unique(pair_point * max(len(f), 1) + pair_face)
    pi, fi = key // max(len(f), 1), key % max(len(f), 1)
    out = np.full(len(pts), np.inf)
    if len(pi):
        d = _point_triangle_distance(pts[pi], v[f[fi, 0]], v[f[fi, 1]], v[f[fi, 2]])
        np.minimum.at(out, pi, d)
    return out


def sample_mesh_surface(mesh: Mesh, n: int, *, seed: int = 0) -> np.ndarray:
    """Points drawn uniformly by area over the mesh's triangles.

    A triangle is chosen with probability proportional to its area, then a point
    uniformly inside it (barycentric ``(1 - sqrt(r1), sqrt(r1) (1 - r2), sqrt(r1) r2)``).

    Parameters
    ----------
    mesh : Mesh
    n : int
        Number of samples (>= 1).
    seed : int, default: 0
        Same seed, same samples.

    Returns
    -------
    (n, 3) float64
    """
    v, f = _check_mesh(mesh, "mesh")
    if int(n) < 1:
        raise InvalidInputError(f"sample_mesh_surface: n must be at least 1, got {n}")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = face_areas(v, f)
    total = float(area.sum())
    if not total > 0:
        raise InvalidInputError("mesh: every face is degenerate (zero total area); nothing to sample")
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(area)
    tri = np.searchsorted(cdf, rng.random(int(n)) * cdf[-1], side="right")
    tri = np.minimum(tri, len(f) - 1)
    s = np.sqrt(rng.random(int(n)))[:, None]
    r2 = rng.random(int(n))[:, None]
    return (1.0 - s) * a[tri] + s * (1.0 - r2) * b[tri] + s * r2 * c[tri]


def summarize_distances(d: np.ndarray, diagonal: float) -> dict[str, Any]:
    """The summary dict (``mean``, ``p99``, ``hausdorff``, their ``_rel`` versions, ``diagonal``, ``n``) of ``d``."""
    d = np.asarray(d, dtype=np.float64)
    out: dict[str, Any] = {
        "mean": float(d.mean()),
        "p99": float(np.percentile(d, 99)),
        "hausdorff": float(d.max()),
    }
    _add_relative(out, diagonal)
    out["n"] = int(d.size)
    return out


def _add_relative(out: dict[str, Any], diagonal: float) -> None:
    for key in ("mean", "p99", "hausdorff"):
        out[f"{key}_rel"] = out[key] / diagonal if diagonal > 0 else None
    out["diagonal"] = float(diagonal)


def points_to_mesh_distance(points, mesh: Mesh, *, diagonal: float | None = None) -> dict[str, Any]:
    """Distance from every point to the mesh (one way), summarised.

    Only this direction is meaningful for a point set: the way back (mesh to the
    nearest point) measures the spacing of the samples as much as the surface.

    Parameters
    ----------
    points : (N, 3) float array
    mesh : Mesh
    diagonal : float, optional
        Length the ``_rel`` values are relative to; default: the bounding-box diagonal of ``points``.

    Returns
    -------
    dict
        ``mean``, ``p99``, ``hausdorff`` (the largest point distance), ``mean_rel``,
        ``p99_rel``, ``hausdorff_rel``, ``diagonal``, ``n``.
    """
    p = _check_points(points, "points")
    d = unsigned_distance(p, mesh)
    return summarize_distances(d, bounding_box_diagonal(p) if diagonal is None else float(diagonal))


def two_sided_distance(
    mesh_a: Mesh,
    mesh_b: Mesh,
    *,
    n_samples: int = DEFAULT_SAMPLES,
    seed: int = 0,
    diagonal: float | None = None,
) -> dict[str, Any]:
    """Symmetric distance between two meshes, from area-uniform samples of each measured exactly to the other.

    ``mean`` is the average of the two one-way means (each an area-weighted mean over
    its mesh); ``p99`` the larger of the two one-way 99th percentiles; ``hausdorff`` the
    largest distance found either way, over the samples and the vertices of both meshes
    (sampled, so a lower bound of the true Hausdorff distance that tightens with
    ``n_samples``).

    Parameters
    ----------
    mesh_a, mesh_b : Mesh
    n_samples : int, default: 100_000
        Samples per mesh.
    seed : int, default: 0
    diagonal : float, optional
        Length the ``_rel`` values are relative to; default: the bounding-box diagonal of ``mesh_b``
        (pass the reference second).

    Returns
    -------
    dict
        The summary keys (see the module notes) plus ``a_to_b`` and ``b_to_a``, each a
        one-way summary.
    """
    va, fa = _check_mesh(mesh_a, "mesh_a")
    vb, fb = _check_mesh(mesh_b, "mesh_b")
    diag = bounding_box_diagonal(vb) if diagonal is None else float(diagonal)
    both = np.concatenate([va, vb])
    origin = 0.5 * (both.min(axis=0) + both.max(axis=0))
    sa = sample_mesh_surface(mesh_a, n_samples, seed=seed)
    sb = sample_mesh_surface(mesh_b, n_samples, seed=seed + 1)
    scene_a = _Scene(va, fa, origin)
    scene_b = _Scene(vb, fb, origin)
    d_ab = scene_b.distance(sa)
    d_ba = scene_a.distance(sb)
    # Vertices join only the maximum: they are not area-uniform, so they would bias the mean.
    max_ab = max(float(d_ab.max()), float(scene_b.distance(va).max()))
    max_ba = max(float(d_ba.max()), float(scene_a.distance(vb).max()))
    a_to_b = summarize_distances(d_ab, diag)
    a_to_b["hausdorff"] = max_ab
    b_to_a = summarize_distances(d_ba, diag)
    b_to_a["hausdorff"] = max_ba
    _add_relative(a_to_b, diag)
    _add_relative(b_to_a, diag)
    out: dict[str, Any] = {
        "mean": 0.5 * (a_to_b["mean"] + b_to_a["mean"]),
        "p99": max(a_to_b["p99"], b_to_a["p99"]),
        "hausdorff": max(max_ab, max_ba),
    }
    _add_relative(out, diag)
    out["n"] = int(d_ab.size + d_ba.size)
    out["a_to_b"] = a_to_b
    out["b_to_a"] = b_to_a
    return out
