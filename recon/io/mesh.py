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

from recon.errors import InvalidInputError, ReconError, ReconIOError
from recon.io import _ply
from recon.io._atomic import atomic_write
from recon.io._limits import check_read_budget, open_regular, regular_file_size
from recon.mesh.halfedge import from_face_set
from recon.mesh.mesh import Mesh
from recon.mesh.topology import validate_mesh

FORMATS = (".ply", ".obj", ".stl", ".off")
VTK_FORMATS = (".vtk", ".vtp", ".vtu")  # read only (recon.io._vtk, in a child process)


def _format_of(path: Path) -> str:
    ext = path.suffix.lower()
    if ext not in FORMATS:
        raise ReconIOError(
            f"{path}: unknown mesh format {ext or '(no extension)'!r}, expected one of {', '.join(FORMATS)}"
        )
    return ext


# --------------------------------------------------------------------------- reading


def read_mesh(path: str | os.PathLike, *, polygons: str = "triangulate", require_faces: bool = True) -> Mesh:
    """Read a triangle mesh from PLY (ascii / binary), OBJ, STL (ascii / binary), OFF, or VTK
    (``.vtk``, ``.vtp``, ``.vtu``: polygons and triangle strips).

    Parameters
    ----------
    path : str or PathLike
    polygons : {"triangulate", "refuse"}, default: "triangulate"
        What to do with faces of more than three corners: split into a fan, or
        raise :class:`InvalidInputError` naming the first one.
    require_faces : bool, default: True
        Refuse a file with no faces (a point cloud, or a file of another kind that
        parses as nothing).  ``False`` returns its vertices with an empty face array.

    Returns
    -------
    Mesh
        ``vertices (V, 3) float64`` in file order, ``faces (F, 3) int64``.

    Raises
    ------
    ReconIOError
        Missing, empty or unreadable file, unknown extension, no magic of the format,
        truncated content.
    InvalidInputError
        Malformed content (the line, record or byte named, never quoted), negative counts,
        negative or out-of-range indices, non-finite coordinates, refused polygons, no faces.
    ResourceLimitError
        Parsing the file would need more memory than the limit (refused before reading it).
    """
    return read_mesh_and_attributes(path, polygons=polygons, require_faces=require_faces)[0]


def read_mesh_and_attributes(path: str | os.PathLike, *, polygons: str = "triangulate",
                             require_faces: bool = True) -> tuple[Mesh, dict]:
    """`read_mesh`, and the per-vertex attributes the file carries that a Mesh does not keep.

    Returns
    -------
    mesh : Mesh
    attributes : dict
        ``normals`` and ``colors`` ((V, 3) float64, colours in 0..1) where the file has them:
        PLY's ``nx ny nz`` and ``red green blue`` vertex properties, OFF's ``NOFF`` / ``COFF`` /
        ``CNOFF`` columns (colour ``r g b`` or ``r g b a``), OBJ's ``v x y z r g b`` colours and its
        ``vn`` normals when there is one per vertex (taken in order).  PLY also gives every other
        scalar vertex property (``alpha`` aside) under its name at its declared type (e.g. recon's
        ``sample_distance``).  STL: none.
    """
    path = Path(path)
    if polygons not in ("triangulate", "refuse"):
        raise InvalidInputError(f"polygons must be 'triangulate' or 'refuse', got {polygons!r}")
    if path.suffix.lower() in VTK_FORMATS:
        mesh = _read_vtk_mesh(path, polygons)
        if require_faces and mesh.n_faces == 0:
            raise InvalidInputError(f"{path}: no faces ({mesh.n_vertices} vertices): not a surface mesh")
        return mesh, {}
    ext = _format_of(path)
    data = _read_bytes(path, ext)
    reader = {".ply": _read_ply, ".obj": _read_obj, ".stl": _read_stl, ".off": _read_off}[ext]
    try:
        with np.errstate(invalid="ignore"):  # float32 signalling NaNs warn when widened; _checked names them
            vertices, faces, attributes = reader(data, path, polygons)
    except ReconError:
        raise
    except (ValueError, IndexError, OverflowError, UnicodeDecodeError) as exc:
        # a reader's own gap: say so without quoting the file (the exception text may hold its tokens)
        raise InvalidInputError(f"{path}: malformed {ext[1:].upper()} file ({type(exc).__name__})") from None
    mesh = _checked(vertices, faces, path)
    if require_faces and mesh.n_faces == 0:
        raise InvalidInputError(f"{path}: no faces ({mesh.n_vertices} vertices): not a surface mesh")
    return mesh, attributes


def _unit_colors(c: np.ndarray | None) -> np.ndarray | None:
    """Colours as 0..1: 0..255 integers divided, when any channel passes 1."""
    if c is None or not c.size:
        return c
    return c / 255.0 if c.max() > 1.0 else c


# bytes of memory a parse holds per byte of file (lines, tokens, numbers, the welded STL soup)
_BYTES_PER_BYTE = {".obj": 16, ".off": 16, ".stl": 8, ".ply": _ply.ASCII_BYTES_PER_BYTE}
_SNIFF_BYTES = _ply.MAX_HEADER_BYTES


def _read_bytes(path: Path, ext: str) -> bytes:
    """The file's bytes, once its first bytes look like ``ext`` and its parse fits the memory limit."""
    try:
        with open_regular(path) as fh:
            size = regular_file_size(fh, path)
            head = fh.read(_SNIFF_BYTES)
            if not head:
                raise ReconIOError(f"{path}: empty file")
            factor = _sniff(head, size, path, ext)
            check_read_budget(path, size, factor, f"{ext[1:].upper()} mesh")
            return head + fh.read(max(0, size - len(head)))
    except ReconError:
        raise
    except OSError as exc:
        raise ReconIOError(f"{path}: cannot read mesh: {exc.strerror or exc}") from exc


def _sniff(head: bytes, size: int, path: Path, ext: str) -> float:
    """Check the magic on the first bytes; the memory factor of the parse."""
    if ext == ".ply":
        if not head.startswith(b"ply"):
            raise ReconIOError(f"{path}: not a PLY file (no 'ply' magic on line 1)")
        fmt = _ply.parse_header(head, path).format
        return _ply.ASCII_BYTES_PER_BYTE if fmt == "ascii" else _ply.BINARY_BYTES_PER_BYTE
    if ext == ".off":
        first = next((ln.split(b"#", 1)[0].strip() for ln in head.splitlines() if ln.split(b"#", 1)[0].strip()), b"")
        _off_keyword(first.split()[0] if first else b"", path)
    if ext == ".stl" and _stl_binary_count(head, size) is not None:
        return _BYTES_PER_BYTE[".stl"]
    if ext == ".stl" and not head.lstrip().startswith(b"solid"):
        raise ReconIOError(f"{path}: not an STL file: {_stl_size_note(head, size)}")
    return _BYTES_PER_BYTE[ext]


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
    if not counts.size:
        return np.zeros((0, 3), np.int64)
    if (counts == 3).all():
        return flat.reshape(-1, 3)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ntri = counts - 2
    face_of = np.repeat(np.arange(counts.size), ntri)
    k = np.arange(ntri.sum()) - np.repeat(np.cumsum(ntri) - ntri, ntri)  # 0.. within each polygon
    s = start[face_of]
    return np.stack([flat[s], flat[s + k + 1], flat[s + k + 2]], axis=1)


# --------------------------------------------------------------------------- PLY (header and walkers: recon.io._ply)


def _ply_face_prop(el, path):
    lists = [p for p in el.properties if len(p) == 3]
    for name in ("vertex_indices", "vertex_index"):
        for p in lists:
            if p[0] == name:
                return p[0]
    if len(lists) == 1:
        return lists[0][0]
    raise ReconIOError(f"{path}: PLY {el.label} has no 'vertex_indices' list")


def strip_triangles(counts: np.ndarray, flat: np.ndarray, n_vertices: int, path, what: str = "element 'tristrips'"):
    """Triangles of triangle strips, consistently oriented; degenerate ones dropped.

    Each list (``counts`` per record, ``flat`` concatenated) holds strips separated by -1 (the
    Stanford / Cyberware ``tristrips`` element).  Triangle ``t`` of a strip ``s`` is
    ``(s[t], s[t+1], s[t+2])`` for even ``t`` and ``(s[t+1], s[t], s[t+2])`` for odd ``t``, so that
    neighbours share their edge in opposite directions; triangles with a repeated vertex (the
    padding strips use to turn) are dropped.

    Returns
    -------
    (M, 3) int64

    Raises
    ------
    InvalidInputError
        An index below -1, or one not below ``n_vertices`` (its position in the list named).
    """
    counts = np.asarray(counts, dtype=np.int64)
    flat = np.asarray(flat, dtype=np.int64)
    if not flat.size:
        return np.zeros((0, 3), np.int64)
    bad = (flat < -1) | (flat >= n_vertices)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InvalidInputError(
            f"{path}: {what}: index {int(flat[k])} (item {k} of its lists) is not a vertex of the "
            f"{n_vertices} (nor -1, a strip restart)"
        )
    idx = np.arange(flat.size)
    start = np.zeros(flat.size, dtype=bool)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])[counts > 0]
    start[first] = True  # each record's list begins a strip, and so does the item after each -1
    start[1:] |= flat[:-1] == -1
    pos = idx - np.maximum.accumulate(np.where(start, idx, 0))  # position within the strip
    end = np.flatnonzero((pos >= 2) & (flat != -1))  # last corner of each triangle
    a, b, c = flat[end - 2], flat[end - 1], flat[end]
    odd = (pos[end] - 2) % 2 == 1
    tri = np.stack([np.where(odd, b, a), np.where(odd, a, b), c], axis=1)
    keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    return tri[keep]


def _read_ply(data: bytes, path: Path, polygons: str):
    header = _ply.parse_header(data, path)
    vert = header.element("vertex")
    if vert is None:
        raise ReconIOError(f"{path}: PLY file has no 'vertex' element")
    if vert.has_lists:
        raise ReconIOError(f"{path}: PLY vertex element with list properties is not supported")
    names = [p[0] for p in vert.properties]
    if not all(c in names for c in "xyz"):
        raise ReconIOError(f"{path}: PLY vertex element lacks x, y, z properties")
    face, strips = header.element("face"), header.element("tristrips")
    lists = {el.name: _ply_face_prop(el, path) for el in (face, strips) if el is not None}
    got = {name: (np.zeros(0, np.int64), np.zeros(0, np.int64)) for name in ("face", "tristrips")}
    if header.format == "ascii":
        per = _ply.ascii_lines(data, header, path)
        rows, first_line = per["vertex"]
        table = _ply.ascii_table(rows, len(names), path, first_line, "vertex")
        vertices = table[:, [names.index(c) for c in "xyz"]]
        columns = {p[0]: table[:, j] for j, p in enumerate(vert.properties)}
        for name, prop in lists.items():
            rows, first_line = per[name]
            got[name] = _ply.ascii_lists(rows, header.element(name), path, first_line, prop)
    else:
        walked = _ply.binary_walk(data, header, path, {"vertex": None, **lists})
        rec = walked["vertex"][0]
        vertices = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
        columns = {p[0]: rec[p[0]] for p in vert.properties}
        for name in lists:
            got[name] = walked[name][1]
    faces = _fan(*got["face"], path, polygons)
    if strips is not None:
        faces = np.concatenate([faces, strip_triangles(*got["tristrips"], len(vertices), path, strips.label)])
    return vertices, faces, _ply_attributes(columns, vert.properties)


def _read_vtk_mesh(path: Path, polygons: str) -> Mesh:
    """A VTK surface: its polygons fanned and its triangle strips turned by `strip_triangles`,
    decoded in a memory-capped child process (`recon.io._vtk.vtk_mesh_arrays`)."""
    from recon.errors import ReconError
    from recon.io._isolated import decode_isolated
    from recon.io._limits import memory_limit
    from recon.io._vtk import check_vtk_header

    limit = memory_limit()
    try:
        reader = check_vtk_header(path, path.suffix.lower(), limit)
        a, _ = decode_isolated("recon.io._vtk:vtk_mesh_arrays", path, limit, f"the VTK reader ({reader})",
                               (reader, limit))
    except ReconError:
        raise
    except OSError as exc:
        raise ReconIOError(f"{path}: cannot read mesh: {exc.strerror or exc}") from exc
    n = len(a["points"])
    faces = np.concatenate([_fan(a["poly_counts"], a["poly_flat"], path, polygons, "polygon"),
                            strip_triangles(a["strip_counts"], a["strip_flat"], n, path, "triangle strips")])
    return _checked(a["points"], faces, path)


_PLY_NORMALS = ("nx", "ny", "nz")
_PLY_COLORS = ("red", "green", "blue")
_PLY_SKIP = frozenset(("x", "y", "z", "alpha", *_PLY_NORMALS, *_PLY_COLORS))


def _ply_attributes(columns: dict, properties: list) -> dict:
    """``normals``, ``colors`` (0..1; integer channels divided by their type's maximum) and every other
    scalar vertex property at its declared type, from the vertex columns of a PLY file."""
    out = {}
    if all(c in columns for c in _PLY_NORMALS):
        out["normals"] = np.stack([columns[c] for c in _PLY_NORMALS], axis=1).astype(np.float64)
    if all(c in columns for c in _PLY_COLORS):
        kind = {p[0]: p[1] for p in properties}["red"]
        c = np.stack([columns[k] for k in _PLY_COLORS], axis=1).astype(np.float64)
        out["colors"] = c / float(np.iinfo(kind).max) if np.dtype(kind).kind in "ui" else c
    for name, code in properties:
        if name not in _PLY_SKIP and name not in out:
            col = np.asarray(columns[name])
            with np.errstate(invalid="ignore", over="ignore"):
                a = col.astype(np.dtype(code).newbyteorder("="))
            if a.dtype.kind in "iu" and col.dtype.kind == "f" and not np.array_equal(a, col):
                continue  # an ascii value its declared integer type cannot hold: not an attribute we can give
            out[name] = a
    return out


# --------------------------------------------------------------------------- OFF, OBJ


def _numbered_lines(data: bytes, comment: bytes | None = None):
    """(file line number, stripped content) of every line that is not blank (after a comment)."""
    out = []
    for ln, line in enumerate(data.splitlines(), start=1):
        if comment is not None:
            line = line.split(comment, 1)[0]
        line = line.strip()
        if line:
            out.append((ln, line))
    return out


def _int(t: bytes, path: Path, ln: int, what: str) -> int:
    return _ply._int_token(t, f"{path}: line {ln}", what)


def _floats(rows: list, path: Path, what: str, width: int = 3) -> np.ndarray:
    """(n, width) float64 from (line number, tokens) rows; the first bad line is named."""
    try:
        return np.array([t for _, t in rows], dtype=np.float64).reshape(-1, width)
    except ValueError:
        pass
    for ln, t in rows:
        try:
            [float(x) for x in t]
        except ValueError:
            raise InvalidInputError(f"{path}: line {ln}: a {what} coordinate is not a number") from None
    raise InvalidInputError(f"{path}: {what} coordinates are not numbers")  # unreachable


# OFF keyword -> (normals, colours) columns after x y z (geomview: x y z [nx ny nz] [r g b [a]])
_OFF_KEYWORDS = {b"OFF": (False, False), b"NOFF": (True, False), b"COFF": (False, True), b"CNOFF": (True, True)}


def _off_keyword(kw: bytes, path: Path) -> tuple[bool, bool]:
    if kw in _OFF_KEYWORDS:
        return _OFF_KEYWORDS[kw]
    if kw.endswith(b"OFF") and len(kw) <= 8:
        raise ReconIOError(f"{path}: OFF variant with texture coordinates or other than 3 dimensions is not supported "
                           f"(OFF, NOFF, COFF, CNOFF are)")
    raise ReconIOError(f"{path}: not an OFF file (first line should start with 'OFF')")


def _read_off(data: bytes, path: Path, polygons: str):
    lines = _numbered_lines(data, b"#")
    if not lines:
        raise ReconIOError(f"{path}: not an OFF file (first line should start with 'OFF')")
    first = lines[0][1].split()
    has_n, has_c = _off_keyword(first[0], path)
    head_ln, head = lines[0][0], first[1:]
    rest = lines[1:]
    if not head:
        if not rest:
            raise ReconIOError(f"{path}: OFF file has no counts line")
        head_ln, head = rest[0][0], rest[0][1].split()
        rest = rest[1:]
    if len(head) not in (2, 3):
        raise InvalidInputError(f"{path}: line {head_ln}: expected the counts 'NV NF [NE]'")
    nv, nf, *_ = (_int(t, path, head_ln, "count") for t in head)
    if nv < 0 or nf < 0:
        raise InvalidInputError(f"{path}: line {head_ln}: a vertex or face count is negative")
    if len(rest) < nv + nf:
        raise ReconIOError(
            f"{path}: truncated: OFF declares {nv} vertices and {nf} faces, found {len(rest)} lines"
        )
    if len(rest) > nv + nf:
        raise InvalidInputError(
            f"{path}: line {rest[nv + nf][0]}: {len(rest) - nv - nf} lines more than the {nv} vertices and "
            f"{nf} faces the OFF counts declare"
        )
    width = 3 + 3 * has_n + 3 * has_c
    if has_c and nv and len(rest[0][1].split()) == width + 1:
        width += 1  # colour as r g b a (MeshLab, recon): the alpha is read and dropped
    table = _bulk([line for _, line in rest[:nv]], width, np.float64)
    if table is None:  # ragged or not numbers: find the line
        vt = []
        for ln, line in rest[:nv]:
            t = line.split()
            if len(t) < width:
                raise InvalidInputError(f"{path}: line {ln}: an OFF vertex needs {width} values here, has {len(t)}")
            vt.append((ln, t[:width]))
        table = _floats(vt, path, "vertex", width)
    attributes = {}
    if has_n:
        attributes["normals"] = table[:, 3:6]
    if has_c:
        attributes["colors"] = _unit_colors(table[:, 3 + 3 * has_n:6 + 3 * has_n])
    tri = _bulk([line for _, line in rest[nv:]], 4, np.int64)
    if tri is not None and (tri[:, 0] == 3).all() and np.abs(tri).max(initial=0) < _ply._INT64_BOUND:
        return table[:, :3], _fan(tri[:, 0], tri[:, 1:].ravel(), path, polygons), attributes
    counts, flat = [], []
    for ln, line in rest[nv:]:
        tok = line.split()
        k = _int(tok[0], path, ln, "face corner count")
        if k < 0 or len(tok) < k + 1:
            raise InvalidInputError(f"{path}: line {ln}: face declares {k} indices, found {len(tok) - 1}")
        counts.append(k)
        flat.extend(_int(x, path, ln, "vertex index") for x in tok[1:k + 1])
    return table[:, :3], _fan(np.array(counts, np.int64), np.array(flat, np.int64), path, polygons), attributes


def _bulk(lines: list, width: int, dtype) -> np.ndarray | None:
    """(len(lines), width) array when every line holds exactly ``width`` numbers, else None."""
    tokens = b" ".join(lines).split()
    if len(tokens) != len(lines) * width:
        return None
    try:
        return np.array(tokens, dtype=dtype).reshape(len(lines), width)
    except (ValueError, OverflowError):
        return None


def _read_obj(data: bytes, path: Path, polygons: str):
    verts, colors, normals, counts, flat = [], [], [], [], []
    face_lines, seen = [], []  # each face's line, and how many vertices precede it (relative indices)
    lines = data.splitlines()
    for ln, line in enumerate(lines, start=1):
        tok = line.split()
        if not tok:
            continue
        key = tok[0]
        if key == b"v":
            if len(tok) < 4:
                raise InvalidInputError(f"{path}: line {ln}: an OBJ vertex needs 3 coordinates, has {len(tok) - 1}")
            verts.append(tok[1:4])
            if len(tok) >= 7:  # v x y z r g b (vertex colours, MeshLab and others)
                colors.append(tok[4:7])
        elif key == b"vn":
            if len(tok) < 4:
                raise InvalidInputError(f"{path}: line {ln}: an OBJ normal needs 3 components, has {len(tok) - 1}")
            normals.append(tok[1:4])
        elif key == b"f":
            idx = tok[1:]
            if b"/" in line:  # v/vt/vn: the vertex index is the first
                idx = [t.split(b"/", 1)[0] for t in idx]
            counts.append(len(idx))
            flat.extend(idx)
            face_lines.append(ln)
            seen.append(len(verts))
    flat = _obj_indices(flat, counts, face_lines, seen, path)
    v = _obj_floats(verts, lines, b"v", 1, path, "vertex")
    attributes = {}
    if colors and len(colors) == len(verts):
        attributes["colors"] = _unit_colors(_obj_floats(colors, lines, b"v", 4, path, "vertex colour"))
    if normals and len(normals) == len(verts):
        attributes["normals"] = _obj_floats(normals, lines, b"vn", 1, path, "normal")
    return v, _fan(np.array(counts, np.int64), flat, path, polygons), attributes


def _obj_floats(rows: list, lines: list, key: bytes, at: int, path: Path, what: str) -> np.ndarray:
    """(n, 3) float64 of token triples; on a bad one, the line it came from is found and named."""
    try:
        return np.array(rows, dtype=np.float64).reshape(-1, 3)
    except ValueError:
        pass
    for ln, line in enumerate(lines, start=1):
        tok = line.split()
        if tok and tok[0] == key and len(tok) >= at + 3:
            try:
                [float(t) for t in tok[at:at + 3]]
            except ValueError:
                raise InvalidInputError(f"{path}: line {ln}: an OBJ {what} value is not a number") from None
    raise InvalidInputError(f"{path}: an OBJ {what} value is not a number")  # unreachable


def _obj_indices(tokens: list, counts: list, face_lines: list, seen: list, path: Path) -> np.ndarray:
    """0-based indices from OBJ's 1-based and negative (relative) index tokens; the first bad face's line named."""
    if not tokens:
        return np.zeros(0, np.int64)
    counts = np.asarray(counts, np.int64)
    face_of = np.repeat(np.arange(counts.size), counts)
    try:
        a = np.array(tokens, dtype=np.int64)
    except (ValueError, OverflowError):
        a = None
    if a is None or np.abs(a).max() >= _ply._INT64_BOUND:
        for j, t in enumerate(tokens):  # find the first bad one
            _int(t, path, face_lines[face_of[j]], "face index")
        a = np.array([int(t) for t in tokens], dtype=np.int64)  # all good by Python's reading
    if (a == 0).any():
        raise InvalidInputError(f"{path}: line {face_lines[face_of[np.flatnonzero(a == 0)[0]]]}: OBJ index 0 (indices start at 1)")
    before = np.asarray(seen, np.int64)[face_of]
    out = np.where(a > 0, a - 1, before + a)  # negative: relative to the vertices read so far (OBJ spec)
    if (out < 0).any():
        j = int(np.flatnonzero(out < 0)[0])
        raise InvalidInputError(
            f"{path}: line {face_lines[face_of[j]]}: OBJ index {int(a[j])} refers before the first vertex "
            f"({int(before[j])} read so far)"
        )
    return out


# --------------------------------------------------------------------------- STL


_STL_DTYPE = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])


def _stl_binary_count(head: bytes, size: int) -> int | None:
    """The triangle count of a binary STL whose length matches its header's count, else None."""
    if size < 84 or len(head) < 84:
        return None
    n = int.from_bytes(head[80:84], "little")
    return n if size == 84 + 50 * n else None


def _stl_size_note(head: bytes, size: int) -> str:
    if size < 84 or len(head) < 84:
        return f"binary STL needs at least 84 bytes, file has {size}; ascii STL starts with 'solid'"
    n = int.from_bytes(head[80:84], "little")
    return (f"binary STL header declares {n} triangles (84 + 50 x {n} = {84 + 50 * n} bytes), file has {size}; "
            f"ascii STL starts with 'solid'")


_STL_VERTEX = re.compile(rb"^[ \t]*vertex\b([^\r\n]*)", re.MULTILINE)
_STL_FACET = re.compile(rb"^[ \t]*facet\b", re.MULTILINE)


def _read_stl(data: bytes, path: Path, polygons: str):
    n = _stl_binary_count(data, len(data))
    if n is not None:
        tri = np.frombuffer(data, dtype=_STL_DTYPE, count=n, offset=84)["corners"].astype(np.float64)
        m = from_face_set(tri)
        return m.vertices, m.faces, {}
    if not data.lstrip().startswith(b"solid"):
        raise ReconIOError(f"{path}: not an STL file: {_stl_size_note(data, len(data))}")
    rows = []
    for mt in _STL_VERTEX.finditer(data):
        t = mt.group(1).split()
        if len(t) != 3:
            ln = data.count(b"\n", 0, mt.start()) + 1
            raise InvalidInputError(f"{path}: line {ln}: an ascii STL vertex needs 3 coordinates, has {len(t)}")
        rows.append((mt.start(), t))
    if len(rows) % 3:
        raise ReconIOError(f"{path}: truncated ascii STL: {len(rows)} vertex lines, not a multiple of 3")
    facets = len(_STL_FACET.findall(data))
    if facets != len(rows) // 3:
        raise InvalidInputError(
            f"{path}: ascii STL has {facets} facets but {len(rows)} vertex lines (expected 3 per facet)"
        )
    try:
        tri = np.array([t for _, t in rows], dtype=np.float64).reshape(-1, 3, 3)
    except ValueError:
        bad = next(pos for pos, t in rows if not _all_floats(t))
        ln = data.count(b"\n", 0, bad) + 1
        raise InvalidInputError(f"{path}: line {ln}: an ascii STL vertex coordinate is not a number") from None
    m = from_face_set(tri)
    return m.vertices, m.faces, {}


def _all_floats(tokens) -> bool:
    try:
        [float(t) for t in tokens]
    except ValueError:
        return False
    return True


# --------------------------------------------------------------------------- writing


PRECISIONS = ("float32", "float64")

# numpy dtype name -> PLY scalar type name (the inverse of _ply.PLY_TYPES' standard spellings)
_PLY_TYPE_OF = {"int8": "char", "uint8": "uchar", "int16": "short", "uint16": "ushort",
                "int32": "int", "uint32": "uint", "float32": "float", "float64": "double"}


def unwritable_attributes(path: str | os.PathLike, mesh: Mesh) -> list[str]:
    """The vertex attributes of ``mesh`` that :func:`write_mesh` cannot store in ``path``'s format.

    PLY holds them all; OBJ and OFF hold ``colors`` and ``normals`` but no scalar; STL none.
    """
    ext = _format_of(Path(path))
    names = list(mesh.vertex_attributes)
    if ext == ".ply":
        return []
    if ext == ".stl":
        return names
    return [n for n in names if n not in ("colors", "normals")]


FLOAT32_FIX_ROUNDS = 4
"""Rounds of :func:`float32_positions`' repair before it gives up."""


def _zero_area_faces(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F,) bool: faces whose corners repeat no index yet span exactly zero area (as ``recon check`` sees them)."""
    from recon.mesh._kernels import face_geometry
    from recon.mesh.topology import collapsed_faces

    zero = np.zeros(len(f), dtype=bool)
    if len(f):
        face_geometry(np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64),
                      ~collapsed_faces(f), np.zeros(3), zero)
    return zero


def float32_positions(vertices, faces) -> np.ndarray | None:
    """``vertices`` as float32 such that no face that has an area loses it, or None.

    Rounding each coordinate to the nearest float32 can merge two corners of a face that lie
    closer than float32's step (marching cubes puts the vertices of the edges around a grid point
    whose value is nearly zero all but on that point), or line three up; the written mesh would then
    have zero-area faces its report did not.  In such a face, of the corners that rounding merged
    (all three where it only lined them up) the one with the largest rounding error is rounded
    the other way on that axis, toward its exact value (one float32 step: still within a step of
    it), a vertex once at most; None when faces still collapse.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    v32 = v.astype(np.float32)
    if not len(f):
        return v32
    had_area = ~_zero_area_faces(v, f)
    moved = np.zeros(len(v), dtype=bool)
    for _ in range(FLOAT32_FIX_ROUNDS):
        bad = np.flatnonzero(_zero_area_faces(v32, f) & had_area)
        if not len(bad):
            return v32
        corners = f[bad]  # (B, 3)
        p = v32[corners]
        same = np.stack([(p[:, k] == p[:, (k + 1) % 3]).all(axis=1) | (p[:, k] == p[:, (k + 2) % 3]).all(axis=1)
                         for k in range(3)], axis=1)  # (B, 3): corner merged with another
        same[~same.any(axis=1)] = True  # only lined up: any corner may move
        err = v[corners] - p.astype(np.float64)  # (B, 3 corners, 3 axes)
        mag = np.where((same & ~moved[corners])[:, :, None], np.abs(err), -1.0).reshape(len(bad), 9)
        worst = mag.argmax(axis=1)
        ok = mag[np.arange(len(bad)), worst] > 0
        if not ok.any():
            return None
        worst, rows = worst[ok], np.arange(len(bad))[ok]
        vid, axis = corners[rows, worst // 3], worst % 3
        toward = err.reshape(len(bad), 9)[rows, worst]
        vid, first = np.unique(vid, return_index=True)  # one move a vertex
        axis, toward = axis[first], toward[first]
        v32[vid, axis] = np.nextafter(v32[vid, axis], np.where(toward > 0, np.float32(np.inf), np.float32(-np.inf)))
        moved[vid] = True
    return v32 if not (_zero_area_faces(v32, f) & had_area).any() else None


def write_mesh(path: str | os.PathLike, mesh: Mesh, *, binary: bool = True, precision: str | None = None) -> Path:
    """Write ``mesh`` atomically, with its vertex attributes where the format holds them; the format
    follows the extension.

    Parameters
    ----------
    path : str or PathLike
        ``.ply`` (binary little-endian, or ascii with ``binary=False``), ``.obj``, ``.stl``
        (binary, float32 corners, a face set), ``.off``.
    mesh : Mesh
        Its ``vertex_attributes`` are written as follows.  PLY: vertex properties ``x y z``, then
        ``nx ny nz`` (float), ``red green blue`` (uchar, 0..255), then every scalar attribute under
        its name and type (uint8 -> uchar, int32 -> int, float32 -> float, float64 -> double, ...);
        faces ``list uchar int vertex_indices``, in binary ``list uchar uint16`` when the mesh has at
        most :data:`PLY_SHORT_INDEX_VERTICES` vertices (7 bytes a face instead of 13).
        OBJ: ``v x y z r g b`` (colours in 0..1) and ``vn`` lines, faces ``f a//a b//b c//c`` when
        normals are written.  OFF: ``COFF`` / ``NOFF`` / ``CNOFF`` (colour ``r g b a``, 0..255).
        STL, and the scalar attributes in OBJ and OFF: not written (:func:`unwritable_attributes`).
        Colours are stored as 8-bit in every format.
    binary : bool, default: True
        PLY only: ``False`` writes ascii PLY.
    precision : {"float32", "float64"}, optional
        Type of the positions (PLY: ``float`` / ``double``; text formats: 9 / 17 significant
        digits, each enough to read the same number back).  Default: the vertices' own
        (float64 stays float64, so a round trip is exact; float32 stays float32).

    Returns
    -------
    Path
        The written path.

    Raises
    ------
    ReconIOError
        Unknown extension (named), or the file cannot be written.
    InvalidInputError
        Non-finite vertices or out-of-range faces, an unknown precision.
    """
    path = Path(path)
    ext = _format_of(path)
    validate_mesh(mesh)
    if precision is not None and precision not in PRECISIONS:
        raise InvalidInputError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    v = np.asarray(mesh.vertices)
    if precision is None:
        precision = "float32" if v.dtype == np.float32 else "float64"
    if precision == "float32" and v.dtype != np.float32:
        v32 = float32_positions(v, mesh.faces)
        if v32 is None:
            raise InvalidInputError(f"{path}: float32 positions would leave faces with zero area that have area; "
                                    "write float64 (precision='float64')")
        v = v32
    v = v.astype(precision, copy=False)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if f.size and f.max() >= 2**31:
        raise InvalidInputError(f"{path}: vertex index {int(f.max())} does not fit the files' 32-bit indices")
    attrs = mesh.vertex_attributes
    normals = _unit_rows(attrs["normals"]) if "normals" in attrs else None
    colors = _color_bytes(attrs["colors"]) if "colors" in attrs else None
    scalars = {k: a for k, a in attrs.items() if k not in ("colors", "normals")}
    vfmt = "%.9g" if precision == "float32" else "%.17g"
    try:
        with atomic_write(path, "wb") as fh:
            if ext == ".ply":
                _write_ply(fh, v, f, binary, normals, colors, scalars)
            elif ext == ".obj":
                _write_obj(fh, v, f, vfmt, normals, colors)
            elif ext == ".off":
                _write_off(fh, v, f, vfmt, normals, colors)
            else:
                _write_stl(fh, v, f)
    except OSError as exc:
        if isinstance(exc, ReconIOError):
            raise
        raise ReconIOError(f"{path}: cannot write mesh: {exc.strerror or exc}") from exc
    return path


def _unit_rows(n: np.ndarray) -> np.ndarray:
    """float32 normals, non-finite components as 0 (a reader must not meet NaN)."""
    return np.nan_to_num(np.asarray(n, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)


def _color_bytes(c: np.ndarray) -> np.ndarray:
    """(V, 3) uint8 from colours in 0..1 (clipped; NaN as 0)."""
    c = np.nan_to_num(np.asarray(c, dtype=np.float64), nan=0.0)
    return np.rint(np.clip(c, 0.0, 1.0) * 255.0).astype(np.uint8)


def _write_rows(fh, prefix, a, fmt):
    if a.shape[0] == 0:
        return
    line = ((prefix + " ") if prefix else "") + " ".join([fmt] * a.shape[1]) + "\n"
    fh.write((line * a.shape[0] % tuple(a.ravel().tolist())).encode())


def _write_columns(fh, columns: list[tuple[np.ndarray, str]], prefix: str | None = None):
    """One line per row of the (n,) or (n, k) arrays in ``columns``, each with its printf format."""
    n = columns[0][0].shape[0]
    if n == 0:
        return
    blocks = [a.reshape(n, -1) for a, _ in columns]
    fmts = [" ".join([fmt] * b.shape[1]) for b, (_, fmt) in zip(blocks, columns)]
    line = ((prefix + " ") if prefix else "") + " ".join(fmts) + "\n"
    rows = zip(*[b.tolist() for b in blocks])
    fh.write("".join(line % tuple(x for part in row for x in part) for row in rows).encode())


def _write_obj(fh, v, f, vfmt, normals, colors):
    fh.write(b"# written by recon\n")
    if colors is not None:  # 8-bit steps, printed so that each reads back to the same byte
        _write_columns(fh, [(v, vfmt), (colors / 255.0, "%.6g")], "v")
    else:
        _write_rows(fh, "v", v, vfmt)
    if normals is not None:
        _write_rows(fh, "vn", normals, "%.9g")
        if len(f):
            fh.write(("f %d//%d %d//%d %d//%d\n" * len(f) % tuple(np.repeat(f + 1, 2, axis=1).ravel().tolist())).encode())
    else:
        _write_rows(fh, "f", f + 1, "%d")


def _write_off(fh, v, f, vfmt, normals, colors):
    keyword = ("C" if colors is not None else "") + ("N" if normals is not None else "") + "OFF"
    fh.write(f"{keyword}\n{v.shape[0]} {f.shape[0]} 0\n".encode())
    columns = [(v, vfmt)]
    if normals is not None:
        columns.append((normals, "%.9g"))
    if colors is not None:  # geomview order: x y z [nx ny nz] [r g b a]; MeshLab's 0..255 integers
        columns.append((np.column_stack([colors, np.full(len(colors), 255, np.uint8)]), "%d"))
    if len(columns) == 1:
        _write_rows(fh, None, v, vfmt)
    else:
        _write_columns(fh, columns)
    _write_rows(fh, "3", f, "%d")


def _ply_vertex_dtype(v, normals, colors, scalars) -> np.dtype:
    fields = [(c, "<f8" if v.dtype == np.float64 else "<f4") for c in "xyz"]
    if normals is not None:
        fields += [(c, "<f4") for c in ("nx", "ny", "nz")]
    if colors is not None:
        fields += [(c, "u1") for c in ("red", "green", "blue")]
    fields += [(k, np.dtype(a.dtype.name).newbyteorder("<")) for k, a in scalars.items()]
    return np.dtype(fields)


PLY_SHORT_INDEX_VERTICES = 2**16
"""Binary PLY faces index a mesh of at most this many vertices with ``uint16`` (7 bytes a face, not 13)."""


def _write_ply(fh, v, f, binary, normals=None, colors=None, scalars=None):
    scalars = scalars or {}
    dt = _ply_vertex_dtype(v, normals, colors, scalars)
    fmt = "binary_little_endian" if binary else "ascii"
    props = "".join(f"property {_PLY_TYPE_OF[dt[name].name]} {name}\n" for name in dt.names)
    # the narrowest index every reader takes: "uint16" (meshio does not know "ushort"), else "int"
    short = binary and v.shape[0] <= PLY_SHORT_INDEX_VERTICES
    header = (
        f"ply\nformat {fmt} 1.0\ncomment written by recon\nelement vertex {v.shape[0]}\n"
        f"{props}element face {f.shape[0]}\n"
        f"property list uchar {'uint16' if short else 'int'} vertex_indices\nend_header\n"
    )
    fh.write(header.encode("ascii"))
    vfmt = "%.17g" if v.dtype == np.float64 else "%.9g"
    if not binary:
        columns = [(v, vfmt)]
        if normals is not None:
            columns.append((normals, "%.9g"))
        if colors is not None:
            columns.append((colors, "%d"))
        columns += [(a, "%d" if a.dtype.kind in "iu" else ("%.17g" if a.dtype == np.float64 else "%.9g"))
                    for a in scalars.values()]
        if len(columns) == 1:
            _write_rows(fh, None, v, vfmt)
        else:
            _write_columns(fh, columns)
        _write_rows(fh, "3", f, "%d")
        return
    rec = np.empty(v.shape[0], dtype=dt)
    for j, c in enumerate("xyz"):
        rec[c] = v[:, j]
    if normals is not None:
        for j, c in enumerate(("nx", "ny", "nz")):
            rec[c] = normals[:, j]
    if colors is not None:
        for j, c in enumerate(("red", "green", "blue")):
            rec[c] = colors[:, j]
    for k, a in scalars.items():
        rec[k] = a
    fh.write(rec.tobytes())
    frec = np.zeros(f.shape[0], dtype=np.dtype([("n", "u1"), ("i", "<u2" if short else "<i4", (3,))]))
    frec["n"] = 3
    frec["i"] = f
    fh.write(frec.tobytes())


def _write_stl(fh, v, f):
    rec = np.zeros(f.shape[0], dtype=_STL_DTYPE)
    p = v[f].astype(np.float64)
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    rec["normal"] = np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)
    rec["corners"] = p
    head = b"binary STL written by recon".ljust(80, b" ")
    fh.write(head + np.array([f.shape[0]], dtype="<u4").tobytes() + rec.tobytes())

