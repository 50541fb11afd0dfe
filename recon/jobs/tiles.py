"""One scan bigger than one process: tiled reconstruction, seamless, the same mesh as the untiled run.

:func:`reconstruct_tiled` cuts space into tiles, runs every tile as its own task (on Dask, or in
this process with ``scheduler=None``) and stitches the pieces by global grid edge, with no welding
tolerance.  The mesh equals :func:`recon.pipeline.reconstruct`'s, bit for bit (the same vertex
array and the same faces, in the same order), whatever the number of tiles or workers, because
every tile works on the *global* lattice and every figure a value depends on is made global:

1. *Scan* (this process, streaming): LAS/LAZ chunk by chunk (laspy's chunk iterator), other
   formats read once; point count and bounds, then each point written to the core file of its tile
   (a box of world space), with its input index and its view direction or viewpoint.
2. *Clean* (a task per tile): exact duplicates merged (a duplicate lies in the tile of its first
   copy: the same coordinates); the far-outlier core box from exact order statistics (per-tile
   histograms, then the values in the bins that hold the ranks); far points dropped only when the
   whole cloud's count allows it, as :func:`recon.io.points.far_outliers` decides.
3. *Spacing* (a task per tile): kNN of the tile's points in a halo wide enough to be exact (a
   point's k-th neighbour among the tile's own points bounds its true one), the k-th neighbour
   distance of the samples :func:`recon.sdf.grid.estimate_spacing` picks (by their rank in the
   cleaned cloud); the median of those is the global spacing, hence the grid (``fit_band`` on the
   global bounds) and the band.  Each tile stores its points' exact rows (unoriented normal, kNN
   by input index), which the field tasks read instead of searching again.  Without viewpoints
   Hoppe's propagation is a global decision, made without the whole graph in any one process
   (:func:`_propagate`): each tile weighs its points' kNN edges and keeps the candidates for the
   whole graph's spanning forest (its inner edges' forest, and its edges to other tiles); this
   process joins them by Kruskal's algorithm in the forest's strict order, with each point's sign
   relative to its tree's root; then each tile reports its trees' first and extreme points, and
   this process makes each tree's outward test.  The signs are the untiled walk's, bit for bit.
4. *Field* (a task per tile): the tile owns a half-open range of cells (and of grid points);
   it evaluates the grid points of that range plus a margin of two layers below and three above
   from every sample whose band ball can reach them, with those samples' normals and widths
   exact (their kNN verified complete in the loaded region, up to the orientation's dependency
   depth), in the global sample order, on the global lattice (:func:`recon.sdf.grid.evaluate_box`).
   The undefined points are labelled per tile; labels of the points two tiles both hold are
   united here, and the votes, sizes and border contacts summed per global region, so every
   region gets the sign :func:`recon.sdf.grid.resolve_sign` would give it.
5. *Extract* (a task per tile): the regions' fills, the contradiction marks (all 26 neighbours
   of an owned point are in the margin), marching cubes over the owned cells; every vertex is
   named by its global grid edge and placed by the global formula; and each vertex's distance to
   the nearest sample, for the trim (exact as far as the trim uses it); and scikit-image's
   extraction of the same cells, for the report's self-check.
6. *Trim* (a task per tile, :mod:`recon.jobs.tile_trim`): each extract task also returns its
   part of the trim's global decisions (its unsupported components and seeds, and the halfedges a
   neighbouring tile may share); this process pairs those halfedges across tiles and unites the
   components, and each tile cuts its piece by the flap found; the pieces' fragments are united
   across tiles here.  Where the tiles' parts cannot decide it (the stitched mesh not an oriented
   manifold, a fragment's area within rounding of the limit), the stitched mesh is trimmed whole.
7. *Stitch* (this process): vertices by name (the old ones by edge, in marching cubes' own order,
   then the trim's new ones by their edge's two names), faces by cell (kept whole, then the
   clipped faces' pieces); the topology report on the stitched mesh, and the mesh and report
   written as one set.

An octree configuration (``grid.kind: octree``) runs the same way on the dense lattice at
``2**depth``, whose values the octree holds bit for bit (:mod:`recon.sdf.octree`), with the field
tiles cut so that no box exceeds :data:`OCTREE_BOX_POINTS`: the untiled octree run's mesh, up to
the order of its vertices and faces.

Memory: each task holds its tile's points, margin and field (an octree configuration's boxes are
cut below :data:`OCTREE_BOX_POINTS`): about 1 GiB a worker at ~1M points a tile, whatever the
input's size.  This process holds, without viewpoints, the propagation's forest candidates and each
point's tree and sign (~60 B a point at its peak; the whole graph took ~210 B a point here before
the tiles found the candidates), then the trimmed tiles' pieces and the stitched mesh with the
topology's working arrays (the trim's, ~120 B a face above the pieces at its peak, only where the
stitched mesh is trimmed whole).  Measured on the generated
terrain of ``benchmarks/bench_tiles.py --case big`` (voxel 75, 2 workers): 50M points, 33.8M faces
in 477 s, 1.06 GiB a worker, 5.8 GiB here (before the trim was made tile by tile); so about 150M
points of such a terrain on a 24 GiB machine (streaming the mesh out, with the topology report
merged from the tiles, would lift it).

Colours (when the input has them and the output asks for them) are staged with the points; each
field task keeps the Gaussian widths of the samples it read, this process gathers the whole cloud's
width classes and their cell grids from the samples each tile owns
(:func:`recon.mesh.attributes.weight_frame`), and each tile blends its samples' colours in that
frame, so every vertex's sum runs in the untiled run's order: the same colours bit for bit.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from recon import __version__
from recon._arrays import (KthDistances, LookupTable, argsort_stable, lookup, merge_sorted_runs,
                           nearest_distances_within, rows_in_box, take_rows)
from recon.config import PipelineConfig
from recon.errors import InvalidInputError, NoSurfaceError, ReconError, ReconIOError
from recon.io._clean_kernels import box_distances

TILE_POINTS = 1_000_000
#: the staging folder's layout: a folder from another layout is not resumed (2: the propagation's
#: forests in the tiles, ``signs.npy`` in place of ``oriented.npy``; 3: each tile's forest
#: candidates saved in the forest's order; 4: and whether each runs to another tile; 5: each extract
#: result with its tile's part of the trim, and the trimmed pieces)
STAGE_FORMAT = 5
"""``tiles="auto"``: at most about this many points per tile (fewer, larger tiles pay the halo and
the per-task costs less often; a worker's memory follows its tile)."""
AUTO_MIN_TILE_POINTS = 100_000
"""``tiles="auto"``: two tiles per worker where every tile still gets this many points."""
CHUNK_POINTS = 1 << 20
"""Points per chunk of the streaming passes."""
OCTREE_BOX_POINTS = 1 << 25
"""An octree configuration's field tiles are cut so that no tile's box (its owned grid points and
margin, evaluated densely) exceeds about this many grid points (128 MiB of float32 values)."""
_HIST_BINS = 4096
# What this process adds at its peaks (the rest of the run is in the tasks), measured on the 10M- and
# 50M-point terrains of bench_tiles.py --case big (VmHWM per step) and rounded up: the propagation's
# forest candidates and signs (~40-55 B a point at 10M: the candidates, about one edge a point, at
# ~40 B each, a parent, a parity and a first-neighbour distance a point), and the stitched mesh
# with the trim's and the topology's working arrays (the trim's peak over the extract step's, which
# holds the tiles' pieces: 119-139 B a face of the stitched mesh at 10M and 50M).  A run that would
# exceed the memory it has is refused before that step, with the figures, rather than killed by
# the kernel.
CLIENT_BYTES_PER_POINT = 64
CLIENT_BYTES_PER_FACE = 200
TILED_MAX_CELLS = 1 << 16
"""Most cells along the global lattice's longest side of a tiled run (a whole grid in one process
allows :data:`recon.sdf.grid.MAX_RESOLUTION`): only the tiles' boxes are ever allocated, and every
global index (grid point, cell, edge key) is an int64."""
_LAS_SUFFIXES = (".las", ".laz")


# ----------------------------------------------------------------------------- the plan


def parse_tiles(spec) -> str | tuple[int, int, int] | int:
    """``"auto"``, ``N`` (a count, split along the longest sides) or ``"AxBxC"``; refuses anything else."""
    if isinstance(spec, (tuple, list)) and len(spec) == 3:
        dims = tuple(int(d) for d in spec)
    elif isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
        if spec < 1:
            raise InvalidInputError(f"tiles must be at least 1, got {spec}")
        return int(spec)
    elif isinstance(spec, str) and spec.strip().lower() == "auto":
        return "auto"
    elif isinstance(spec, str) and spec.strip().isdigit():
        return parse_tiles(int(spec))
    elif isinstance(spec, str) and len(spec.lower().split("x")) == 3 and all(
            p.strip().isdigit() for p in spec.lower().split("x")):
        dims = tuple(int(p) for p in spec.lower().split("x"))
    else:
        raise InvalidInputError(f"tiles: expected 'auto', a count N or AxBxC (e.g. 2x2x1), got {spec!r}")
    if min(dims) < 1 or math.prod(dims) > 4096:
        raise InvalidInputError(f"tiles: each of AxBxC must be at least 1 and their product at most 4096, got {spec!r}")
    return dims


def check_tiled_config(cfg: PipelineConfig) -> None:
    """Refuse, with one line, the settings a tiled run does not support (yet)."""
    if cfg.sdf.close_holes:
        raise InvalidInputError("sdf.close_holes is not available with --tiles yet (hole closing is a global "
                                "re-evaluation); run without --tiles or without --close-holes")
    if cfg.clean.voxel_size is not None or cfg.clean.outlier_k is not None:
        raise InvalidInputError("clean.voxel_size and clean.outlier_k are not available with --tiles yet")
    if cfg.normals.orientation == "keep":
        raise InvalidInputError("normals.orientation 'keep' is not available with --tiles (normals are estimated)")


def tile_dims(spec, n_points: int, extent, workers: int = 1) -> tuple[int, int, int]:
    """Tiles per axis: ``spec`` as :func:`parse_tiles` gives it; a count is split to cut the least area.

    ``"auto"``: enough tiles for :data:`TILE_POINTS` each, and with several workers two per worker
    (the later ones fill the gaps the uneven tiles leave) as far as :data:`AUTO_MIN_TILE_POINTS` allows.
    """
    if isinstance(spec, tuple):
        return spec
    if spec == "auto":
        share = min(2 * max(1, int(workers)), n_points // AUTO_MIN_TILE_POINTS) if workers > 1 else 1
        count = max(1, math.ceil(n_points / TILE_POINTS), share)
    else:
        count = int(spec)
    # the fewest cut area (the halos' size) among the tilings with count to 1.25 count tiles
    ext = np.maximum(np.asarray(extent, dtype=np.float64), 1e-300)
    ext = ext / ext.max()
    best, best_cost = (count, 1, 1), None
    top = max(count, math.ceil(1.25 * count))
    for a in range(1, top + 1):
        for b in range(1, top // a + 1):
            c = max(1, math.ceil(count / (a * b)))
            if a * b * c > top:
                continue
            cost = (a - 1) * ext[1] * ext[2] + (b - 1) * ext[0] * ext[2] + (c - 1) * ext[0] * ext[1]
            if best_cost is None or cost < best_cost - 1e-12:
                best, best_cost = (a, b, c), cost
    return best


def _axis_tile(x: np.ndarray, splits: np.ndarray) -> np.ndarray:
    return np.searchsorted(splits, x, side="right")


def bounded_splits(cell_splits, shape, max_points: int) -> list[list[int]]:
    """``cell_splits`` (per axis, increasing cell indices in ``[1, shape - 2]``) with more splits, so
    that every tile's box of grid points, with its margin of five layers, holds at most about
    ``max_points``: the longest piece of the longest-piece axis halved until it does (or every
    piece is a few cells long)."""
    cuts = [[0, *c, int(n) - 1] for c, n in zip(cell_splits, shape)]
    while True:
        longest = [max(b - a for a, b in zip(c[:-1], c[1:])) for c in cuts]
        if math.prod(x + 6 for x in longest) <= max_points or max(longest) <= 8:
            return [c[1:-1] for c in cuts]
        a = int(np.argmax(longest))
        c = cuts[a]
        i = max(range(len(c) - 1), key=lambda j: c[j + 1] - c[j])
        c.insert(i + 1, (c[i] + c[i + 1]) // 2)


def tile_of(points: np.ndarray, splits) -> np.ndarray:
    """Flat tile id of each point (C order over the tiles per axis); ``splits[a]`` the inner boundaries."""
    dims = [len(s) + 1 for s in splits]
    ta = [_axis_tile(points[:, a], np.asarray(splits[a])) for a in range(3)]
    return (ta[0] * dims[1] + ta[1]) * dims[2] + ta[2]


def _tile_index(t: int, dims) -> tuple[int, int, int]:
    return t // (dims[1] * dims[2]), (t // dims[2]) % dims[1], t % dims[2]


def _core_box(t: int, dims, splits) -> tuple[np.ndarray, np.ndarray]:
    """World box of tile ``t``'s core (open ends at the outer tiles)."""
    idx = _tile_index(t, dims)
    lo = np.array([-np.inf if i == 0 else splits[a][i - 1] for a, i in enumerate(idx)])
    hi = np.array([np.inf if i == dims[a] - 1 else splits[a][i] for a, i in enumerate(idx)])
    return lo, hi


# ----------------------------------------------------------------------------- streaming input


@dataclass
class Chunk:
    points: np.ndarray
    view: np.ndarray | None  # view directions or viewpoints (Stage.view_kind says which)
    start: int  # input index of the first point
    where: str  # "points a-b" for messages
    colors: np.ndarray | None = None  # (n, 3) float64: in 0..1, or a LAS file's raw integers (see iter_chunks)


def iter_chunks(path: str, cfg: PipelineConfig, chunk_points: int = CHUNK_POINTS, colors: bool = False):
    """Yield the input's points in chunks, in the order :func:`recon.io.points.read_points` gives them.

    LAS/LAZ: laspy's chunk iterator (the header checked first); a chunk laspy cannot decode is a
    :class:`~recon.errors.ReconIOError` naming the file and the chunk's points.  Other formats
    are read once (:func:`read_points`) and handed out in slices.  The first item is the
    ``(format, n_points, view_kind, has_normals, info)`` header.  With ``colors``, each chunk
    carries its points' colours: in 0..1 as :func:`read_points` gives them, except a LAS file's,
    which come as its raw integers (float64) with ``info["color_scale"]`` None: the reader divides
    them by 65535 or 255 by the *whole file's* largest value, which only the scan's first pass
    knows (:func:`_write_cores`).
    """
    from recon.io.points import read_points

    suffix = Path(path).suffix.lower()
    if suffix in _LAS_SUFFIXES:
        import laspy

        from recon.io._las import check_las_header

        header = check_las_header(path, 2**62)
        n = int(header.get("count", header.get("points", 0)) or 0)
        try:
            fh = laspy.open(path)
        except Exception as exc:
            raise ReconIOError(f"{path}: cannot read LAS/LAZ (laspy: {type(exc).__name__})") from None
        with fh:
            n = int(fh.header.point_count)
            rgb = "red" in set(fh.header.point_format.dimension_names)
            yield ("las", n, None, False, {"format": "las", "has_colors": bool(rgb), "color_scale": None})
            start = 0
            it = fh.chunk_iterator(chunk_points)
            while start < n:
                where = f"points {start}-{min(start + chunk_points, n) - 1}"
                try:
                    rec = next(it)
                    pts = np.stack([np.asarray(rec.x), np.asarray(rec.y), np.asarray(rec.z)], axis=1)
                    col = (np.stack([rec.red, rec.green, rec.blue], axis=1).astype(np.float64)
                           if colors and rgb else None)  # as recon.io._las reads them, before the scale
                except StopIteration:
                    raise ReconIOError(f"{path}: cannot read LAS/LAZ: truncated at {where} of {n}") from None
                except BaseException as exc:  # laspy's own errors, a LAZ decoder panic (pyo3 PanicException)
                    if isinstance(exc, (KeyboardInterrupt, SystemExit)):
                        raise
                    raise ReconIOError(
                        f"{path}: cannot read LAS/LAZ chunk at {where} (laspy: {type(exc).__name__})") from None
                if len(pts) == 0:
                    raise ReconIOError(f"{path}: cannot read LAS/LAZ: no points at {where} of {n}")
                if not np.isfinite(pts).all():  # scaled integers are finite; a corrupt scale is not
                    raise InvalidInputError(f"{path}: LAS chunk at {where} has non-finite coordinates")
                yield Chunk(pts, None, start, where, col)
                start += len(pts)
        return
    cloud = read_points(path, allow_outside_conf=cfg.input.allow_outside_conf)
    view, kind = None, None
    if cloud.viewpoints is not None:
        view, kind = cloud.viewpoints, "viewpoints"
    elif cloud.view_directions is not None:
        view, kind = cloud.view_directions, "view_directions"
    n = cloud.n_points
    yield (cloud.info.get("format"), n, kind, cloud.normals is not None,
           {"format": cloud.info.get("format"), "points_read": int(cloud.info.get("points_read", n)),
            "non_finite_dropped": int(cloud.info.get("non_finite_dropped", 0)),
            "has_colors": cloud.colors is not None, "color_scale": 1.0})
    col = cloud.colors if colors else None
    for s in range(0, n, chunk_points):
        e = min(n, s + chunk_points)
        yield Chunk(cloud.points[s:e], None if view is None else view[s:e], s, f"points {s}-{e - 1}",
                    None if col is None else col[s:e])


# ----------------------------------------------------------------------------- the stage folder


class Stage:
    """The staging folder: each tile's core points, every task's result, written atomically.

    ``<out folder>/.<stem>.tiles/``; removed when the run has written its mesh.  A task whose result
    file exists returns it without work: an interrupted run resumes, a retried task is idempotent.
    """

    def __init__(self, root: Path, meta: dict[str, Any]):
        self.root = Path(root)
        self.meta = meta

    @property
    def dims(self):
        return tuple(self.meta["dims"])

    @property
    def splits(self):
        return [np.asarray(s, dtype=np.float64) for s in self.meta["splits"]]

    @property
    def n_tiles(self) -> int:
        return math.prod(self.dims)

    def path(self, name: str) -> Path:
        return self.root / name

    def _write(self, name: str, write) -> None:
        """Write ``name`` by a temporary file and a rename: a killed task leaves the old state or the
        new one (no fsync: the staging folder is scratch, rebuilt if the machine itself goes down)."""
        path = self.path(name)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{os.urandom(4).hex()}.tmp")
        try:
            with open(tmp, "wb") as fh:
                write(fh)
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    def save(self, name: str, **arrays) -> None:
        self._write(name + ".npz", lambda fh: np.savez(fh, **arrays))

    def load(self, name: str) -> dict[str, np.ndarray]:
        with np.load(self.path(name + ".npz"), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    def has(self, name: str) -> bool:
        return self.path(name + ".npz").exists()

    def save_cloud(self, name: str, points, idx, view, colors=None) -> None:
        """Points, input indices, view and colours as raw files ``name.xyz/.idx/.view/.rgb`` (read
        back in blocks)."""
        for ext, arr in (("xyz", points), ("idx", idx), ("view", view), ("rgb", colors)):
            if arr is not None:
                self._write(f"{name}.{ext}", lambda fh, a=arr: fh.write(np.ascontiguousarray(a).tobytes()))

    def iter_cloud(self, name: str, block: int = CHUNK_POINTS):
        """Blocks ``{"points", "idx"[, "view"][, "colors"]}`` of a cloud :meth:`save_cloud` wrote:
        the memory a reader holds is a block, not the file."""
        n = self.path(f"{name}.idx").stat().st_size // 8
        has_view = self.path(f"{name}.view").exists()
        has_rgb = self.path(f"{name}.rgb").exists()
        for s in range(0, n, block):
            m = min(block, n - s)
            d = {"points": np.fromfile(self.path(f"{name}.xyz"), dtype=np.float64, count=3 * m,
                                       offset=24 * s).reshape(-1, 3),
                 "idx": np.fromfile(self.path(f"{name}.idx"), dtype=np.int64, count=m, offset=8 * s)}
            if has_view:
                d["view"] = np.fromfile(self.path(f"{name}.view"), dtype=np.float64, count=3 * m,
                                        offset=24 * s).reshape(-1, 3)
            if has_rgb:
                d["colors"] = np.fromfile(self.path(f"{name}.rgb"), dtype=np.float64, count=3 * m,
                                          offset=24 * s).reshape(-1, 3)
            yield d

    def core(self, t: int):
        """Tile ``t``'s raw core: points, input indices, view (or None), colours (or None)."""
        pts = np.fromfile(self.path(f"core{t}.xyz"), dtype=np.float64).reshape(-1, 3)
        idx = np.fromfile(self.path(f"core{t}.idx"), dtype=np.int64)
        view = colors = None
        if self.meta["view_kind"]:
            view = np.fromfile(self.path(f"core{t}.view"), dtype=np.float64).reshape(-1, 3)
        if self.meta.get("colors"):
            colors = np.fromfile(self.path(f"core{t}.rgb"), dtype=np.float64).reshape(-1, 3)
        return pts, idx, view, colors


def _cached(stage: Stage, name: str, compute: Callable[[], dict]) -> dict:
    if stage.has(name):
        return stage.load(name)
    out = compute()
    stage.save(name, **out)
    return out


def _write_cores(path: str, cfg: PipelineConfig, root: Path, tiles_spec, progress, workers: int = 1) -> dict:
    """Passes 1 and 2 over the input: counts and bounds, then every point into its tile's core files."""
    want_rgb = bool(cfg.output.colors)
    it = iter_chunks(path, cfg, colors=want_rgb)
    fmt, n, view_kind, has_normals, info = next(it)
    want_rgb = want_rgb and bool(info.get("has_colors"))
    if has_normals and not cfg.normals.reestimate:
        raise InvalidInputError(
            f"{path}: the file carries normals; tiled runs estimate them (set normals.reestimate: true), "
            "file normals are not supported with --tiles yet")
    held = None if Path(path).suffix.lower() in _LAS_SUFFIXES else list(it)  # read once: views of one cloud
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    count = 0
    cmax = 0.0
    for ch in (it if held is None else held):
        lo = np.minimum(lo, ch.points.min(axis=0))
        hi = np.maximum(hi, ch.points.max(axis=0))
        count += len(ch.points)
        if want_rgb and info.get("color_scale") is None:
            cmax = max(cmax, float(ch.colors.max(initial=0)))
    # a LAS file's colours are scaled by its largest value, as recon.io._las does it
    scale = info.pop("color_scale", 1.0)
    divisor = None if scale is not None else (65535.0 if cmax > 255 else 255.0)
    progress("scan", f"{count} points, bounds {lo.tolist()} .. {hi.tolist()}")
    if count == 0:
        raise InvalidInputError(f"{path}: the file holds no points")
    dims = tile_dims(tiles_spec, count, hi - lo, workers)
    splits = [[float(lo[a] + (hi[a] - lo[a]) * i / dims[a]) for i in range(1, dims[a])] for a in range(3)]
    root.mkdir(parents=True, exist_ok=True)
    n_tiles = math.prod(dims)
    files = {}
    try:
        for t in range(n_tiles):
            files[t] = [open(root / f"core{t}.xyz", "wb"), open(root / f"core{t}.idx", "wb")]
            if view_kind:
                files[t].append(open(root / f"core{t}.view", "wb"))
            if want_rgb:
                files[t].append(open(root / f"core{t}.rgb", "wb"))
        if held is None:
            it = iter_chunks(path, cfg, colors=want_rgb)
            next(it)
        for ch in (it if held is None else held):
            tid = tile_of(ch.points, splits)
            order = np.argsort(tid, kind="stable")
            bounds = np.searchsorted(tid[order], np.arange(n_tiles + 1))
            gidx = ch.start + order
            for t in np.flatnonzero(np.diff(bounds)):
                sel = order[bounds[t]:bounds[t + 1]]
                files[t][0].write(np.ascontiguousarray(ch.points[sel]).tobytes())
                files[t][1].write(np.ascontiguousarray(gidx[bounds[t]:bounds[t + 1]], dtype=np.int64).tobytes())
                if view_kind:
                    files[t][2].write(np.ascontiguousarray(ch.view[sel], dtype=np.float64).tobytes())
                if want_rgb:
                    rgb = ch.colors[sel] if divisor is None else ch.colors[sel] / divisor
                    files[t][-1].write(np.ascontiguousarray(rgb, dtype=np.float64).tobytes())
    finally:
        for fs in files.values():
            for f in fs:
                f.close()
    info.update(points_read=int(info.get("points_read", count)))
    return {"dims": list(dims), "splits": splits, "n": count, "raw_lo": lo.tolist(), "raw_hi": hi.tolist(),
            "view_kind": view_kind, "colors": want_rgb, "format": fmt, "read_info": info}


# ----------------------------------------------------------------------------- tasks (run on the workers)


def _hist_bin(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Monotone bin of each value in [lo, hi] (the same function in every task)."""
    w = hi - lo
    if not w > 0:
        return np.zeros(len(x), dtype=np.int64)
    return np.clip(np.floor((x - lo) / w * _HIST_BINS), 0, _HIST_BINS - 1).astype(np.int64)


def task_clean(stage: Stage, t: int) -> dict:
    """Merge exact duplicates (keep the first by input index); per-axis histograms for the core box."""
    def compute():
        pts, idx, view, colors = stage.core(t)
        dup = np.zeros(0, np.int64)
        if len(pts):
            from recon.io._clean_kernels import first_of_equal_points

            keep = first_of_equal_points(pts)  # as clean_points: the first of each equal set
            dup = idx[~keep]
            pts, idx = pts[keep], idx[keep]
            view = None if view is None else view[keep]
            colors = None if colors is None else colors[keep]
        stage.save_cloud(f"clean{t}", pts, idx, view, colors)
        lo, hi = stage.meta["raw_lo"], stage.meta["raw_hi"]
        hist = np.stack([np.bincount(_hist_bin(pts[:, a], lo[a], hi[a]), minlength=_HIST_BINS) for a in range(3)])
        return {"n": np.int64(len(pts)), "dup": dup, "hist": hist}

    return _cached(stage, f"r_clean{t}", compute)


def task_bin_values(stage: Stage, t: int, want: np.ndarray) -> dict:
    """Values of tile ``t``'s cleaned points in the bins ``want[axis, :]`` (the order statistics' bins)."""
    lo, hi = stage.meta["raw_lo"], stage.meta["raw_hi"]
    out = {f"v{a}{r}": [] for a in range(3) for r in range(len(want[a]))}
    for d in stage.iter_cloud(f"clean{t}"):
        pts = d["points"]
        for a in range(3):
            b = _hist_bin(pts[:, a], lo[a], hi[a])
            for r, wb in enumerate(want[a]):
                out[f"v{a}{r}"].append(pts[b == wb, a])
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}


def _kept(stage: Stage, t: int, box=None) -> dict:
    """Tile ``t``'s points after cleaning (duplicates merged, far outliers dropped when decided),
    those inside the world box ``(lo, hi)`` only when given; read block by block."""
    far = stage.meta.get("far")
    parts = []
    for d in stage.iter_cloud(f"clean{t}"):
        keep = np.ones(len(d["idx"]), dtype=bool)
        if far and far["remove"] and len(keep):
            dist = box_distances(d["points"], np.asarray(far["lo"]), np.asarray(far["hi"]))
            keep &= ~(dist > far["threshold"]) if far["threshold"] > 0 else ~(dist > 0.0)
        if box is not None:
            keep &= rows_in_box(d["points"], box[0], box[1])
        parts.append({k: v[keep] for k, v in d.items()})
    if not parts:
        view = {"view": np.zeros((0, 3))} if stage.meta["view_kind"] else {}
        rgb = {"colors": np.zeros((0, 3))} if stage.meta.get("colors") else {}
        return {"points": np.zeros((0, 3)), "idx": np.zeros(0, np.int64), **view, **rgb}
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def task_far(stage: Stage, t: int) -> dict:
    """Far-outlier figures of tile ``t`` against the core box; bounds with and without them."""
    far = stage.meta["far"]
    d = _kept(stage, t)
    pts = d["points"]
    out = {"far_idx": np.zeros(0, np.int64), "farthest": np.float64(0.0),
           "lo_all": np.full(3, np.inf), "hi_all": np.full(3, -np.inf),
           "lo_kept": np.full(3, np.inf), "hi_kept": np.full(3, -np.inf)}
    if len(pts) == 0:
        return out
    out["lo_all"], out["hi_all"] = pts.min(axis=0), pts.max(axis=0)
    if far["check"]:
        dist = box_distances(pts, np.asarray(far["lo"]), np.asarray(far["hi"]))
        out["farthest"] = np.float64(dist.max())
        is_far = dist > far["threshold"] if far["threshold"] > 0 else dist > 0.0
        out["far_idx"] = d["idx"][is_far]
        if (~is_far).any():
            out["lo_kept"], out["hi_kept"] = pts[~is_far].min(axis=0), pts[~is_far].max(axis=0)
    else:
        out["lo_kept"], out["hi_kept"] = out["lo_all"], out["hi_all"]
    return out


def _region(stage: Stage, lo: np.ndarray, hi: np.ndarray) -> dict:
    """The cleaned points inside the world box [lo, hi], from every tile whose core meets it, in input order."""
    dims, splits = _input_tiling(stage)
    parts = []
    for t in range(math.prod(dims)):
        clo, chi = _core_box(t, dims, splits)
        if np.any(chi < lo) or np.any(clo > hi):
            continue
        d = _kept(stage, t, (lo, hi))
        if len(d["points"]):
            parts.append(d)
    if not parts:
        return {"points": np.zeros((0, 3)), "idx": np.zeros(0, np.int64)}
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    order = np.argsort(out["idx"], kind="stable")
    return {k: np.ascontiguousarray(v[order]) for k, v in out.items()}


def _input_tiling(stage: Stage):
    """Tiles per axis and world splits of the input's core files (the field's tiles may differ)."""
    return tuple(stage.meta["dims"]), [np.asarray(x, dtype=np.float64) for x in stage.meta["splits"]]


def _boundary_distance(pts, lo, hi, glo, ghi):
    """Distance from each point to the faces of the box [lo, hi] that lie inside the data's bounds."""
    d = np.full(len(pts), np.inf)
    for a in range(3):
        if lo[a] > glo[a]:
            d = np.minimum(d, pts[:, a] - lo[a])
        if hi[a] < ghi[a]:
            d = np.minimum(d, hi[a] - pts[:, a])
    return d


def _neighbors(stage: Stage, pts: np.ndarray):
    """Normals, the normals' kNN, and the k-th distance deciding exactness, with the whole cloud's Morton frame."""
    from recon.normals.estimate import estimate_normals

    g = stage.meta["global"]
    cfg = _config(stage)
    nk, sk = cfg.normals.k, cfg.sdf.k
    normals, nbr = estimate_normals(pts, k=nk, return_neighbors=True, frame=np.array([g["lo"], g["hi"]]))
    kk = max(nk, sk)
    if nk >= sk:
        dk = np.linalg.norm(pts[nbr[:, nk]] - pts, axis=1)
    else:
        from scipy.spatial import cKDTree

        dk = cKDTree(pts).query(pts, k=kk + 1, workers=-1)[0][:, kk]
    return normals, nbr, dk


def _config(stage: Stage) -> PipelineConfig:
    return _config_of(json.dumps(stage.meta["config"], sort_keys=True))


@functools.lru_cache(maxsize=4)
def _config_of(text: str) -> PipelineConfig:
    from recon.config import config_from_dict

    return config_from_dict(json.loads(text), source="tiled run")


def _owned_world(stage: Stage, t: int):
    """Tile ``t``'s core box clipped to the data's bounds (finite)."""
    g = stage.meta["global"]
    lo, hi = _core_box(t, stage.dims, stage.splits)
    return np.maximum(lo, g["lo"]), np.minimum(hi, g["hi"])


def task_spacing(stage: Stage, t: int) -> dict:
    """k-th neighbour distances of tile ``t``'s picked samples (exact: see the module docstring, step 3)."""
    def compute():
        g = stage.meta["global"]
        cfg = _config(stage)
        own = _kept(stage, t)
        out = {"pick_idx": np.zeros(0, np.int64), "pick_kth": np.zeros(0), "r_max": np.float64(0.0),
               "d1": np.zeros(0)}
        if len(own["points"]) == 0:  # no rows, but their files: the tasks reading a region find them all
            ix = np.int32 if int(stage.meta["n"]) < 2**31 else np.int64
            for name, arr in (("idx", np.zeros(0, np.int64)), ("normals", np.zeros((0, 3))),
                              ("nbr", np.zeros((0, cfg.normals.k + 1), ix))):
                stage._write(f"rows{t}.{name}.npy", lambda fh, a=arr: np.save(fh, a))
            return out
        pick = np.asarray(g["pick"], dtype=np.int64) if g["pick"] is not None else None
        mine = np.isin(own["idx"], pick) if pick is not None else np.ones(len(own["idx"]), bool)
        # the halo: the k-th distance among the tile's own points bounds the true one, so a point needs
        # the halo to reach (its own k-th distance - its distance to the tile's inner faces); that is
        # searched for a sample and the points near those faces only (the check below makes it exact)
        kk = max(cfg.normals.k, cfg.sdf.k)
        m = min(kk + 1, len(own["points"]))
        lo, hi = _owned_world(stage, t)
        r_own = 0.0
        if m > 1:
            opts = own["points"]
            kdist = KthDistances(opts)  # the points binned once (a tree of them cost 0.44 s at 1M)
            sample = opts[np.linspace(0, len(opts) - 1, min(len(opts), 4096)).astype(np.int64)]
            guess = float(kdist(sample, m).max())
            bd_own = _boundary_distance(opts, lo, hi, g["lo"], g["hi"])
            near = np.flatnonzero(bd_own < 4.0 * guess)
            r_own = guess
            if len(near):
                r_near = kdist(opts[near], m)
                r_own = max(guess, float((r_near - bd_own[near]).max()))
            del kdist
        w = r_own * (1 + 1e-6) + 1e-12 * max(1.0, float(np.abs(np.asarray(g["hi"])).max()))
        if m < kk + 1:  # fewer points than neighbours: the halo must find them elsewhere (grown below)
            w = float(np.max(np.asarray(g["hi"]) - np.asarray(g["lo"]))) / 64.0
        while True:
            reg = _region(stage, lo - w, hi + w)
            pts = reg["points"]
            if len(pts) < kk + 1:
                w *= 2.0
                continue
            normals, nbr, dk = _neighbors(stage, pts)
            inner = lookup(own["idx"], reg["idx"]) >= 0
            bd = _boundary_distance(pts, lo - w, hi + w, g["lo"], g["hi"])
            if np.all(dk[inner] * (1 + 1e-9) < bd[inner]):
                break
            w *= 2.0  # a point far from the inner faces with a longer k-th distance than the sample had
        sk = cfg.sdf.k
        if cfg.normals.k > sk:
            kth = np.linalg.norm(pts[nbr[:, sk]] - pts, axis=1)
        else:
            from scipy.spatial import cKDTree

            kth = cKDTree(pts).query(pts, k=sk + 1, workers=-1)[0][:, sk]
        sel = inner & (lookup(own["idx"][mine], reg["idx"]) >= 0)
        out.update(pick_idx=reg["idx"][sel], pick_kth=kth[sel], r_max=np.float64(dk[inner].max()))
        if stage.meta["orientation"] == "mst":  # the propagation's distance scale is their median
            from recon._arrays import neighbour_distances

            out["d1"] = neighbour_distances(pts, nbr, 1)[inner]
        # the tile's exact rows (unoriented normals, kNN by input index): the field tasks read them
        # instead of searching and fitting again
        ix = np.int32 if int(stage.meta["n"]) < 2**31 else np.int64
        for name, arr in (("idx", reg["idx"][inner]), ("normals", normals[inner]),
                          ("nbr", reg["idx"][nbr[inner]].astype(ix))):
            stage._write(f"rows{t}.{name}.npy", lambda fh, a=arr: np.save(fh, np.ascontiguousarray(a)))
        return out

    return _cached(stage, f"r_spacing{t}", compute)


def _rank_sorted(stage: Stage, pts: np.ndarray, idx: np.ndarray):
    """Morton codes of points in the whole cloud's frame (the propagation's), and the order that sorts
    them by rank in it: by code, ties by input index (:func:`recon.normals.orient.orient_normals`' order)."""
    from recon.normals import _kernels as nk
    from recon.normals.estimate import _morton_frame

    g = stage.meta["global"]
    lo, scale = _morton_frame(np.array([g["lo"], g["hi"]], dtype=np.float64))
    codes = nk.morton_codes(np.ascontiguousarray(pts, dtype=np.float64), lo, scale)
    return codes, np.lexsort((idx, codes))


def task_forest(stage: Stage, t: int, dist_scale: float) -> dict:
    """Tile ``t``'s share of the propagation's spanning forest (no viewpoints; step 3): the kNN graph's
    edges from the tile's points, weighted as :func:`recon.normals.orient.mst_graph` weights them,
    and the candidates for the whole cloud's forest among them: the forest of the edges between two
    of the tile's points (an edge between two of them outside it is the heaviest of a cycle there,
    so of none of the whole graph's forest either), and every edge to another tile's point.  Saved as
    ``forest<t>`` with the keys of the forest's strict order (weight key, then the row point's rank
    in the whole cloud: Morton code and input index, then the edge's place in its row), the input
    indices of both ends, the sign of their normals' dot and whether the edge runs to another tile."""
    def compute():
        from recon.normals import _kernels as nk
        from recon.normals.orient import _unit_normals, forest_candidates

        own = _kept(stage, t)
        cols = ("key", "code", "row", "col", "other", "sign", "between")
        empty = {"key": np.zeros(0, np.uint32), "code": np.zeros(0, np.uint64), "row": np.zeros(0, np.int64),
                 "col": np.zeros(0, np.uint16), "other": np.zeros(0, np.int64), "sign": np.zeros(0, np.int8),
                 "between": np.zeros(0, bool)}
        if len(own["points"]) == 0 or not stage.path(f"rows{t}.idx.npy").exists():
            stage.save(f"forest{t}", **empty)
            return {"candidates": np.int64(0), "between": np.int64(0)}
        w = float(stage.meta["global"]["r_tiles"][t]) * (1 + 1e-6) + 1e-12 * max(
            1.0, float(np.abs(np.asarray(stage.meta["global"]["hi"])).max()))
        lo, hi = own["points"].min(axis=0), own["points"].max(axis=0)
        while True:  # every neighbour of the tile's points (within its largest k-th distance), with its row
            reg = _region(stage, lo - w, hi + w)
            rows = _rows(stage, reg["idx"], lo - w, hi + w)
            if rows is None:  # pragma: no cover - the spacing tasks wrote every tile's rows
                raise RuntimeError(f"tile {t}: a tile's kNN rows are missing")
            raw, nbr, found = rows
            mine = lookup(own["idx"], reg["idx"]) >= 0
            if found[mine].all():
                break
            w *= 2.0  # pragma: no cover - the k-th distance bounds every neighbour's
        pts = reg["points"]
        codes, order = _rank_sorted(stage, pts, reg["idx"])
        where = np.empty(len(order), np.int64)
        where[order] = np.arange(len(order))
        pts = np.ascontiguousarray(pts[order])
        unit = _unit_normals(raw[order], len(order), "orient_normals")
        nbr = np.ascontiguousarray(where[nbr[order]].astype(np.int32))
        codes, idx, mine = codes[order], reg["idx"][order], mine[order]
        indptr, indices, keys = nk.knn_graph_keys(pts, unit, nbr, float(dist_scale))
        cand = forest_candidates(indptr, indices, keys, mine, min(4, _threads()))
        r = nk.rows_of_edges(indptr, cand)  # each candidate's row (the candidates are ascending)
        # in the forest's strict order (ascending edge numbers are the rows' rank order, then the
        # places in a row): stably by key, so the client merges the tiles' runs instead of sorting
        by_key = argsort_stable(keys[cand])
        cand, r = cand[by_key], r[by_key]
        o = indices[cand].astype(np.int64)
        out = {"key": keys[cand], "code": codes[r], "row": idx[r], "col": (cand - indptr[r]).astype(np.uint16),
               "other": idx[o], "sign": nk.dot_signs(unit, r, o), "between": ~mine[o]}  # to another tile's point
        stage.save(f"forest{t}", **{c: out[c] for c in cols})
        return {"candidates": np.int64(len(cand)), "between": np.int64(np.count_nonzero(out["between"]))}

    return _cached(stage, f"r_forest{t}", compute)


def _threads() -> int:
    import numba

    return int(numba.get_num_threads())


def task_votes(stage: Stage, t: int) -> dict:
    """Tile ``t``'s part of the propagation's outward test, once the whole cloud's forest is known
    (``forest_root.npy`` and ``forest_parity.npy``: each point's tree, by its root's input index, and
    its sign relative to that root): per tree, its first point in the whole cloud's order (Morton
    code, input index) and, along each of the 26 directions, the first of its points farthest out
    (:func:`recon.normals._kernels.extreme_votes`' choice) with the dot of its unit normal; and the
    conflicting kNN edges between two of the tile's points (their signs relative to one root: their
    final signs differ from them by one flip of the whole tree)."""
    def compute():
        from recon.normals import _kernels as nk
        from recon.normals.orient import _DIRS, _unit_normals

        nd = len(_DIRS)
        empty = {"root": np.zeros(0, np.int64), "first_code": np.zeros(0, np.uint64),
                 "first_idx": np.zeros(0, np.int64), "first_parity": np.zeros(0, np.int8),
                 "h": np.zeros((0, nd)), "arg_code": np.zeros((0, nd), np.uint64),
                 "arg_idx": np.zeros((0, nd), np.int64), "arg_parity": np.zeros((0, nd), np.int8),
                 "dot": np.zeros((0, nd)), "conflicts": np.int64(0)}
        if not stage.path(f"rows{t}.idx.npy").exists():
            return empty
        idx = np.load(stage.path(f"rows{t}.idx.npy"))
        if len(idx) == 0:
            return empty
        raw = np.load(stage.path(f"rows{t}.normals.npy"))
        gnbr = np.load(stage.path(f"rows{t}.nbr.npy"))
        own = _kept(stage, t)
        pos = lookup(own["idx"], idx)
        pts = own["points"][pos]
        codes, order = _rank_sorted(stage, pts, idx)
        idx, codes, pts = idx[order], codes[order], np.ascontiguousarray(pts[order])
        unit = _unit_normals(raw[order], len(idx), "orient_normals")
        root = np.asarray(np.load(stage.path("forest_root.npy"), mmap_mode="r")[idx], dtype=np.int64)
        parity = np.asarray(np.load(stage.path("forest_parity.npy"), mmap_mode="r")[idx], dtype=np.int8)
        # the kNN among the tile's own points (a neighbour elsewhere: the point itself, no edge)
        local = lookup(idx, gnbr[order])
        nbr = np.ascontiguousarray(np.where(local >= 0, local, np.arange(len(idx))[:, None]).astype(np.int32))
        flipped = np.ascontiguousarray(np.where(parity[:, None] == 1, -unit, unit))
        conflicts = int(nk.count_conflicts(flipped, nbr))
        roots, first, label = np.unique(root, return_index=True, return_inverse=True)
        label = label.reshape(-1).astype(np.int64)
        h, arg = nk.extreme_points(pts, label, len(roots), _DIRS)
        dot = nk.direction_dots(unit, arg, _DIRS)
        return {"root": roots.astype(np.int64), "first_code": codes[first], "first_idx": idx[first],
                "first_parity": parity[first], "h": h, "arg_code": codes[arg], "arg_idx": idx[arg],
                "arg_parity": parity[arg], "dot": dot, "conflicts": np.int64(conflicts)}

    return _cached(stage, f"r_votes{t}", compute)


def _dependencies_exact(nbr: np.ndarray, start: np.ndarray, exact: np.ndarray, grazing, layers: int) -> bool:
    """Whether everything the samples ``start`` depend on has exact kNN rows (``exact``).

    A sample's normal needs its own row; its width (the mean local spacing of its neighbours)
    their rows; with viewpoints, a grazing sample's sign follows its neighbours', layer by layer
    up to ``layers`` (``recon.normals.orient``), so the grazing points reached spread the need
    further (a confident point's sign is its own).
    """
    if not exact[start].all():
        return False
    reach = start.copy()
    reach[nbr[start].ravel()] = True
    if not exact[reach].all():
        return False
    if grazing is None:
        return True
    front = start & grazing
    reach = start.copy()
    for _ in range(layers):
        if not front.any():
            break
        nb = np.zeros_like(reach)
        nb[nbr[front].ravel()] = True
        new = nb & ~reach
        if not exact[new].all():
            return False
        reach |= new
        front = new & grazing
    return True


def _point_ranges(stage: Stage, t: int):
    """Owned grid points ``[p0, p1)`` and the evaluated box ``[b0, b1)`` of tile ``t``, per axis: two
    layers of margin each side, so that every point of ``[p0 - 1, p1 + 1]`` has all its 26 neighbours
    in the box (the contradiction marks, and the keep flags of the cells around the owned ones)."""
    g = stage.meta["global"]
    shape = g["shape"]
    idx = _tile_index(t, stage.dims)
    p0, p1, b0, b1 = [], [], [], []
    for a in range(3):
        cs = g["cell_splits"][a]
        lo_c = 0 if idx[a] == 0 else cs[idx[a] - 1]
        hi_c = shape[a] if idx[a] == stage.dims[a] - 1 else cs[idx[a]]
        p0.append(lo_c)
        p1.append(hi_c)
        b0.append(max(0, lo_c - 2))
        b1.append(min(shape[a], hi_c + 3))
    return np.array(p0), np.array(p1), np.array(b0), np.array(b1)


def _rows(stage: Stage, reg_idx: np.ndarray, lo, hi):
    """The spacing tasks' rows for the region's points (input indices ``reg_idx``, ascending):
    unoriented normals, the kNN as indices into the region (a neighbour outside it: the point
    itself), and whether the whole row lies in the region; None where a row file is missing."""
    dims, splits = _input_tiling(stage)
    idx_p, nrm_p, nbr_p = [], [], []
    find = LookupTable(reg_idx)  # one table for every tile's rows and the neighbours
    for t in range(math.prod(dims)):
        clo, chi = _core_box(t, dims, splits)
        if np.any(chi < lo) or np.any(clo > hi):
            continue
        if not stage.path(f"rows{t}.nbr.npy").exists():
            return None
        idx = np.load(stage.path(f"rows{t}.idx.npy"))
        sel = np.flatnonzero(find(idx) >= 0)
        idx_p.append(idx[sel])
        nrm_p.append(np.load(stage.path(f"rows{t}.normals.npy"), mmap_mode="r")[sel])
        nbr_p.append(np.load(stage.path(f"rows{t}.nbr.npy"), mmap_mode="r")[sel])
    idx = np.concatenate(idx_p)
    order = argsort_stable(idx)
    if not np.array_equal(idx[order], reg_idx):  # pragma: no cover - every kept point has one row
        raise RuntimeError("tile rows do not cover the region's points")
    normals = take_rows(np.concatenate(nrm_p), order)
    gnbr = np.concatenate(nbr_p)[order]
    n = len(reg_idx)
    pos = find(gnbr)
    found = pos >= 0
    nbr = np.where(found, pos, np.arange(n)[:, None])
    return normals, np.ascontiguousarray(nbr), found.all(axis=1)


def _kill_once_for_tests(t: int) -> None:
    """``RECON_TILES_KILL_ONCE=<marker path>``: the first field task to run SIGKILLs its own worker
    (the marker records it), so tests can check that a dead worker costs only its tile's retry."""
    marker = os.environ.get("RECON_TILES_KILL_ONCE")
    if not marker:
        return
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    os.write(fd, str(t).encode())
    os.close(fd)
    import signal

    os.kill(os.getpid(), signal.SIGKILL)


def task_field(stage: Stage, t: int) -> dict:
    """Evaluate tile ``t``'s box and label its undefined points (step 4 of the module docstring)."""
    def compute():
        _kill_once_for_tests(t)
        from recon.normals.orient import _GRAZING_LAYERS, GRAZING_COS, _unit_normals, orient_normals
        from recon.pipeline import peak_memory_mb
        from recon.sdf.grid import estimate_spacing, evaluate_box, order_samples

        g = stage.meta["global"]
        cfg = _config(stage)
        s = cfg.sdf
        origin = np.asarray(g["origin"], dtype=np.float64)
        h, bw, shape = float(g["h"]), float(g["band"]), tuple(g["shape"])
        p0, p1, b0, b1 = _point_ranges(stage, t)
        # samples that can reach the box: within band (+ a cell of rounding) of it
        s_lo = origin + h * b0 - bw - 2 * h
        s_hi = origin + h * (b1 - 1) + bw + 2 * h
        mode = stage.meta["orientation"]
        # a first margin from the k-th neighbour distances of the input tiles near the box (grown if short)
        dims_in, splits_in = _input_tiling(stage)
        r_near = [r for ti, r in enumerate(g["r_tiles"])
                  if not (np.any(_core_box(ti, dims_in, splits_in)[1] < s_lo)
                          or np.any(_core_box(ti, dims_in, splits_in)[0] > s_hi))]
        margin = 3.0 * max(r_near + [0.0]) * (1 + 1e-6) + h
        n_eval, values = 0, None
        colour_info = {"sigma_min": np.float64(np.inf)}  # no sample evaluated here: none owned
        while True:
            reg = _region(stage, s_lo - margin, s_hi + margin)
            pts = reg["points"]
            in_s = rows_in_box(pts, s_lo, s_hi)
            if not in_s.any():
                values = np.full(tuple(b1 - b0), np.nan, dtype=np.float32)
                break
            if len(pts) < max(cfg.normals.k, s.k) + 1:  # too few for a neighbourhood: widen the halo
                margin *= 2.0
                continue
            rows = _rows(stage, reg["idx"], s_lo - margin, s_hi + margin) if cfg.normals.k >= s.k else None
            if rows is not None:
                normals, nbr, exact = rows
            else:
                normals, nbr, dk = _neighbors(stage, pts)
                bd = _boundary_distance(pts, s_lo - margin, s_hi + margin, g["lo"], g["hi"])
                exact = dk * (1 + 1e-9) < bd
            grazing = None
            if mode == "viewpoint":
                toward = reg["view"] - pts if stage.meta["view_kind"] == "viewpoints" else reg["view"]
                cos = np.abs(np.einsum("ij,ij->i", _unit_normals(normals, len(pts), "tiles"), toward)) / np.maximum(np.linalg.norm(toward, axis=1), 1e-300)
                grazing = ~(cos >= GRAZING_COS)
            if not _dependencies_exact(nbr, in_s, exact, grazing, _GRAZING_LAYERS):
                margin *= 2.0
                continue
            if mode == "viewpoint":
                kind = stage.meta["view_kind"]
                normals, _ = orient_normals(pts, normals, k=cfg.normals.k, neighbors=nbr,
                                            **{kind: reg["view"]})
            else:  # the global propagation's signs of the unit normals (by input index)
                raw = normals if rows is not None else _rows(stage, reg["idx"], s_lo - margin, s_hi + margin)[0]
                negate = np.load(stage.path("signs.npy"), mmap_mode="r")[reg["idx"][in_s]] != 0
                unit = _unit_normals(raw[in_s], int(in_s.sum()), "orient_normals")
                normals = np.where(negate[:, None], -unit, unit)
            use_nbr = nbr if nbr.shape[1] > s.k else None
            adaptive = s.adaptive_sigma and s.method != "hoppe"
            local = None
            if adaptive:
                _, local = estimate_spacing(pts, k=int(s.k), local=True, neighbors=use_nbr)
                local = local[in_s]
            nrm_s = normals[in_s] if mode == "viewpoint" else normals
            # unit normals as check_sampler_inputs makes them (its scale check is the whole cloud's)
            pts_s = np.ascontiguousarray(pts[in_s])
            nrm_s = np.ascontiguousarray(nrm_s / np.linalg.norm(nrm_s, axis=1)[:, None])
            spts, snrm, widths = order_samples(pts_s, nrm_s, origin, h, bw, shape, float(g["spacing"]), 1.0, local)
            values, n_eval = evaluate_box(spts, snrm, origin, h, shape, bw, s.method, widths, b0, b1)
            if _carries_colors(stage, cfg):
                colour_info = _save_widths(stage, t, reg["idx"][in_s], pts_s, float(g["spacing"]), local)
            break
        owned = _owned_slices(p0, p1, b0)
        n_band_owned = int(np.isfinite(values[owned]).sum())
        stage.save(f"values{t}", values=values)
        info = _label_box(values, p0, p1, b0, b1, shape)
        info["n_band"] = np.int64(n_band_owned)
        info["n_samples"] = np.int64(int(in_s.sum()) if len(pts) else 0)
        info["peak_mb"] = np.float64(peak_memory_mb())
        if _carries_colors(stage, cfg):
            info.update(colour_info)
        return info

    return _cached(stage, f"r_field{t}", compute)


def _save_widths(stage: Stage, t: int, idx, pts, spacing: float, local) -> dict:
    """For the colours' blend: the Gaussian widths of the samples field tile ``t`` read (the same
    box as its attributes task's, in input order), and the smallest width among the samples whose
    cell it owns (each sample counted once over the tiles)."""
    from recon.sdf.grid import sample_sigmas

    sigma = sample_sigmas(len(pts), spacing, 1.0, local)
    stage.save(f"widths{t}", idx=idx, sigma=sigma)
    owned = _vertex_tiles(stage, pts) == t
    stage.save(f"owned_widths{t}", points=pts[owned], sigma=sigma[owned])
    return {"sigma_min": np.float64(sigma[owned].min() if owned.any() else np.inf)}


def _colour_frame(stage: Stage, fi: list) -> None:
    """The whole cloud's width classes and cell grids for the colours' blend (each tile's owned
    samples read one tile at a time), into ``stage.meta["global"]["colour_frame"]``."""
    from recon.mesh.attributes import class_stats, merge_class_stats, weight_frame

    s_min = float(min(float(f["sigma_min"]) for f in fi))
    stats = None
    for t in range(stage.n_tiles):
        if not stage.has(f"owned_widths{t}"):
            continue
        d = stage.load(f"owned_widths{t}")
        st = class_stats(d["points"], d["sigma"], s_min)
        stats = st if stats is None else merge_class_stats(stats, st)
    stage.meta["global"]["colour_frame"] = weight_frame(stats, s_min, float(stage.meta["global"]["band"]))


def _owned_slices(p0, p1, b0):
    return tuple(slice(int(a - o), int(b - o)) for a, b, o in zip(p0, p1, b0))


def _runs_labels(values):
    """The undefined points' runs, their components, and a dense label array of the box (0: defined)."""
    from recon.sdf import _kernels

    nx, ny, nz = values.shape
    vflat = values.reshape(-1)
    row_start, run_k0, run_k1 = _kernels.nan_runs(vflat, nx, ny, nz)
    run_label, n_comp = _kernels.label_runs(row_start, run_k0, run_k1, nx, ny)
    lengths = run_k1 - run_k0
    rows = np.repeat(np.arange(nx * ny, dtype=np.int64), np.diff(row_start))
    dense = np.zeros(values.size, dtype=np.int32)
    if len(lengths):
        starts = rows * nz + run_k0
        offs = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
        dense[offs + np.arange(int(lengths.sum()))] = np.repeat(run_label, lengths).astype(np.int32)
    return (row_start, run_k0, run_k1, run_label), int(n_comp), dense.reshape(values.shape)


def _label_box(values, p0, p1, b0, b1, shape) -> dict:
    """Per local region: votes, sizes, border contact of the owned points; the shared points' labels."""
    from recon.sdf import _kernels

    runs, n_comp, dense = _runs_labels(values)
    bx = values.shape
    own = np.zeros(bx, dtype=bool)
    own[_owned_slices(p0, p1, b0)] = True
    vflat = values.reshape(-1)
    flat_owned = np.flatnonzero(own.reshape(-1) & np.isfinite(vflat)).astype(np.int64)
    votes = _kernels.count_votes(vflat, flat_owned, runs[0], runs[1], runs[3], *bx, n_comp)
    lab_own = dense[own]
    sizes = np.bincount(lab_own, minlength=n_comp + 1).astype(np.int64)
    sizes[0] = 0
    # border: owned undefined points on the global grid's faces
    gi = [np.arange(b0[a], b1[a]) for a in range(3)]
    on_face = np.zeros(bx, dtype=bool)
    for a in range(3):
        sl = [slice(None)] * 3
        for edge in (0, shape[a] - 1):
            if b0[a] <= edge < b1[a]:
                sl[a] = edge - b0[a]
                on_face[tuple(sl)] = True
    border = np.zeros(n_comp + 1, dtype=bool)
    border[np.unique(dense[on_face & own])] = True
    border[0] = False
    # labels at the points other tiles also hold: the box minus its inner core, which lies three
    # layers inside the owned range's faces towards another tile (that tile's box reaches two below
    # and three above its own range) and runs to the box's end where the grid ends (nothing beyond:
    # on a one-tile-thick axis, as a terrain's z, the box's top and bottom are no one else's)
    inner = np.zeros(bx, dtype=bool)
    sl = tuple(slice(int(p0[a] - b0[a] + 3) if p0[a] > 0 else 0,
                     int(p1[a] - b0[a] - 3) if p1[a] < shape[a] else bx[a]) for a in range(3))
    inner[sl] = True
    share = (~inner) & (dense > 0)
    ii, jj, kk = np.nonzero(share)
    gflat = ((ii + b0[0]) * shape[1] + (jj + b0[1])) * shape[2] + (kk + b0[2])
    del gi
    return {"n_comp": np.int64(n_comp), "votes": votes, "sizes": sizes, "border": border,
            "share_flat": gflat.astype(np.int64), "share_label": dense[share].astype(np.int32),
            "share_owned": own[share]}


def _filled_box(stage: Stage, t: int, fill: np.ndarray):
    """Tile ``t``'s box of the field with its undefined regions filled (``fill``: a value per label
    of :func:`_runs_labels`), the contradicting fills left undefined: ``(values, marked)``, marked
    the points the contradiction check kept from their fill.  What the extraction triangulates and
    the attributes' gradient reads."""
    from recon.sdf import _kernels

    values = stage.load(f"values{t}")["values"]
    runs, _, _ = _runs_labels(values)
    nx, ny, nz = values.shape
    vflat = values.reshape(-1)
    was_nan = np.isnan(values)
    fl = np.asarray(fill, dtype=np.float32)
    _kernels.drop_contradicting_fill(vflat, *runs, fl, nx, ny, nz)
    marked = was_nan & ~np.isnan(values)
    _kernels.fill_runs(vflat, *runs, fl, nz)
    return values, marked


def task_extract(stage: Stage, t: int, fill: np.ndarray) -> dict:
    """Fill, mark contradictions, extract the owned cells; vertices named by global edge (step 5)."""
    def compute():
        from recon.extract.marching_cubes import marching_cubes

        g = stage.meta["global"]
        shape = tuple(g["shape"])
        origin = np.asarray(g["origin"], dtype=np.float64)
        h = float(g["h"])
        p0, p1, b0, b1 = _point_ranges(stage, t)
        values, marked = _filled_box(stage, t, fill)
        own = _owned_slices(p0, p1, b0)
        dropped = int(marked[own].sum())
        defined = int(np.isfinite(values[own]).sum())
        # owned cells [p0, p1) (the last tile along an axis: up to the last cell), their corner points
        c1 = np.minimum(p1, np.asarray(shape) - 1)
        sub = np.ascontiguousarray(values[tuple(slice(int(a - o), int(b - o) + 1) for a, b, o in zip(p0, c1, b0))])
        empty = {"keys": np.zeros(0, np.int64), "verts": np.zeros((0, 3)), "faces": np.zeros((0, 3), np.int64),
                 "cells": np.zeros(0, np.int64), "support": np.zeros(0), "dropped": np.int64(dropped),
                 "defined": np.int64(defined)}
        if _trims_by_tile(stage):  # no faces: no part in the trim's decisions
            from recon.jobs.tile_trim import no_prep

            empty.update({f"tp_{k}": v for k, v in no_prep().items()}, areas=np.zeros(0))
        if min(sub.shape) < 2:
            return empty
        whole = stage.n_tiles == 1  # the whole grid: the extraction's own placement and order
        try:
            mesh = marching_cubes(sub, 0.0, spacing=(h, h, h), origin=origin) if whole else marching_cubes(sub, 0.0)
        except (NoSurfaceError, InvalidInputError):
            return empty  # no crossing in this tile's cells
        if whole:
            verts = np.asarray(mesh.vertices, dtype=np.float64)
            keys, cells = np.arange(len(verts), dtype=np.int64), np.arange(mesh.n_faces, dtype=np.int64)
        else:
            keys, verts, cells = _global_vertices(values, b0, p0, c1, shape, origin, h, mesh)
        support = _support_distances(stage, verts, h)
        from recon.pipeline import compare_with_skimage, peak_memory_mb

        faces = np.asarray(mesh.faces, dtype=np.int32)  # the tile's own vertices: half the client's copy
        out = {"keys": keys, "verts": verts, "faces": faces, "cells": cells,
               "support": support, "dropped": np.int64(dropped), "defined": np.int64(defined)}
        if _trims_by_tile(stage):  # the tile's part of the trim's decisions (recon.jobs.tile_trim)
            from recon.jobs.tile_trim import shared_vertices, trim_prep
            from recon.mesh._kernels import face_areas

            shared = shared_vertices(keys, shape, p0, c1)
            prep = trim_prep(faces, keys, support - _trim_radius(stage), shared)
            out.update({f"tp_{k}": v for k, v in prep.items()})
            out["areas"] = face_areas(verts, np.ascontiguousarray(faces, dtype=np.int64))
        if _config(stage).validation.compare_skimage:
            # scikit-image on the very cells this tile extracted (the untiled check, cut by tile)
            from types import SimpleNamespace

            from recon.mesh.mesh import Mesh

            check = compare_with_skimage(SimpleNamespace(values=sub, origin=origin + h * p0, voxel_size=h),
                                         Mesh(verts, faces))
            out.update(sk_faces=np.int64(check["skimage_faces"]), sk_area=np.float64(check["area_skimage"]),
                       sk_hausdorff=np.float64(check["hausdorff"]))
        out["peak_mb"] = np.float64(peak_memory_mb())
        return out

    out = _cached(stage, f"r_extract{t}", compute)
    out["n_faces"] = np.int64(len(out["faces"]))
    if _trims_by_tile(stage):  # the mesh stays in the staging folder until the tiles have trimmed it
        for k in ("keys", "verts", "faces", "support"):
            out.pop(k, None)
        if not _config(stage).validation.compare_skimage:
            out.pop("cells", None)
            out.pop("areas", None)
    return out


def _trims_by_tile(stage: Stage) -> bool:
    """Whether the tiles trim their own pieces (:mod:`recon.jobs.tile_trim`): with the trim, on
    more than one tile."""
    return bool(_config(stage).trim.enabled) and stage.n_tiles > 1


def _trim_radius(stage: Stage) -> float:
    return _config(stage).trim.radius * float(stage.meta["global"]["spacing"])


def task_trim(stage: Stage, t: int, flap: np.ndarray) -> dict:
    """Tile ``t``'s piece cut by its flap labels (:func:`recon.jobs.tile_trim.trim_tile`)."""
    def compute():
        from recon.jobs.tile_trim import shared_vertices, trim_tile

        e = stage.load(f"r_extract{t}")
        g = stage.meta["global"]
        shape = np.asarray(g["shape"], dtype=np.int64)
        p0, p1, _, _ = _point_ranges(stage, t)
        c1 = np.minimum(p1, shape - 1)
        spacing = float(g["spacing"])
        min_area = _config(stage).trim.min_fragment_area * spacing**2
        return trim_tile(e["verts"], e["faces"], e["keys"], e["support"] - _trim_radius(stage),
                         shared_vertices(e["keys"], shape, p0, c1), e["cells"], flap,
                         int(np.prod(shape - 1)), min_area)

    return _cached(stage, f"r_trim{t}", compute)


def task_attributes(stage: Stage, t: int, fill: np.ndarray) -> dict:
    """The field gradient, nearest-sample distance and density count at the final mesh's vertices
    whose cell tile ``t`` owns (the trim's new vertices among them; the client saved them as
    ``attr_verts<t>``): from the tile's box, filled as
    its extraction filled it (exact on its owned points and one layer beyond, all the gradient
    reads), and the samples its field task read (all those within the band of its box, hence every
    sample a vertex's nearest search or density count can reach: every vertex of a band-limited
    mesh lies within the band of a sample, the trim's new ones within a cell more). Not cached:
    cheap, and the vertices are the client's."""
    from recon.mesh.attributes import DENSITY_RADIUS, field_gradients, nearest_samples, sample_weights

    g = stage.meta["global"]
    cfg = _config(stage)
    origin, h, shape = np.asarray(g["origin"], dtype=np.float64), float(g["h"]), tuple(g["shape"])
    _, _, b0, b1 = _point_ranges(stage, t)
    verts = np.ascontiguousarray(stage.load(f"attr_verts{t}")["verts"], dtype=np.float64)
    out: dict[str, np.ndarray] = {}
    if cfg.output.normals:
        values, _ = _filled_box(stage, t, fill)
        out["gradient"] = field_gradients(verts, values, b0, shape, origin, h)
    want_rgb = _carries_colors(stage, cfg)
    if cfg.output.quality or want_rgb:
        spacing, band = float(g["spacing"]), float(g["band"])
        # the samples the field task evaluated the box from: all those within the band (and a cell)
        reg = _region(stage, origin + h * b0 - band - 2 * h, origin + h * (b1 - 1) + band + 2 * h)
        pts = reg["points"]
    if want_rgb:  # the field's own weights, binned in the whole cloud's frame
        from recon.mesh.attributes import blend_samples

        if len(pts) and len(verts):
            wd = stage.load(f"widths{t}")
            if not np.array_equal(wd["idx"], reg["idx"]):  # pragma: no cover - the same box as the field task's
                raise RuntimeError(f"tile {t}: the attributes' samples are not the field task's")
            w = sample_weights(pts, wd["sigma"], band, rho=DENSITY_RADIUS * spacing, frame=g["colour_frame"])
            out["colors"] = blend_samples(verts, w, reg["colors"])[0]
        else:
            out["colors"] = np.zeros((len(verts), 3))
    if cfg.output.quality:
        if len(pts) and len(verts):
            w = sample_weights(pts, np.full(len(pts), spacing), band, rho=DENSITY_RADIUS * spacing)
            _, dist, count = nearest_samples(verts, w)
        else:
            dist, count = np.full(len(verts), np.inf), np.zeros(len(verts), np.int64)
        out["distance"], out["count"] = np.asarray(dist, dtype=np.float64), np.asarray(count, dtype=np.int64)
    from recon.pipeline import peak_memory_mb

    out["peak_mb"] = np.float64(peak_memory_mb())
    return out


def _carries_colors(stage: Stage, cfg: PipelineConfig) -> bool:
    """Whether the mesh gets the input's colours: asked for, and the input has them."""
    return bool(cfg.output.colors and stage.meta.get("colors"))


def _vertex_tiles(stage: Stage, verts: np.ndarray) -> np.ndarray:
    """The field tile owning each vertex's cell (the cell the gradient interpolates over)."""
    g = stage.meta["global"]
    origin, h, shape = np.asarray(g["origin"], dtype=np.float64), float(g["h"]), g["shape"]
    t = np.zeros(len(verts), np.int64)
    for a in range(3):
        c = np.clip(np.floor((verts[:, a] - origin[a]) / h), 0, shape[a] - 2).astype(np.int64)
        t = t * stage.dims[a] + np.searchsorted(np.asarray(g["cell_splits"][a], dtype=np.int64), c, side="right")
    return t


def _tiled_attributes(runner, stage: Stage, mesh, fills: list, cfg: PipelineConfig, on_start=None):
    """``compute_attributes``' colours, normals and quality for the stitched mesh, from the tiles (the
    field and the samples never come to this process): the mesh, the report's ``mesh.attributes`` and
    the tasks' peak memory (MiB).  ``on_start()`` runs here while the tasks run."""
    from recon.mesh.attributes import DENSITY_RADIUS, face_normals_at_vertices, quantiles, sample_quality, unit_gradients

    verts = np.asarray(mesh.vertices, dtype=np.float64)
    owner = _vertex_tiles(stage, verts)
    order = np.argsort(owner, kind="stable")
    bounds = np.searchsorted(owner[order], np.arange(stage.n_tiles + 1))
    parts = [order[bounds[t]:bounds[t + 1]] for t in range(stage.n_tiles)]
    busy = [t for t in range(stage.n_tiles) if len(parts[t])]
    for t in busy:  # through the staging folder, not the task graph (megabytes of vertices)
        stage.save(f"attr_verts{t}", verts=verts[parts[t]])
    res = runner.map("attributes", t_attributes, stage, busy, [fills[t] for t in busy], on_start=on_start)
    attrs: dict[str, np.ndarray] = {}
    info: dict[str, Any] = {"computed": []}
    if _carries_colors(stage, cfg):  # as compute_attributes: the blend, clipped to 0..1
        rgb = np.empty((len(verts), 3))
        for t, r in zip(busy, res):
            rgb[parts[t]] = r["colors"]
        attrs["colors"] = np.clip(rgb, 0.0, 1.0).astype(np.float32)
    if cfg.output.normals:
        grad = np.empty((len(verts), 3))
        for t, r in zip(busy, res):
            grad[parts[t]] = r["gradient"]
        n = unit_gradients(grad)
        bad = ~np.isfinite(n).all(axis=1)
        if bad.any():
            n[bad] = face_normals_at_vertices(mesh)[bad]
        attrs["normals"] = n.astype(np.float32)
        info["normals"] = {"source": "field gradient", "fallback": int(bad.sum())}
    if cfg.output.quality:
        dist, count = np.empty(len(verts)), np.empty(len(verts), np.int64)
        for t, r in zip(busy, res):
            dist[parts[t]], count[parts[t]] = r["distance"], r["count"]
        g = stage.meta["global"]
        rho = min(DENSITY_RADIUS * float(g["spacing"]), float(g["band"]))  # as sample_weights bounds it
        q = sample_quality(dist, count, rho)
        attrs.update(q)
        info["density_radius"] = rho
        for name, a in q.items():
            info[name] = quantiles(a)
    info["computed"] = list(attrs)
    return mesh.with_attributes(**attrs), info, max([0.0] + [float(r["peak_mb"]) for r in res])


def _extract_results(stage: Stage) -> list:
    """The tiles' extract results as the staging folder holds them (the whole mesh's pieces)."""
    return [stage.load(f"r_extract{t}") for t in range(stage.n_tiles)]


def _trim_whole(mesh, support, stage: Stage, radius: float, min_area: float):
    """:func:`recon.mesh.trim.trim_unsupported` on the stitched mesh."""
    from recon.mesh.trim import trim_unsupported

    pts_all = _all_points(stage) if support is None else None  # a stage from before the tiles did it
    return trim_unsupported(mesh, pts_all, radius, distances=support, min_fragment_area=min_area)


def _mesh_area(mesh) -> float:
    from recon.mesh.stats import surface_area

    return float(surface_area(mesh))


def _stitched_area(ex: list) -> float | None:
    """The stitched mesh's area from the tiles' face areas, summed in its face order (by cell), as
    :func:`recon.mesh.stats.surface_area` sums it; None without them."""
    if any("areas" not in e for e in ex):
        return None
    areas = np.concatenate([e["areas"] for e in ex])
    if len(areas) == 0:
        return 0.0
    return float(np.add.accumulate(areas[argsort_stable(np.concatenate([e["cells"] for e in ex]))])[-1])


def _tiled_validation(ex: list, area, h: float, cfg: PipelineConfig) -> dict:
    """The report's ``validation`` from the tiles' scikit-image checks (the stitched mesh before the
    trim, as the untiled run checks it): scikit-image's faces and areas summed, our area from the
    stitched mesh, the Hausdorff distance the largest of the tiles' (a vertex near a tile's face is
    measured against that tile's triangles only).  scikit-image places its vertices in float32
    within each block it is given, so its area and the Hausdorff distance's last digits (1e-6 voxel
    here) follow the blocks, which the tiles cut differently from the untiled run."""
    if not cfg.validation.compare_skimage:
        return {}
    if any("sk_faces" not in e for e in ex if e["n_faces"]):  # pragma: no cover - a stage from before the check
        return {"skipped": "a resumed tiled run whose tiles were extracted without the scikit-image check"}
    faces_sk = int(sum(int(e.get("sk_faces", 0)) for e in ex))
    area_sk = float(sum(float(e.get("sk_area", 0.0)) for e in ex))
    haus = float(max([0.0] + [float(e["sk_hausdorff"]) for e in ex if "sk_hausdorff" in e]))
    return {"reference": "skimage.measure.marching_cubes(method='lewiner')", "skimage_faces": faces_sk,
            "hausdorff": haus, "hausdorff_voxels": haus / h, "area": area, "area_skimage": area_sk,
            "area_rel_diff": abs(area - area_sk) / area_sk if area_sk > 0 else None,
            "tiled": "scikit-image per tile, on the cells each tile extracted: its faces and area summed, the "
                     "Hausdorff distance the largest of the tiles'"}


def _support_distances(stage: Stage, verts: np.ndarray, h: float) -> np.ndarray:
    """Each vertex's distance to its nearest cleaned sample, for the trim (``distances`` of
    :func:`recon.mesh.trim.trim_unsupported`): exact up to the trim radius plus two voxels (longer
    than any edge of a cell), inf beyond, from the samples within that reach of the tile's vertices."""
    cfg = _config(stage)
    if not cfg.trim.enabled or len(verts) == 0:
        return np.zeros(len(verts) if cfg.trim.enabled else 0)
    reach = cfg.trim.radius * float(stage.meta["global"]["spacing"]) + 2.0 * h
    reg = _region(stage, verts.min(axis=0) - reach - h, verts.max(axis=0) + reach + h)
    return nearest_distances_within(reg["points"], verts, reach)


def _nv(mm, pm, mp, pp):
    """Vertices marching cubes puts on a crossing edge from its four cells' keep flags (two at a pinch)."""
    n = mm.astype(np.int8) + pm + mp + pp
    return np.where((n == 2) & ((mm & pp) | (pm & mp)), 2, (n > 0).astype(np.int8))


def _around(kp, axis, ii, jj, kk):
    """The keep flags of the four cells around the edges ``(ii, jj, kk)`` along ``axis``:
    ``(mm, pm, mp, pp)`` as ``recon.extract._kernels._nv_masked`` names them; ``kp[i + 1, j + 1, k + 1]``
    is cell ``(i, j, k)``'s flag (cells -1 .. n - 1 per axis, False where there is none)."""
    o = [a for a in range(3) if a != axis]
    base = [ii + 1, jj + 1, kk + 1]

    def cell(d0, d1):
        c = list(base)
        c[o[0]] = c[o[0]] + d0
        c[o[1]] = c[o[1]] + d1
        return kp[c[0], c[1], c[2]]

    return cell(-1, -1), cell(0, -1), cell(-1, 0), cell(0, 0)


def _global_vertices(vb, b0, p0, c1, shape, origin, h, mesh):
    """Global names and positions of a tile's marching-cubes vertices, and each face's global cell.

    ``vb`` is the tile's filled box (from grid point ``b0``); the tile extracted the cells
    ``[p0, c1)``.  Marching cubes emits the vertices of point row ``(i, j)`` axis by axis, ``k``
    increasing, on the edges that cross the level beside a kept cell (all 8 corners finite), two
    at a pinch (two diagonally opposite kept cells only; the second to the cell on the edge's
    ``+`` side); the same rules here list them in that order, so vertex ``v`` is the ``v``-th
    listed.  A vertex is named ``(((i * ny + j) * 3 + axis) * nz + k) * 2 + copy`` in global
    indices, with the pinch decided from the cells around the edge in the whole grid (the margin
    holds them), which is the order the whole grid's extraction emits them in; it is placed by the
    extraction's own formula in global indices, so a vertex two tiles share is the same in both,
    bit for bit.
    """
    from recon.extract.tables import case_table

    p0 = np.asarray(p0)
    c1 = np.asarray(c1)
    sub = vb[tuple(slice(int(a - o), int(b - o) + 1) for a, b, o in zip(p0, c1, b0))]
    n = sub.shape
    n0, n1, n2 = n
    inside = sub < 0.0
    # keep flags of cells -1 .. n - 1 (sub-volume indices): local ones (the tile's own cells) and
    # global ones (the margin's cells too, where the grid has them)
    fb = np.isfinite(vb)
    kb = fb[:-1, :-1, :-1].copy()
    for a, b, c in ((1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1), (1, 1, 1)):
        kb &= fb[a:fb.shape[0] - 1 + a, b:fb.shape[1] - 1 + b, c:fb.shape[2] - 1 + c]
    kg = np.zeros(tuple(x + 1 for x in n), dtype=bool)  # cells p0 - 1 .. c1 - 1 + 1
    lo_c = p0 - 1
    for_sl_g, for_sl_b = [], []
    for a in range(3):
        g_lo = max(int(lo_c[a]), int(b0[a]), 0)
        g_hi = min(int(c1[a]) + 1, int(b0[a]) + kb.shape[a], int(shape[a]) - 1)  # cells [g_lo, g_hi)
        for_sl_g.append(slice(g_lo - int(lo_c[a]), g_hi - int(lo_c[a])))
        for_sl_b.append(slice(g_lo - int(b0[a]), g_hi - int(b0[a])))
    kg[tuple(for_sl_g)] = kb[tuple(for_sl_b)]
    kl = np.zeros_like(kg)
    kl[1:-1, 1:-1, 1:-1] = kg[1:-1, 1:-1, 1:-1]
    lists = []
    for axis in range(3):
        e = [slice(None)] * 3
        e[axis] = slice(0, n[axis] - 1)
        f = [slice(None)] * 3
        f[axis] = slice(1, None)
        ii, jj, kk = np.nonzero(inside[tuple(e)] ^ inside[tuple(f)])
        mm, pm, mp, pp = _around(kl, axis, ii, jj, kk)
        nl = _nv(mm, pm, mp, pp)
        ng = _nv(*_around(kg, axis, ii, jj, kk))
        plus = pp | mp  # the single local cell (when nl == 1) is on the + side
        on = nl > 0
        ii, jj, kk, nl, ng, plus = ii[on], jj[on], kk[on], nl[on], ng[on], plus[on]
        rep = np.repeat(np.arange(len(ii)), nl)
        first = np.concatenate([[0], np.cumsum(nl)[:-1]]) if len(nl) else np.zeros(0, np.int64)
        c_l = np.arange(len(rep)) - first[rep]
        copy = np.where(ng[rep] == 2, np.where(nl[rep] == 2, c_l, plus[rep].astype(np.int64)), 0)
        lists.append((ii[rep], jj[rep], kk[rep], np.full(len(rep), axis), c_l, copy))
    ii, jj, kk, ax, cl, copy = (np.concatenate([l[c] for l in lists]) for c in range(6))
    order = np.argsort(((((ii * n1 + jj) * 3 + ax) * n2 + kk) * 2 + cl).astype(np.int64))  # unique keys
    ii, jj, kk, ax, copy = ii[order], jj[order], kk[order], ax[order], copy[order]
    if len(ii) != mesh.n_vertices:  # pragma: no cover - would mean the rule above is not marching cubes'
        raise RuntimeError(f"tile vertex rule found {len(ii)} vertices, marching cubes made {mesh.n_vertices}")
    a = sub[ii, jj, kk].astype(np.float64)
    step = np.eye(3, dtype=np.int64)[ax]
    b = sub[ii + step[:, 0], jj + step[:, 1], kk + step[:, 2]].astype(np.float64)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        d = b - a
        t = np.where(np.isfinite(d), (0.0 - a) / d, (0.5 * 0.0 - 0.5 * a) / (0.5 * b - 0.5 * a))
    t = np.minimum(np.maximum(t, 0.0), 1.0)
    gi, gj, gk = ii + p0[0], jj + p0[1], kk + p0[2]
    idx = np.stack([gi, gj, gk], axis=1).astype(np.float64)
    pos = origin[None, :] + idx * h
    for axis in range(3):
        sel = ax == axis
        pos[sel, axis] = origin[axis] + (idx[sel, axis] + t[sel]) * h
    local = np.asarray(mesh.vertices)
    check = np.stack([ii, jj, kk], axis=1).astype(np.float64)
    check[np.arange(len(ax)), ax] += t
    if len(local) and not np.allclose(local, check, atol=1e-6, rtol=0):  # pragma: no cover
        raise RuntimeError("tile vertices do not follow marching cubes' edge order")
    ny, nz = shape[1], shape[2]
    keys = (((gi * ny + gj) * 3 + ax) * nz + gk) * 2 + copy
    # each face's cell: marching cubes emits cell rows (i, j), k increasing, case_ntri triangles per cell
    case_ntri, _ = case_table()
    ins = inside.view(np.uint8)
    case = (ins[:-1, :-1, :-1] | (ins[1:, :-1, :-1] << 1) | (ins[:-1, 1:, :-1] << 2) | (ins[1:, 1:, :-1] << 3)
            | (ins[:-1, :-1, 1:] << 4) | (ins[1:, :-1, 1:] << 5) | (ins[:-1, 1:, 1:] << 6) | (ins[1:, 1:, 1:] << 7))
    ci, cj, ck = np.nonzero((case != 0) & (case != 255) & kl[1:-1, 1:-1, 1:-1])
    reps = case_ntri[case[ci, cj, ck]]
    cells = ((ci + p0[0]) * (shape[1] - 1) + (cj + p0[1])) * (shape[2] - 1) + (ck + p0[2])
    cells = np.repeat(cells, reps)
    if len(cells) != mesh.n_faces:  # pragma: no cover
        raise RuntimeError(f"tile face rule found {len(cells)} faces, marching cubes made {mesh.n_faces}")
    return keys.astype(np.int64), pos, cells.astype(np.int64)


# ----------------------------------------------------------------------------- executors


class _Runner:
    """Maps a task over the tiles: in this process (``scheduler=None``) or on Dask."""

    def __init__(self, scheduler, jobs, retries, progress, threads=None):
        self.scheduler = scheduler
        self.want_threads = threads
        self.jobs = jobs
        self.retries = retries
        self.progress = progress
        self.client = None
        self.workers = 1
        self.threads = None

    @property
    def spare_cores(self) -> bool:
        """Whether the tasks leave this process a core of its own, so that its work beside them
        does not take theirs: on a cluster (the workers run on their hosts), on a LocalCluster only
        when its workers' threads are fewer than this machine's cores (2 workers of 1 core on 2
        cores: none; the topology check of 6.75M faces beside them took 11.2 s, not 6)."""
        if self.client is None:
            return False
        if self.scheduler != "local":
            return True
        return self.workers * (self.threads or 1) < (os.cpu_count() or 1)

    @contextmanager
    def open(self):
        if self.scheduler is None:
            yield self
            return
        from recon.jobs.batch import dask_client

        with dask_client(self.scheduler, self.jobs, self.retries, threads=self.want_threads) as (client, threads):
            self.client = client
            self.workers = max(1, len(client.scheduler_info().get("workers", {})))
            # cores per task: one figure locally; on a cluster the smallest share of any host
            self.threads = threads if isinstance(threads, int) else min(threads.values(), default=None)
            yield self

    def map(self, name: str, fn, stage: Stage, tiles, *args_per_tile, on_start=None, on_result=None) -> list:
        """``fn(stage, t, ...)`` for every tile; on Dask ``on_start()`` runs here while the tasks run
        and ``on_result(n, result)`` as each one's result comes back.  In this process both come
        after the tasks (nothing to overlap, and the tasks' memory is then released)."""
        tiles = list(tiles)
        t0 = time.monotonic()
        out: list = [None] * len(tiles)
        if self.client is None:
            for n, t in enumerate(tiles):
                out[n] = fn(stage, t, *[a[n] for a in args_per_tile])
                self._tick(name, n + 1, len(tiles), t0)
            if on_start is not None:
                on_start()
            if on_result is not None:
                for n in range(len(tiles)):
                    on_result(n, out[n])
            return out
        from distributed import as_completed

        futs = {}
        for n, t in enumerate(tiles):
            f = self.client.submit(fn, stage, t, *[a[n] for a in args_per_tile], retries=self.retries,
                                   pure=False, key=f"recon-tile-{name}-{t}-{os.urandom(4).hex()}")
            futs[f] = n
        done = 0
        try:
            if on_start is not None:
                on_start()
            for f in as_completed(list(futs)):
                n = futs[f]
                try:
                    out[n] = f.result()
                except ReconError as exc:
                    raise type(exc)(f"tile {tiles[n]} ({name}): {exc}") from None
                except Exception as exc:
                    if type(exc).__name__ == "KilledWorker":
                        raise ReconIOError(f"tile {tiles[n]} ({name}): Dask gave up after its workers died: "
                                           f"{' '.join(str(exc).split())}") from None
                    raise
                if on_result is not None:
                    on_result(n, out[n])
                done += 1
                self._tick(name, done, len(tiles), t0)
                f.release()
        except BaseException:
            self.client.cancel(list(futs))
            raise
        return out

    def _tick(self, name, done, total, t0):
        el = time.monotonic() - t0
        eta = el / done * (total - done) if done else None
        from recon.jobs.progress import format_duration

        self.progress(name, f"{done}/{total} tiles, elapsed {format_duration(el)}, ETA {format_duration(eta)}")


def _named(fn, stage: Stage, t: int, *args):
    """A task with errors naming the tile and the input (the message the user sees); on a worker,
    its numba kernels take the worker's share of the cores (several workers on one machine must not
    each take every core)."""
    threads = stage.meta.get("threads")
    if threads:
        import numba

        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        return fn(stage, t, *args)
    except ReconError as exc:
        raise type(exc)(f"{stage.meta['input']}: tile {t} {list(_tile_index(t, stage.dims))}: {exc}") from None


# module-level wrappers so Dask can pickle them by name
def t_clean(stage, t):
    return _named(task_clean, stage, t)


def t_bin_values(stage, t, want):
    return _named(task_bin_values, stage, t, want)


def t_far(stage, t):
    return _named(task_far, stage, t)


def t_spacing(stage, t):
    return _named(task_spacing, stage, t)


def t_forest(stage, t, dist_scale):
    return _named(task_forest, stage, t, dist_scale)


def t_votes(stage, t):
    return _named(task_votes, stage, t)


def t_field(stage, t):
    return _named(task_field, stage, t)


def t_extract(stage, t, fill):
    return _named(task_extract, stage, t, fill)


def t_trim(stage, t, flap):
    return _named(task_trim, stage, t, flap)


def t_attributes(stage, t, fill):
    return _named(task_attributes, stage, t, fill)


# ----------------------------------------------------------------------------- the run


def run_key(path: str, cfg: PipelineConfig) -> str:
    """What a tiled run's mesh depends on: the input's bytes, the config, recon's version (not the tiling)."""
    from recon.jobs.batch import config_sha256, input_sha256

    text = json.dumps({"input": input_sha256(path, allow_outside_conf=cfg.input.allow_outside_conf),
                       "config": config_sha256(cfg), "recon": __version__, "mode": "tiled",
                       "stage": STAGE_FORMAT}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def stage_folder(output: Path) -> Path:
    return output.absolute().parent / f".{output.name}.tiles"


def reconstruct_tiled(source, output, *, config: PipelineConfig | None = None, tiles="auto",
                      scheduler: str | None = "local", jobs: int = 2, threads: int | None = None, retries: int = 2,
                      progress: Callable[[str, str], None] | None = None, keep_stage: bool = False,
                      force: bool = False):
    """Reconstruct ``source`` tile by tile; the mesh is :func:`recon.pipeline.reconstruct`'s.

    Parameters
    ----------
    source : str or Path
        A point-cloud file.
    output : str or Path, optional
        Mesh path; written with its report as one set.  A second run with the same input and
        config finds its report's key and does nothing (``report["tiled"]["unchanged"]``).
    tiles : "auto", int or (A, B, C) or "AxBxC"
    scheduler : None, "local" or "tcp://host:port"
        None: the tasks run in this process; "local": a Dask ``LocalCluster`` of ``jobs`` workers.
    threads : int, optional
        Cores each worker's tasks use (numba's threads).  Default: the machine's cores shared
        among the ``jobs`` local workers (on a cluster, each host's cores among its workers).
        The mesh does not depend on it.
    retries : int
        Task retries on Dask (a killed worker's task reruns elsewhere: its result files are atomic).
    progress : callable(stage, text), optional
    force : bool, default: False
        Run even when the mesh and report are up to date (``recon batch`` decides that itself).

    Returns
    -------
    recon.pipeline.ReconResult
        ``grid`` is None (the field is never whole in one place).
    """
    from recon.pipeline import ReconResult, check_output_path, check_outputs_spare_inputs, report_path_for

    cfg = config or PipelineConfig()
    spec = parse_tiles(tiles)
    if scheduler is not None and scheduler != "local" and "://" not in str(scheduler):
        raise InvalidInputError(f"scheduler: expected 'local' or an address like tcp://host:8786, got {scheduler!r}")
    check_tiled_config(cfg)
    path = str(source)
    if not os.path.isfile(path):
        raise ReconIOError(f"{path}: cannot read input: not a regular file")
    say = progress or (lambda stage, text: None)
    out = None
    if output is not None:
        out = check_output_path(output)
        check_outputs_spare_inputs(path, out, cfg)
        key = run_key(path, cfg)
        rep = report_path_for(out)
        if out.exists() and rep.exists() and not force:
            try:
                old = json.loads(rep.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                old = {}
            if (old.get("tiled") or {}).get("key") == key:
                from recon.io.mesh import read_mesh

                old["tiled"]["unchanged"] = True
                say("done", "unchanged: the mesh and report are up to date")
                return ReconResult(mesh=read_mesh(out), grid=None, report=old)
    else:
        key = None
    t0 = time.perf_counter()
    if out is not None:
        root = stage_folder(out)
    else:  # nothing is written beside the input (it may be read-only, or shared)
        import tempfile

        root = Path(tempfile.mkdtemp(prefix="recon-tiles-"))
    try:
        result = _run(path, out, cfg, spec, scheduler, jobs, threads, retries, say, root, key, t0)
    except BaseException:
        if not keep_stage:
            shutil.rmtree(root, ignore_errors=True)  # nothing half-written is left behind
        raise
    if not keep_stage:
        shutil.rmtree(root, ignore_errors=True)
    return result


def _run(path, out, cfg, spec, scheduler, jobs, threads, retries, say, root, key, t0):
    from recon.io.points import FAR_OUTLIER_TRIM, _FAR_OUTLIER_MIN_POINTS
    from recon.pipeline import (ReconResult, _Timer, _write_outputs, _written_precision, peak_memory_mb,
                                 release_free_memory)
    from recon.sdf.grid import check_scale, fit_band, _SPACING_SUBSET

    timer = _Timer()
    manifest = root / "manifest.json"
    meta = None
    if manifest.exists() and key is not None:
        try:
            meta = json.loads(manifest.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            meta = None
        if meta is None or meta.get("key") != key or meta.get("tiles") != str(spec):
            meta = None
    runner = _Runner(scheduler, jobs, retries, say, threads)
    with runner.open():  # first: "auto" tiles by the workers it has
        if meta is None:
            shutil.rmtree(root, ignore_errors=True)
            with timer.stage("read"):
                meta = _write_cores(path, cfg, root, spec, say, runner.workers)
            meta.update(key=key, tiles=str(spec), input=path, config=cfg.to_dict())
            from recon.io._atomic import atomic_write_text

            atomic_write_text(manifest, json.dumps(meta))
        stage = Stage(root, meta)
        n_tiles = stage.n_tiles
        tiles = range(n_tiles)
        stage.meta["threads"] = runner.threads
        with timer.stage("clean"):
            cl = runner.map("clean", t_clean, stage, tiles)
            n_dedup = int(sum(int(c["n"]) for c in cl))
            dups = np.sort(np.concatenate([c["dup"] for c in cl]))
            factor = cfg.clean.far_outlier_factor
            far_info = None
            far = {"check": False, "remove": False, "lo": [0, 0, 0], "hi": [0, 0, 0], "threshold": 0.0}
            if factor is not None and n_dedup >= _FAR_OUTLIER_MIN_POINTS:
                m = max(1, int(np.ceil(FAR_OUTLIER_TRIM * n_dedup)))
                ranks = (m, n_dedup - 1 - m)
                hist = np.sum([c["hist"] for c in cl], axis=0)
                cum = np.cumsum(hist, axis=1)
                want = np.array([[int(np.searchsorted(cum[a], r, side="right")) for r in ranks] for a in range(3)])
                vals = runner.map("order statistics", t_bin_values, stage, tiles, [want] * n_tiles)
                lo, hi = np.zeros(3), np.zeros(3)
                for a in range(3):
                    for r_i, r in enumerate(ranks):
                        v = np.sort(np.concatenate([d[f"v{a}{r_i}"] for d in vals]))
                        below = int(cum[a][want[a][r_i] - 1]) if want[a][r_i] > 0 else 0
                        (lo if r_i == 0 else hi)[a] = v[r - below]
                diagonal = float(np.linalg.norm(hi - lo))
                far = {"check": True, "remove": False, "lo": lo.tolist(), "hi": hi.tolist(),
                       "threshold": float(factor) * diagonal if diagonal > 0 else 0.0, "m": m}
                far_info = {"far": 0, "removed": 0, "mixture": False, "core_diagonal": diagonal, "farthest": 0.0}
            elif factor is not None:
                far_info = {"far": 0, "removed": 0, "mixture": False, "core_diagonal": None, "farthest": 0.0}
            stage.meta["far"] = far
            fr = runner.map("far outliers", t_far, stage, tiles)
            far_idx = np.sort(np.concatenate([f["far_idx"] for f in fr]))
            if far["check"]:
                far_info["far"] = int(len(far_idx))
                far_info["farthest"] = float(max(float(f["farthest"]) for f in fr))
                if len(far_idx) > far["m"]:
                    far_info["mixture"] = True
                else:
                    far_info["removed"] = int(len(far_idx))
                    far["remove"] = bool(len(far_idx))
            kept_far = far["remove"]
            glo = np.min([f["lo_kept" if kept_far else "lo_all"] for f in fr], axis=0)
            ghi = np.max([f["hi_kept" if kept_far else "hi_all"] for f in fr], axis=0)
            removed = np.sort(np.concatenate([dups, far_idx if kept_far else np.zeros(0, np.int64)]))
            np.save(root / "removed.npy", removed)
            n = n_dedup - (len(far_idx) if kept_far else 0)
        need = max(4, cfg.normals.k + 1)
        if n < need:
            raise InvalidInputError(f"{path}: only {n} usable points after cleaning; need at least {need} "
                                    "(4, and normals.k + 1)")
        check_scale(np.array([glo, ghi]), path)
        # the samples estimate_spacing picks, by rank in the cleaned cloud, as input indices
        pick = None
        if n > _SPACING_SUBSET:
            ranks = np.linspace(0, n - 1, _SPACING_SUBSET).astype(np.int64)
            pick = ranks.copy()
            while True:
                nxt = ranks + np.searchsorted(removed, pick, side="right")
                if np.array_equal(nxt, pick):
                    break
                pick = nxt
        mode = cfg.normals.orientation
        if mode == "auto":
            mode = "viewpoint" if meta["view_kind"] else "mst"
        if mode == "viewpoint" and not meta["view_kind"]:
            raise InvalidInputError(f"{path}: normals.orientation is 'viewpoint' but the input carries no scan viewpoint")
        stage.meta["orientation"] = mode
        stage.meta["global"] = {"lo": glo.tolist(), "hi": ghi.tolist(), "n": int(n),
                                "pick": None if pick is None else pick.tolist()}
        with timer.stage("normals"):
            if mode == "mst":
                _check_client_memory(path, cfg, "the normals' propagation", CLIENT_BYTES_PER_POINT * n,
                                     f"{n} points without a viewpoint",
                                     "give the scan's viewpoints (the orientation is then local to the tiles), "
                                     "or run on a machine with more memory")
            sp = runner.map("spacing", t_spacing, stage, tiles)
            kth = np.concatenate([s["pick_kth"] for s in sp])
            r_tiles = [float(s_["r_max"]) for s_ in sp]
            d1 = np.concatenate([s_["d1"] for s_ in sp]) if mode == "mst" else None
            del sp  # the rows stay in the staging folder
            rk = float(np.median(kth))
            if rk <= 0:
                raise InvalidInputError(f"{path}: points are mostly duplicates: the median distance to the "
                                        f"{cfg.sdf.k}-th neighbour is 0")
            spacing = rk * math.sqrt(math.pi / cfg.sdf.k)
            normals_info: dict[str, Any] = {"k": cfg.normals.k, "source": "estimated", "reestimated": n,
                                            "method": mode}
            if mode == "mst":
                say("orient", f"propagating the normals' orientation over {n} points (the tiles' forests, "
                              "joined here)")
                stage.meta["global"]["r_tiles"] = r_tiles
                _propagate(runner, stage, d1, normals_info)
                del d1
        g = cfg.grid
        s = cfg.sdf
        octree = g.kind == "octree"
        if octree:  # the octree's field is the dense grid's at 2**depth, bit for bit (recon.sdf.octree)
            from recon.pipeline import octree_depth

            depth = octree_depth(g)
            resolution, voxel_size = 2**depth, None
        else:
            resolution, voxel_size = (None if g.voxel_size else g.resolution), g.voxel_size
        origin, h, shape, bw, padding = fit_band(
            np.array([glo, ghi]), spacing, resolution=resolution, voxel_size=voxel_size, band=s.band,
            band_factor=2.5, band_voxels=2.0, max_cells=TILED_MAX_CELLS)
        cell_splits = []
        for a in range(3):
            cs = sorted({int(np.clip(np.rint((x - origin[a]) / h), 1, shape[a] - 2)) for x in stage.splits[a]})
            cell_splits.append(cs)
        if octree:  # a tile evaluates its box densely: boxes small enough whatever the depth
            cell_splits = bounded_splits(cell_splits, shape, OCTREE_BOX_POINTS)
        stage.meta["global"].update(origin=origin.tolist(), h=float(h), shape=[int(x) for x in shape],
                                    band=float(bw), spacing=float(spacing), cell_splits=cell_splits,
                                    r_tiles=r_tiles)
        # tiles of the field: the cell splits (a world split that rounds onto another merges them)
        fdims = tuple(len(c) + 1 for c in cell_splits)
        field_tiles = _FieldTiles(stage, fdims)
        with timer.stage("sdf"):
            fi = runner.map("field", t_field, field_tiles, range(field_tiles.n_tiles))
            fills, sign = _global_sign(fi, shape, bw, 0.05)
            if _carries_colors(stage, cfg):
                _colour_frame(field_tiles, fi)
            # what the report takes of the field tasks; their label arrays go
            n_band = int(sum(int(f["n_band"]) for f in fi))
            samples_max = int(max(int(f["n_samples"]) for f in fi))
            worker_peak = max(float(f.get("peak_mb", 0.0)) for f in fi)
            del fi
        with timer.stage("extract"):
            ex = runner.map("extract", t_extract, field_tiles, range(field_tiles.n_tiles), fills)
        by_tile = _trims_by_tile(field_tiles)
        with timer.stage("extract"):
            n_faces = sum(int(e["n_faces"]) for e in ex)
            _check_client_memory(path, cfg, "stitching the mesh", CLIENT_BYTES_PER_FACE * n_faces,
                                 f"{n_faces} faces, with the trim and the topology check",
                                 "give a coarser grid.voxel_size (the faces fall with its square)")
            if not by_tile:
                say("stitch", f"{n_faces} faces from {len(ex)} tiles")
                mesh, support = _stitch(ex)
        if n_faces == 0:
            raise NoSurfaceError("no surface was extracted: the signed distance never crosses zero")
        sign["fill_dropped"] = int(sum(int(e["dropped"]) for e in ex))
        worker_peak = max([worker_peak] + [float(e.get("peak_mb", 0.0)) for e in ex])
        area = None  # the stitched mesh's, for the self-check's report
        if cfg.validation.compare_skimage:
            area = _stitched_area(ex) if by_tile else _mesh_area(mesh)
        validation = _tiled_validation(ex, area, float(h), cfg)
        clean_info = {"non_finite": 0, "duplicates": int(len(dups)),
                      "far_outliers": int(far_info["removed"]) if far_info else 0, "voxel_merged": 0, "outliers": 0,
                      "far_outlier_info": far_info, "n_points": int(n)}
        trim_info: dict[str, Any] = {"enabled": cfg.trim.enabled, "faces_removed": 0, "faces_clipped": 0,
                                     "vertices_split": 0, "fragments_removed": 0, "fragment_faces_removed": 0}
        radius, min_area = cfg.trim.radius * spacing, cfg.trim.min_fragment_area * spacing**2
        trimmed_how = "the stitched mesh" if cfg.trim.enabled else None
        if by_tile:
            from recon.jobs.tile_trim import stitch_trimmed, tile_flaps
            from recon.mesh.mesh import Mesh

            say("trim", f"{n_faces} faces, tile by tile")
            with timer.stage("trim"):
                flaps = tile_flaps([{k[3:]: v for k, v in e.items() if k.startswith("tp_")} for e in ex])
                del ex
                stitched = None
                if flaps is not None:
                    parts = runner.map("trim", t_trim, field_tiles, range(field_tiles.n_tiles), flaps)
                    stitched = stitch_trimmed(parts, min_area)
                if stitched is None:  # not a manifold, or a fragment's area too near the limit: the whole mesh's trim
                    trimmed_how = ("the stitched mesh: " + ("it is not an oriented manifold" if flaps is None else
                                   "a fragment's area is too near the limit to decide from the tiles' sums"))
                    say("trim", trimmed_how)
                    mesh, support = _stitch(_extract_results(field_tiles))
                    mesh, info = _trim_whole(mesh, support, stage, radius, min_area)
                    trim_info.update(info)
                else:
                    trimmed_how = "tile by tile"
                    v, f, n_frag, n_frag_faces = stitched
                    mesh = Mesh(v, f)
                    trim_info.update(faces_removed=int(sum(int(p["removed"]) for p in parts)),
                                     faces_clipped=int(sum(int(p["clipped"]) for p in parts)), vertices_split=0,
                                     radius=float(radius), fragments_removed=n_frag,
                                     fragment_faces_removed=n_frag_faces)
                parts = stitched = None
        else:
            del ex  # the pieces are in the stitched mesh now
        release_free_memory()  # theirs, before the trim's
        sign["sign_resolved"] -= sign["fill_dropped"]
        if cfg.trim.enabled and not by_tile:
            say("trim", f"{mesh.n_faces} faces")
            with timer.stage("trim"):  # the vertices' distances to the samples came from the tiles
                mesh, info = _trim_whole(mesh, support, stage, radius, min_area)
                trim_info.update(info)
        attributes_info: dict[str, Any] = {"computed": []}
        checked: dict[str, Any] = {}

        def check_topology():  # the mesh's faces, not its attributes: beside the tiles computing those
            # when they leave this process a core (runner.spare_cores), else before them
            t = time.perf_counter()
            with timer.stage("validate"):
                checked["topology"] = None
                if cfg.validation.topology:
                    say("topology", f"{mesh.n_faces} faces")
                    from recon.mesh.topology import analyze_mesh

                    checked["topology"] = analyze_mesh(mesh)
            return time.perf_counter() - t

        if (cfg.output.normals or cfg.output.quality or _carries_colors(field_tiles, cfg)) and mesh.n_vertices:
            t_check = []
            if runner.client is not None and not runner.spare_cores:
                check_topology()  # first: beside the tasks it would only take their cores
            with timer.stage("attributes"):
                beside = None if "topology" in checked else (lambda: t_check.append(check_topology()))
                mesh, attributes_info, peak = _tiled_attributes(runner, field_tiles, mesh, fills, cfg,
                                                                on_start=beside)
                worker_peak = max(worker_peak, peak)
            timer.timings["attributes"] = round(timer.timings["attributes"] - sum(t_check), 6)  # not twice
    if "topology" not in checked:
        check_topology()
    topology = checked["topology"]
    notes = []
    if topology is not None and topology.get("boundary_edges", 0) > 0:
        notes.append(f"the mesh is open: {topology['boundary_loops']} boundary loop(s) where the data has holes "
                     "wider than the data-proximity band")
    read_info = meta["read_info"]
    report: dict[str, Any] = {
        "recon_version": __version__,
        "input": {"path": path, "format": meta["format"], "points_read": int(read_info.get("points_read", meta["n"])),
                  "points_used": int(n), "dropped": int(read_info.get("non_finite_dropped", 0)) + len(dups)
                  + clean_info["far_outliers"], "non_finite_on_read": int(read_info.get("non_finite_dropped", 0)),
                  "clean": clean_info},
        "normals": normals_info,
        "grid": {"kind": "octree" if octree else "regular", "resolution": int(max(shape) - 1),
                 **({"depth": int(depth), "tiled_field": "each tile's box evaluated densely: the octree's "
                     "values bit for bit, the same mesh (tests/test_tiles.py)"} if octree else {}),
                 "shape": [int(x) for x in shape],
                 "voxel_size": float(h), "origin": [float(x) for x in origin],
                 "points_evaluated": n_band, "method": s.method,
                 "spacing": float(spacing), "band": float(bw), "padding": int(padding), "k": int(s.k),
                 "close_holes": False, **sign},
        "mesh": {"vertices": mesh.n_vertices, "faces": mesh.n_faces, "path": None, "trim": trim_info,
                 "attributes": attributes_info},
        "topology": topology,
        "validation": validation,
        "notes": notes,
        "config": cfg.to_dict(),
        "tiled": {"key": key, "tiles": list(field_tiles.dims), "input_tiles": list(stage.dims),
                  "scheduler": scheduler or "in-process", "workers": runner.workers,
                  "threads_per_worker": runner.threads,
                  "samples_per_tile_max": samples_max, "worker_peak_mb": float(worker_peak), "trim": trimmed_how,
                  "client_peak_mb": peak_memory_mb(), "unchanged": False},
    }
    if out is None:
        report["timings"] = {**timer.timings, "total": timer.total()}
        report["peak_memory_mb"] = peak_memory_mb()
    else:
        say("write", str(out))
        _write_outputs(out, mesh, report, cfg, timer, _written_precision(cfg.output.precision, mesh, float(h))[0])
    say("done", f"{mesh.n_faces} faces in {time.perf_counter() - t0:.1f} s")
    return ReconResult(mesh=mesh, grid=None, report=report)


class _FieldTiles(Stage):
    """The stage seen by the field and extraction tasks: tiles are the cell ranges."""

    def __init__(self, stage: Stage, dims):
        super().__init__(stage.root, stage.meta)
        self._dims = tuple(dims)

    @property
    def dims(self):
        return self._dims

    @property
    def n_tiles(self) -> int:
        return math.prod(self._dims)


def available_memory() -> float:
    """Bytes this process may still take: ``MemAvailable`` (psutil)."""
    import psutil

    return float(psutil.virtual_memory().available)


def _check_client_memory(path: str, cfg: PipelineConfig, step: str, need: float, what: str, advice: str) -> None:
    """Refuse ``step`` when it needs more than 90% of the available memory (or than ``grid.max_memory_gb``
    less what this process holds): a clear error naming the file, not an out-of-memory kill."""
    from recon.errors import ResourceLimitError
    from recon.sdf.grid import resident_memory

    room = 0.9 * available_memory()
    if cfg.grid.max_memory_gb is not None:
        room = min(room, cfg.grid.max_memory_gb * 2**30 - resident_memory())
    if need > room:
        raise ResourceLimitError(
            f"{path}: {step} needs about {need / 2**30:.1f} GiB more in this process ({what}), and "
            f"{max(room, 0.0) / 2**30:.1f} GiB are available to it; {advice}")


def _propagate(runner, stage: Stage, d1: np.ndarray, info: dict) -> None:
    """Hoppe's propagation without viewpoints, a global decision, made exactly over the tiles
    (``signs.npy``: which points' unit normals it negates, by input index; the report's figures in
    ``info``): :func:`recon.normals.orient.orient_on_graph` on the whole cloud's kNN graph, without
    the graph in one process.

    1. The graph's distance scale: the median distance to the first neighbour (``d1``: every
       point's, from the spacing tasks).
    2. A task per tile (:func:`task_forest`) weighs its points' edges and keeps the candidates for
       the whole graph's minimum spanning forest: the forest of its inner edges and every edge to
       another tile.  The whole graph's forest lies among them, and Kruskal's algorithm in the
       forest's strict order (:func:`recon.normals._kernels.kruskal_forest_keys`' order: weight key,
       then edge number, i.e. the row point's rank and the edge's place in its row) finds it here,
       with each point's sign relative to its tree's root (the walk's: a child is negated when its
       dot with its parent's oriented normal is negative, so its sign is its parent's times the sign
       of their unit normals' dot).
    3. A task per tile (:func:`task_votes`) gives, per tree, its first point in the cloud's order
       (the walk's root, whose normal it keeps) and its extreme points along the 26 directions; here
       each tree's vote, summed in the directions' order, decides its flip as the walk's outward test
       does.

    This process holds ~40 bytes an edge candidate (about one a point, plus the edges between tiles)
    and 6 a point: not the graph (~210 bytes a point)."""
    from recon._unionfind import kruskal_parities_in_order
    from recon.normals.orient import _DIST_WEIGHT

    med = float(np.median(d1, overwrite_input=True)) if len(d1) else 1.0
    med = med if med > 0 else 1.0
    tiles = list(range(stage.n_tiles))
    fr = runner.map("forest", t_forest, stage, tiles, [_DIST_WEIGHT / med] * len(tiles))
    total = int(sum(int(f["candidates"]) for f in fr))
    n_input = int(stage.meta["n"])
    ix = np.int32 if n_input < 2**31 else np.int64
    key = np.empty(total, np.uint32)
    code = np.empty(total, np.uint64)
    place = np.empty(total, np.int64)  # row point's input index, then the edge's place in its row
    other = np.empty(total, ix)
    rel = np.empty(total, np.int8)  # the dot's sign: -1, 0, 1
    between = np.zeros(total, bool)  # an edge to another tile (the tiles count their inner conflicts)
    at = 0
    starts = [0]
    for t in tiles:
        z = stage.load(f"forest{t}")
        m = len(z["key"])
        starts.append(at + m)
        if m == 0:  # no points, or none with a neighbour
            continue
        sl = slice(at, at + m)
        key[sl], code[sl], other[sl], rel[sl], between[sl] = z["key"], z["code"], z["other"], z["sign"], z["between"]
        place[sl] = (z["row"].astype(np.int64) << 16) | z["col"].astype(np.int64)
        at += m
        del z
    order = merge_sorted_runs(key, code, place, np.asarray(starts))  # each tile's run is in that order
    del key, code
    # the edges gathered into the forest's order, so that the join reads them in sequence
    row = (place >> 16).astype(ix)[order]
    del place
    other, rel, between = other[order], rel[order], between[order]
    del order
    parent = np.arange(n_input, dtype=ix)
    parity = np.zeros(n_input, np.int8)
    kruskal_parities_in_order(row, other, (rel < 0).astype(np.int8), parent, parity)
    same = parity[row[between]] == parity[other[between]]
    rb = rel[between]
    conflicts = int(np.count_nonzero(((rb < 0) & same) | ((rb > 0) & ~same)))
    del row, other, rel, between, same, rb
    np.save(stage.path("forest_root.npy"), parent)
    np.save(stage.path("forest_parity.npy"), parity)
    vr = runner.map("outward test", t_votes, stage, tiles)
    root = np.concatenate([v["root"] for v in vr])
    comps, comp = np.unique(root, return_inverse=True)
    comp = comp.reshape(-1)
    nc = len(comps)

    def firsts(*keys):  # per tree, the row that sorts first by keys (most significant last)
        o = np.lexsort(keys + (comp,))
        head = np.r_[True, comp[o][1:] != comp[o][:-1]]
        return o[head]

    cat = {k: np.concatenate([v[k] for v in vr]) for k in vr[0] if k not in ("root", "conflicts")}
    first_parity = cat["first_parity"][firsts(cat["first_idx"], cat["first_code"])]
    votes = np.zeros(nc)
    from recon.normals.orient import _DIRS

    for d in range(len(_DIRS)):  # each tree's dots summed in the directions' order, as the walk's test
        pick = firsts(cat["arg_idx"][:, d], cat["arg_code"][:, d], -cat["h"][:, d])
        s = np.where(cat["arg_parity"][pick, d] != first_parity, -1.0, 1.0)
        votes += s * cat["dot"][pick, d]
    flip_tree = votes < 0
    negate = np.zeros(n_input, np.int8)
    negate[comps] = first_parity ^ flip_tree.astype(np.int8)
    negate = parity ^ negate[parent]  # the final sign of each point's unit normal: 1 negates it
    del parity, parent
    flips = 0
    for t in tiles:
        if stage.path(f"rows{t}.idx.npy").exists():
            flips += int(np.count_nonzero(negate[np.load(stage.path(f"rows{t}.idx.npy"))]))
    np.save(stage.path("signs.npy"), negate)
    info.update(method="mst", components=int(nc), component_flips=int(flip_tree.sum()), flips=flips,
                conflicting_edges=conflicts + int(sum(int(v["conflicts"]) for v in vr)))


def _all_points(stage: Stage) -> np.ndarray:
    """The cleaned cloud, in its order (what the untiled run trims against)."""
    parts = [_kept(stage, t) for t in range(math.prod(_input_tiling(stage)[0]))]
    idx = np.concatenate([p["idx"] for p in parts])
    pts = np.concatenate([p["points"] for p in parts])
    return np.ascontiguousarray(pts[np.argsort(idx, kind="stable")])


def _global_sign(fi: list, shape, band: float, tolerance: float):
    """Unite the tiles' undefined regions across their shared points and decide each region's sign,
    as :func:`recon.sdf.grid._resolve_sign` does on the whole grid; per tile the fill of its labels."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    offs = np.concatenate([[0], np.cumsum([int(f["n_comp"]) for f in fi])]).astype(np.int64)
    total = int(offs[-1])
    flat = np.concatenate([f["share_flat"] for f in fi])
    lab = np.concatenate([f["share_label"].astype(np.int64) + offs[i] for i, f in enumerate(fi)])
    order = np.lexsort((lab, flat))
    flat, lab = flat[order], lab[order]
    same = flat[1:] == flat[:-1]
    a, b = lab[:-1][same], lab[1:][same]
    # nodes 1..total (0 per tile is "defined"): shift by -1 per tile's offset
    nodes = total
    graph = coo_matrix((np.ones(len(a), np.int8), (a - 1, b - 1)), shape=(max(nodes, 1), max(nodes, 1)))
    _, comp = connected_components(graph, directed=False) if nodes else (0, np.zeros(0, np.int64))
    # labels that have owned points or votes define components; fold per-tile arrays onto them
    local_global = []
    votes = np.zeros((nodes, 2), np.int64)
    sizes = np.zeros(nodes, np.int64)
    border = np.zeros(nodes, bool)
    for i, f in enumerate(fi):
        nc = int(f["n_comp"])
        sl = slice(int(offs[i]) - 0, int(offs[i]) + nc)
        votes[sl] = f["votes"][1:]
        sizes[sl] = f["sizes"][1:]
        border[sl] = f["border"][1:]
    n_comp_g = int(comp.max()) + 1 if nodes else 0
    gv = np.zeros((n_comp_g, 2), np.int64)
    np.add.at(gv, comp, votes)
    gs = np.bincount(comp, weights=sizes, minlength=n_comp_g).astype(np.int64)
    gb = np.zeros(n_comp_g, bool)
    np.logical_or.at(gb, comp, border)
    real = gs > 0  # every region has owned points (each point has one owner)
    pos, neg = gv[:, 0].astype(np.float64), gv[:, 1].astype(np.float64)
    tot = np.maximum(pos + neg, 1.0)
    neg_frac = neg / tot
    inside = (~gb) & (neg_frac >= 1.0 - tolerance) & (neg > 0)
    outside = (gb & (neg_frac <= tolerance)) | ((~gb) & (neg_frac <= tolerance))
    gfill = np.full(n_comp_g, np.nan, dtype=np.float32)
    gfill[outside] = band
    gfill[inside] = -band
    is_open = ~(inside | outside)
    for i, f in enumerate(fi):
        nc = int(f["n_comp"])
        fl = np.full(nc + 1, np.nan, dtype=np.float32)
        fl[1:] = gfill[comp[int(offs[i]):int(offs[i]) + nc]]
        local_global.append(fl)
    sign = {"components": int(real.sum()), "inside_regions": int((inside & real).sum()),
            "outside_regions": int((outside & real).sum()), "open_regions": int((is_open & real).sum()),
            "open_region_points": int(gs[is_open].sum()), "sign_resolved": int(gs[inside | outside].sum()),
            "fill_dropped": 0}
    return local_global, sign


def _stitch(ex: list):
    """The tiles' pieces as one mesh: vertices by global edge (marching cubes' order), faces by cell;
    and the vertices' distances to the samples (the first tile's copy: both are the same).  The
    pieces' arrays are consumed (each goes once it is used; ``n_faces`` stays in each piece), so the
    faces are held once, in their final order, beside the pieces not yet placed."""
    from recon.mesh.mesh import Mesh

    nv = [len(e["keys"]) for e in ex]
    nf = [len(e["faces"]) for e in ex]
    keys = np.concatenate([e.pop("keys") for e in ex]) if ex else np.zeros(0, np.int64)
    _, first, inv = np.unique(keys, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    del keys
    verts = np.concatenate([e.pop("verts") for e in ex]) if ex else np.zeros((0, 3))
    v = np.ascontiguousarray(verts[first])
    if len(verts) and not np.array_equal(verts.view(np.uint64), v[inv].view(np.uint64)):  # pragma: no cover
        raise RuntimeError("tiles disagree on a shared vertex: the field is not the same on both sides")
    del verts
    sup = [e.pop("support", np.zeros(0)) for e in ex]
    support = np.concatenate(sup)[first] if sum(nv) and sum(map(len, sup)) == sum(nv) else None
    del sup, first
    cells = np.concatenate([e.pop("cells") for e in ex]) if ex else np.zeros(0, np.int64)
    order = argsort_stable(cells)  # numpy's stable argsort, as the project sorts its integer keys
    del cells
    dest = np.empty_like(order)
    dest[order] = np.arange(len(order))
    del order
    faces = np.empty((sum(nf), 3), np.int64)
    at = vb = 0
    for e, m, k in zip(ex, nf, nv):
        faces[dest[at:at + m]] = inv[vb:vb + k][e.pop("faces")]
        e["n_faces"] = m
        at, vb = at + m, vb + k
    return Mesh(v, faces), support
