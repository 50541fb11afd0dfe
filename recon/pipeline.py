"""The main job: points in, a checked mesh and its report out.

:func:`reconstruct` chains the stages, each of which is also a public function::

    read_points -> clean_points -> estimate_normals -> orient_normals
      -> sample_sdf -> marching_cubes (+ scikit-image cross-check) -> trim_unsupported
      -> analyze_mesh -> write_mesh

and assembles the run report (a JSON-ready dict whose keys are documented in
the README, section "The run report").
"""

from __future__ import annotations

import math
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from recon import __version__
from recon.config import PipelineConfig
from recon.errors import InvalidInputError
from recon.mesh.mesh import Mesh

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off")
SKIMAGE_SLAB = 32  # cells along axis 0 per scikit-image call in the self-check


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
                timer.timings[name] = round(timer.timings.get(name, 0.0) + time.perf_counter() - self_inner.t, 6)
                return False

        return _Stage()

    def total(self) -> float:
        return round(time.perf_counter() - self._t0, 6)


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
    return output


def report_path_for(mesh_path: str | Path) -> Path:
    """``out/scan.ply`` -> ``out/scan.report.json``."""
    mesh_path = Path(mesh_path)
    return mesh_path.with_name(mesh_path.stem + ".report.json")


def prepare_normals(cloud, cfg: PipelineConfig, *, return_neighbors: bool = False):
    """Estimate (or keep) and orient the normals of a cleaned cloud, per ``cfg.normals``.

    Returns ``(normals, info)``, and with ``return_neighbors`` also the kNN of the points
    (``knn(points, normals.k)``) when the estimation computed it, else None.
    """
    from recon.normals.estimate import complete_normals, estimate_normals
    from recon.normals.orient import check_outward, orient_normals

    ncfg = cfg.normals
    points = cloud.points
    info: dict[str, Any] = {"k": ncfg.k}
    given = cloud.normals is not None and not ncfg.reestimate
    neighbors = None
    if given:
        normals, n_fixed, neighbors = complete_normals(points, cloud.normals, k=ncfg.k, return_neighbors=True)
        info.update(source="file", reestimated=int(n_fixed))
    else:
        normals, neighbors = estimate_normals(points, k=ncfg.k, return_neighbors=True)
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
        return (normals, info, neighbors) if return_neighbors else (normals, info)
    if mode == "viewpoint":
        normals, oinfo = orient_normals(
            points, normals, k=ncfg.k, viewpoints=cloud.viewpoints, view_directions=cloud.view_directions,
            neighbors=neighbors,
        )
    else:
        normals, oinfo = orient_normals(points, normals, k=ncfg.k, neighbors=neighbors)
    info.update(oinfo)
    return (normals, info, neighbors) if return_neighbors else (normals, info)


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
    g = (np.asarray(vertices, dtype=np.float64) - np.asarray(origin, dtype=np.float64)) / h
    r = np.rint(g)
    on = np.abs(g - r) < 1e-3
    ok = on.sum(axis=1) == 2
    axis = np.argmin(on, axis=1)
    low = np.where(on, r, np.floor(g)).astype(np.int64)
    _, ny, nz = shape
    key = ((low[:, 0] * ny + low[:, 1]) * nz + low[:, 2]) * 3 + axis
    return np.where(ok, key, -1)


def _vertex_to_mesh_max(points: np.ndarray, point_keys: np.ndarray, mesh: Mesh, mesh_keys: np.ndarray,
                        tol: float, longest_edge: float) -> float:
    """Largest distance from ``points`` to ``mesh``'s triangles, exact to within ``tol`` (an upper bound).

    A point's distance to the triangles is at most its distance to any vertex of the mesh; the two
    extractions share almost every vertex (the same grid edge, :func:`grid_edge_keys`), and where
    that shared vertex lies within ``tol`` its distance stands in for the exact one.  The rest (a
    vertex scikit-image adds inside an ambiguous cell, any disagreement) are measured exactly.
    """
    from scipy.spatial import cKDTree

    from recon.mesh.distance import local_distance

    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return 0.0
    mv = np.asarray(mesh.vertices, dtype=np.float64)
    order = np.argsort(mesh_keys, kind="stable")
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
    tree = cKDTree(mv)
    d_vertex = tree.query(points[far], workers=-1)[0]
    return max(near_max, float(local_distance(points[far], mesh, d_vertex, tree=tree,
                                              longest_edge=longest_edge).max()))


def compare_with_skimage(grid, mesh: Mesh) -> dict[str, Any]:
    """Extract the same grid with scikit-image (Lewiner) and compare: Hausdorff distance and area.

    The Hausdorff distance is taken from each mesh's vertices to the other mesh's triangles
    (an upper bound, exact to 1e-4 voxel).

    Cells with an undefined (NaN) corner are excluded from both extractions.
    """
    from skimage.measure import marching_cubes as sk_marching_cubes

    from recon.mesh.stats import surface_area

    values = grid.values
    h = float(grid.voxel_size)
    # Slabs of cells along axis 0 (each with its closing layer of grid points), so the filled copy
    # scikit-image needs is a slab, not the grid; the cells partition, so areas add up exactly, and
    # vertices on slab faces repeat, which no distance minds.
    verts, faces, n_verts = [], [], 0
    for x0 in range(0, values.shape[0] - 1, SKIMAGE_SLAB):
        sub = values[x0:min(x0 + SKIMAGE_SLAB, values.shape[0] - 1) + 1]
        f = np.isfinite(sub)
        # scikit-image consults its mask once per cell, at the cell's far corner (i+1, j+1, k+1)
        # (established by experiment: a mask there reproduces our exclusion of every cell with a
        # NaN corner; at the near corner it drops or adds whole layers).  So hand it the per-cell
        # verdict "all 8 corners finite", shifted by one along each axis.
        cell_ok = np.zeros_like(f)
        ok = cell_ok[1:, 1:, 1:]
        np.copyto(ok, f[:-1, :-1, :-1])
        for a, b, c in ((1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1), (1, 1, 1)):
            ok &= f[a:f.shape[0] - 1 + a, b:f.shape[1] - 1 + b, c:f.shape[2] - 1 + c]
        if not ok.any():
            continue
        filled = np.where(f, sub, np.float32(0)).astype(np.float32, copy=False)
        try:
            v, tri, _, _ = sk_marching_cubes(
                filled, 0.0, spacing=(h, h, h), mask=cell_ok, method="lewiner", allow_degenerate=True
            )
        except (ValueError, RuntimeError):
            continue  # no crossing in this slab: scikit-image refuses a level outside its values
        v[:, 0] += np.float32(x0 * h)
        verts.append(v)
        faces.append(tri + n_verts)
        n_verts += len(v)
    sk_verts = np.concatenate(verts) if verts else np.zeros((0, 3), np.float32)
    sk_faces = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    sk_verts = sk_verts + np.asarray(grid.origin)[None, :]
    theirs = Mesh(sk_verts, sk_faces)
    # vertices of each to the other's triangles: Lewiner may add a vertex inside an ambiguous
    # cell, which lies on our surface but is no vertex of ours
    keys_ours = grid_edge_keys(mesh.vertices, grid.origin, h, values.shape)
    keys_sk = grid_edge_keys(sk_verts, grid.origin, h, values.shape)
    # both meshes keep every triangle inside one cell: no edge is longer than its diagonal
    diagonal = math.sqrt(3.0) * h * (1 + 1e-6)
    hausdorff = max(_vertex_to_mesh_max(mesh.vertices, keys_ours, theirs, keys_sk, 1e-4 * h, diagonal),
                    _vertex_to_mesh_max(sk_verts, keys_sk, mesh, keys_ours, 1e-4 * h, diagonal))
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

    Returns
    -------
    ReconResult
        ``.mesh``, ``.grid`` (the sampled :class:`~recon.sdf.grid.SDFGrid`) and ``.report``.
    """
    from recon.extract.marching_cubes import marching_cubes
    from recon.io.points import PointCloud, clean_points, read_points
    from recon.sdf.grid import sample_sdf

    cfg = config or PipelineConfig()
    if output is not None:
        output = check_output_path(output)
    timer = _Timer()

    with timer.stage("read"):
        cloud = source if isinstance(source, PointCloud) else read_points(source)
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
        )
    if cloud.n_points < 4:
        raise InvalidInputError(f"{cloud.source}: only {cloud.n_points} usable points after cleaning; need at least 4")

    with timer.stage("normals"):
        normals, normals_info, neighbors = prepare_normals(cloud, cfg, return_neighbors=True)

    g = cfg.grid
    s = cfg.sdf
    max_memory = default_memory_limit() if g.max_memory_gb is None else g.max_memory_gb * 2**30
    octree = g.kind == "octree"
    if octree and s.close_holes:
        raise InvalidInputError("sdf.close_holes is not available with grid.kind 'octree' yet; use the regular grid")
    if octree and g.voxel_size is not None:
        raise InvalidInputError("grid.voxel_size cannot be used with grid.kind 'octree'; give grid.depth")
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
                max_memory=max_memory,
            )

    with timer.stage("extract"):
        h = float(grid.voxel_size)
        if octree:
            from recon.extract.octree import marching_cubes_octree

            mesh = marching_cubes_octree(grid)
        else:
            mesh = marching_cubes(grid.values, 0.0, spacing=(h, h, h), origin=grid.origin)

    validation: dict[str, Any] = {}
    with timer.stage("validate"):
        # scikit-image sees the same grid: compare before trimming changes the mesh
        if cfg.validation.compare_skimage and not octree:
            validation = compare_with_skimage(grid, mesh)
        elif cfg.validation.compare_skimage:
            validation = {"skipped": "the octree has no dense volume for scikit-image; its mesh equals the "
                                     "regular grid's at resolution 2**depth (tests/sdf/test_octree.py)"}

    trim_info: dict[str, Any] = {"enabled": cfg.trim.enabled, "faces_removed": 0, "faces_clipped": 0,
                                 "vertices_split": 0, "fragments_removed": 0, "fragment_faces_removed": 0}
    if cfg.trim.enabled:
        from recon.mesh.trim import trim_unsupported

        with timer.stage("trim"):
            spacing = float(grid.info.get("spacing", h))
            mesh, info = trim_unsupported(mesh, cloud.points, cfg.trim.radius * spacing,
                                          min_fragment_area=cfg.trim.min_fragment_area * spacing**2)
            trim_info.update(info)

    topology: dict[str, Any] | None = None
    with timer.stage("validate"):
        if cfg.validation.topology:
            from recon.mesh.topology import analyze_mesh

            topology = analyze_mesh(mesh)

    notes: list[str] = []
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
    if not grid.info.get("seal_faithful", True):
        notes.append(
            f"close_holes: the holes are wider than the seal can follow (a morphological closing of "
            f"{grid.info['seal_radius_voxels']} voxels leaves {grid.info['seal_contradiction']:.1%} of the data's rim on "
            "the other side of its lid): the mesh is closed, but the lid is a guess there and may add spurious "
            "pieces along the data (see topology.components and genus)"
        )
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
        "grid": {
            "kind": cfg.grid.kind,
            "resolution": int(2**grid.depth if octree else grid.resolution),
            "shape": [int(n) for n in (grid.shape if octree else grid.values.shape)],
            "voxel_size": float(grid.voxel_size),
            "origin": [float(x) for x in grid.origin],
            "points_evaluated": int(grid.info.get("points_evaluated", -1)),
            **{k: v for k, v in grid.info.items() if k != "points_evaluated"},
        },
        "mesh": {"vertices": mesh.n_vertices, "faces": mesh.n_faces, "path": None, "trim": trim_info},
        "topology": topology,
        "validation": validation,
        "notes": notes,
        "config": cfg.to_dict(),
    }

    if output is not None:
        from recon.io._atomic import atomic_write_text
        from recon.io.mesh import write_mesh

        with timer.stage("write"):
            write_mesh(output, mesh)
        report["mesh"]["path"] = str(output)
        if cfg.output.write_report:
            report["report_path"] = str(report_path_for(output))
    report["timings"] = {**timer.timings, "total": timer.total()}
    report["peak_memory_mb"] = peak_memory_mb()
    if output is not None and cfg.output.write_report:
        atomic_write_text(report["report_path"], to_json(report))
    return ReconResult(mesh=mesh, grid=grid, report=report, normals=normals)


def _dropped(clean_info: dict[str, Any]) -> int:
    return int(sum(int(clean_info.get(k, 0)) for k in ("non_finite", "duplicates", "voxel_merged", "outliers")))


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
