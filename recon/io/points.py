"""Point clouds in: readers for real scans, multi-scan alignment, and cleaning.

``read_points(path)`` picks a reader by extension (or ``format=``) and returns a `PointCloud`.
Readers, and why each is what it is:

- PLY (ascii LF/CRLF, binary both endians; meshes read as their vertices) and PCD (ascii, binary,
  binary_compressed LZF, organized with NaN holes, VIEWPOINT): our own (`_ply`, `_pcd`), because
  Open3D returns an empty cloud on failure, drops the PCD viewpoint and PLY doubles.
- ``.conf`` (scanalyze multi-scan alignment): `_conf` documents the pose convention.
- LAS/LAZ: laspy; coordinates as scaled by the header's scale and offset.
- XYZ / XYZN / PTS / TXT / CSV: whitespace or comma separated columns (see `_read_text`).
- NPY (N, 3|6|9) and NPZ (``points`` [, ``normals``, ``colors``]).
- OBJ / OFF / STL: Open3D's mesh reader, vertices only; an empty result is raised, not returned.

Every reader drops non-finite points (``info["non_finite_dropped"]``) and refuses to return an
empty cloud.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from recon.errors import InvalidInputError, ReconIOError

# extension -> format name; one table, used by read_points and its error message
FORMATS = {
    ".ply": "ply", ".pcd": "pcd", ".conf": "conf",
    ".xyz": "xyz", ".xyzn": "xyzn", ".pts": "pts", ".txt": "txt", ".csv": "csv",
    ".las": "las", ".laz": "las", ".npy": "npy", ".npz": "npz",
    ".obj": "mesh", ".off": "mesh", ".stl": "mesh",
}


@dataclass
class PointCloud:
    """Points and their per-point attributes; every array has one row per point.

    Attributes
    ----------
    points : (N, 3) float64
    normals : (N, 3) float64 or None
        As stored in the file (not necessarily unit, may contain zero rows).
    colors : (N, 3) float64 in 0..1, or None
    viewpoints : (N, 3) float64 or None
        Sensor *position* each point was seen from (PCD VIEWPOINT).
    view_directions : (N, 3) float64 or None
        Unit vector from the surface toward the sensor, for scanners whose viewpoint is a
        direction (the Cyberware scans of a ``.conf``).
    scan_index : (N,) int32 or None
        Which scan of a multi-scan input each point came from.
    source : str
        The file read ("" when built in memory).
    info : dict
        ``format``, ``points_read``, ``non_finite_dropped`` and reader specifics.
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    viewpoints: np.ndarray | None = None
    view_directions: np.ndarray | None = None
    scan_index: np.ndarray | None = None
    source: str = ""
    info: dict = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])


_PER_POINT = ("points", "normals", "colors", "viewpoints", "view_directions", "scan_index")


def _take(cloud: PointCloud, idx) -> PointCloud:
    """The cloud restricted to ``idx`` (bool mask or index array), every attribute following."""
    kw = {a: (None if getattr(cloud, a) is None else getattr(cloud, a)[idx]) for a in _PER_POINT}
    return replace(cloud, **kw, info=dict(cloud.info))


def _check_attr(name, a, n, path, width=3):
    if a is None:
        return None
    a = np.ascontiguousarray(a, dtype=np.float64)  # also materialises broadcast views
    if a.shape != (n, width):
        raise InvalidInputError(f"{path}: {name} must be ({n}, {width}), got {a.shape}")
    return a


def _finish(path, points, *, normals=None, colors=None, viewpoints=None, view_directions=None,
            scan_index=None, info=None) -> PointCloud:
    """Validate shapes, drop non-finite points, refuse an empty cloud."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InvalidInputError(f"{path}: points must be (N, 3), got {pts.shape}")
    n = pts.shape[0]
    info = dict(info or {})
    info["points_read"] = n
    if n == 0:
        raise InvalidInputError(f"{path}: the file holds no points")
    cloud = PointCloud(
        points=np.ascontiguousarray(pts),
        normals=_check_attr("normals", normals, n, path),
        colors=_check_attr("colors", colors, n, path),
        viewpoints=_check_attr("viewpoints", viewpoints, n, path),
        view_directions=_check_attr("view_directions", view_directions, n, path),
        scan_index=None if scan_index is None else np.asarray(scan_index, dtype=np.int32),
        source=str(path),
        info=info,
    )
    finite = np.isfinite(pts).all(axis=1)
    dropped = int(n - finite.sum())
    cloud.info["non_finite_dropped"] = dropped
    if dropped == n:
        raise InvalidInputError(f"{path}: all {n} points are NaN or infinite")
    if dropped:
        cloud = _take(cloud, finite)
    return cloud


def _colors_from_columns(cols: dict) -> np.ndarray | None:
    for names in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(c in cols for c in names):
            c = np.stack([cols[k] for k in names], axis=1)
            kind = cols[names[0]].dtype.kind
            if kind in "ui":
                return c.astype(np.float64) / float(np.iinfo(cols[names[0]].dtype).max)
            return c.astype(np.float64)
    return None


def _normals_from_columns(cols: dict) -> np.ndarray | None:
    for names in (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z")):
        if all(c in cols for c in names):
            return np.stack([cols[k] for k in names], axis=1).astype(np.float64)
    return None


def _read_ply(path: str) -> PointCloud:
    from recon.io._ply import read_ply_vertices

    cols, info = read_ply_vertices(path)
    pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    return _finish(path, pts, normals=_normals_from_columns(cols), colors=_colors_from_columns(cols), info=info)


def _read_pcd(path: str) -> PointCloud:
    from recon.io._pcd import read_pcd, unpack_rgb

    cols, info = read_pcd(path)
    pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    colors = _colors_from_columns(cols)
    for packed in ("rgb", "rgba"):
        if colors is None and packed in cols:
            colors = unpack_rgb(cols[packed])
    vp = np.broadcast_to(np.asarray(info["viewpoint"][:3], dtype=np.float64), pts.shape)
    return _finish(path, pts, normals=_normals_from_columns(cols), colors=colors, viewpoints=vp, info=info)


def _read_conf(path: str) -> PointCloud:
    from recon.io._conf import parse_conf

    scans = parse_conf(path)
    parts, dirs, index, names = [], [], [], []
    for i, (scan, rot, t) in enumerate(scans):
        if scan.suffix.lower() == ".conf":
            raise InvalidInputError(f"{path}: scan {scan} is itself a .conf file")
        sub = read_points(scan)
        parts.append(sub.points @ rot.T + t)
        dirs.append(np.broadcast_to(rot @ np.array([0.0, 0.0, 1.0]), sub.points.shape))
        index.append(np.full(sub.n_points, i, np.int32))
        names.append(str(scan))
    info = {"format": "conf", "scans": names, "scan_points": [len(p) for p in parts]}
    return _finish(path, np.concatenate(parts), view_directions=np.concatenate(dirs),
                   scan_index=np.concatenate(index), info=info)


# text column layouts: number of columns -> (normals slice, colors slice) by format
def _read_text(path: str, fmt: str) -> PointCloud:
    with open(path, "rb") as fh:
        raw = fh.read()
    lines = [ln for ln in raw.splitlines() if ln.strip() and not ln.lstrip().startswith((b"#", b"//"))]
    if not lines:
        raise InvalidInputError(f"{path}: empty file (no data lines)")
    names = None
    first = lines[0].replace(b",", b" ").split()
    if fmt == "pts" and len(first) == 1:
        lines = lines[1:]  # Leica PTS: the first line is the point count
        if not lines:
            raise InvalidInputError(f"{path}: PTS file has a count line but no points")
    else:
        try:
            [float(t) for t in first]
        except ValueError:
            names = [t.decode("latin-1").strip().lower() for t in first]
            lines = lines[1:]
            if not lines:
                raise InvalidInputError(f"{path}: header line only, no points") from None
    tokens = b" ".join(lines).replace(b",", b" ").split()
    m = len(lines[0].replace(b",", b" ").split())
    if len(tokens) != m * len(lines):
        for i, ln in enumerate(lines):
            if len(ln.replace(b",", b" ").split()) != m:
                raise InvalidInputError(f"{path}: data line {i + 1}: expected {m} columns like line 1, got "
                                        f"{len(ln.replace(b',', b' ').split())}")
    try:
        table = np.array(tokens, dtype=np.float64).reshape(len(lines), m)
    except ValueError as exc:
        raise InvalidInputError(f"{path}: non-numeric value ({exc})") from None
    info = {"format": fmt, "columns": m}
    if names is not None:
        if len(names) != m:
            raise InvalidInputError(f"{path}: header names {len(names)} columns, data has {m}")
        cols = {n: table[:, j] for j, n in enumerate(names)}
        if not all(c in cols for c in "xyz"):
            raise InvalidInputError(f"{path}: header {names} lacks x, y, z columns")
        colors = _colors_from_columns(cols)
        if colors is not None and colors.max(initial=0) > 1.0:
            colors = colors / 255.0
        return _finish(path, np.stack([cols["x"], cols["y"], cols["z"]], axis=1),
                       normals=_normals_from_columns(cols), colors=colors, info=info)
    if m < 3:
        raise InvalidInputError(f"{path}: expected at least 3 columns (x y z), got {m}")
    normals = colors = None
    if fmt == "xyzn":
        if m < 6:
            raise InvalidInputError(f"{path}: XYZN needs 6 columns (x y z nx ny nz), got {m}")
        normals = table[:, 3:6]
    elif fmt == "pts" and m in (7, 8):
        colors = table[:, 4:7] / 255.0  # x y z intensity r g b
    elif m == 6 or m == 9:
        extra = table[:, 3:6]
        if m == 9 or np.allclose(np.linalg.norm(extra, axis=1), 1.0, atol=1e-3):
            normals = extra  # x y z nx ny nz [r g b]
            if m == 9:
                colors = table[:, 6:9]
        else:
            colors = extra
        if colors is not None and colors.max(initial=0) > 1.0:
            colors = colors / 255.0
    elif m not in (3, 4, 7):
        raise InvalidInputError(
            f"{path}: {m} columns: expected 3 (xyz), 4 (xyz i), 6 (xyz + normals or rgb), "
            f"7 (xyz i rgb) or 9 (xyz normals rgb), or a header line naming them"
        )
    return _finish(path, table[:, :3], normals=normals, colors=colors, info=info)


def _read_las(path: str) -> PointCloud:
    import laspy

    try:
        las = laspy.read(path)
    except Exception as exc:  # laspy raises its own LaspyException and plain errors
        raise ReconIOError(f"{path}: cannot read LAS/LAZ ({exc})") from exc
    pts = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    info = {"format": "las", "version": str(las.header.version),
            "point_format": las.header.point_format.id,
            "scale": las.header.scales.tolist(), "offset": las.header.offsets.tolist(),
            "units": _las_units(las)}
    colors = None
    if "red" in set(las.point_format.dimension_names):
        rgb = np.stack([las.red, las.green, las.blue], axis=1).astype(np.float64)
        colors = rgb / (65535.0 if rgb.max(initial=0) > 255 else 255.0)
    return _finish(path, pts, colors=colors, info=info)


def _las_units(las) -> str | None:
    """Linear units the file states (GeoTIFF ProjLinearUnitsGeoKey), or None when it says nothing."""
    try:
        crs = las.header.parse_crs()
    except Exception:
        crs = None
    if crs is not None:
        try:
            return crs.axis_info[0].unit_name
        except Exception:
            pass
    for vlr in las.header.vlrs:
        keys = getattr(vlr, "geo_keys", None)
        for key in keys or ():
            if getattr(key, "id", None) == 3076:
                return {9001: "metre", 9002: "foot", 9003: "US survey foot"}.get(key.value_offset, str(key.value_offset))
    return None


def _read_npy(path: str, fmt: str) -> PointCloud:
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise ReconIOError(f"{path}: cannot read {fmt.upper()} ({exc})") from exc
    if fmt == "npz":
        with data:
            if "points" not in data:
                raise InvalidInputError(f"{path}: NPZ needs a 'points' array, has {list(data.keys())}")
            arrays = {k: data[k] for k in ("points", "normals", "colors") if k in data}
        return _finish(path, arrays["points"], normals=arrays.get("normals"), colors=arrays.get("colors"),
                       info={"format": "npz"})
    if data.ndim != 2 or data.shape[1] not in (3, 6, 9):
        raise InvalidInputError(f"{path}: NPY array must be (N, 3), (N, 6) or (N, 9), got {data.shape}")
    return _finish(path, data[:, :3], normals=data[:, 3:6] if data.shape[1] >= 6 else None,
                   colors=data[:, 6:9] if data.shape[1] == 9 else None, info={"format": "npy"})


def _read_mesh_vertices(path: str) -> PointCloud:
    import open3d as o3d

    if os.path.getsize(path) == 0:
        raise InvalidInputError(f"{path}: empty file")
    mesh = o3d.io.read_triangle_mesh(path, enable_post_processing=False, print_progress=False)
    v = np.asarray(mesh.vertices)
    if v.shape[0] == 0:
        raise InvalidInputError(f"{path}: no vertices read (Open3D's mesh reader found none: corrupt or empty)")
    normals = np.asarray(mesh.vertex_normals) if mesh.has_vertex_normals() else None
    colors = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None
    info = {"format": Path(path).suffix.lower().lstrip("."), "faces": len(mesh.triangles)}
    return _finish(path, v, normals=normals, colors=colors, info=info)


def read_points(path: str | os.PathLike, *, format: str | None = None) -> PointCloud:
    """Read a point cloud (or a mesh's vertices, or an aligned multi-scan ``.conf``).

    Parameters
    ----------
    path : str or PathLike
    format : str, optional
        One of the values of `FORMATS` (``"ply"``, ``"pcd"``, ``"conf"``, ``"xyz"``, ``"xyzn"``,
        ``"pts"``, ``"txt"``, ``"csv"``, ``"las"``, ``"npy"``, ``"npz"``, ``"mesh"``); default: from
        the extension, case-insensitive.

    Returns
    -------
    PointCloud
        Non-finite points already dropped (``info["non_finite_dropped"]``); never empty.

    Raises
    ------
    ReconIOError
        Missing, unreadable, truncated file or unknown format.
    InvalidInputError
        Content wrong: no points, wrong column count, bad header.
    """
    path = str(path)
    if not os.path.exists(path):
        raise ReconIOError(f"{path}: no such file")
    if os.path.isdir(path):
        raise ReconIOError(f"{path}: is a directory, not a point-cloud file")
    if format is None:
        ext = Path(path).suffix.lower()
        if ext not in FORMATS:
            raise ReconIOError(f"{path}: unknown point-cloud extension {ext!r}; expected one of {sorted(FORMATS)}")
        format = FORMATS[ext]
    elif format not in set(FORMATS.values()):
        raise ReconIOError(f"{path}: unknown format {format!r}; expected one of {sorted(set(FORMATS.values()))}")
    try:
        if os.path.getsize(path) == 0:
            raise InvalidInputError(f"{path}: empty file")
        if format == "ply":
            return _read_ply(path)
        if format == "pcd":
            return _read_pcd(path)
        if format == "conf":
            return _read_conf(path)
        if format in ("xyz", "xyzn", "pts", "txt", "csv"):
            return _read_text(path, format)
        if format == "las":
            return _read_las(path)
        if format in ("npy", "npz"):
            return _read_npy(path, format)
        return _read_mesh_vertices(path)
    except PermissionError as exc:
        raise ReconIOError(f"{path}: cannot read ({exc.strerror})") from exc


FAR_OUTLIER_FACTOR = 20.0
"""Default of ``clean_points(far_outlier_factor=)``: how many core diagonals away a point is far."""
FAR_OUTLIER_TRIM = 0.01
"""Share of the points cut from each end of each axis for the core box, and the most removed as far."""
_FAR_OUTLIER_MIN_POINTS = 20


def far_outliers(points: np.ndarray, factor: float = FAR_OUTLIER_FACTOR) -> tuple[np.ndarray, dict]:
    """Points far from the bulk of the cloud: ``(mask, info)``.

    The *core box* spans, per axis, the points between the ``FAR_OUTLIER_TRIM`` (1 %) lowest and
    highest coordinates (order statistics: a few stray points cannot move it).  A point is far
    when its distance to the core box exceeds ``factor`` times the box's diagonal: it would
    stretch the grid to more than ``2 * factor + 1`` times the data's size, leaving the data a
    few cells.  Such points are reported as far only while they are at most ``FAR_OUTLIER_TRIM``
    of the cloud (stray points, not a part of the data); more of them is a mixture of scales:
    the mask is then all false and ``info["mixture"]`` true.  Clouds of fewer than 20 points are
    never split.

    Returns
    -------
    mask : (N,) bool
    info : dict
        ``far`` (points beyond), ``removed`` (= far unless a mixture), ``mixture``,
        ``core_diagonal``, ``farthest`` (largest distance to the core box).
    """
    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    info = {"far": 0, "removed": 0, "mixture": False, "core_diagonal": None, "farthest": 0.0}
    mask = np.zeros(n, dtype=bool)
    if n < _FAR_OUTLIER_MIN_POINTS:
        return mask, info
    m = max(1, int(np.ceil(FAR_OUTLIER_TRIM * n)))
    part = np.partition(pts, (m, n - 1 - m), axis=0)
    lo, hi = part[m], part[n - 1 - m]
    diagonal = float(np.linalg.norm(hi - lo))
    info["core_diagonal"] = diagonal
    with np.errstate(over="ignore", invalid="ignore"):
        dist = np.linalg.norm(np.maximum(lo - pts, 0.0) + np.maximum(pts - hi, 0.0), axis=1)
    info["farthest"] = float(dist.max())
    if diagonal == 0.0:  # the core is one point: anything elsewhere is far
        far = dist > 0.0
    else:
        far = dist > float(factor) * diagonal
    info["far"] = int(far.sum())
    if info["far"] > m:
        info["mixture"] = True
        return mask, info
    info["removed"] = info["far"]
    return far, info


def clean_points(cloud: PointCloud, *, voxel_size: float | None = None, outlier_k: int | None = None,
                 outlier_std_ratio: float = 2.0, merge_duplicates: bool = True,
                 far_outlier_factor: float | None = FAR_OUTLIER_FACTOR) -> tuple[PointCloud, dict]:
    """Drop non-finite points, merge exact duplicates, drop far outliers, optionally voxel-downsample
    and remove statistical outliers.

    Parameters
    ----------
    cloud : PointCloud
    voxel_size : float, optional
        Replace the points of each cubic voxel (grid anchored at the origin) by their centroid;
        colours, viewpoints and view directions averaged, normals summed and renormalised, the
        scan index of the voxel's first point kept.  Voxels come out in lexicographic order.
    outlier_k : int, optional
        Statistical outlier removal: drop points whose mean distance to their ``outlier_k``
        nearest neighbours exceeds the mean of that figure by ``outlier_std_ratio`` standard
        deviations.
    outlier_std_ratio : float, default: 2.0
    merge_duplicates : bool, default: True
        Keep the first of each set of exactly equal points (with its attributes).
    far_outlier_factor : float or None, default: 20
        Drop the points farther from the cloud's core box than this many times its diagonal
        (:func:`far_outliers`: a stray point at 1e6 beside a unit object), when they are at most
        1 % of the cloud; more such points are a mixture of scales, kept, and flagged in
        ``far_outlier_info["mixture"]``.  None: off.

    Returns
    -------
    cloud : PointCloud
    info : dict
        ``non_finite``, ``duplicates``, ``far_outliers``, ``voxel_merged``, ``outliers`` (counts
        removed), ``n_points``, and ``far_outlier_info`` (:func:`far_outliers`' figures; None when off).
    """
    info = {"non_finite": 0, "duplicates": 0, "far_outliers": 0, "voxel_merged": 0, "outliers": 0}
    pts = np.asarray(cloud.points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InvalidInputError(f"clean_points: points must be (N, 3), got {pts.shape}")
    finite = np.isfinite(pts).all(axis=1)
    info["non_finite"] = int((~finite).sum())
    if not finite.any():
        raise InvalidInputError(f"clean_points: all {len(pts)} points of {cloud.source or 'the cloud'} are non-finite")
    out = _take(cloud, finite) if info["non_finite"] else replace(cloud, info=dict(cloud.info))
    if merge_duplicates:
        _, first = np.unique(out.points, axis=0, return_index=True)
        first.sort()  # keep original order of the survivors
        info["duplicates"] = out.n_points - len(first)
        if info["duplicates"]:
            out = _take(out, first)
    info["far_outlier_info"] = None
    if far_outlier_factor is not None:
        if not (far_outlier_factor > 0 and np.isfinite(far_outlier_factor)):
            raise InvalidInputError(
                f"clean_points: far_outlier_factor must be a positive finite number, got {far_outlier_factor}"
            )
        far, far_info = far_outliers(out.points, far_outlier_factor)
        info["far_outlier_info"] = far_info
        info["far_outliers"] = int(far_info["removed"])
        if info["far_outliers"]:
            out = _take(out, ~far)
    if voxel_size is not None:
        if not (voxel_size > 0 and np.isfinite(voxel_size)):
            raise InvalidInputError(f"clean_points: voxel_size must be a positive finite number, got {voxel_size}")
        reach = float(np.abs(out.points).max()) / float(voxel_size)
        if not reach < 2.0**62:
            raise InvalidInputError(
                f"clean_points: voxel_size {voxel_size:g} is too small for coordinates up to "
                f"{float(np.abs(out.points).max()):g} ({reach:.3g} voxels from the origin, at most 2**62)"
            )
        out, merged = _voxel_downsample(out, float(voxel_size))
        info["voxel_merged"] = merged
    if outlier_k is not None:
        if outlier_k < 1 or outlier_k >= out.n_points:
            raise InvalidInputError(f"clean_points: outlier_k must be in 1..{out.n_points - 1}, got {outlier_k}")
        from scipy.spatial import cKDTree

        d, _ = cKDTree(out.points).query(out.points, k=outlier_k + 1, workers=-1)
        mean_d = d[:, 1:].mean(axis=1)
        keep = mean_d <= mean_d.mean() + outlier_std_ratio * mean_d.std()
        info["outliers"] = int((~keep).sum())
        if info["outliers"]:
            out = _take(out, keep)
    info["n_points"] = out.n_points
    out.info["clean"] = dict(info)
    return out, info


def _voxel_downsample(cloud: PointCloud, size: float) -> tuple[PointCloud, int]:
    keys = np.floor(cloud.points / size).astype(np.int64)
    _, first, inverse, counts = np.unique(keys, axis=0, return_index=True, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    m = len(counts)

    def mean_of(a):
        s = np.stack([np.bincount(inverse, a[:, j], minlength=m) for j in range(a.shape[1])], axis=1)
        return s / counts[:, None]

    kw = {"points": mean_of(cloud.points)}
    for a in ("colors", "viewpoints", "view_directions"):
        v = getattr(cloud, a)
        kw[a] = None if v is None else mean_of(v)
    if cloud.view_directions is not None:
        nrm = np.linalg.norm(kw["view_directions"], axis=1, keepdims=True)
        kw["view_directions"] = kw["view_directions"] / np.where(nrm > 0, nrm, 1.0)
    if cloud.normals is not None:
        s = mean_of(cloud.normals)
        nrm = np.linalg.norm(s, axis=1, keepdims=True)
        kw["normals"] = s / np.where(nrm > 0, nrm, 1.0)
    else:
        kw["normals"] = None
    kw["scan_index"] = None if cloud.scan_index is None else cloud.scan_index[first]
    return replace(cloud, **kw, info=dict(cloud.info)), cloud.n_points - m
