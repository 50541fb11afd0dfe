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
- OBJ / OFF / STL: our mesh reader (`recon.io.mesh`): vertices, and the normals and colours OFF and OBJ
  carry; an empty result is raised, not returned.
- E57: pye57 (libE57Format) in a child process (`_e57`, `_isolated`): every scan moved by its pose
  into the world frame, the scan's position as each point's viewpoint, ``scan_index``, colours,
  intensity in ``info["intensity"]``.
- VTK ``.vtk`` / ``.vtp`` / ``.vtu``: meshio or pyvista in a child process (`_vtk`): points,
  ``Normals`` and ``RGB``/``Colors``; a surface is read as its points.
- ``NAME.EXT.gz``: inflated with a cap on the decompressed size (`_gzip`), then read as ``EXT``.

Every reader drops non-finite points (``info["non_finite_dropped"]``) and refuses to return an
empty cloud.
"""

from __future__ import annotations

import os
import re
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
    ".e57": "e57", ".vtk": "vtk", ".vtp": "vtk", ".vtu": "vtk", ".gz": "gzip",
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
            c = c.astype(np.float64)
            # float channels are 0..1 by convention; some writers store 0..255 in them
            return c / 255.0 if np.nanmax(c, initial=0.0) > 1.0 else c
    return None


def _normals_from_columns(cols: dict) -> np.ndarray | None:
    for names in (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z")):
        if all(c in cols for c in names):
            return np.stack([cols[k] for k in names], axis=1).astype(np.float64)
    return None


def _read_ply(path: str) -> PointCloud:
    from recon.io._ply import read_ply_vertices

    cols, info = read_ply_vertices(path)
    with np.errstate(invalid="ignore"):  # float32 signalling NaNs warn when widened; _finish drops them
        pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float64)
        return _finish(path, pts, normals=_normals_from_columns(cols), colors=_colors_from_columns(cols), info=info)


def _read_pcd(path: str, limit: int) -> PointCloud:
    from recon.io._pcd import read_pcd, unpack_rgb

    cols, info = read_pcd(path, limit=limit)
    pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    flat = {k: v for k, v in cols.items() if v.ndim == 1}  # a COUNT > 1 field is no normal or colour
    colors = _colors_from_columns(flat)
    for packed in ("rgb", "rgba"):
        if colors is None and packed in flat:
            colors = unpack_rgb(flat[packed])
    vp = np.broadcast_to(np.asarray(info["viewpoint"][:3], dtype=np.float64), pts.shape)
    return _finish(path, pts, normals=_normals_from_columns(flat), colors=colors, viewpoints=vp, info=info)


def _read_conf(path: str, limit: int, allow_outside_conf: bool) -> PointCloud:
    """The scans of a ``.conf``, each read once and moved into the common frame.

    Scans must lie in the ``.conf``'s folder unless ``allow_outside_conf`` (see `parse_conf`); a
    scan's error is re-raised with the ``.conf`` and its line in front.  The scans together share
    ``limit``.
    """
    from recon.errors import ReconError
    from recon.io._conf import parse_conf
    from recon.io._limits import check_memory

    scans = parse_conf(path, allow_outside_conf=allow_outside_conf, with_lines=True)
    parts, dirs, index, names = [], [], [], []
    used = 0
    per_point = 8 * 3 * 4  # aligned points, view directions, the concatenated copies
    for i, (scan, rot, t, lineno) in enumerate(scans):
        if scan.suffix.lower() == ".conf":
            raise InvalidInputError(f"{path}: line {lineno}: the scan is itself a .conf file (nesting is not supported)")
        try:
            sub = read_points(scan, max_memory=limit - used)
        except ReconError as exc:
            raise type(exc)(f"{path}: line {lineno}: {exc}") from exc
        used += sub.n_points * per_point + sub.points.nbytes
        check_memory(path, used, limit, f"{sum(map(len, parts)) + sub.n_points:,} points of {i + 1} scans")
        parts.append(sub.points @ rot.T + t)
        dirs.append(np.broadcast_to(rot @ np.array([0.0, 0.0, 1.0]), sub.points.shape))
        index.append(np.full(sub.n_points, i, np.int32))
        names.append(str(scan))
        del sub
    info = {"format": "conf", "scans": names, "scan_points": [len(p) for p in parts]}
    return _finish(path, np.concatenate(parts), view_directions=np.concatenate(dirs),
                   scan_index=np.concatenate(index), info=info)


_NAME = re.compile(rb"[A-Za-z_][A-Za-z0-9_]*")


def _read_text(path: str, fmt: str, limit: int) -> PointCloud:
    """Text columns: ``#`` and ``//`` comment lines and blank lines skipped; an optional first
    line naming the columns (``x y z nx ny nz red green blue ...``); PTS: an optional count line.

    Read linearly in chunks (`recon.io._ascii`): the memory needed is estimated from the file's
    size and the first lines before the rest is read, and checked again as the table grows.
    Errors give the line number and what was expected, never the line's text.
    """
    from recon.io._ascii import data_lines, iter_line_chunks, read_table
    from recon.io._limits import CLOUD_BYTES_PER_POINT, check_memory

    size = os.path.getsize(path)
    comments = (b"#", b"//")
    with open(path, "rb") as fh:
        chunks = iter_line_chunks(fh, path)
        keep, nums = [], []
        for lineno, lines in chunks:
            keep, nums = data_lines(lines, lineno, comments)
            if keep:
                break
        if not keep:
            raise InvalidInputError(f"{path}: empty file (no data lines)")
        first = keep[0].replace(b",", b" ").split()
        names = None
        head = nums[0]
        if fmt == "pts" and len(first) == 1:
            keep, nums = keep[1:], nums[1:]  # Leica PTS: the first line is the point count
        else:
            try:
                [float(t) for t in first]
            except ValueError:
                if not all(_NAME.fullmatch(t) for t in first):
                    raise InvalidInputError(
                        f"{path}: line {head}: expected numbers (x y z ...) or a header line naming the columns"
                    ) from None
                names = [t.decode("ascii").lower() for t in first]
                keep, nums = keep[1:], nums[1:]
        while not keep:
            nxt = next(chunks, None)
            if nxt is None:
                what = "count line" if names is None else "header line"
                raise InvalidInputError(f"{path}: {what} (line {head}) only, no points")
            keep, nums = data_lines(nxt[1], nxt[0], comments)
        m = len(keep[0].replace(b",", b" ").split())
        if names is not None and len(names) != m:
            raise InvalidInputError(f"{path}: header line {head} names {len(names)} columns, line {nums[0]} has {m}")
        if names is not None and not all(c in names for c in "xyz"):
            raise InvalidInputError(f"{path}: header line {head} does not name x, y and z columns")
        if names is None and m < 3:
            raise InvalidInputError(f"{path}: line {nums[0]}: expected at least 3 columns (x y z), got {m}")
        per_row = 2 * 8 * m + CLOUD_BYTES_PER_POINT
        sample = sum(len(s) + 1 for s in keep)
        est_rows = int(size / max(sample / len(keep), 1.0))
        check_memory(path, est_rows * per_row, limit,
                     f"about {est_rows:,} rows of {m} numbers, estimated from its {size:,} bytes")
        table = read_table(chunks, path, ncol=m, limit=limit, comma=True, comments=comments,
                           what="columns", pending=(keep, nums), bytes_per_row=CLOUD_BYTES_PER_POINT)
    return _text_cloud(path, fmt, table, names)


def _text_cloud(path: str, fmt: str, table: np.ndarray, names: list[str] | None) -> PointCloud:
    """The cloud of a parsed text table: by the header's names, else by the column count."""
    m = table.shape[1]
    info = {"format": fmt, "columns": m}
    if names is not None:
        cols = {n: table[:, j] for j, n in enumerate(names)}
        colors = _colors_from_columns(cols)
        return _finish(path, np.stack([cols["x"], cols["y"], cols["z"]], axis=1),
                       normals=_normals_from_columns(cols), colors=colors, info=info)
    normals = colors = None
    if fmt == "xyzn":
        if m < 6:
            raise InvalidInputError(f"{path}: XYZN needs 6 columns (x y z nx ny nz), got {m}")
        normals = table[:, 3:6]
    elif fmt == "pts" and m in (7, 8):
        colors = table[:, 4:7] / 255.0  # x y z intensity r g b
    elif m == 6 or m == 9:
        extra = table[:, 3:6]
        with np.errstate(all="ignore"):
            unit = np.allclose(np.linalg.norm(extra, axis=1), 1.0, atol=1e-3)
        if m == 9 or unit:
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


def _read_las(path: str, limit: int) -> PointCloud:
    """LAS/LAZ through laspy, after `recon.io._las.check_las_header` has checked the header, the
    VLRs, the point records (LAZ: the chunk table) against the file's length and ``limit``.
    LAZ is decoded in a child process (`recon.io._las.las_arrays_isolated`): a corrupt chunk can
    make the LAZ library abort its process."""
    from recon.io._las import check_las_header, las_arrays, las_arrays_isolated

    header = check_las_header(path, limit)
    arrays, info = las_arrays_isolated(path, limit) if header["compressed"] else las_arrays(path)
    return _finish(path, arrays["points"], colors=arrays.get("colors"), info=info)


def _read_gzip(path: str, limit: int) -> PointCloud:
    """``NAME.EXT.gz``: inflated into a temporary file with a cap (`recon.io._gzip`), then read as
    ``EXT``; messages name the ``.gz`` file ("(decompressed)": offsets and lines are of the
    decompressed data)."""
    import tempfile

    from recon.errors import ReconError
    from recon.io._gzip import inflate_capped

    name = Path(path).name
    inner = Path(name[:-3]).suffix.lower() if name.lower().endswith(".gz") else ""
    if inner not in FORMATS or FORMATS[inner] in ("gzip", "conf"):
        usable = sorted(e for e, f in FORMATS.items() if f not in ("gzip", "conf"))
        raise ReconIOError(f"{path}: a gzip file is read by the extension before .gz: expected NAME.EXT.gz with "
                           f"EXT one of {usable}")
    with tempfile.TemporaryDirectory(prefix="recon-gz-") as tmp:
        inflated = os.path.join(tmp, name[:-3])
        size = inflate_capped(path, inflated, limit)
        try:
            cloud = read_points(inflated, max_memory=limit)
        except ReconError as exc:
            raise type(exc)(str(exc).replace(inflated, f"{path} (decompressed)")) from None
    cloud.source = path
    cloud.info.update(compression="gzip", decompressed_bytes=size)
    return cloud


def _read_vtk(path: str, limit: int) -> PointCloud:
    """A VTK point set (legacy ``.vtk``, XML ``.vtp``/``.vtu``) through meshio or pyvista, in a child process
    (`recon.io._vtk`, `recon.io._isolated`); a surface's cells are not used (``info["note"]``)."""
    from recon.io._isolated import decode_isolated
    from recon.io._vtk import check_vtk_header

    reader = check_vtk_header(path, Path(path).suffix.lower(), limit)
    arrays, info = decode_isolated("recon.io._vtk:vtk_arrays", path, limit, f"the VTK reader ({reader})",
                                   (reader, limit))
    return _finish(path, arrays["points"], normals=arrays.get("normals"), colors=arrays.get("colors"), info=info)


def _read_e57(path: str, limit: int) -> PointCloud:
    """Every scan of an E57 file in its world frame (`recon.io._e57`), decoded in a child process
    (`recon.io._isolated`): libE57Format dies on SIGSEGV on some malformed files.  Each point's
    viewpoint is its scan's sensor position (the pose's translation); ``info["intensity"]`` holds
    the intensities, row for row with the returned points, when every scan has them."""
    from recon.io._e57 import check_e57_header
    from recon.io._isolated import decode_isolated

    check_e57_header(path)
    arrays, info = decode_isolated("recon.io._e57:e57_arrays", path, limit, "the E57 library", (limit,))
    pts, index = arrays["points"], arrays["scan_index"]
    viewpoints = arrays["positions"][index]
    cloud = _finish(path, pts, colors=arrays.get("colors"), viewpoints=viewpoints, scan_index=index, info=info)
    if "intensity" in arrays:
        cloud.info["intensity"] = arrays["intensity"][np.isfinite(pts).all(axis=1)]
    return cloud


_NPY_MAGIC = b"\x93NUMPY"


def _read_npy_stream(fh, path: str, where: str, available: int, limit: int, widths: tuple[int, ...]) -> np.ndarray:
    """One ``.npy`` array from ``fh``: header parsed without pickle, dtype numeric, shape (N, w)
    with w in ``widths``, its bytes checked against ``available`` and ``limit`` before reading."""
    from recon.io._limits import CLOUD_BYTES_PER_POINT, check_memory

    fmt = np.lib.format
    start = fh.tell()
    if fh.read(6) != _NPY_MAGIC:
        raise InvalidInputError(f"{path}: {where}: not an NPY array (expected the NPY signature at its byte 0)")
    fh.seek(start)
    try:
        version = fmt.read_magic(fh)
        reader = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
        shape, fortran, dtype = reader(fh, max_header_size=10000)
    except Exception:  # numpy's messages quote the header: name the place instead
        raise InvalidInputError(f"{path}: {where}: not a valid NPY header") from None
    if dtype.kind not in "fiu" or dtype.fields is not None or dtype.subdtype is not None:
        raise InvalidInputError(f"{path}: {where}: NPY array must hold numbers (float or integer), not {dtype.kind!r} data")
    if len(shape) != 2 or shape[1] not in widths or shape[0] < 0:
        want = ", ".join(f"(N, {w})" for w in widths[:-1]) + (" or " if len(widths) > 1 else "") + f"(N, {widths[-1]})"
        raise InvalidInputError(f"{path}: {where}: NPY array must be {want}, got {shape}")
    nbytes = int(shape[0]) * int(shape[1]) * dtype.itemsize
    header_len = fh.tell() - start
    if nbytes > available - header_len:
        raise ReconIOError(
            f"{path}: {where}: truncated NPY: {shape} x {dtype.itemsize} bytes = {nbytes} bytes after the "
            f"{header_len}-byte header, {available - header_len} there"
        )
    check_memory(path, 2 * nbytes + shape[0] * CLOUD_BYTES_PER_POINT, limit, f"{where}: a {shape} array")
    # read into a writable array of our own (as every other reader gives): the kernels then run
    # in the variants the warm-up compiled, not read-only ones compiled on a first .npy run
    arr = np.empty(int(shape[0]) * int(shape[1]), dtype)
    got = 0
    view = memoryview(arr.view(np.uint8))
    while got < nbytes:
        n = fh.readinto(view[got:])
        if not n:
            break
        got += n
    if got != nbytes:
        raise ReconIOError(f"{path}: {where}: truncated NPY: {nbytes} bytes declared, {got} read")
    return arr.reshape(shape[::-1]).T if fortran else arr.reshape(shape)


def _read_npy(path: str, fmt: str, limit: int) -> PointCloud:
    """NPY (N, 3|6|9) or NPZ with ``points`` (N, 3) [, ``normals``, ``colors`` (N, 3)].

    Never unpickles; object, string and structured arrays are refused; every array's declared
    size is checked against the file (or the zip member) and ``limit`` before it is read, so a
    zip bomb is refused by the figure its members declare.
    """
    import zipfile
    import zlib

    size = os.path.getsize(path)
    if fmt == "npy":
        with open(path, "rb") as fh:
            data = _read_npy_stream(fh, path, "array", size, limit, (3, 6, 9))
        return _finish(path, data[:, :3], normals=data[:, 3:6] if data.shape[1] >= 6 else None,
                       colors=data[:, 6:9] if data.shape[1] == 9 else None, info={"format": "npy"})
    from recon.errors import ReconError
    from recon.io._limits import check_memory

    arrays = {}
    try:
        with zipfile.ZipFile(path) as zf:
            members = {i.filename: i for i in zf.infolist()}
            if "points.npy" not in members:
                raise InvalidInputError(
                    f"{path}: NPZ needs a 'points' array (a member points.npy); it has {len(members)} members, none named so"
                )
            wanted = [k for k in ("points", "normals", "colors") if f"{k}.npy" in members]
            declared = sum(members[f"{k}.npy"].file_size for k in wanted)
            check_memory(path, 2 * declared, limit, f"NPZ members declare {declared:,} bytes uncompressed")
            for k in wanted:
                info = members[f"{k}.npy"]
                with zf.open(info) as fh:
                    arrays[k] = _read_npy_stream(fh, path, f"member {k}.npy", info.file_size, limit, (3,))
    except ReconError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError, ValueError, OSError) as exc:
        raise ReconIOError(f"{path}: not a readable NPZ (zip) file ({type(exc).__name__})") from None
    return _finish(path, arrays["points"], normals=arrays.get("normals"), colors=arrays.get("colors"),
                   info={"format": "npz"})


def _read_mesh_vertices(path: str) -> PointCloud:
    """A mesh file's vertices, normals and colours, read by our own reader (total on hostile input;
    Open3D's follows an OBJ's ``mtllib`` to any path and returns an empty mesh on failure)."""
    from recon.io.mesh import read_mesh_and_attributes

    mesh, attributes = read_mesh_and_attributes(path, require_faces=False)
    if mesh.n_vertices == 0:
        raise InvalidInputError(f"{path}: no vertices read (the file holds none)")
    info = {"format": Path(path).suffix.lower().lstrip("."), "faces": mesh.n_faces}
    return _finish(path, mesh.vertices, normals=attributes.get("normals"), colors=attributes.get("colors"), info=info)


def read_points(path: str | os.PathLike, *, format: str | None = None, allow_outside_conf: bool = False,
                max_memory: float | None = None) -> PointCloud:
    """Read a point cloud (or a mesh's vertices, or an aligned multi-scan ``.conf``).

    Parameters
    ----------
    path : str or PathLike
        A regular file: directories, devices, FIFOs and sockets are refused before opening.
    format : str, optional
        One of the values of `FORMATS` (``"ply"``, ``"pcd"``, ``"conf"``, ``"xyz"``, ``"xyzn"``,
        ``"pts"``, ``"txt"``, ``"csv"``, ``"las"``, ``"npy"``, ``"npz"``, ``"mesh"``, ``"e57"``,
        ``"vtk"``, ``"gzip"``); default: from the extension, case-insensitive (``.gz``: the
        extension before it says what the decompressed file is).
    allow_outside_conf : bool, default: False
        For a ``.conf``: read scans that resolve (after symbolic links, ``..`` and absolute paths)
        outside the ``.conf``'s folder.  By default such a scan is refused, naming the ``.conf``
        and the line.  A ``.conf`` naming the same scan twice is refused either way.
    max_memory : float, optional
        Bytes the read may allocate; a file whose header (or size) says it needs more is refused
        with `ResourceLimitError` before the data is read.  Default: half the available memory.

    Returns
    -------
    PointCloud
        Non-finite points already dropped (``info["non_finite_dropped"]``); never empty.

    Raises
    ------
    ReconIOError
        Missing, unreadable, not a regular file, truncated file or unknown format.
    InvalidInputError
        Content wrong: no points, wrong column count, bad header.  Messages say where (line,
        byte offset, field) and what was expected, never the file's text.
    ResourceLimitError
        Reading would take more than ``max_memory``.
    """
    import stat

    from recon.errors import ReconError, ResourceLimitError
    from recon.io._limits import memory_limit

    path = str(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ReconIOError(f"{path}: no such file") from None
    except OSError as exc:
        raise ReconIOError(f"{path}: cannot read ({exc.strerror or type(exc).__name__})") from None
    except ValueError:  # a NUL byte in the path
        raise ReconIOError(f"{path!r}: cannot read (the path holds a NUL byte)") from None
    if stat.S_ISDIR(st.st_mode):
        raise ReconIOError(f"{path}: is a directory, not a point-cloud file")
    if not stat.S_ISREG(st.st_mode):
        raise ReconIOError(f"{path}: not a regular file (a device, FIFO or socket): refused, its input may never end")
    if format is None:
        ext = Path(path).suffix.lower()
        if ext not in FORMATS:
            raise ReconIOError(f"{path}: unknown point-cloud extension {ext!r}; expected one of {sorted(FORMATS)}")
        format = FORMATS[ext]
    elif format not in set(FORMATS.values()):
        raise ReconIOError(f"{path}: unknown format {format!r}; expected one of {sorted(set(FORMATS.values()))}")
    limit = memory_limit(max_memory)
    try:
        if st.st_size == 0:
            raise InvalidInputError(f"{path}: empty file")
        if format == "ply":
            return _read_ply(path)
        if format == "pcd":
            return _read_pcd(path, limit)
        if format == "conf":
            return _read_conf(path, limit, allow_outside_conf)
        if format in ("xyz", "xyzn", "pts", "txt", "csv"):
            return _read_text(path, format, limit)
        if format == "las":
            return _read_las(path, limit)
        if format in ("npy", "npz"):
            return _read_npy(path, format, limit)
        if format == "e57":
            return _read_e57(path, limit)
        if format == "vtk":
            return _read_vtk(path, limit)
        if format == "gzip":
            return _read_gzip(path, limit)
        return _read_mesh_vertices(path)
    except ReconError:
        raise
    except MemoryError as exc:  # a reader's estimate fell short: still the documented exit
        raise ResourceLimitError(f"{path}: ran out of memory while reading it (limit {limit / 2**20:,.0f} MiB)") from exc
    except OSError as exc:
        raise ReconIOError(f"{path}: cannot read ({exc.strerror or type(exc).__name__})") from exc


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
    from recon.io._clean_kernels import box_distances

    dist = box_distances(pts, lo, hi)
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
        from recon.io._clean_kernels import first_of_equal_points

        keep = first_of_equal_points(out.points)
        info["duplicates"] = out.n_points - int(np.count_nonzero(keep))
        if info["duplicates"]:
            out = _take(out, keep)  # the first of each set, in the original order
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
