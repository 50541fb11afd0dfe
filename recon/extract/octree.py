"""Marching cubes over an octree's finest crossing leaves, with the dense grid's cell kernel.

Every crossing leaf is one finest cell with its 8 corner values
(:class:`recon.sdf.octree.OctreeSDF`); its configuration comes from
:func:`recon.extract._kernels.cell_case` and its triangles from
:func:`recon.extract._kernels.emit_cell` with the table of
:func:`recon.extract.tables.case_table`, the functions the dense driver calls.
A vertex is made per crossing grid edge, identified by the edge's integer key
(``point_key * 3 + axis`` of its lower end): sort/unique on int64 keys, never a
coordinate weld.  Its position is interpolated exactly as the dense driver
does (same expression, same float order), so the mesh is the dense grid's mesh:
the same vertices and the same triangles, up to order.  Like the dense driver,
an edge whose only triangulated neighbours are two diagonally opposite cells
gets two vertices, the second for the cell on its ``+q`` side (``q`` the
higher of the two other axes), so the mesh does not pinch there.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from recon.errors import InvalidInputError, NoSurfaceError
from recon.extract import _kernels
from recon.extract.tables import CORNER_OFFSETS, EDGE_AXIS, EDGE_CORNERS, case_table
from recon.mesh.mesh import Mesh


@njit(cache=True)
def _cases(values8, level):
    """Configuration of each cell, by the dense driver's cell function."""
    m = values8.shape[0]
    case = np.empty(m, np.int64)
    for t in range(m):
        case[t] = _kernels.cell_case(values8[t], level)
    return case


@njit(cache=True)
def _edge_entries(cell_xyz, values8, case, edge_corners, edge_axis, corner_offsets, bits, start, keys, lo_val,
                  hi_val, side_p, side_q):
    """Per cell and crossing edge: edge key, its two values (lower end first), the cell's side of it."""
    for t in range(cell_xyz.shape[0]):
        pos = start[t]
        c = case[t]
        for e in range(12):
            c0 = edge_corners[e, 0]
            c1 = edge_corners[e, 1]
            if ((c >> c0) & 1) == ((c >> c1) & 1):
                continue
            a = edge_axis[e]
            x = cell_xyz[t, 0] + corner_offsets[c0, 0]
            y = cell_xyz[t, 1] + corner_offsets[c0, 1]
            z = cell_xyz[t, 2] + corner_offsets[c0, 2]
            key = (np.int64(x) << (2 * bits)) | (np.int64(y) << bits) | np.int64(z)
            keys[pos] = key * 3 + a
            lo_val[pos] = values8[t, c0]
            hi_val[pos] = values8[t, c1]
            p = 1 if a == 0 else 0  # the lower of the other two axes
            q = 1 if a == 2 else 2  # the higher
            # the cell lies on the + side of the edge along an axis where the edge is at the cell's low face
            side_p[pos] = 1 - corner_offsets[c0, p]
            side_q[pos] = 1 - corner_offsets[c0, q]
            pos += 1


@njit(cache=True)
def _positions(ekeys, lo_val, hi_val, level, bits, origin, h, nvert, vstart, verts):
    mask = (np.int64(1) << bits) - 1
    for u in range(ekeys.shape[0]):
        a = ekeys[u] % 3
        pk = ekeys[u] // 3
        p0 = (pk >> (2 * bits)) & mask
        p1 = (pk >> bits) & mask
        p2 = pk & mask
        t = _kernels._t(lo_val[u], hi_val[u], level)
        x = origin[0] + (p0 + t) * h if a == 0 else origin[0] + p0 * h
        y = origin[1] + (p1 + t) * h if a == 1 else origin[1] + p1 * h
        z = origin[2] + (p2 + t) * h if a == 2 else origin[2] + p2 * h
        for r in range(nvert[u]):
            verts[vstart[u] + r, 0] = x
            verts[vstart[u] + r, 1] = y
            verts[vstart[u] + r, 2] = z


@njit(cache=True)
def _emit(case, start, entry_vid, edge_corners, case_ntri, case_tris, tstart, faces):
    ids = np.empty(12, np.int64)
    for t in range(case.shape[0]):
        c = case[t]
        pos = start[t]
        for e in range(12):
            if ((c >> edge_corners[e, 0]) & 1) != ((c >> edge_corners[e, 1]) & 1):
                ids[e] = entry_vid[pos]
                pos += 1
            else:
                ids[e] = -1
        _kernels.emit_cell(c, ids, case_ntri, case_tris, faces, tstart[t])


def marching_cubes_octree(octree_sdf, level=0.0) -> Mesh:
    """Extract the zero set of an :class:`~recon.sdf.octree.OctreeSDF` from its finest crossing leaves.

    Parameters
    ----------
    octree_sdf : OctreeSDF
        From :func:`recon.sdf.octree.sample_sdf_octree`.
    level : float, default: 0.0
        Isovalue; only 0 is offered (the crossing leaves were found for it).

    Returns
    -------
    Mesh
        ``vertices`` (V, 3) float64, one per crossing edge of the crossing
        leaves (two at the pinches described in the module docstring);
        ``faces`` (F, 3) int64 wound as the dense driver winds them.  The same
        mesh as ``marching_cubes(sample_sdf(..., resolution=2**depth).values)``
        up to vertex and face order.

    Raises
    ------
    InvalidInputError
        Not an OctreeSDF, or a level other than 0.
    NoSurfaceError
        No leaf crosses the surface.
    """
    from recon.sdf.octree import OctreeSDF

    if not isinstance(octree_sdf, OctreeSDF):
        raise InvalidInputError(f"octree_sdf must be an OctreeSDF, got {type(octree_sdf).__name__}")
    if float(level) != 0.0:
        raise InvalidInputError(f"level must be 0 (the crossing leaves were found for it), got {level!r}")
    osdf = octree_sdf
    m = len(osdf.crossing)
    if m == 0:
        raise NoSurfaceError("no surface found at level 0: no octree leaf crosses it")
    case_ntri, case_tris = case_table()
    values8 = np.ascontiguousarray(osdf.corner_values[osdf.crossing_corners])
    cell_xyz = np.ascontiguousarray(osdf.octree.coords[osdf.crossing], dtype=np.int64)
    case = _cases(values8, 0.0)
    # crossing edges per case: a bit differs between the edge's two corners
    bits_c = (np.arange(256)[:, None] >> EDGE_CORNERS[None, :, 0]) & 1
    bits_d = (np.arange(256)[:, None] >> EDGE_CORNERS[None, :, 1]) & 1
    edges_of_case = (bits_c != bits_d).sum(axis=1)
    count = edges_of_case[case]
    start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    n_ent = int(count.sum())
    keys = np.empty(n_ent, np.int64)
    lo_val = np.empty(n_ent, np.float32)
    hi_val = np.empty(n_ent, np.float32)
    side_p = np.empty(n_ent, np.int8)
    side_q = np.empty(n_ent, np.int8)
    _edge_entries(cell_xyz, values8, case, np.ascontiguousarray(EDGE_CORNERS), np.ascontiguousarray(EDGE_AXIS),
                  np.ascontiguousarray(CORNER_OFFSETS), osdf.key_bits, start, keys, lo_val, hi_val, side_p, side_q)
    ekeys, first, inv, ncell = np.unique(keys, return_index=True, return_inverse=True, return_counts=True)
    sp = np.bincount(inv, weights=side_p, minlength=len(ekeys))
    sq = np.bincount(inv, weights=side_q, minlength=len(ekeys))
    pinch = (ncell == 2) & (sp == 1) & (sq == 1)
    nvert = 1 + pinch.astype(np.int64)
    vstart = np.concatenate([[0], np.cumsum(nvert)[:-1]]).astype(np.int64)
    entry_vid = vstart[inv] + (pinch[inv] & (side_q == 1))
    verts = np.empty((int(nvert.sum()), 3), dtype=np.float64)
    _positions(ekeys, lo_val[first], hi_val[first], 0.0, osdf.key_bits, np.asarray(osdf.origin, np.float64),
               float(osdf.voxel_size), nvert, vstart, verts)
    ntri = case_ntri[case]
    tstart = np.concatenate([[0], np.cumsum(ntri)[:-1]]).astype(np.int64)
    faces = np.empty((int(ntri.sum()), 3), dtype=np.int64)
    _emit(case, start, np.ascontiguousarray(entry_vid, dtype=np.int64), np.ascontiguousarray(EDGE_CORNERS),
          case_ntri, case_tris, tstart, faces)
    return Mesh(verts, faces)
