"""VTK point sets: legacy ``.vtk`` and XML ``.vtp`` (PolyData) / ``.vtu`` (UnstructuredGrid).

Read through meshio (``.vtu`` and legacy grids) and pyvista (PolyData: ``.vtp`` and legacy
``DATASET POLYDATA``, which meshio does not read), in a child process (`recon.io._isolated`) whose
address space is capped near the memory limit: both allocate what the file declares, and VTK's
readers are C++ that report a failure as a log line and an empty or partial data set (caught
here with pyvista's `VtkErrorCatcher`).  `check_vtk_header` checks the first bytes (and a legacy
PolyData's ``POINTS`` section) before the child starts.

What is kept: the points, and per-point ``Normals``/``normals`` (N, 3) and colours
``RGB``/``RGBA``/``Colors``/``colors`` (integers scaled from 0..255, floats above 1 likewise).
A file that holds a surface (polygons, triangle strips, volume cells) is read as its points; its
cells are counted in ``info["cells"]`` and ``info["note"]`` says they were not used.
"""

from __future__ import annotations

import re

import numpy as np

from recon.errors import InvalidInputError, ReconIOError
from recon.io._limits import CLOUD_BYTES_PER_POINT, check_memory

LEGACY_MAGIC = b"# vtk DataFile Version"
_ASCII_BYTES_PER_BYTE = 12  # the file, its tokens, a float64 per token
_NORMALS = ("Normals", "normals")
_COLOURS = ("RGB", "RGBA", "Colors", "colors")
_LEGACY_DATASETS = frozenset({b"POLYDATA", b"UNSTRUCTURED_GRID", b"STRUCTURED_GRID", b"STRUCTURED_POINTS",
                              b"RECTILINEAR_GRID"})


def check_vtk_header(path, ext: str, limit: int) -> str:
    """Check the first bytes of a ``.vtk`` (legacy) or ``.vtp``/``.vtu`` (XML) file; the reader
    that can read it: ``"pyvista"`` for PolyData (``.vtp``, legacy ``DATASET POLYDATA``, which
    meshio does not read), else ``"meshio"``.

    VTK's legacy PolyData reader fills a ``POINTS`` section that ends early without a word, so
    for those files `_check_legacy_points` counts what the section holds first."""
    with open(path, "rb") as fh:
        head = fh.read(1024)
    if ext == ".vtk":
        if not head.startswith(LEGACY_MAGIC):
            raise InvalidInputError(f"{path}: not a legacy VTK file (expected '# vtk DataFile Version' on line 1)")
        lines = head.split(b"\n", 4)
        if len(lines) < 4 or lines[2].strip().upper() not in (b"ASCII", b"BINARY"):
            raise InvalidInputError(f"{path}: legacy VTK line 3 should be ASCII or BINARY")
        kind = lines[3].split()
        if len(kind) != 2 or kind[0].upper() != b"DATASET":
            raise InvalidInputError(f"{path}: legacy VTK line 4 should be 'DATASET <type>'")
        if kind[1].upper() not in _LEGACY_DATASETS:
            raise InvalidInputError(
                f"{path}: legacy VTK data set type on line 4 is not one of {', '.join(sorted(d.decode() for d in _LEGACY_DATASETS))}"
            )
        if kind[1].upper() == b"POLYDATA":
            _check_legacy_points(path, lines[2].strip().upper() == b"ASCII", limit)
            return "pyvista"
        return "meshio"
    start = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if not (start.startswith(b"<?xml") or start.startswith(b"<VTKFile")):
        raise InvalidInputError(f"{path}: not a VTK XML file (expected '<?xml' or '<VTKFile' at its start)")
    return "pyvista" if ext == ".vtp" else "meshio"


_POINTS_LINE = re.compile(rb"^POINTS[ \t]+(\d{1,19})[ \t]+([A-Za-z_]{1,20})[ \t]*\r?$", re.MULTILINE)
_VTK_SIZES = {b"float": 4, b"double": 8, b"int": 4, b"unsigned_int": 4, b"short": 2, b"unsigned_short": 2,
              b"char": 1, b"unsigned_char": 1, b"long": 8, b"unsigned_long": 8, b"vtktypeint64": 8,
              b"vtktypeuint64": 8, b"vtktypeint32": 4, b"vtktypeuint32": 4}


def _check_legacy_points(path, ascii: bool, limit: int) -> None:
    """A legacy file's ``POINTS n type`` section holds its ``3 n`` numbers (ascii) or bytes (binary)."""
    import os

    size = os.path.getsize(path)
    if ascii:
        check_memory(path, size * _ASCII_BYTES_PER_BYTE, limit, f"a {size:,}-byte legacy VTK file checked as text")
    with open(path, "rb") as fh:
        raw = fh.read() if ascii else fh.read(1 << 16)  # binary: the POINTS line is in the header lines
    m = _POINTS_LINE.search(raw)
    if m is None:
        raise InvalidInputError(f"{path}: legacy VTK PolyData has no 'POINTS n type' line")
    n, kind = int(m.group(1)), m.group(2).lower()
    if kind not in _VTK_SIZES:
        raise InvalidInputError(f"{path}: legacy VTK POINTS type (byte {m.start(2)}) is not a VTK numeric type")
    line = raw.count(b"\n", 0, m.start()) + 1
    body = m.end() + 1
    if not ascii:
        need = 3 * n * _VTK_SIZES[kind]
        if body + need > size:
            raise ReconIOError(f"{path}: truncated legacy VTK: POINTS {n} (line {line}) needs {need:,} bytes from "
                               f"byte {body}, the file has {max(0, size - body):,}")
        return
    tokens = raw[body:].split(maxsplit=3 * n)[: 3 * n]
    try:
        np.array(tokens, dtype=np.float64)
        numbers = len(tokens)
    except ValueError:
        numbers = next(i for i, t in enumerate(tokens) if not _is_number(t))
    if numbers < 3 * n:
        raise ReconIOError(f"{path}: truncated legacy VTK: POINTS {n} (line {line}) needs {3 * n} numbers, "
                           f"{numbers} follow before the data ends")


def _is_number(t: bytes) -> bool:
    try:
        float(t)
    except ValueError:
        return False
    return True


def _colours(a: np.ndarray, n: int) -> np.ndarray | None:
    if a.ndim != 2 or a.shape[0] != n or a.shape[1] not in (3, 4):
        return None
    c = a[:, :3]
    if c.dtype.kind in "ui":
        return c.astype(np.float64) / 255.0
    c = c.astype(np.float64)
    return c / 255.0 if c.max(initial=0.0) > 1.0 else c


def _meshio_mesh(path, meshio):
    try:
        return meshio.read(str(path), file_format="vtk" if str(path).lower().endswith(".vtk") else "vtu")
    except MemoryError:
        raise  # the child's address-space cap: a ResourceLimitError in the parent
    except (Exception, SystemExit) as exc:  # ReadError, a malformed body's numpy errors; meshio exits on some
        raise ReconIOError(f"{path}: cannot read VTK: meshio refused the file ({type(exc).__name__})") from None


def _pyvista_data(path, pv):
    """The file's PolyData by VTK's reader; any error or warning VTK logs is an error here."""
    try:
        with pv.VtkErrorCatcher() as caught:  # VTK's errors and warnings ("Error reading binary data!")
            data = pv.read(str(path))
    except MemoryError:
        raise
    except Exception as exc:
        raise ReconIOError(f"{path}: cannot read VTK: its reader refused the file ({type(exc).__name__})") from None
    if caught.events:
        raise ReconIOError(f"{path}: cannot read VTK: its reader reported {len(caught.events)} error(s) or warning(s) "
                           f"(truncated or malformed data)")
    if not isinstance(data, pv.PolyData):
        raise InvalidInputError(f"{path}: expected VTK PolyData, the file holds a {type(data).__name__}")
    return data


def _read_meshio(path):
    """(points, point_data, number of cells, number of cells that are not points) by meshio."""
    import meshio

    m = _meshio_mesh(path, meshio)
    cells = sum(len(c.data) for c in m.cells)
    surface = sum(len(c.data) for c in m.cells if c.type not in ("vertex", "polyvertex"))
    return np.asarray(m.points), dict(m.point_data), cells, surface


def _read_pyvista(path):
    """The same by pyvista (VTK's XML PolyData reader; any VTK error is an error here)."""
    import pyvista as pv

    data = _pyvista_data(path, pv)
    pd = {k: np.asarray(data.point_data[k]) for k in data.point_data.keys()}
    return np.asarray(data.points), pd, int(data.n_cells), int(data.n_cells - data.n_verts)


def vtk_arrays(path, reader: str, limit: int) -> tuple[dict, dict]:
    """Decode a VTK file (run in a child process by the point reader): ``points`` and, when the
    file has them, ``normals`` and ``colors``; info ``format`` "vtk", ``cells`` (and ``note``).

    ``reader`` (from `check_vtk_header`): ``"meshio"`` for legacy grids and ``.vtu`` (pure Python;
    it also reads the legacy 5.1 files meshio writes, whose ``vtktypeuint8`` arrays VTK's own
    legacy reader refuses), ``"pyvista"`` for PolyData, which meshio does not read.  More points
    than ``limit`` bytes hold as a cloud are refused before they go back to the parent (meshio and
    VTK allocate what the file declares: the child's address-space cap bounds that)."""
    read = _read_pyvista if reader == "pyvista" else _read_meshio
    pts, pd, cells, surface = read(path)
    n = int(pts.shape[0]) if pts.ndim == 2 else 0
    if n == 0:
        raise InvalidInputError(f"{path}: VTK file holds no points")
    if pts.shape[1] != 3:
        raise InvalidInputError(f"{path}: VTK points have {pts.shape[1]} coordinates, expected 3")
    # the child held them within its cap (limit + the interpreter's); the parent is spared them
    check_memory(path, n * CLOUD_BYTES_PER_POINT, limit, f"{n:,} points")
    arrays = {"points": pts.astype(np.float64)}
    for name in _NORMALS:
        a = pd.get(name)
        if a is not None and a.shape == (n, 3):
            arrays["normals"] = a.astype(np.float64)
            break
    for name in _COLOURS:
        c = _colours(pd[name], n) if name in pd else None
        if c is not None:
            arrays["colors"] = c
            break
    info = {"format": "vtk", "cells": cells}
    if surface:
        info["note"] = f"the file's {surface} surface or volume cells were not used: read as its {n} points"
    return arrays, info


def _cell_lists(cells, pv) -> tuple[np.ndarray, np.ndarray]:
    """(counts, concatenated indices) of a vtkCellArray."""
    offsets = np.asarray(pv.convert_array(cells.GetOffsetsArray()), dtype=np.int64)
    flat = np.asarray(pv.convert_array(cells.GetConnectivityArray()), dtype=np.int64)
    return np.diff(offsets) if offsets.size else np.zeros(0, np.int64), flat


def vtk_mesh_arrays(path, reader: str, limit: int) -> tuple[dict, dict]:
    """A VTK surface for the mesh reader (run in a child process): ``points``, the polygons as
    ``poly_counts``/``poly_flat`` and the triangle strips as ``strip_counts``/``strip_flat``
    (triangulated by `recon.io.mesh`, so the fan and strip rules are recon's)."""
    arrays, info = {}, {"format": "vtk"}
    if reader == "pyvista":
        import pyvista as pv

        data = _pyvista_data(path, pv)
        pts = np.asarray(data.points)
        arrays["poly_counts"], arrays["poly_flat"] = _cell_lists(data.GetPolys(), pv)
        arrays["strip_counts"], arrays["strip_flat"] = _cell_lists(data.GetStrips(), pv)
    else:
        import meshio

        m = _meshio_mesh(path, meshio)
        pts = np.asarray(m.points)
        surface = [c for c in m.cells if c.type in ("triangle", "quad", "polygon")]
        other = sum(len(c.data) for c in m.cells if c.type not in ("triangle", "quad", "polygon", "vertex"))
        if other:
            info["note"] = f"{other} cells that are not polygons (lines, volume cells) were not used"
        counts = [np.full(len(c.data), np.asarray(c.data).shape[1], np.int64) for c in surface]
        arrays["poly_counts"] = np.concatenate(counts) if counts else np.zeros(0, np.int64)
        flats = [np.asarray(c.data, dtype=np.int64).ravel() for c in surface]
        arrays["poly_flat"] = np.concatenate(flats) if flats else np.zeros(0, np.int64)
        arrays["strip_counts"] = arrays["strip_flat"] = np.zeros(0, np.int64)
    n = int(pts.shape[0]) if pts.ndim == 2 else 0
    if n and pts.shape[1] != 3:
        raise InvalidInputError(f"{path}: VTK points have {pts.shape[1]} coordinates, expected 3")
    check_memory(path, n * CLOUD_BYTES_PER_POINT, limit, f"{n:,} points")
    arrays["points"] = pts.astype(np.float64).reshape(n, 3)
    return arrays, info
