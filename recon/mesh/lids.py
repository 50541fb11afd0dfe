"""What of a closed reconstruction the data saw, and what hole closing added (its *lids*).

With ``close_holes`` the grid's values are the evaluated distance in the data's band and a
diffused field elsewhere (:mod:`recon.sdf.fill`).  A mesh vertex is *observed* when both ends of
the grid edge it lies on were evaluated: its position is then exactly the open run's.  A face
with a vertex that is not observed belongs to a lid; the lids are the edge-connected pieces of
such faces.

Smoothness of a lid is measured by the angles between the normals of adjacent faces (the
discrete curvature times the edge length): :func:`lid_report` gives their 95th percentile and
maximum inside the lids (farther than ``RIM_VOXELS`` from an observed vertex), at their rims,
and on the observed surface.  A membrane over a hole bends no more sharply than the data
around it, so inside a lid the angles should be those of the data; where it meets the data it
may crease (a membrane across a bowl's mouth meets the wall at an angle), which the diffusion
rounds over a few voxels; the stair steps and slabs of a morphological seal show as right angles.
"""

from __future__ import annotations

import numpy as np

from recon.mesh.mesh import Mesh

RIM_VOXELS = 4.0
"""Lid edges within this many voxels of an observed vertex (along the mesh) count as the rim."""


def vertex_observed(vertices, grid) -> np.ndarray:
    """(V,) bool: whether each vertex lies on a grid edge whose two ends hold evaluated values.

    ``grid`` is an :class:`~recon.sdf.grid.SDFGrid`.  A vertex off the lattice's edges (a trim
    clip) takes the state of its nearest grid point.
    """
    from recon.pipeline import grid_edge_keys

    v = np.asarray(vertices, dtype=np.float64)
    shape = grid.values.shape
    key = grid_edge_keys(v, grid.origin, float(grid.voxel_size), shape)
    on = key >= 0
    ny, nz = shape[1], shape[2]
    low = np.where(on, key // 3, 0)
    axis = np.where(on, key % 3, 0)
    step = np.array([ny * nz, nz, 1], dtype=np.int64)[axis]
    out = np.zeros(len(v), dtype=bool)
    out[on] = grid.evaluated_at(low[on]) & grid.evaluated_at(low[on] + step[on])
    off = ~on
    if off.any():
        g = np.rint((v[off] - grid.origin) / float(grid.voxel_size)).astype(np.int64)
        g = np.clip(g, 0, np.array(shape) - 1)
        out[off] = grid.evaluated_at((g[:, 0] * ny + g[:, 1]) * nz + g[:, 2])
    return out


def _near_observed(f, observed, h1, h2, v, voxel_size) -> np.ndarray:
    """(V,) bool: vertices within ``RIM_VOXELS`` voxels of an observed vertex along the mesh's edges
    (rings grown over the edges, as many as ``RIM_VOXELS`` spans in median edge lengths)."""
    a, b = f[:, [0, 1, 2]].reshape(-1), f[:, [1, 2, 0]].reshape(-1)
    length = np.linalg.norm(v[a] - v[b], axis=1)
    med = float(np.median(length)) if len(length) else voxel_size
    rings = int(np.ceil(RIM_VOXELS * voxel_size / max(med, 1e-12 * voxel_size)))
    near = observed.copy()
    for _ in range(min(rings, 64)):
        grow = near[a] & ~near[b]
        if not grow.any():
            break
        near[b[grow]] = True
    return near


def _face_normals(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    length = np.linalg.norm(n, axis=1)
    return n / np.where(length > 0, length, 1.0)[:, None], 0.5 * length


def lid_report(mesh: Mesh, observed, voxel_size: float) -> dict:
    """Figures of the lids of ``mesh`` given its vertices' ``observed`` flags.

    Returns
    -------
    dict
        ``filled_area_share`` (lid area / total area), ``lids`` (edge-connected pieces of lid
        faces), ``largest_lid_diameter`` (world units: the bounding-box diagonal of the largest
        lid by area), ``largest_lid_area``, ``observed_vertices``, ``filled_vertices``,
        ``lid_bend_p95_deg`` / ``lid_bend_max_deg`` (the angle between adjacent faces' normals
        inside the lids, farther than ``RIM_VOXELS`` voxels from an observed vertex),
        ``rim_bend_p95_deg`` (lid edges nearer) and ``data_bend_p95_deg`` (observed edges);
        None where there are none.
    """
    from recon._unionfind import label_components
    from recon.mesh.trim import _interior_pairs

    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    observed = np.asarray(observed, dtype=bool)
    if observed.shape != (len(v),):
        raise ValueError(f"observed must have one entry per vertex ({len(v)}), got shape {observed.shape}")
    out = {"observed_vertices": int(observed.sum()), "filled_vertices": int((~observed).sum()),
           "filled_area_share": 0.0, "lids": 0, "largest_lid_diameter": 0.0, "largest_lid_area": 0.0,
           "lid_bend_p95_deg": None, "lid_bend_max_deg": None, "rim_bend_p95_deg": None,
           "data_bend_p95_deg": None}
    if len(f) == 0:
        return out
    normals, area = _face_normals(v, f)
    lid = ~observed[f].all(axis=1)
    total = float(area.sum())
    out["filled_area_share"] = float(area[lid].sum() / total) if total > 0 else 0.0
    h1, h2 = _interior_pairs(f, len(v))
    fa, fb = h1 // 3, h2 // 3
    cos = np.clip(np.einsum("ij,ij->i", normals[fa], normals[fb]), -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    both_lid = lid[fa] & lid[fb]
    both_data = ~lid[fa] & ~lid[fb]
    if both_lid.any():
        near = _near_observed(f, observed, h1, h2, v, float(voxel_size))
        reach = np.where(near[f[fa[both_lid], 0]], 0.0, np.inf)
        inner = angle[both_lid][reach > RIM_VOXELS]
        rim = angle[both_lid][reach <= RIM_VOXELS]
        if len(inner):
            out["lid_bend_p95_deg"] = float(np.percentile(inner, 95))
            out["lid_bend_max_deg"] = float(inner.max())
        if len(rim):
            out["rim_bend_p95_deg"] = float(np.percentile(rim, 95))
    if both_data.any():
        out["data_bend_p95_deg"] = float(np.percentile(angle[both_data], 95))
    if lid.any():
        # lids: lid faces joined across shared edges (a graph over faces)
        sel = both_lid
        n_f = len(f)
        _, label = label_components(n_f, fa[sel], fb[sel], lid)
        ids = label[lid]
        uniq, inv = np.unique(ids, return_inverse=True)
        out["lids"] = int(len(uniq))
        lid_area = np.bincount(inv, weights=area[lid])
        big = int(np.argmax(lid_area))
        corners = v[f[lid][inv == big].reshape(-1)]
        out["largest_lid_area"] = float(lid_area[big])
        out["largest_lid_diameter"] = float(np.linalg.norm(corners.max(axis=0) - corners.min(axis=0)))
    return out
