"""PLY vertex reader: ASCII (LF or CRLF) and binary (little and big endian).

Why our own: Open3D's reader hands back an empty cloud on any failure (a truncated body, a header
that lies), keeps only float32, and cannot say where a file went wrong.  This reader returns every
scalar property of the ``vertex`` element at its stored precision and skips every other element
(faces, the Cyberware ``range_grid``), whether it comes before or after the vertices.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from recon.errors import InvalidInputError, ReconIOError

# PLY scalar type names (both spellings of the standard) -> numpy type code
PLY_TYPES = {
    "char": "i1", "int8": "i1",
    "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4",
    "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}


@dataclass
class PlyElement:
    name: str
    count: int
    # (name, type code) for scalars; (name, count type code, item type code) for lists
    properties: list = field(default_factory=list)

    @property
    def has_lists(self) -> bool:
        return any(len(p) == 3 for p in self.properties)


def _parse_header(raw: bytes, path: str):
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply"):
        raise InvalidInputError(f"{path}: not a PLY file (expected 'ply' magic on line 1)")
    if end < 0:
        raise InvalidInputError(f"{path}: PLY header has no 'end_header' line")
    nl = raw.find(b"\n", end)
    if nl < 0:
        body_start = len(raw)
    else:
        body_start = nl + 1
    text = raw[:end].decode("latin-1")
    fmt = None
    elements: list[PlyElement] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        tok = line.split()
        if not tok or tok[0] in ("ply", "comment", "obj_info"):
            continue
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise InvalidInputError(f"{path}: line {lineno}: unknown PLY format {line.strip()!r}")
            fmt = tok[1]
        elif tok[0] == "element":
            try:
                elements.append(PlyElement(tok[1], int(tok[2])))
            except (IndexError, ValueError):
                raise InvalidInputError(
                    f"{path}: line {lineno}: expected 'element NAME COUNT', got {line.strip()!r}"
                ) from None
        elif tok[0] == "property":
            if not elements:
                raise InvalidInputError(f"{path}: line {lineno}: property before any element")
            try:
                if tok[1] == "list":
                    elements[-1].properties.append((tok[4], PLY_TYPES[tok[2]], PLY_TYPES[tok[3]]))
                else:
                    elements[-1].properties.append((tok[2], PLY_TYPES[tok[1]]))
            except (IndexError, KeyError):
                raise InvalidInputError(
                    f"{path}: line {lineno}: bad property line {line.strip()!r}"
                ) from None
        else:
            raise InvalidInputError(f"{path}: line {lineno}: unexpected PLY header line {line.strip()!r}")
    if fmt is None:
        raise InvalidInputError(f"{path}: PLY header has no 'format' line")
    return fmt, elements, body_start, text.count("\n") + 2



def _binary_element_size(raw, offset, el: PlyElement, endian: str, path: str) -> int:
    """Byte length of one binary element block starting at offset (walks list counts if needed)."""
    if not el.has_lists:
        return el.count * sum(np.dtype(p[1]).itemsize for p in el.properties)
    # Lists: walk row by row.  Only elements that precede the vertices need this (rare).
    pos = offset
    for _ in range(el.count):
        for p in el.properties:
            if len(p) == 2:
                pos += np.dtype(p[1]).itemsize
            else:
                ct = np.dtype(p[1]).newbyteorder(endian)
                if pos + ct.itemsize > len(raw):
                    raise ReconIOError(f"{path}: truncated PLY body at byte {pos} in element {el.name!r}")
                n = int(np.frombuffer(raw, ct, 1, pos)[0])
                pos += ct.itemsize + n * np.dtype(p[2]).itemsize
    return pos - offset


def read_ply_vertices(path: str) -> tuple[dict, dict]:
    """Read the ``vertex`` element of a PLY file.

    Parameters
    ----------
    path : str
        The file.

    Returns
    -------
    columns : dict of str -> (N,) ndarray
        Every scalar vertex property at its stored dtype.
    info : dict
        ``format`` ("ply"), ``encoding``, ``elements`` (name -> count), ``faces`` (count, if any).
    """
    with open(path, "rb") as fh:
        raw = fh.read()
    if not raw:
        raise InvalidInputError(f"{path}: empty file")
    fmt, elements, body_start, _ = _parse_header(raw, path)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise InvalidInputError(f"{path}: PLY has no 'vertex' element (elements: {names})")
    vi = names.index("vertex")
    vert = elements[vi]
    if vert.has_lists:
        raise InvalidInputError(f"{path}: list properties in the vertex element are not supported")
    pnames = [p[0] for p in vert.properties]
    for c in "xyz":
        if c not in pnames:
            raise InvalidInputError(f"{path}: vertex element has no '{c}' property (has {pnames})")
    info = {"format": "ply", "encoding": fmt, "elements": {e.name: e.count for e in elements}}
    n = vert.count
    if fmt == "ascii":
        # Each element instance is one line; the vertices follow the lines of earlier elements.
        first_line = sum(e.count for e in elements[:vi])
        body = raw[body_start:]
        lines = body.splitlines()
        # header occupies lines before the body; line numbers in messages are 1-based file lines
        header_lines = raw[:body_start].count(b"\n")
        if len(lines) < first_line + n:
            raise ReconIOError(
                f"{path}: truncated ASCII PLY body: header declares {n} vertices, file ends at line "
                f"{header_lines + len(lines)} after {max(0, len(lines) - first_line)} of them"
            )
        rows = lines[first_line:first_line + n]
        tokens = b" ".join(rows).split()
        m = len(vert.properties)
        if len(tokens) != n * m:
            for i, r in enumerate(rows):
                if len(r.split()) != m:
                    raise InvalidInputError(
                        f"{path}: line {header_lines + first_line + i + 1}: expected {m} vertex values, "
                        f"got {len(r.split())}"
                    )
        try:
            table = np.array(tokens, dtype=np.float64).reshape(n, m)
        except ValueError as exc:
            raise InvalidInputError(f"{path}: non-numeric vertex value ({exc})") from None
        # integer properties (colours) keep their type so their range is known; floats stay float64
        cols = {p[0]: (table[:, j].astype(p[1]) if np.dtype(p[1]).kind in "ui" else table[:, j])
                for j, p in enumerate(vert.properties)}
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        offset = body_start
        for el in elements[:vi]:
            offset += _binary_element_size(raw, offset, el, endian, path)
        dt = np.dtype([(p[0], np.dtype(p[1]).newbyteorder(endian)) for p in vert.properties])
        need = n * dt.itemsize
        if offset + need > len(raw):
            raise ReconIOError(
                f"{path}: truncated binary PLY body: {n} vertices of {dt.itemsize} bytes need bytes "
                f"{offset}..{offset + need}, file has {len(raw)}"
            )
        rec = np.frombuffer(raw, dt, n, offset)
        cols = {p[0]: rec[p[0]].astype(np.dtype(p[1]).newbyteorder("=")) for p in vert.properties}
    if "face" in info["elements"]:
        info["faces"] = info["elements"]["face"]
    return cols, info
