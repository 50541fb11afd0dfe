"""Reading and writing triangle meshes: PLY, OBJ, STL, OFF.

Our own numpy readers, so that no vertex is ever merged, dropped or reordered
behind the caller's back (STL, a face set, is the exception: its corners are
welded where their coordinates are exactly equal).  Polygons with more than
three corners are split into a fan ``(v0, vi, vi+1)`` or, with
``polygons="refuse"``, refused.  Every error names the file and, where known,
the line or element.

Writers go through :func:`recon.io._atomic.atomic_write`; the format follows
the extension: ``.ply`` (binary little-endian by default), ``.obj``, ``.stl``
(binary), ``.off``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from recon.errors import InvalidInputError, ReconIOError
from recon.io._atomic import atomic_write
from recon.mesh.halfedge import from_face_set
from recon.mesh.mesh import Mesh
from recon.mesh.topology import validate_mesh

FORMATS = (".ply", ".obj", ".stl", ".off")

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _format_of(path: Path) -> str:
    ext = path.suffix.lower()
    if ext not in FORMATS:
        raise ReconIOError(
            f"{path}: unknown mesh format {ext or '(no extension)'!r}, expected one of {', '.join(FORMATS)}"
        )
    return ext


# --------------------------------------------------------------------------- reading


def read_mesh(path: str | os.PathLike, *, polygons: str = "triangulate") -> Mesh:
    """Read a triangle mesh from PLY (ascii / binary), OBJ, STL (ascii / binary) or OFF.

    Parameters
    ----------
    path : str or PathLike
    polygons : {"triangulate", "refuse"}, default: "triangulate"
        What to do with faces of more than three corners: split into a fan, or
        raise :class:`InvalidInputError` naming the first one.

    Returns
    -------
    Mesh
        ``vertices (V, 3) float64`` in file order, ``faces (F, 3) int64``.

    Raises
    ------
    ReconIOError
        Missing or unreadable file, unknown extension, truncated or malformed content.
    InvalidInputError
        Negative or out-of-range indices, non-finite coordinates, refused polygons.
    """
    path = Path(path)
    ext = _format_of(path)
    if polygons not in ("triangulate", "refuse"):
        raise InvalidInputError(f"polygons must be 'triangulate' or 'refuse', got {polygons!r}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ReconIOError(f"{path}: cannot read mesh: {exc.strerror or exc}") from exc
    reader = {".ply": _read_ply, ".obj": _read_obj, ".stl": _read_stl, ".off": _read_off}[ext]
    try:
        vertices, faces = reader(data, path, polygons)
    except (InvalidInputError, ReconIOError):
        raise
    except (ValueError, IndexError, UnicodeDecodeError) as exc:
        raise ReconIOError(f"{path}: malformed {ext[1:].upper()} file: {exc}") from exc
    return _checked(vertices, faces, path)


def _checked(vertices: np.ndarray, faces: np.ndarray, path: Path) -> Mesh:
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    mesh = Mesh(vertices, faces)
    try:
        validate_mesh(mesh, name=str(path))
    except InvalidInputError as exc:
        raise InvalidInputError(str(exc)) from None
    return mesh


def _fan(counts: np.ndarray, flat: np.ndarray, path: Path, polygons: str, what: str = "face") -> np.ndarray:
    """Triangles from polygons given as per-face corner counts and the concatenated indices."""
    counts = np.asarray(counts, dtype=np.int64)
    flat = np.asarray(flat, dtype=np.int64)
    if counts.size and counts.min() < 3:
        i = int(np.flatnonzero(counts < 3)[0])
        raise InvalidInputError(f"{path}: {what} {i} has {int(counts[i])} corners, expected at least 3")
    if polygons == "refuse" and counts.size and counts.max() > 3:
        i = int(np.flatnonzero(counts > 3)[0])
        raise InvalidInputError(
            f"{path}: {what} {i} has {int(counts[i])} corners; only triangles accepted (polygons='refuse')"
        )
    if counts.size and (counts == 3).all():
        return flat.reshape(-1, 3)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ntri = counts - 2
    face_of = np.repeat(np.arange(counts.size), ntri)
    k = np.arange(ntri.sum()) - np.repeat(np.cumsum(ntri) - ntri, ntri)  # 0.. within each polygon
    s = start[face_of]
    return np.stack([flat[s], flat[s + k + 1], flat[s + k + 2]], axis=1)


def _parse_ply_header(data: bytes, path: Path):
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ReconIOError(f"{path}: not a PLY file (no 'ply' magic or no 'end_header')")
    nl = data.find(b"\n", end)
    if nl < 0:
        raise ReconIOError(f"{path}: PLY header ends without a newline (truncated)")
    header = data[:end].decode("ascii", errors="replace").splitlines()
    fmt, elements = None, []
    for ln, line in enumerate(header, start=1):
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info", "ply"):
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append({"name": tok[1], "count": int(tok[2]), "props": []})
        elif tok[0] == "property":
            if not elements:
                raise ReconIOError(f"{path}: line {ln}: property before any element")
            if tok[1] == "list":
                if tok[2] not in _PLY_TYPES or tok[3] not in _PLY_TYPES:
                    raise ReconIOError(f"{path}: line {ln}: unknown PLY type in {line!r}")
                elements[-1]["props"].append((tok[4], _PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]]))
            else:
                if tok[1] not in _PLY_TYPES:
                    raise ReconIOError(f"{path}: line {ln}: unknown PLY type {tok[1]!r}")
                elements[-1]["props"].append((tok[2], _PLY_TYPES[tok[1]], None))
        else:
            raise ReconIOError(f"{path}: line {ln}: unexpected PLY header line {line!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ReconIOError(f"{path}: unknown PLY format {fmt!r}")
    return fmt, elements, nl + 1


def _ply_face_prop(el, path):
    lists = [p for p in el["props"] if p[2] is not None]
    for name in ("vertex_indices", "vertex_index"):
        for p in lists:
            if p[0] == name:
                return p
    if len(lists) == 1:
        return lists[0]
    raise ReconIOError(f"{path}: PLY face element has no 'vertex_indices' list")


def _read_ply(data: bytes, path: Path, polygons: str):
    fmt, elements, body = _parse_ply_header(data, path)
    names = [e["name"] for e in elements]
    if "vertex" not in names:
        raise ReconIOError(f"{path}: PLY file has no 'vertex' element")
    vertices, faces = None, np.zeros((0, 3), np.int64)
    if fmt == "ascii":
        text = data[body:].decode("ascii", errors="replace")
        lines = text.splitlines()
        pos = 0
        for el in elements:
            n = el["count"]
            chunk = lines[pos : pos + n]
            if len(chunk) < n:
                raise ReconIOError(
                    f"{path}: truncated: element '{el['name']}' declares {n} lines, found {len(chunk)}"
                )
            pos += n
            if el["name"] == "vertex":
                vertices = _ascii_vertex_table(chunk, el, path)
            elif el["name"] == "face":
                faces = _ascii_face_table(chunk, el, path, polygons, pos - n + 1)
        return vertices, faces
    order = "<" if fmt == "binary_little_endian" else ">"
    off = body
    for el in elements:
        n = el["count"]
        scalars_only = all(p[2] is None for p in el["props"])
        if scalars_only:
            dt = np.dtype([(p[0], order + p[1]) for p in el["props"]])
            need = n * dt.itemsize
            if off + need > len(data):
                raise ReconIOError(
                    f"{path}: truncated: element '{el['name']}' needs {need} bytes at offset {off}, "
                    f"file has {len(data) - off}"
                )
            arr = np.frombuffer(data, dtype=dt, count=n, offset=off)
            off += need
            if el["name"] == "vertex":
                vertices = _xyz(arr, path)
            continue
        arr, off, counts, flat = _binary_list_element(data, off, el, order, path)
        if el["name"] == "face":
            faces = _fan(counts, flat, path, polygons)
    return vertices, faces


def _xyz(arr, path):
    try:
        return np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
    except (ValueError, KeyError) as exc:
        raise ReconIOError(f"{path}: PLY vertex element lacks x, y, z properties") from exc


def _binary_list_element(data, off, el, order, path):
    """Read an element with a list property: fast when every list has the same length."""
    n = el["count"]
    props = el["props"]
    face_prop = _ply_face_prop(el, path) if el["name"] == "face" else None
    if n == 0:
        return None, off, np.zeros(0, np.int64), np.zeros(0, np.int64)
    # fast path: guess the list length from the first record, then verify every count
    fields, guess_ok = [], True
    cur = off
    for name, t, it in props:
        if it is None:
            fields.append((name, order + t))
            cur += np.dtype(t).itemsize
        else:
            if cur + np.dtype(t).itemsize > len(data):
                raise ReconIOError(f"{path}: truncated inside element '{el['name']}' at offset {cur}")
            k = int(np.frombuffer(data, dtype=order + t, count=1, offset=cur)[0])
            fields.append((name + "__n", order + t))
            fields.append((name, order + it, (k,)))
            cur += np.dtype(t).itemsize + k * np.dtype(it).itemsize
    dt = np.dtype(fields)
    if off + n * dt.itemsize <= len(data) and n > 0:
        arr = np.frombuffer(data, dtype=dt, count=n, offset=off)
        for name, t, it in props:
            if it is not None:
                k = dt[name].shape[0] if dt[name].shape else 1
                if not (arr[name + "__n"] == k).all():
                    guess_ok = False
        if guess_ok:
            counts = flat = None
            if face_prop is not None:
                col = arr[face_prop[0]].reshape(n, -1)
                counts = np.full(n, col.shape[1], dtype=np.int64)
                flat = col.astype(np.int64).ravel()
            return arr, off + n * dt.itemsize, counts, flat
    # slow path: record by record
    counts, chunks = [], []
    cur = off
    for i in range(n):
        for name, t, it in props:
            ts = np.dtype(t).itemsize
            if it is None:
                cur += ts
                continue
            if cur + ts > len(data):
                raise ReconIOError(f"{path}: truncated in '{el['name']}' record {i} at offset {cur}")
            k = int(np.frombuffer(data, dtype=order + t, count=1, offset=cur)[0])
            cur += ts
            isz = np.dtype(it).itemsize
            if cur + k * isz > len(data):
                raise ReconIOError(f"{path}: truncated in '{el['name']}' record {i} at offset {cur}")
            if face_prop is not None and name == face_prop[0]:
                counts.append(k)
                chunks.append(np.frombuffer(data, dtype=order + it, count=k, offset=cur).astype(np.int64))
            cur += k * isz
    flat = np.concatenate(chunks) if chunks else np.zeros(0, np.int64)
    return None, cur, np.array(counts, dtype=np.int64), flat


def _ascii_vertex_table(lines, el, path):
    if any(p[2] is not None for p in el["props"]):
        raise ReconIOError(f"{path}: PLY vertex element with list properties is not supported")
    names = [p[0] for p in el["props"]]
    try:
        ix = [names.index(c) for c in "xyz"]
    except ValueError:
        raise ReconIOError(f"{path}: PLY vertex element lacks x, y, z properties") from None
    if not lines:
        return np.zeros((0, 3))
    tok = " ".join(lines).split()
    if len(tok) != len(lines) * len(names):
        raise ReconIOError(
            f"{path}: PLY vertex lines should have {len(names)} values each ({len(lines)} lines, {len(tok)} values)"
        )
    vals = np.array(tok, dtype=np.float64).reshape(len(lines), len(names))
    return vals[:, ix]


def _ascii_face_table(lines, el, path, polygons, first_line):
    props = el["props"]
    fp = _ply_face_prop(el, path)
    if len(props) == 1 and lines:
        tok = " ".join(lines).split()
        arr = np.array(tok, dtype=np.int64) if tok else np.zeros(0, np.int64)
        if arr.size == 4 * len(lines) and (arr[0::4] == 3).all():
            return arr.reshape(-1, 4)[:, 1:]
    counts, flat = [], []
    for i, line in enumerate(lines):
        tok = line.split()
        j = 0
        for name, _t, it in props:
            if it is None:
                j += 1
                continue
            k = int(tok[j])
            vals = tok[j + 1 : j + 1 + k]
            if len(vals) != k:
                raise ReconIOError(f"{path}: face {i}: list declares {k} indices, found {len(vals)}")
            if name == fp[0]:
                counts.append(k)
                flat.extend(int(x) for x in vals)
            j += 1 + k
    return _fan(np.array(counts, np.int64), np.array(flat, np.int64), path, polygons)


def _read_off(data: bytes, path: Path, polygons: str):
    text = data.decode("ascii", errors="replace")
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines or not lines[0].startswith("OFF"):
        raise ReconIOError(f"{path}: not an OFF file (first line should start with 'OFF')")
    head = lines[0][3:].split()
    rest = lines[1:]
    if not head:
        if not rest:
            raise ReconIOError(f"{path}: OFF file has no counts line")
        head, rest = rest[0].split(), rest[1:]
    nv, nf = int(head[0]), int(head[1])
    if len(rest) < nv + nf:
        raise ReconIOError(f"{path}: truncated: OFF declares {nv} vertices and {nf} faces, found {len(rest)} lines")
    vt = [ln.split()[:3] for ln in rest[:nv]]
    if any(len(t) < 3 for t in vt):
        i = next(i for i, t in enumerate(vt) if len(t) < 3)
        raise ReconIOError(f"{path}: vertex {i} has fewer than 3 coordinates")
    v = np.array(vt, dtype=np.float64).reshape(-1, 3)
    counts, flat = [], []
    for i, ln in enumerate(rest[nv : nv + nf]):
        tok = ln.split()
        k = int(tok[0])
        if len(tok) < k + 1:
            raise ReconIOError(f"{path}: face {i} declares {k} indices, found {len(tok) - 1}")
        counts.append(k)
        flat.extend(int(x) for x in tok[1 : k + 1])
    return v, _fan(np.array(counts, np.int64), np.array(flat, np.int64), path, polygons)


def _read_obj(data: bytes, path: Path, polygons: str):
    text = data.decode("utf-8", errors="replace")
    verts, counts, flat = [], [], []
    for ln, line in enumerate(text.splitlines(), start=1):
        if line.startswith("v "):
            t = line.split()
            if len(t) < 4:
                raise ReconIOError(f"{path}: line {ln}: vertex needs 3 coordinates: {line.strip()!r}")
            verts.append(t[1:4])
        elif line.startswith("f "):
            t = line.split()[1:]
            idx = []
            for s in t:
                i = int(s.split("/", 1)[0])
                if i > 0:
                    idx.append(i - 1)
                elif i < 0:  # relative to the vertices read so far (OBJ spec)
                    idx.append(len(verts) + i)
                else:
                    raise InvalidInputError(f"{path}: line {ln}: OBJ index 0 (indices start at 1)")
                if idx[-1] < 0:
                    raise InvalidInputError(
                        f"{path}: line {ln}: OBJ index {i} refers before the first vertex"
                    )
            counts.append(len(idx))
            flat.extend(idx)
    v = np.array(verts, dtype=np.float64).reshape(-1, 3)
    return v, _fan(np.array(counts, np.int64), np.array(flat, np.int64), path, polygons)


_STL_DTYPE = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])


def _read_stl(data: bytes, path: Path, polygons: str):
    if len(data) >= 84:
        n = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
        if len(data) == 84 + 50 * n:
            tri = np.frombuffer(data, dtype=_STL_DTYPE, count=n, offset=84)["corners"].astype(np.float64)
            m = from_face_set(tri) if n else Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
            return m.vertices, m.faces
    if not data.lstrip().startswith(b"solid"):
        raise ReconIOError(
            f"{path}: not an STL file: binary STL needs 84 + 50 n bytes, ascii STL starts with 'solid'"
        )
    text = data.decode("ascii", errors="replace")
    nums = re.findall(r"^\s*vertex\s+(\S+)\s+(\S+)\s+(\S+)", text, flags=re.MULTILINE)
    if len(nums) % 3:
        raise ReconIOError(f"{path}: truncated ascii STL: {len(nums)} vertex lines, not a multiple of 3")
    tri = np.array(nums, dtype=np.float64).reshape(-1, 3, 3)
    if not len(tri):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    m = from_face_set(tri)
    return m.vertices, m.faces


# --------------------------------------------------------------------------- writing


def write_mesh(path: str | os.PathLike, mesh: Mesh, *, binary: bool = True) -> Path:
    """Write ``mesh`` atomically; the format follows the extension.

    Parameters
    ----------
    path : str or PathLike
        ``.ply`` (binary little-endian, or ascii with ``binary=False``; float64
        coordinates stay float64, so a round trip is exact), ``.obj``, ``.stl``
        (binary, float32 corners, a face set), ``.off``.
    mesh : Mesh
    binary : bool, default: True
        PLY only: ``False`` writes ascii PLY.

    Returns
    -------
    Path
        The written path.

    Raises
    ------
    ReconIOError
        Unknown extension (named), or the file cannot be written.
    InvalidInputError
        Non-finite vertices or out-of-range faces.
    """
    path = Path(path)
    ext = _format_of(path)
    validate_mesh(mesh)
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if f.size and f.max() >= 2**31:
        raise InvalidInputError(f"{path}: vertex index {int(f.max())} does not fit the files' 32-bit indices")
    try:
        with atomic_write(path, "wb") as fh:
            if ext == ".ply":
                _write_ply(fh, v, f, binary)
            elif ext == ".obj":
                fh.write(b"# written by recon\n")
                _write_rows(fh, "v", v, "%.17g")
                _write_rows(fh, "f", f + 1, "%d")
            elif ext == ".off":
                fh.write(f"OFF\n{v.shape[0]} {f.shape[0]} 0\n".encode())
                _write_rows(fh, None, v, "%.17g")
                _write_rows(fh, "3", f, "%d")
            else:
                _write_stl(fh, v, f)
    except OSError as exc:
        if isinstance(exc, ReconIOError):
            raise
        raise ReconIOError(f"{path}: cannot write mesh: {exc.strerror or exc}") from exc
    return path


def _write_rows(fh, prefix, a, fmt):
    if a.shape[0] == 0:
        return
    line = ((prefix + " ") if prefix else "") + " ".join([fmt] * a.shape[1]) + "\n"
    fh.write((line * a.shape[0] % tuple(a.ravel().tolist())).encode())


def _write_ply(fh, v, f, binary):
    vt = "double" if v.dtype == np.float64 else "float"
    fmt = "binary_little_endian" if binary else "ascii"
    header = (
        f"ply\nformat {fmt} 1.0\ncomment written by recon\nelement vertex {v.shape[0]}\n"
        f"property {vt} x\nproperty {vt} y\nproperty {vt} z\nelement face {f.shape[0]}\n"
        "property list uchar int vertex_indices\nend_header\n"
    )
    fh.write(header.encode("ascii"))
    if not binary:
        _write_rows(fh, None, v, "%.17g" if vt == "double" else "%.9g")
        _write_rows(fh, "3", f, "%d")
        return
    fh.write(np.ascontiguousarray(v, dtype="<f8" if vt == "double" else "<f4").tobytes())
    rec = np.zeros(f.shape[0], dtype=np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    rec["n"] = 3
    rec["i"] = f
    fh.write(rec.tobytes())


def _write_stl(fh, v, f):
    rec = np.zeros(f.shape[0], dtype=_STL_DTYPE)
    p = v[f].astype(np.float64)
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    rec["normal"] = np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)
    rec["corners"] = p
    head = b"binary STL written by recon".ljust(80, b" ")
    fh.write(head + np.array([f.shape[0]], dtype="<u4").tobytes() + rec.tobytes())

