"""Band-limited signed distance on an adaptive octree: refined only where the surface passes.

The octree describes the same field as :func:`recon.sdf.grid.sample_sdf` at
``resolution=2**depth`` (same padded box, same voxel size, same band, same
values bit for bit) without ever allocating anything the size of that grid.

The octree (:class:`Octree`)
----------------------------
Arrays, not pointers.  Node ``n`` has a ``level`` (0 = root, ``depth`` =
finest), integer ``coords`` at its level (the cell spans finest-grid points
``coords * 2**(depth - level)`` to ``(coords + 1) * 2**(depth - level)``) and
``children[n]``, eight node ids or ``-1`` for a leaf.  Nodes are sorted by
level (``offsets[l]:offsets[l + 1]`` are the nodes of level ``l``) and within a
level by Morton code.

**Octant bit order** (the one place it is spelled out here): child ``o`` (0..7)
of a node at coords ``c`` has coords ``2 * c + ((o >> 0) & 1, (o >> 1) & 1,
(o >> 2) & 1)``, bit 0 along axis 0 (x), bit 1 along y, bit 2 along z -- the
corner order of :mod:`recon.extract.tables` (corner ``c`` of a cell is at
offset ``CORNER_OFFSETS[c]``).  Morton codes interleave the coordinate bits in
the same order (bit ``3 b + a`` is bit ``b`` of axis ``a``), so the children of
a node are consecutive and in octant order.

Where it is refined
-------------------
A node is split when its cell contains a *crossing cell*: a finest cell whose 8
corners are all in the band (evaluated) and carry both signs.  These are
exactly the cells the dense grid's marching cubes triangulates:

* a kept (all 8 corners finite) dense cell with an evaluated corner of each
  sign cannot have a filled corner: ``drop_contradicting_fill`` sets to NaN every
  filled value sharing a cell with an evaluated value of the other sign, and a
  filled value disagrees with one of the two;
* a kept cell whose evaluated corners all have one sign has fills of that sign
  only (the others were dropped), so no crossing;
* a cell with no evaluated corner has its 8 corners face-connected through
  its edges, so they lie in one undefined component and take one fill value.

So the mesh depends on the evaluated band values alone, not on how the sign of
the undefined region is resolved, and refining to the finest level around
every crossing cell (and nowhere else) is exact, not a heuristic: no crossing
cell stays coarse.  The finest leaves are the 8 children of each refined node
at level ``depth - 1``; their corners (the 3 x 3 x 3 grid points of each such
node) are stored once each, keyed by :func:`corner_key`.

How it is evaluated
-------------------
Level by level, in blocks of ``BLOCK`` cells a side (``_octree_kernels``),
each block evaluated alone by the dense grid's window kernel
``_kernels.evaluate_window`` from the samples whose band ball meets it.  Level
``l`` samples the finest grid every ``2**(depth - l)`` points with the finest
band and sigma (its spacing is ``2**(depth - l) * h``; at the finest level it
is ``h`` itself, so every finest value equals the dense grid's bit for bit).

1. The coarsest level (the coarsest whose spacing is at most ``band /
   COARSE_BAND_CELLS``, or ``coarsest_level``) is evaluated over the whole band.
2. In every evaluated block, a cell is *near* when its band corners carry both
   signs or, above the finest level, one of them lies within ``NEAR_DIAGONALS``
   cell diagonals of zero (``NEAR_LAST`` cell widths at the level above the
   finest).  The next level evaluates the blocks under the near cells.
3. *Closure*: at every level, a block whose near (at the finest level: mixed
   sign) cell has a face on the block's face makes the block across that face
   evaluated too, until no block asks for another.  From one crossing cell the
   closure therefore reaches every crossing cell of its connected piece of
   mesh (pieces meet through faces whose corners carry both signs), however far
   it strays from the coarse levels' guess.

So the finest level is evaluated only in a shell of a few cells around the
zero set, and the work grows with the surface (about 4x per level), not with
the band's volume (towards 8x per level: the band is ``2.5 * spacing + 2 h``
thick, so once ``h`` is below the sample spacing it is many voxels thick).
What the closure cannot reach is a piece of mesh no coarser level saw near
(a bubble smaller than the coarse cells with no near corner); the near test
is there for these, and the tests compare the mesh with the whole band's on
the real scans (noisy, with such bubbles) starting one to three levels up.
It is a tested heuristic, not a proof: the field is not Lipschitz (Hoppe's
steps between samples, the weight cut-off), so no corner bound excludes a
crossing for certain.  ``points_evaluated`` is still the dense grid's band
size, counted (not evaluated) row by row (``_octree_kernels.count_band_points``).

Sign away from the data
-----------------------
Coarse leaves carry ``leaf_sign`` (+1 outside, -1 inside, 0 unknown).  A leaf
holding evaluated points takes their sign when they agree (a coarse leaf
contains no crossing cell, so they agree unless the surface runs out at the
band's rim: a hole in the data).  A leaf holding none takes the sign of its
region, labelled on the grid of bricks (a flood fill at 32-voxel resolution):
empty bricks face-connected to the grid border are outside, enclosed ones take
the majority sign of the evaluated points of the bricks around them.  The
points counted per brick are the coarsest level's (the only level evaluated
over the whole band).  This is
coarser than the dense grid's ``resolve_sign`` (which labels voxels), but it
never touches the mesh (see above); it says which side of the surface the
empty space lies on, e.g. for a later adaptive extraction.  Holes in the data
wider than the band stay open exactly as in the dense grid: the cells there
are not all evaluated, so none is triangulated.  ``close_holes`` is not
offered here.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from recon.errors import InvalidInputError, ResourceLimitError
from recon.sdf import _octree_kernels as _ok
from recon.sdf.grid import (
    _check_resolution, brick_pairs, check_sampler_inputs, fit_band, order_samples, sampler_spacing,
)

BRICK = 32
"""Cells per side of a brick: the unit of the sample lists, the band count and the coarse sign labelling."""

BLOCK = 4
"""Cells per side of an evaluation block, at every level (even: a refined parent never straddles two)."""

COARSE_BAND_CELLS = 2.5
"""The evaluation starts at the coarsest level whose spacing is at most ``band / COARSE_BAND_CELLS``."""

NEAR_DIAGONALS = 1.0
"""Above the finest level, a cell is refined when its corners have both signs or one is within this many
cell diagonals of zero."""

NEAR_LAST = 0.5
"""At the level above the finest, the same test with ``NEAR_LAST`` cell widths."""

MAX_DEPTH = 11
_METHOD_CODE = {"hoppe": 0, "imls": 1, "simls": 2}
_CHUNK = 2048  # blocks per kernel call: bounds the scratch buffers
_BLOCK_SCRATCH = (BLOCK + 1) ** 3 * 24 + BLOCK**3 * 48  # bytes a block in a chunk (values, emitted parts)


@dataclass(frozen=True, eq=False)
class Octree:
    """An octree stored as flat arrays, nodes sorted by level then Morton code.

    Attributes
    ----------
    depth : int
        Level of the finest nodes (the root is level 0).
    level : (N,) int8
        Level of each node.
    coords : (N, 3) int32
        Integer cell coordinates of each node at its own level.
    children : (N, 8) int32
        Node ids of the 8 children in octant order (module docstring), ``-1``
        for a leaf.  A node has all 8 children or none.
    offsets : (depth + 2,) int64
        Nodes of level ``l`` are ``offsets[l]:offsets[l + 1]``.
    """

    depth: int
    level: np.ndarray
    coords: np.ndarray
    children: np.ndarray
    offsets: np.ndarray

    @property
    def n_nodes(self) -> int:
        return int(self.level.shape[0])

    @property
    def is_leaf(self) -> np.ndarray:
        """(N,) bool."""
        return self.children[:, 0] < 0

    def nodes_per_level(self) -> list[int]:
        return [int(n) for n in np.diff(self.offsets)]

    def leaves_per_level(self) -> list[int]:
        leaf = self.is_leaf
        return [int(leaf[self.offsets[lv]:self.offsets[lv + 1]].sum()) for lv in range(self.depth + 1)]


@dataclass(frozen=True, eq=False)
class OctreeSDF:
    """The band-limited signed distance on an adaptive octree.

    Attributes
    ----------
    octree : Octree
    corner_keys : (K,) int64, sorted
        :func:`corner_key` of every distinct corner of the finest leaves.
    corner_values : (K,) float32
        Signed distance there, positive outside; NaN outside the band.  Equal
        to the dense grid's value at that grid point.
    key_bits : int
        Bits per axis in the keys (``depth + 1``).
    origin : (3,) float64
        World position of finest-grid point ``(0, 0, 0)``.
    voxel_size : float
        Finest grid spacing ``h``.
    shape : tuple of 3 int
        Points per axis of the equivalent dense grid (``sample_sdf`` at
        ``resolution=2**depth``); the octree's root spans ``2**depth`` cells on
        every axis, which may reach past it on the shorter axes.
    crossing : (M,) int64
        Node ids of the crossing leaves (finest cells with 8 evaluated corners
        of both signs), increasing.
    crossing_corners : (M, 8) int64
        Indices into ``corner_keys`` of each crossing leaf's corners, corner
        order of :mod:`recon.extract.tables`.
    leaf_sign : (N,) int8
        Per coarse leaf (level < depth): +1 outside, -1 inside, 0 unknown or
        mixed (module docstring, "Sign away from the data"); 0 for internal
        nodes and finest leaves (whose corners carry their values).
    info : dict
        ``depth``, ``method``, ``spacing``, ``sigma``, ``band``, ``padding``,
        ``nodes_per_level``, ``leaves_per_level``, ``nodes``, ``leaves``,
        ``crossing_leaves``, ``corners`` (distinct stored corners),
        ``points_evaluated`` (band points: the dense grid's ``points_evaluated``,
        counted), ``evaluations`` (points evaluated at all levels, block faces
        counted once per block), ``evaluated_per_level``, ``blocks_per_level``
        and ``closure_rounds_per_level`` (from ``coarsest_level`` to ``depth``),
        ``finest_evaluated``, ``bricks``, ``memory_bytes`` (the arrays returned),
        ``dense_bytes`` (what the dense grid's values alone would take),
        ``timings`` (seconds per step).
    """

    octree: Octree
    corner_keys: np.ndarray
    corner_values: np.ndarray
    key_bits: int
    origin: np.ndarray
    voxel_size: float
    shape: tuple
    crossing: np.ndarray
    crossing_corners: np.ndarray
    leaf_sign: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def depth(self) -> int:
        return self.octree.depth

    def corner_coords(self) -> np.ndarray:
        """(K, 3) int64 finest-grid coordinates of the stored corners."""
        return unpack_keys(self.corner_keys, self.key_bits)


def corner_key(coords, bits: int) -> np.ndarray:
    """Keys of finest-grid points: ``(x << 2 bits) | (y << bits) | z``.

    Parameters
    ----------
    coords : (N, 3) int
    bits : int
        Bits per axis (``depth + 1``: coordinates run to ``2**depth``).

    Returns
    -------
    (N,) int64
    """
    c = np.asarray(coords, dtype=np.int64)
    return (c[:, 0] << (2 * bits)) | (c[:, 1] << bits) | c[:, 2]


def unpack_keys(keys, bits: int) -> np.ndarray:
    """Inverse of :func:`corner_key`: (N, 3) int64 coordinates."""
    k = np.asarray(keys, dtype=np.int64)
    mask = (1 << bits) - 1
    return np.stack([(k >> (2 * bits)) & mask, (k >> bits) & mask, k & mask], axis=1)


def _check_depth(depth) -> int:
    if isinstance(depth, bool) or not isinstance(depth, (int, np.integer)):
        raise InvalidInputError(f"depth must be an integer, got {depth!r}")
    d = int(depth)
    lo = int(math.ceil(math.log2(8)))
    if not lo <= d <= MAX_DEPTH:
        raise InvalidInputError(f"depth must be between {lo} and {MAX_DEPTH} (2**depth cells), got {d}")
    _check_resolution(2**d)
    return d


def sample_sdf_octree(
    points,
    normals,
    *,
    depth,
    k=8,
    method="simls",
    band=None,
    band_factor=2.5,
    band_voxels=2.0,
    sigma_factor=1.0,
    adaptive_sigma=True,
    neighbors=None,
    max_memory=None,
    coarsest_level=None,
):
    """Signed distance to oriented samples on an octree refined only where the surface passes.

    Parameters
    ----------
    points : (N, 3) float64
        Samples of the surface.
    normals : (N, 3) float64
        Their outward normals (normalised here; must not be zero).
    depth : int
        Finest level: ``2**depth`` cells along the longest side of the padded
        box, the grid of ``sample_sdf(..., resolution=2**depth)``; 3..11.
    k, method, band, band_factor, band_voxels, sigma_factor, adaptive_sigma, neighbors
        As in :func:`recon.sdf.grid.sample_sdf` (same defaults, same meaning).
    max_memory : int, optional
        Bytes; refuse with :class:`~recon.errors.ResourceLimitError` when the
        predicted peak (scratch buffers plus the corners and nodes, estimated
        from the band's size) exceeds it.
    coarsest_level : int, optional
        Level the evaluation starts at (module docstring, "How it is
        evaluated"); default the coarsest whose spacing is at most
        ``band / COARSE_BAND_CELLS``.  ``depth`` evaluates the whole band at the
        finest level.  The mesh does not depend on it (tests check it).

    Returns
    -------
    OctreeSDF

    Raises
    ------
    InvalidInputError
        Bad arrays or arguments; the message names the argument.
    ResourceLimitError
        The predicted memory exceeds ``max_memory``.
    """
    timings = {}
    t0 = time.perf_counter()
    depth = _check_depth(depth)
    pts, nrm = check_sampler_inputs(points, normals, method=method, k=k, band=band, band_factor=band_factor,
                                    band_voxels=band_voxels, sigma_factor=sigma_factor)
    resolution = 2**depth

    # Geometry, band and sample order: the statements of sample_sdf, so that every number matches.
    spacing, local = sampler_spacing(pts, k, adaptive_sigma and method != "hoppe", neighbors)
    sigma = float(sigma_factor) * spacing
    origin, h, shape, bw, padding = fit_band(pts, spacing, resolution=resolution, voxel_size=None, band=band,
                                             band_factor=band_factor, band_voxels=band_voxels)
    pts, nrm, widths = order_samples(pts, nrm, origin, h, bw, shape, spacing, sigma_factor, local)
    nx, ny, nz = shape
    bits = depth + 1
    if coarsest_level is None:
        coarsest = _coarsest_level(depth, h, bw)
    elif isinstance(coarsest_level, (int, np.integer)) and not isinstance(coarsest_level, bool) \
            and 1 <= int(coarsest_level) <= depth:
        coarsest = int(coarsest_level)
    else:
        raise InvalidInputError(f"coarsest_level must be an integer in [1, depth={depth}], got {coarsest_level!r}")
    timings["setup"] = time.perf_counter() - t0

    # Finest bricks (closed boxes: a point on a shared face belongs to both): the samples of every
    # finest block, the dense grid's band count, the coarse sign labelling.
    t = time.perf_counter()
    bsize = min(BRICK, resolution)
    brick_ids, brick_lo, pair_start, pair_sample, nb_axes = brick_pairs(pts, origin, h, bw, bsize, shape,
                                                                        closed=True)
    nb = len(brick_ids)
    if max_memory is not None:
        # chunk scratch, the pair lists, and the finest shell: about (spacing / h)**2 crossing cells a sample
        shell = len(pts) * max(1.0, spacing / h) ** 2
        need = _CHUNK * _BLOCK_SCRATCH + 24 * len(pair_sample) + int(shell * 160)
        if need > max_memory:
            raise ResourceLimitError(
                f"depth {depth} needs about {need / 2**20:.0f} MiB, over "
                f"max_memory={max_memory / 2**20:.0f} MiB; lower the depth or the band"
            )
    n_band = np.zeros(nb, dtype=np.int64)
    _ok.count_band_points(pts, origin, float(h), nx, ny, nz, float(bw), bsize, brick_lo, pair_start, pair_sample,
                          n_band)
    timings["bricks"] = time.perf_counter() - t

    t = time.perf_counter()
    parts = _evaluate_levels(pts, nrm, origin, h, shape, bw, widths, _METHOD_CODE[method], depth, coarsest,
                             (brick_ids, pair_start, pair_sample, nb_axes, bsize))
    parts["n_band_owned"] = int(n_band.sum())
    timings["evaluate"] = time.perf_counter() - t

    t = time.perf_counter()
    ckeys, inverse = np.unique(parts["corner_key"], return_inverse=True)
    cvals = np.empty(len(ckeys), dtype=np.float32)
    cvals[inverse] = parts["corner_val"]
    cross_corners = inverse[parts["cross_corner"]].astype(np.int64).reshape(-1, 8)
    del inverse
    parent_coords = unpack_keys(parts["par_key"], bits) >> 1
    tree, level_codes = _build_octree(parent_coords, depth)
    cross_coords = unpack_keys(parts["cross_key"], bits)
    cross_codes = _ok.morton_encode(np.ascontiguousarray(cross_coords), depth)
    pos = np.searchsorted(level_codes[depth], cross_codes)
    crossing = tree.offsets[depth] + pos
    srt = np.argsort(crossing, kind="stable")
    crossing = np.ascontiguousarray(crossing[srt])
    cross_corners = np.ascontiguousarray(cross_corners[srt])
    timings["octree"] = time.perf_counter() - t

    t = time.perf_counter()
    leaf_sign = _leaf_signs(tree, parts["sign_count"].reshape(*(int(n) for n in nb_axes), 2), nb_axes, bsize)
    timings["sign"] = time.perf_counter() - t

    leaves = tree.leaves_per_level()
    memory = sum(a.nbytes for a in (tree.level, tree.coords, tree.children, ckeys, cvals, crossing,
                                    cross_corners, leaf_sign))
    info = {
        "depth": depth,
        "method": method,
        "spacing": spacing,
        "sigma": sigma,
        "sigma_adaptive": local is not None,
        "sigma_p99": float(np.percentile(widths, 99)) if len(widths) else sigma,
        "band": bw,
        "band_voxels": bw / h,
        "padding": padding,
        "k": int(k),
        "nodes": tree.n_nodes,
        "nodes_per_level": tree.nodes_per_level(),
        "leaves_per_level": leaves,
        "leaves": int(sum(leaves)),
        "crossing_leaves": int(len(crossing)),
        "corners": int(len(ckeys)),
        "points_evaluated": int(parts["n_band_owned"]),
        "evaluations": int(sum(parts["evaluated_per_level"])),
        "finest_evaluated": int(parts["evaluated_per_level"][-1]),
        "coarsest_level": int(coarsest),
        "evaluated_per_level": [int(n) for n in parts["evaluated_per_level"]],
        "blocks_per_level": [int(n) for n in parts["blocks_per_level"]],
        "closure_rounds_per_level": [int(n) for n in parts["rounds_per_level"]],
        "bricks": int(nb),
        "brick_cells": int(bsize),
        "block_cells": BLOCK,
        "memory_bytes": int(memory),
        "dense_bytes": int(4 * nx * ny * nz),
        "timings": {key: round(v, 4) for key, v in timings.items()},
    }
    info["timings"]["total"] = round(time.perf_counter() - t0, 4)
    return OctreeSDF(
        octree=tree, corner_keys=ckeys, corner_values=cvals, key_bits=bits, origin=origin, voxel_size=float(h),
        shape=tuple(int(s) for s in shape), crossing=crossing, crossing_corners=cross_corners,
        leaf_sign=leaf_sign, info=info,
    )


def _coarsest_level(depth, h, band):
    """The level the evaluation starts at: the coarsest whose spacing is at most ``band / COARSE_BAND_CELLS``."""
    level = depth
    while level > 3 and band / (h * 2 ** (depth - level + 1)) >= COARSE_BAND_CELLS:
        level -= 1
    return level


_KEY_BITS = 21  # bits per axis of a block key (block coordinates stay below 2**12)


def _block_keys(q):
    q = np.asarray(q, dtype=np.int64)
    return (q[:, 0] << (2 * _KEY_BITS)) | (q[:, 1] << _KEY_BITS) | q[:, 2]


def _block_coords(keys):
    mask = (1 << _KEY_BITS) - 1
    return np.stack([keys >> (2 * _KEY_BITS), (keys >> _KEY_BITS) & mask, keys & mask], axis=1)


def _in_grid(q, shape_l):
    """Blocks whose lowest point holds a cell of the level's grid."""
    lo = q * BLOCK
    return np.all((q >= 0) & (lo < np.asarray(shape_l, dtype=np.int64) - 1), axis=1)


def _evaluate_levels(pts, nrm, origin, h, shape, band, sigma, method, depth, coarsest, finest_pairs):
    """Evaluate level by level, refining only blocks where the surface may pass (module docstring)."""
    out = {key: [] for key in ("par_key", "cross_key", "cross_corner", "corner_key", "corner_val")}
    brick_ids_f, _, _, nb_axes_f, brick_f = finest_pairs
    sign_count = np.zeros((int(np.prod(nb_axes_f)), 2), dtype=np.int64)
    per_level, blocks_level, rounds_level = [], [], []
    corner_base = [0]
    blocks = None
    for lv in range(coarsest, depth + 1):
        stride = 2 ** (depth - lv)
        hl = h * stride  # exactly h at the finest level
        shape_l = tuple((int(n) - 1) // stride + 1 for n in shape)
        if lv == depth:
            ids, _, start, smp, nb_axes, psize = (*finest_pairs[:1], None, *finest_pairs[1:])
        else:
            psize = BLOCK if lv == coarsest else BRICK
            ids, _, start, smp, nb_axes = brick_pairs(pts, origin, hl, band, psize, shape_l, closed=True)
        pairs = (ids, start, smp, np.asarray(nb_axes, dtype=np.int64), psize)
        if lv == coarsest:
            # every block of every brick a band ball meets
            q = np.stack([ids // (nb_axes[1] * nb_axes[2]), (ids // nb_axes[2]) % nb_axes[1], ids % nb_axes[2]],
                         axis=1)
            per = psize // BLOCK
            sub = np.stack(np.meshgrid(*[np.arange(per)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
            q = (per * q[:, None, :] + sub[None]).reshape(-1, 3)
            blocks = q[_in_grid(q, shape_l)]
        # the surface may pass between corners within about a cell diagonal of it (a 1-Lipschitz field)
        if lv == depth:
            near = 0.0
        elif lv == depth - 1:
            near = NEAR_LAST * hl  # thinner: this layer sets the finest evaluation's volume
        else:
            near = NEAR_DIAGONALS * math.sqrt(3.0) * hl
        done = np.empty(0, dtype=np.int64)
        frontier = np.unique(_block_keys(blocks))
        children = []
        n_eval = 0
        rounds = 0
        while len(frontier):
            rounds += 1
            done = np.union1d(done, frontier)
            q = _block_coords(frontier)
            faces = np.empty(len(q), dtype=np.uint8)
            for c0 in range(0, len(q), _CHUNK):
                qc = np.ascontiguousarray(q[c0:c0 + _CHUNK])
                vals, n_band = _evaluate_chunk(pts, nrm, origin, hl, shape_l, band, sigma, method, qc, pairs)
                n_eval += int(n_band.sum())
                cmask = np.empty(len(qc), dtype=np.uint8)
                _ok.classify_blocks(vals, BLOCK, near, cmask, faces[c0:c0 + _CHUNK])
                if lv == coarsest:
                    _ok.sign_votes(vals, qc * BLOCK, BLOCK, stride, brick_f, int(nb_axes_f[1]), int(nb_axes_f[2]),
                                   sign_count)
                if lv == depth:
                    _emit_chunk(vals, qc * BLOCK, depth + 1, out, corner_base)
                else:
                    octs = np.flatnonzero(np.unpackbits(cmask[:, None], axis=1, bitorder="little").reshape(-1))
                    oct_off = np.stack([octs % 8 & 1, (octs % 8 >> 1) & 1, (octs % 8 >> 2) & 1], axis=1)
                    children.append(2 * qc[octs // 8] + oct_off)
            # close over the faces the surface leaves a block through
            nbrs = []
            for a in range(3):
                for side, step in ((0, -1), (1, 1)):
                    sel = (faces >> (2 * a + side)) & 1 == 1
                    nq = q[sel].copy()
                    nq[:, a] += step
                    nbrs.append(nq)
            nq = np.concatenate(nbrs)
            nq = nq[_in_grid(nq, shape_l)]
            frontier = np.setdiff1d(np.unique(_block_keys(nq)), done, assume_unique=True)
        per_level.append(n_eval)
        blocks_level.append(len(done))
        rounds_level.append(rounds)
        if lv < depth:
            blocks = np.concatenate(children) if children else np.empty((0, 3), dtype=np.int64)
            nxt = tuple((int(n) - 1) // (stride // 2) + 1 for n in shape)
            blocks = blocks[_in_grid(blocks, nxt)]
    parts = {key: (np.concatenate(v) if v else np.empty(0)) for key, v in out.items()}
    parts["par_key"] = parts["par_key"].astype(np.int64)
    parts["cross_key"] = parts["cross_key"].astype(np.int64)
    parts["cross_corner"] = parts["cross_corner"].astype(np.int64).reshape(-1, 8)
    parts["corner_key"] = parts["corner_key"].astype(np.int64)
    parts["corner_val"] = parts["corner_val"].astype(np.float32)
    parts["sign_count"] = sign_count
    parts["evaluated_per_level"] = per_level
    parts["blocks_per_level"] = blocks_level
    parts["rounds_per_level"] = rounds_level
    return parts


def _evaluate_chunk(pts, nrm, origin, hl, shape_l, band, sigma, method, q, pairs):
    """Values of the blocks ``q`` (level coordinates) of one level: ((m, (B + 1)**3) float32, (m,) int64)."""
    ids, start, smp, nb_axes, psize = pairs
    qq = q * BLOCK // psize
    flat = (qq[:, 0] * nb_axes[1] + qq[:, 1]) * nb_axes[2] + qq[:, 2]
    pos = np.minimum(np.searchsorted(ids, flat), max(len(ids) - 1, 0))
    found = (ids[pos] == flat) if len(ids) else np.zeros(len(q), dtype=bool)
    first = np.where(found, start[pos], 0).astype(np.int64)
    end = np.where(found, start[pos + 1], 0).astype(np.int64)
    m = len(q)
    vals = np.empty((m, (BLOCK + 1) ** 3), dtype=np.float32)
    n_band = np.zeros(m, dtype=np.int64)
    nx, ny, nz = shape_l
    _ok.evaluate_blocks(pts, nrm, origin, float(hl), nx, ny, nz, float(band), sigma, method, BLOCK,
                        np.ascontiguousarray(q * BLOCK), first, end, smp, vals, n_band)
    return vals, n_band


def _emit_chunk(vals, blk_lo, bits, out, corner_base):
    """Append the octree parts of a chunk of finest blocks to ``out`` (corner positions made global)."""
    m = len(vals)
    n_pt = (BLOCK + 1) ** 3
    n_cell = BLOCK**3
    n_par_max = (BLOCK // 2) ** 3
    n_cross = np.zeros(m, np.int64)
    n_par = np.zeros(m, np.int64)
    n_corner = np.zeros(m, np.int64)
    par_key = np.empty((m, n_par_max), np.int64)
    cross_key = np.empty((m, n_cell), np.int64)
    cross_corner = np.empty((m, n_cell, 8), np.int32)
    corner_key = np.empty((m, n_pt), np.int64)
    corner_val = np.empty((m, n_pt), np.float32)
    _ok.emit_finest(vals, np.ascontiguousarray(blk_lo), BLOCK, bits, n_cross, n_par, n_corner, par_key, cross_key,
                    cross_corner, corner_key, corner_val)
    keep_par = np.arange(n_par_max) < n_par[:, None]
    keep_cross = np.arange(n_cell) < n_cross[:, None]
    keep_corner = np.arange(n_pt) < n_corner[:, None]
    out["par_key"].append(par_key[keep_par])
    out["cross_key"].append(cross_key[keep_cross])
    # corner positions within a block's list -> positions in the concatenated list
    base = corner_base[0] + np.concatenate([[0], np.cumsum(n_corner)[:-1]])
    out["cross_corner"].append((cross_corner + base[:, None, None])[keep_cross].astype(np.int64))
    out["corner_key"].append(corner_key[keep_corner])
    out["corner_val"].append(corner_val[keep_corner])
    corner_base[0] += int(n_corner.sum())


def _build_octree(parent_coords, depth):
    """The octree whose refined nodes at level ``depth - 1`` are ``parent_coords`` (and all their ancestors).

    Returns the :class:`Octree` and, per level, the sorted Morton codes of its nodes.
    """
    internal = [None] * depth
    if len(parent_coords):
        internal[depth - 1] = np.unique(_ok.morton_encode(np.ascontiguousarray(parent_coords), depth - 1))
        for lv in range(depth - 1, 0, -1):
            internal[lv - 1] = np.unique(internal[lv] >> 3)
    else:
        for lv in range(depth):
            internal[lv] = np.empty(0, np.int64)
    codes = [np.zeros(1, np.int64)]
    for lv in range(1, depth + 1):
        par = internal[lv - 1]
        codes.append(((par[:, None] << 3) | np.arange(8, dtype=np.int64)).reshape(-1))
    sizes = np.array([len(c) for c in codes], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    n = int(offsets[-1])
    if n >= 2**31:
        raise ResourceLimitError(f"the octree would have {n} nodes, more than int32 child ids can name")
    level = np.repeat(np.arange(depth + 1, dtype=np.int8), sizes)
    coords = np.empty((n, 3), dtype=np.int32)
    children = np.full((n, 8), -1, dtype=np.int32)
    for lv in range(depth + 1):
        coords[offsets[lv]:offsets[lv + 1]] = _ok.morton_decode(codes[lv], lv)
        if lv < depth and len(internal[lv]):
            where = offsets[lv] + np.searchsorted(codes[lv], internal[lv])
            first = offsets[lv + 1] + 8 * np.arange(len(internal[lv]), dtype=np.int64)
            children[where] = (first[:, None] + np.arange(8)).astype(np.int32)
    return Octree(depth=depth, level=level, coords=coords, children=children, offsets=offsets), codes


def _leaf_signs(tree, counts, nb_axes, bsize):
    """+1 / -1 / 0 per node (module docstring, "Sign away from the data").

    ``counts`` : (nbx, nby, nbz, 2) int64, per finest brick the evaluated points of each sign.
    """
    depth = tree.depth
    sign = np.zeros(tree.n_nodes, dtype=np.int8)
    leaf = tree.is_leaf
    # finest leaves keep 0: their own corner values (corner_values) say more than one sign could
    # coarse leaves: the brick grid's labelling
    has_data = counts.sum(axis=3) > 0
    bsign = np.zeros(counts.shape[:3], dtype=np.int8)
    bsign[has_data & (counts[..., 1] == 0)] = 1
    bsign[has_data & (counts[..., 0] == 0)] = -1
    labels, n_comp = ndimage.label(~has_data)
    if n_comp:
        border = np.zeros(n_comp + 1, dtype=bool)
        for face in (labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, 0], labels[:, :, -1]):
            border[np.unique(face)] = True
        # votes: evaluated points of the data bricks face-adjacent to each empty component
        votes = np.zeros((n_comp + 1, 2), dtype=np.int64)
        for axis in range(3):
            for shift in (1, -1):
                nb_lab = np.roll(labels, shift, axis=axis)
                valid = np.ones(labels.shape, dtype=bool)
                sl = [slice(None)] * 3
                sl[axis] = 0 if shift == 1 else -1
                valid[tuple(sl)] = False
                sel = valid & has_data & (nb_lab > 0)
                np.add.at(votes, nb_lab[sel], counts[sel])
        comp_sign = np.where(border, 1, np.where(votes[:, 1] > votes[:, 0], -1, np.where(votes[:, 0] > 0, 1, 0)))
        comp_sign[0] = 0
        bsign = np.where(has_data, bsign, comp_sign[labels]).astype(np.int8)
    # a coarse leaf at level l spans 2**(depth - l) cells; take the sign of the brick (or bricks) it lies in
    for lv in range(depth):
        ids = np.arange(tree.offsets[lv], tree.offsets[lv + 1])
        ids = ids[leaf[ids]]
        if not len(ids):
            continue
        size = 2 ** (depth - lv)
        lo_pt = tree.coords[ids].astype(np.int64) * size
        if size >= bsize:
            # whole bricks: all of them empty (the leaf holds no crossing cell); they agree unless a hole
            first = np.minimum(lo_pt // bsize, nb_axes - 1)
            last = np.minimum((lo_pt + size - 1) // bsize, nb_axes - 1)
            s_first = bsign[first[:, 0], first[:, 1], first[:, 2]]
            s_last = bsign[last[:, 0], last[:, 1], last[:, 2]]
            sign[ids] = np.where(s_first == s_last, s_first, 0)
        else:
            q = np.minimum(lo_pt // bsize, nb_axes - 1)
            sign[ids] = bsign[q[:, 0], q[:, 1], q[:, 2]]
    sign[~leaf] = 0
    return sign
