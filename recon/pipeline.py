"""The main job: points in, a checked mesh and its report out.

:func:`reconstruct` chains the stages, each of which is also a public function::

    read_points -> clean_points -> estimate_normals -> orient_normals
      -> sample_sdf -> marching_cubes (+ scikit-image cross-check) -> trim_unsupported
      -> compute_attributes (colours, normals, quality) -> analyze_mesh -> write_mesh

and assembles the run report (a JSON-ready dict whose keys are documented in
the README, section "The run report").
"""

from __future__ import annotations

import math
import os
import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from recon import __version__
from recon.config import PipelineConfig
from recon._arrays import argsort_stable, bounds
from recon.errors import InvalidInputError, NoSurfaceError, ReconError, ReconIOError
from recon.mesh.mesh import Mesh

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off")
SKIMAGE_SLAB = 64  # cells a side of the blocks the self-check hands scikit-image one at a time


@dataclass
class ReconResult:
    """What :func:`reconstruct` returns: the mesh, the sampled grid and the report."""

    mesh: Mesh
    grid: Any
    report: dict[str, Any]
    normals: np.ndarray | None = field(default=None, repr=False)


class _Timer:
    def __init__(self) -> None:
        self.timings: dict[str, float] = {}
        self._t0 = time.perf_counter()

    def stage(self, name: str):
        timer = self

        class _Stage:
            def __enter__(self_inner):
                self_inner.t = time.perf_counter()

            def __exit__(self_inner, *exc):
                release_free_memory()  # what the stage freed, back to the system before the next one
                timer.timings[name] = round(timer.timings.get(name, 0.0) + time.perf_counter() - self_inner.t, 6)
                return False

        return _Stage()

    def total(self) -> float:
        return round(time.perf_counter() - self._t0, 6)


_LIBC = None


def release_free_memory() -> None:
    """Hand the heap's free pages back to the system (glibc's ``malloc_trim``; elsewhere nothing).

    glibc keeps what a stage frees in its arenas, so the next stage's resident memory starts from
    the last one's peak; trimmed between stages, a 2M-point tiled run's client peaked 90 MB lower
    in its trim and 110 MB lower in its write (``benchmarks/README.md``).  The arrays are the same.
    """
    global _LIBC
    if _LIBC is None:
        _LIBC = False
        if sys.platform.startswith("linux"):
            try:
                import ctypes

                libc = ctypes.CDLL("libc.so.6")
                libc.malloc_trim.argtypes = [ctypes.c_size_t]
                _LIBC = libc
            except (OSError, AttributeError):
                pass
    if _LIBC:
        _LIBC.malloc_trim(0)


def peak_memory_mb() -> float:
    """Peak resident memory of this process so far, in MiB.

    Linux's ``VmHWM``; ``ru_maxrss`` is only the fallback, because Linux carries it across
    exec, so a freshly spawned worker would report at least its parent's peak.
    """
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024.0, 1)
    except OSError:
        pass
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)


def check_output_path(output: str | Path) -> Path:
    """Refuse an output whose extension names no mesh format we write, before any work is done."""
    output = Path(output)
    if output.suffix.lower() not in MESH_SUFFIXES:
        raise InvalidInputError(
            f"{output}: unknown mesh format {output.suffix or '(no extension)'!r}; "
            f"expected one of {', '.join(MESH_SUFFIXES)}"
        )
    if output.is_dir():
        raise InvalidInputError(f"{output}: is a directory, expected a mesh file path")
    # the folder must be writable now, not after minutes of work: the nearest existing ancestor
    # (the write creates the missing folders below it)
    folder = output.absolute().parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise ReconIOError(f"{output}: cannot be written: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ReconIOError(f"{output}: cannot be written: no permission to write in {folder}")
    return output


def report_path_for(mesh_path: str | Path) -> Path:
    """``out/scan.ply`` -> ``out/scan.report.json``."""
    mesh_path = Path(mesh_path)
    return mesh_path.with_name(mesh_path.stem + ".report.json")


def output_files(output: str | Path, cfg: PipelineConfig) -> list[Path]:
    """The files :func:`reconstruct` writes for ``output``, as one set: the mesh, then its report."""
    output = Path(output)
    return [output] + ([report_path_for(output)] if cfg.output.write_report else [])


def check_outputs_spare_inputs(source, output: str | Path, cfg: PipelineConfig) -> None:
    """Refuse (InvalidInputError) when the mesh or its report would overwrite the input, or a scan its ``.conf`` names."""
    from recon.io._atomic import input_files, refuse_overwriting_inputs

    refuse_overwriting_inputs(output_files(output, cfg), input_files(getattr(source, "source", source)))


def prepare_normals(cloud, cfg: PipelineConfig, *, return_neighbors: bool = False, return_morton: bool = False,
                    return_components: bool = False):
    """Estimate (or keep) and orient the normals of a cleaned cloud, per ``cfg.normals``.

    Returns ``(normals, info)``, and with ``return_neighbors`` also the kNN of the points
    (``knn(points, normals.k)``) when the estimation computed it, else None; with
    ``return_morton`` also the estimation's ``(order, sorted_neighbors)`` (what
    :func:`recon.normals.estimate.estimate_normals` gives with ``return_morton``), else None;
    with ``return_components`` also the kNN graph's components in that order when the
    propagation found them (``orient_normals(return_components=True)``), else None.
    """
    from recon.normals.estimate import complete_normals, estimate_normals, unsorted_neighbors
    from recon.normals.orient import check_outward, orient_normals

    ncfg = cfg.normals
    points = cloud.points
    info: dict[str, Any] = {"k": ncfg.k}
    given = cloud.normals is not None and not ncfg.reestimate
    neighbors = morton = components = None
    if given:
        normals, n_fixed, neighbors = complete_normals(points, cloud.normals, k=ncfg.k, return_neighbors=True)
        info.update(source="file", reestimated=int(n_fixed))
    else:
        # the kNN in the input's order is made after the orientation, which works in Morton order:
        # the two copies (N x (k + 1) int32 each) are then never held with the propagation's graph
        normals, morton = estimate_normals(points, k=ncfg.k, return_morton=True)
        info.update(source="estimated", reestimated=int(len(points)))

    mode = ncfg.orientation
    has_view = cloud.view_directions is not None or cloud.viewpoints is not None
    if mode == "auto":
        # File normals are trusted as oriented (they come from the scanner or a previous tool);
        # estimated ones take the viewpoint when the scan carries one, else propagation.
        mode = "keep" if given and info["reestimated"] == 0 else ("viewpoint" if has_view else "mst")
    if mode == "viewpoint" and not has_view:
        raise InvalidInputError(
            f"{cloud.source}: normals.orientation is 'viewpoint' but the input carries no scan viewpoint"
        )
    if mode == "keep":
        info.update(method="keep", components=None, flips=0, conflicting_edges=None)
        if given:  # the file's orientation is checked by the outward test, not trusted blindly
            if neighbors is None:
                from recon.normals.estimate import knn

                neighbors = knn(points, ncfg.k)  # the SDF stage reuses it
            normals, cinfo = check_outward(points, normals, k=ncfg.k, neighbors=neighbors)
            info.update(cinfo)
            if cinfo["file_normals_flipped"]:
                info["flips"] = cinfo["file_normals_flipped_points"]
        return _normals_result(normals, info, neighbors, morton, components, return_neighbors, return_morton,
                               return_components)
    if mode == "viewpoint":
        if neighbors is None and morton is not None:
            neighbors = unsorted_neighbors(morton)
        normals, oinfo = orient_normals(
            points, normals, k=ncfg.k, viewpoints=cloud.viewpoints, view_directions=cloud.view_directions,
            neighbors=neighbors,
        )
    else:
        normals, oinfo, components = orient_normals(points, normals, k=ncfg.k, neighbors=neighbors, morton=morton,
                                                    return_components=True)
        if morton is None:
            components = None  # in an order of the orientation's own, not one the caller has
    info.update(oinfo)
    return _normals_result(normals, info, neighbors, morton, components, return_neighbors, return_morton,
                           return_components)


def _normals_result(normals, info, neighbors, morton, components, return_neighbors, return_morton,
                    return_components):
    """prepare_normals' tuple; the kNN in input order made from the Morton one when asked and not made yet."""
    if return_neighbors and neighbors is None and morton is not None:
        from recon.normals.estimate import unsorted_neighbors

        neighbors = unsorted_neighbors(morton)
    return ((normals, info) + ((neighbors,) if return_neighbors else ()) + ((morton,) if return_morton else ())
            + ((components,) if return_components else ()))


def default_memory_limit() -> float:
    """Bytes a run may plan to use when ``grid.max_memory_gb`` is null: half the available memory."""
    import psutil

    return 0.5 * float(psutil.virtual_memory().available)


def octree_depth(grid_cfg) -> int:
    """``grid.depth``, or the smallest depth whose 2**depth reaches ``grid.resolution``."""
    if grid_cfg.depth is not None:
        return int(grid_cfg.depth)
    return max(3, int(np.ceil(np.log2(grid_cfg.resolution))))


def grid_edge_keys(vertices: np.ndarray, origin, h: float, shape) -> np.ndarray:
    """Id of the grid edge each vertex lies on (marching cubes puts every vertex on one), or -1.

    Two of a vertex's grid coordinates are integers (to 1e-3 voxel: scikit-image's float32
    positions included); the edge is the one from the lower grid point along the third axis,
    numbered ``((i * ny + j) * nz + k) * 3 + axis``.  A vertex on a grid point (all three
    integer) or off the lattice gets -1.
    """
    from recon.extract._check_kernels import grid_edge_keys as kernel

    v = np.ascontiguousarray(vertices, dtype=np.float64)
    out = np.empty(len(v), np.int64)
    kernel(v, np.asarray(origin, dtype=np.float64), float(h), int(shape[1]), int(shape[2]), out)
    return out


def _vertex_to_mesh_max(points: np.ndarray, point_keys: np.ndarray, mesh: Mesh, mesh_keys: np.ndarray,
                        tol: float, longest_edge: float, lattice=None) -> float:
    """Largest distance from ``points`` to ``mesh``'s triangles, exact to within ``tol`` (an upper bound).

    A point's distance to the triangles is at most its distance to any vertex of the mesh; the two
    extractions share almost every vertex (the same grid edge, :func:`grid_edge_keys`), and where
    that shared vertex lies within ``tol`` its distance stands in for the exact one.  The rest (a
    vertex scikit-image adds inside an ambiguous cell, any disagreement) are measured exactly;
    ``lattice`` ``(origin, h)``, the grid both meshes come from (each triangle inside one of its
    cells), lets those be measured against the triangles near them first.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return 0.0
    mv = np.asarray(mesh.vertices, dtype=np.float64)
    order = argsort_stable(mesh_keys + 1)  # (-1: off the lattice)
    sk = mesh_keys[order]
    matched = np.zeros(len(points), dtype=bool)
    if len(sk):
        pos = np.minimum(np.searchsorted(sk, point_keys), len(sk) - 1)
        matched = (point_keys >= 0) & (sk[pos] == point_keys)
    d_match = np.full(len(points), np.inf)
    if matched.any():
        d_match[matched] = np.linalg.norm(points[matched] - mv[order[pos[matched]]], axis=1)
    far = d_match > tol
    near_max = float(d_match[~far].max(initial=0.0))
    if not far.any():
        return near_max
    rest = points[far]
    # First against the triangles in the cells around each point (a few hundred points against a
    # mesh of millions of faces): a triangle lies inside one cell, so one that is left out lies two
    # or more cells away, at least a voxel from the point; a distance found within a voxel is
    # therefore exact.  The others (a real disagreement, not a clean run's) are measured against the
    # whole mesh.
    d = np.full(len(rest), np.inf)
    guard = -1.0
    if lattice is not None:
        origin, h = lattice
        guard = h * (1 - 1e-3)  # a voxel, less what float32 positions may stray from their cell
        d = _distance_to_faces_near(rest, mesh, origin, h)
    again = ~(d <= guard)
    if again.any():
        from scipy.spatial import cKDTree  # here only: a clean run never needs it (~0.4 s to import)

        from recon.mesh.distance import local_distance

        tree = cKDTree(mv)
        d_vertex = tree.query(rest[again], workers=-1)[0]
        d[again] = local_distance(rest[again], mesh, d_vertex, tree=tree, longest_edge=longest_edge)
    return max(near_max, float(d.max()))


_NEAR_CHUNK = 4096  # points per round of _distance_to_faces_near: 512k keys


def _distance_to_faces_near(points: np.ndarray, mesh: Mesh, origin, h: float) -> np.ndarray:
    """Per point, the exact distance to the faces of ``mesh`` whose first corner lies in a cell of
    the lattice (``origin``, ``h``) within two cells (per axis) of the point's own cell; inf where
    there is none.  (A corner on a cell's face or edge is counted in the cell above: within one cell
    of the face's own.)  Every such (point, face) pair is measured once, in numpy."""
    from recon.extract._check_kernels import first_corner_cells
    from recon.mesh.distance import _point_triangle_distance

    o = np.asarray(origin, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    out = np.full(len(p), np.inf)
    v = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    if len(p) == 0 or len(f) == 0:
        return out
    pc = np.floor((p - o) / h).astype(np.int64)
    # the vertices' cells' bounds from their coordinates' (floor is monotonic): no per-vertex array
    v_lo, v_hi = bounds(v)
    lo = np.minimum(pc.min(axis=0), np.floor((v_lo - o) / h).astype(np.int64)) - 3
    dims = np.maximum(pc.max(axis=0), np.floor((v_hi - o) / h).astype(np.int64)) - lo + 4
    steps = np.arange(-2, 3)
    offsets = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), axis=-1).reshape(-1, 3)

    def cell_keys(q):  # (len(q) * 125,) keys of the cells around points q, inside the padded box
        c = pc[q, None, :] + offsets[None, :, :] - lo
        return ((c[..., 0] * dims[1] + c[..., 1]) * dims[2] + c[..., 2]).ravel()

    first = np.empty(len(f), np.int64)
    first_corner_cells(v, f, o, float(h), lo, int(dims[1]), int(dims[2]), first)
    # only the faces in some point's cells are sorted (a few thousand of millions)
    chunks = [np.arange(s, min(s + _NEAR_CHUNK, len(p)), dtype=np.int64)
              for s in range(0, len(p), _NEAR_CHUNK)]
    near = np.unique(np.concatenate([cell_keys(q) for q in chunks]))
    sel = np.flatnonzero(near[np.minimum(np.searchsorted(near, first), len(near) - 1)] == first)
    order = sel[argsort_stable(first[sel])]
    cells = first[order]
    for q in chunks:  # (chunk, 125) keys and their pairs at a time
        keys = cell_keys(q)
        start = np.searchsorted(cells, keys, side="left")
        n_each = np.searchsorted(cells, keys, side="right") - start
        total = int(n_each.sum())
        if total == 0:
            continue
        pair_point = np.repeat(np.repeat(q, len(offsets)), n_each)
        skip = np.repeat(start - (np.cumsum(n_each) - n_each), n_each)  # a run's first, less its offset
        fp = f[order[np.arange(total, dtype=np.int64) + skip]]
        dist = _point_triangle_distance(p[pair_point], v[fp[:, 0]], v[fp[:, 1]], v[fp[:, 2]])
        np.minimum.at(out, pair_point, dist)
    return out


def compare_with_skimage(grid, mesh: Mesh) -> dict[str, Any]:
    """Extract the same grid with scikit-image (Lewiner) and compare: Hausdorff distance and area.

    The Hausdorff distance is taken from each mesh's vertices to the other mesh's triangles
    (an upper bound, exact to 1e-4 voxel).

    Cells with an undefined (NaN) corner are excluded from both extractions.
    """
    from skimage.measure import marching_cubes as sk_marching_cubes

    from recon.extract._check_kernels import skimage_block
    from recon.mesh.stats import surface_area

    values = np.ascontiguousarray(grid.values, dtype=np.float32)
    h = float(grid.voxel_size)
    # Blocks of SKIMAGE_SLAB cells a side (each with its closing layer of grid points), so the
    # filled copy scikit-image needs is a block, not the grid, and blocks the band does not reach
    # (most of a band-limited grid) are skipped after one look; the cells partition, so areas add
    # up exactly, and vertices on block faces repeat, which no distance minds.
    verts, faces, n_verts = [], [], 0
    nx, ny, nz = values.shape
    for x0 in range(0, nx - 1, SKIMAGE_SLAB):
        for y0 in range(0, ny - 1, SKIMAGE_SLAB):
            for z0 in range(0, nz - 1, SKIMAGE_SLAB):
                block = (min(x0 + SKIMAGE_SLAB, nx - 1) + 1 - x0, min(y0 + SKIMAGE_SLAB, ny - 1) + 1 - y0,
                         min(z0 + SKIMAGE_SLAB, nz - 1) + 1 - z0)
                # scikit-image consults its mask once per cell, at the cell's far corner (i+1, j+1, k+1)
                # (established by experiment: a mask there reproduces our exclusion of every cell with
                # a NaN corner; at the near corner it drops or adds whole layers).  So hand it the
                # per-cell verdict "all 8 corners finite", shifted by one along each axis.
                filled = np.empty(block, np.float32)
                cell_ok = np.empty(block, bool)
                _, any_ok = skimage_block(values, x0, y0, z0, filled, cell_ok)
                if not any_ok:
                    continue
                try:
                    v, tri, _, _ = sk_marching_cubes(
                        filled, 0.0, spacing=(h, h, h), mask=cell_ok, method="lewiner", allow_degenerate=True
                    )
                except (ValueError, RuntimeError):
                    continue  # no crossing in this block: scikit-image refuses a level outside its values
                v = v.astype(np.float64) + np.array([x0 * h, y0 * h, z0 * h])  # float32 within the block only
                verts.append(v)
                faces.append(tri + n_verts)
                n_verts += len(v)
    sk_verts = np.concatenate(verts) if verts else np.zeros((0, 3))
    sk_faces = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    sk_verts = sk_verts + np.asarray(grid.origin)[None, :]
    theirs = Mesh(sk_verts, sk_faces)
    # vertices of each to the other's triangles: Lewiner may add a vertex inside an ambiguous
    # cell, which lies on our surface but is no vertex of ours
    keys_ours = grid_edge_keys(mesh.vertices, grid.origin, h, values.shape)
    keys_sk = grid_edge_keys(sk_verts, grid.origin, h, values.shape)
    # both meshes keep every triangle inside one cell: no edge is longer than its diagonal
    diagonal = math.sqrt(3.0) * h * (1 + 1e-6)
    lattice = (np.asarray(grid.origin, dtype=np.float64), h)
    hausdorff = max(_vertex_to_mesh_max(mesh.vertices, keys_ours, theirs, keys_sk, 1e-4 * h, diagonal, lattice),
                    _vertex_to_mesh_max(sk_verts, keys_sk, mesh, keys_ours, 1e-4 * h, diagonal, lattice))
    area_ours = float(surface_area(mesh))
    area_sk = float(surface_area(theirs))
    return {
        "reference": "skimage.measure.marching_cubes(method='lewiner')",
        "skimage_faces": int(len(sk_faces)),
        "hausdorff": hausdorff,
        "hausdorff_voxels": hausdorff / h,
        "area": area_ours,
        "area_skimage": area_sk,
        "area_rel_diff": abs(area_ours - area_sk) / area_sk if area_sk > 0 else None,
    }


def reconstruct(
    source,
    output: str | Path | None = None,
    *,
    config: PipelineConfig | None = None,
    keep_grid: bool = True,
) -> ReconResult:
    """Reconstruct a closed (where the data allows) mesh from a point cloud, check it, and write it.

    Parameters
    ----------
    source : str, Path or PointCloud
        A point-cloud file (any format :func:`recon.read_points` reads) or a loaded cloud.
    output : str or Path, optional
        Mesh path (``.ply``, ``.obj``, ``.stl`` or ``.off``); written atomically, with the report
        beside it as ``<stem>.report.json`` when ``config.output.write_report``.  ``None`` writes nothing.
    config : PipelineConfig, default: the built-in defaults
    keep_grid : bool, default: True
        Return the sampled grid.  False lets it go once the vertex attributes are computed, so the
        topology check does not hold it (resolution 512: 0.5 GiB); ``.grid`` is then None.  The
        command line and the batch workers pass False.

    Returns
    -------
    ReconResult
        ``.mesh`` (with its ``vertex_attributes``: colours, normals, qualities, as ``config.output``
        asks; :mod:`recon.mesh.attributes`), ``.grid`` (the sampled :class:`~recon.sdf.grid.SDFGrid`,
        or None with ``keep_grid=False``) and ``.report``.
    """
    try:
        return _reconstruct(source, output, config, keep_grid)
    except ReconError as exc:
        raise _naming(exc, getattr(source, "source", None) or source) from exc.__cause__


def _naming(exc: ReconError, source) -> ReconError:
    """``exc`` with its message led by the input's name, when a stage's message does not already say it."""
    if not isinstance(source, (str, os.PathLike)) or str(source) == "":
        return exc
    name = str(source)
    text = str(exc)
    if text.startswith(name):
        return exc
    named = type(exc)(f"{name}: {text}")
    named.__traceback__ = exc.__traceback__
    return named


def _reconstruct(source, output, config, keep_grid: bool = True) -> ReconResult:
    from recon.extract.marching_cubes import marching_cubes
    from recon.io.points import PointCloud, clean_points, read_points
    from recon.sdf.grid import check_scale, sample_sdf

    cfg = config or PipelineConfig()
    if not isinstance(source, (str, os.PathLike, PointCloud)):
        what = f"an array of shape {np.shape(source)}" if isinstance(source, np.ndarray) else type(source).__name__
        raise InvalidInputError(f"source must be a file path or a PointCloud, got {what}; wrap points in "
                                "recon.PointCloud(points=...)")
    if output is not None:
        output = check_output_path(output)
        check_outputs_spare_inputs(source, output, cfg)
    timer = _Timer()

    with timer.stage("read"):
        cloud = source if isinstance(source, PointCloud) else read_points(
            source, allow_outside_conf=cfg.input.allow_outside_conf,
            max_memory=None if cfg.grid.max_memory_gb is None else cfg.grid.max_memory_gb * 2**30)
    n_read = int(cloud.info.get("points_read", cloud.n_points))
    dropped_on_read = int(cloud.info.get("non_finite_dropped", 0))  # readers drop NaN holes themselves
    with timer.stage("clean"):
        cc = cfg.clean
        cloud, clean_info = clean_points(
            cloud,
            voxel_size=cc.voxel_size,
            outlier_k=cc.outlier_k,
            outlier_std_ratio=cc.outlier_std_ratio,
            merge_duplicates=cc.merge_duplicates,
            far_outlier_factor=cc.far_outlier_factor,
        )
    need = max(4, cfg.normals.k + 1)
    if cloud.n_points < need:
        merged = f" (voxel downsampling merged {clean_info['voxel_merged']})" if clean_info["voxel_merged"] else ""
        raise InvalidInputError(
            f"{cloud.source}: only {cloud.n_points} usable points after cleaning{merged}; need at least {need} "
            f"(4, and normals.k + 1)"
        )
    # a cloud the samplers cannot represent is refused here, with its figures, before any stage
    check_scale(cloud.points, cloud.source or "points")

    with timer.stage("normals"):
        normals, normals_info, neighbors, morton, components = prepare_normals(
            cloud, cfg, return_neighbors=True, return_morton=True, return_components=True)

    g = cfg.grid
    s = cfg.sdf
    max_memory = default_memory_limit() if g.max_memory_gb is None else g.max_memory_gb * 2**30
    octree = g.kind == "octree"
    if octree and s.close_holes:
        raise InvalidInputError("sdf.close_holes is not available with grid.kind 'octree' yet; use the regular grid")
    if octree and g.voxel_size is not None:
        raise InvalidInputError("grid.voxel_size cannot be used with grid.kind 'octree'; give grid.depth")
    # before sampling: its memory is then resident, not extra; in Morton order where the
    # estimation sorted the points (the union-find then stays in cache: 4M points 2.9 -> 0.5 s)
    parts = cloud_parts(cloud.points, neighbors, morton=morton, components=components)
    del morton, components
    knn = neighbors  # the attributes' Gaussian widths come from it, whatever the sampler takes
    if neighbors is not None and neighbors.shape[1] <= s.k:
        neighbors = None  # normals.k < sdf.k: too few for the spacing, which then searches its own
    if neighbors is not None and not octree:
        # The regular grid keeps its samples' widths (the attributes take them from it, not from
        # the kNN), and the sampler's local spacing reads the first sdf.k + 1 columns only: those
        # are copied and the whole array goes before the field (0.27 -> 0.14 GiB at 4M points, k 16).
        neighbors = np.ascontiguousarray(neighbors[:, :s.k + 1])
        knn = None
    with timer.stage("sdf"):
        if octree:
            from recon.sdf.octree import sample_sdf_octree

            grid = sample_sdf_octree(
                cloud.points, normals, depth=octree_depth(g), method=s.method, k=s.k, band=s.band,
                adaptive_sigma=s.adaptive_sigma, neighbors=neighbors, max_memory=max_memory,
            )
        else:
            grid = sample_sdf(
                cloud.points,
                normals,
                resolution=g.resolution,
                voxel_size=g.voxel_size,
                method=s.method,
                k=s.k,
                band=s.band,
                adaptive_sigma=s.adaptive_sigma,
                neighbors=neighbors,
                close_holes=s.close_holes,
                view_directions=cloud.view_directions,
                viewpoints=cloud.viewpoints,
                max_memory=max_memory,
            )

    # The kNN array (N x (k + 1) indices) serves after the field only to recompute the samples'
    # widths for blending on the octree; the regular grid keeps them, so it goes (0.27 GiB at 4M points).
    neighbors = None
    kept_widths = getattr(grid, "sample_sigma", None)
    if kept_widths is not None and len(kept_widths) == cloud.n_points:
        knn = None
    h = float(grid.voxel_size)
    notes: list[str] = _scale_notes(clean_info, cfg, cloud.points, parts, h)
    with timer.stage("extract"):
        try:
            if octree:
                from recon.extract.octree import marching_cubes_octree

                mesh = marching_cubes_octree(grid)
            else:
                mesh = marching_cubes(grid.values, 0.0, spacing=(h, h, h), origin=grid.origin)
        except (InvalidInputError, NoSurfaceError) as exc:
            # level 0 outside the field's range: the distance never changes sign, i.e. no surface
            mixture = [n for n in notes if n.startswith("mixture of scales")]
            why = f"no surface was extracted: the signed distance never crosses zero ({exc})"
            raise NoSurfaceError(f"{why}; {mixture[0]}" if mixture else why) from exc

    validation: dict[str, Any] = {}
    with timer.stage("validate"):
        # scikit-image sees the same grid: compare before trimming changes the mesh
        if cfg.validation.compare_skimage and not octree:
            validation = compare_with_skimage(grid, mesh)
        elif cfg.validation.compare_skimage:
            validation = {"skipped": "the octree has no dense volume for scikit-image; its mesh equals the "
                                     "regular grid's at resolution 2**depth (tests/sdf/test_octree.py)"}

    parts_info: dict[str, Any] = {}
    if s.close_holes:
        from recon.mesh.trim import drop_small_parts

        with timer.stage("trim"):
            mesh, n_parts, n_faces = drop_small_parts(mesh, s.min_part_share)
        parts_info = {"parts_removed": n_parts, "part_faces_removed": n_faces}

    trim_info: dict[str, Any] = {"enabled": cfg.trim.enabled, "faces_removed": 0, "faces_clipped": 0,
                                 "vertices_split": 0, "fragments_removed": 0, "fragment_faces_removed": 0}
    oc = cfg.output
    want_colors = oc.colors and cloud.colors is not None
    weights = None  # the samples binned once serve the trim's search and the attributes
    if cfg.trim.enabled:
        from recon.mesh.attributes import attribute_weights, support_distances
        from recon.mesh.stats import longest_edge
        from recon.mesh.trim import trim_unsupported

        with timer.stage("trim"):
            spacing = float(grid.info.get("spacing", h))
            radius = cfg.trim.radius * spacing
            weights = attribute_weights(cloud.points, grid, colors=cloud.colors if want_colors else None,
                                        normals=oc.normals, neighbors=knn)
            # the trim needs each vertex's distance exactly up to its radius plus the longest edge
            support = support_distances(mesh.vertices, weights, radius + longest_edge(mesh))
            mesh, info = trim_unsupported(mesh, cloud.points, radius,
                                          min_fragment_area=cfg.trim.min_fragment_area * spacing**2,
                                          distances=support)
            trim_info.update(info)
    trim_info.update(parts_info)

    lids: dict[str, Any] | None = None
    if s.close_holes:
        from recon.mesh.lids import lid_report, vertex_observed

        with timer.stage("validate"):
            observed = vertex_observed(mesh.vertices, grid)
            lids = lid_report(mesh, observed, h)
        mesh = mesh.with_attributes(observed=observed.astype(np.uint8))
        if lids["filled_area_share"] > 0:
            notes.append(
                f"close_holes: {lids['filled_area_share']:.1%} of the surface is lid where no scan saw it "
                f"({lids['lids']} lid(s), the largest {lids['largest_lid_diameter']:.4g} across); the PLY's vertex "
                "property 'observed' marks them (0)"
            )
        if n_parts:
            notes.append(f"close_holes: {n_parts} piece(s) under {s.min_part_share:.1%} of the area were dropped "
                         "(closed blobs around stray samples)")

    attributes_info: dict[str, Any] = {"computed": []}
    if want_colors or oc.normals or oc.quality:
        from recon.mesh.attributes import compute_attributes

        with timer.stage("attributes"):
            mesh, attributes_info = compute_attributes(
                mesh, cloud.points, grid, colors=cloud.colors if want_colors else None, sample_normals=normals,
                normals=oc.normals, quality=oc.quality, neighbors=knn, weights=weights)
    # the binned samples (about 60 bytes a point) and the kNN are done with: not held during the topology check
    weights = knn = support = None
    grid_report = {
        "kind": cfg.grid.kind,
        "resolution": int(2**grid.depth if octree else grid.resolution),
        "shape": [int(n) for n in (grid.shape if octree else grid.values.shape)],
        "voxel_size": float(grid.voxel_size),
        "origin": [float(x) for x in grid.origin],
        "points_evaluated": int(grid.info.get("points_evaluated", -1)),
        **{k: v for k, v in grid.info.items() if k != "points_evaluated"},
    }
    if not keep_grid:
        grid = None  # nor the grid, when the caller does not want it back

    topology: dict[str, Any] | None = None
    with timer.stage("validate"):
        if cfg.validation.topology:
            from recon.mesh.topology import analyze_mesh

            topology = analyze_mesh(mesh)

    if normals_info.get("file_normals_flipped"):
        notes.append(
            f"the file's normals pointed inward ({normals_info['file_normals_flipped_points']} of "
            f"{cloud.n_points} points, {normals_info['file_normals_components_flipped']} part(s)): they were "
            "flipped so that the mesh faces outward"
        )
    if normals_info.get("file_normals_reoriented"):
        notes.append(
            f"the file's normals are not consistently oriented ({normals_info['file_normals_conflicting_share']:.0%} "
            "of neighbour pairs disagree): they were oriented anew by propagation"
        )
    precision = cfg.output.precision
    if output is not None:
        notes.extend(_unwritten_note(output, mesh))
        precision, why = _written_precision(cfg.output.precision, mesh, h)
        if why:
            notes.append(f"positions written as float64: {why}; output.precision: float64 asks for it outright")
    if topology is not None and topology.get("boundary_edges", 0) > 0:
        notes.append(
            f"the mesh is open: {topology['boundary_loops']} boundary loop(s) where the data has holes wider "
            "than the data-proximity band; set sdf.close_holes: true (or --close-holes) to seal them"
        )

    report: dict[str, Any] = {
        "recon_version": __version__,
        "input": {
            "path": str(cloud.source),
            "format": cloud.info.get("format"),
            "points_read": n_read,
            "points_used": int(cloud.n_points),
            "dropped": dropped_on_read + _dropped(clean_info),
            "non_finite_on_read": dropped_on_read,
            "clean": clean_info,
        },
        "normals": normals_info,
        "grid": grid_report,
        "mesh": {"vertices": mesh.n_vertices, "faces": mesh.n_faces, "path": None, "trim": trim_info,
                 "attributes": attributes_info},
        "topology": topology,
        "lids": lids,
        "validation": validation,
        "notes": notes,
        "config": cfg.to_dict(),
    }

    if output is None:
        report["timings"] = {**timer.timings, "total": timer.total()}
        report["peak_memory_mb"] = peak_memory_mb()
    else:
        _write_outputs(output, mesh, report, cfg, timer, precision)
    return ReconResult(mesh=mesh, grid=grid, report=report, normals=normals)


def _write_outputs(output: Path, mesh: Mesh, report: dict[str, Any], cfg: PipelineConfig, timer: _Timer,
                   precision: str) -> None:
    """Write the mesh and its report as one set (:func:`recon.io._atomic.atomic_file_set`): an
    interrupt leaves the previous pair or the new one, never a mesh without its report."""
    from recon.errors import ReconIOError
    from recon.io._atomic import atomic_file_set, pause_for_tests
    from recon.io.mesh import write_mesh

    targets = output_files(output, cfg)
    pause_for_tests("before-write")
    with atomic_file_set(targets) as tmps:
        with timer.stage("write"):
            try:
                write_mesh(tmps[0], mesh, precision=precision)
            except ReconIOError as exc:  # name the file the user asked for, not our temporary
                raise ReconIOError(str(exc).replace(str(tmps[0]), str(output))) from None
        report["mesh"]["path"] = str(output)
        if cfg.output.write_report:
            report["report_path"] = str(targets[1])
        report["timings"] = {**timer.timings, "total": timer.total()}
        report["peak_memory_mb"] = peak_memory_mb()
        if cfg.output.write_report:
            tmps[1].write_text(to_json(report), encoding="utf-8")


FLOAT32_VOXEL_SHARE = 1e-3
"""float32 positions are written only while their rounding step stays below this share of the voxel."""


def _written_precision(asked: str, mesh: Mesh, h: float) -> tuple[str, str | None]:
    """``(precision, why)``: ``asked``, or float64 where float32 would round the positions by more
    than a thousandth of a voxel (georeferenced coordinates: at 5e6, float32 steps are 0.5) or give
    a face zero area; ``why`` says which (None when ``asked`` stands)."""
    if asked != "float32" or mesh.n_vertices == 0:
        return asked, None
    top = float(np.abs(mesh.vertices).max())
    if float(np.spacing(np.float32(top))) > FLOAT32_VOXEL_SHARE * h:
        return "float64", (f"float32 steps at coordinates up to {top:.6g} exceed {FLOAT32_VOXEL_SHARE:g} of "
                           f"the voxel ({h:.3g})")
    from recon.io.mesh import float32_positions

    # rounding must not collapse a face (the file would then fail the check the report passed)
    if float32_positions(mesh.vertices, mesh.faces) is None:
        return "float64", "float32 rounding would give faces zero area"
    return asked, None


def _unwritten_note(output: Path, mesh: Mesh) -> list[str]:
    """The note (or none) that the output's format cannot hold some of the mesh's vertex attributes."""
    from recon.io.mesh import unwritable_attributes

    lost = unwritable_attributes(output, mesh)
    if not lost:
        return []
    kind = output.suffix.lower()[1:].upper()
    what = {"STL": "vertex attributes", "OBJ": "per-vertex scalars", "OFF": "per-vertex scalars"}[kind]
    return [f"{', '.join(lost)} not written: {kind} cannot hold {what}; write .ply to keep them"]


def _dropped(clean_info: dict[str, Any]) -> int:
    return int(sum(int(clean_info.get(k, 0))
                   for k in ("non_finite", "duplicates", "far_outliers", "voxel_merged", "outliers")))


MIXTURE_MIN_VOXELS = 8
"""A part of the cloud smaller than this many voxels across is noted as lost in a mixture of scales."""


def _scale_notes(clean_info: dict[str, Any], cfg: PipelineConfig, points: np.ndarray, parts,
                 h: float) -> list[str]:
    """Notes on far outliers dropped and on parts of the cloud too small for the grid.

    The cloud's parts (:func:`cloud_parts`): one whose bounding box spans fewer than
    ``MIXTURE_MIN_VOXELS`` voxels beside a larger part is a mixture of scales: the grid, sized
    for the whole, cannot resolve it.
    """
    notes = []
    far = clean_info.get("far_outlier_info") or {}
    factor = cfg.clean.far_outlier_factor
    if clean_info.get("far_outliers"):
        notes.append(
            f"cleaning dropped {clean_info['far_outliers']} far outlier point(s): farther than {factor:g} times "
            f"the diagonal ({far['core_diagonal']:.3g}) of the cloud's 1-99% box from that box (the farthest at "
            f"{far['farthest']:.3g}); set clean.far_outlier_factor: null to keep them"
        )
    elif far.get("mixture"):
        notes.append(
            f"mixture of scales: {far['far']} points lie farther than {factor:g} times the diagonal "
            f"({far['core_diagonal']:.3g}) of the cloud's 1-99% box from that box (up to {far['farthest']:.3g}); too "
            "many to be stray outliers, so they were kept, and the grid spans them all"
        )
    sizes, spans = parts
    if len(spans) < 2:
        return notes
    small = spans < MIXTURE_MIN_VOXELS * h
    if small.any():
        i = int(np.argmin(spans))
        whole = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
        notes.append(
            f"mixture of scales: the cloud has {len(spans)} separate parts and {int(small.sum())} of them span fewer "
            f"than {MIXTURE_MIN_VOXELS} voxels (the smallest: {int(sizes[i])} points across {spans[i]:.3g}, "
            f"with voxels of {h:.3g} sized for the whole cloud, {whole:.3g} across), so the mesh loses them or "
            "keeps a blob of them; reconstruct the parts separately or use a finer grid"
        )
    return notes


def cloud_parts(points: np.ndarray, neighbors=None, *, morton=None,
                components=None) -> tuple[np.ndarray, np.ndarray]:
    """The cloud's separate parts: ``(sizes, spans)`` of the connected components of its kNN graph
    (``neighbors``, e.g. the normals' own; else an 8-NN search) that hold at least 1 % of the
    points and 20, in the order of their first point; spans are their bounding-box diagonals.
    ``morton``: the same graph as ``(order, sorted_neighbors)`` (``estimate_normals(...,
    return_morton=True)``), walked in that order instead (the same parts, faster); ``components``,
    that graph's ``(count, labels)`` in that order as the orientation's propagation found them
    (``prepare_normals(return_components=True)``), not walked again.  Fewer than 40 points: no parts."""
    n = len(points)
    if n < 40:
        return np.zeros(0, np.int64), np.zeros(0)
    from recon._unionfind import component_boxes, label_knn_components, renumber_by_first
    from recon.normals.estimate import knn

    if morton is not None:
        order, sorted_nb = morton
        if components is not None:
            n_parts, sorted_label = components
        else:
            n_parts, sorted_label = label_knn_components(np.ascontiguousarray(sorted_nb))
        label = renumber_by_first(sorted_label, np.asarray(order, dtype=np.int64), n_parts)
    else:
        nb = np.asarray(neighbors) if neighbors is not None else knn(points, min(8, n - 1))
        n_parts, label = label_knn_components(np.ascontiguousarray(nb))
    sizes = np.bincount(label, minlength=n_parts)
    big = np.flatnonzero(sizes >= max(20, 0.01 * n))
    if n_parts < 2 or len(big) < 2:
        return sizes[big], np.zeros(len(big))
    slot = np.full(n_parts, -1, np.int64)
    slot[big] = np.arange(len(big))
    lo, hi = component_boxes(np.ascontiguousarray(points, dtype=np.float64), label, slot, len(big))
    return sizes[big], np.linalg.norm(hi - lo, axis=1)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        obj = float(obj)
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def to_json(report: dict[str, Any]) -> str:
    """The report as JSON text (numpy scalars converted, non-finite floats as null)."""
    import json

    return json.dumps(_jsonable(report), indent=2, sort_keys=False) + "\n"
