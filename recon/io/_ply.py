"""PLY: the one header parser and body walkers, and the point (vertex) reader.

Why our own: Open3D's reader hands back an empty cloud on any failure (a truncated body, a header
that lies), keeps only float32, and cannot say where a file went wrong.  This reader returns every
scalar property of the ``vertex`` element at its stored precision and walks every other element
(faces, the Cyberware ``range_grid``), whether it comes before or after the vertices.

The header parser and the element walkers here are shared with the mesh reader
(:mod:`recon.io.mesh`).  They are total and linear: the magic is checked on the first bytes, the
header is bounded (`MAX_HEADER_BYTES`), every count is checked against what the file can hold
before anything is allocated, every record walked makes progress, and no message quotes the file
(elements are named by index, and by name only when it is one of the standard names).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from recon.errors import InvalidInputError, ReconIOError
from recon.io._limits import check_read_budget, regular_file_size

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
FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
MAX_HEADER_BYTES = 64 * 1024
# element names a message may quote (anything else is named by its index only)
_STANDARD_NAMES = frozenset({"vertex", "face", "edge", "range_grid", "material", "tristrips"})
# bytes that may pad a binary body after its last element
_PADDING = b" \t\r\n\0"
# a parsed ascii PLY holds each line, its tokens and a float64 per token: bytes of memory per file byte
ASCII_BYTES_PER_BYTE = 12
BINARY_BYTES_PER_BYTE = 3


@dataclass
class PlyElement:
    name: str
    count: int
    index: int = 0
    # (name, type code) for scalars; (name, count type code, item type code) for lists
    properties: list = field(default_factory=list)

    @property
    def has_lists(self) -> bool:
        return any(len(p) == 3 for p in self.properties)

    @property
    def label(self) -> str:
        """How messages name the element: its standard name, else its position in the header."""
        return f"element '{self.name}'" if self.name in _STANDARD_NAMES else f"element {self.index}"

    def min_record_bytes(self) -> int:
        """Binary bytes of one record when every list is empty."""
        return sum(np.dtype(p[1]).itemsize for p in self.properties)


@dataclass
class PlyHeader:
    format: str
    elements: list
    body_start: int  # byte offset of the body
    header_lines: int  # lines up to and including end_header (body line i is file line header_lines + i + 1)

    def element(self, name):
        return next((e for e in self.elements if e.name == name), None)


def _end_of_header(raw: bytes, path) -> tuple[int, int]:
    """(offset of 'end_header', offset of the body) within the first MAX_HEADER_BYTES."""
    start = 0
    limit = min(len(raw), MAX_HEADER_BYTES)
    while True:
        end = raw.find(b"end_header", start, limit)
        if end < 0:
            if len(raw) >= MAX_HEADER_BYTES:
                raise InvalidInputError(
                    f"{path}: PLY header has no 'end_header' line in its first {MAX_HEADER_BYTES} bytes"
                )
            raise InvalidInputError(f"{path}: PLY header has no 'end_header' line")
        if raw[end - 1:end] in (b"\n", b"\r"):
            break
        start = end + 1
    pos = end + len(b"end_header")
    while raw[pos:pos + 1] in (b" ", b"\t"):
        pos += 1
    if raw[pos:pos + 2] == b"\r\n":
        return end, pos + 2
    if raw[pos:pos + 1] in (b"\n", b"\r"):
        return end, pos + 1
    if pos >= len(raw):
        return end, pos  # the file ends with the header
    raise InvalidInputError(f"{path}: PLY header: 'end_header' at byte {end} is not alone on its line")


def parse_header(raw: bytes, path) -> PlyHeader:
    """Parse the header at the start of ``raw`` (the file, or at least its first MAX_HEADER_BYTES).

    Raises
    ------
    InvalidInputError
        No ``ply`` magic, no ``end_header`` within MAX_HEADER_BYTES, unknown format or type,
        a negative or malformed count, duplicate element or property names, a stray line.
    """
    if not (raw[:3] == b"ply" and raw[3:4] in (b"\n", b"\r")):
        raise InvalidInputError(f"{path}: not a PLY file (expected 'ply' magic on line 1)")
    end, body_start = _end_of_header(raw, path)
    text = raw[:end].decode("latin-1")
    fmt = None
    elements: list[PlyElement] = []
    lines = text.splitlines()
    for lineno, line in enumerate(lines, start=1):
        tok = line.split()
        if lineno == 1:
            if tok != ["ply"]:
                raise InvalidInputError(f"{path}: not a PLY file (expected 'ply' alone on line 1)")
            continue
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        where = f"{path}: PLY header line {lineno}"
        if tok[0] == "format":
            if fmt is not None:
                raise InvalidInputError(f"{where}: a second 'format' line")
            if len(tok) != 3 or tok[1] not in FORMATS:
                raise InvalidInputError(
                    f"{where}: unknown format, expected 'format ascii|binary_little_endian|binary_big_endian 1.0'"
                )
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3:
                raise InvalidInputError(f"{where}: expected 'element NAME COUNT'")
            try:
                count = int(tok[2])
            except ValueError:
                raise InvalidInputError(f"{where}: element count is not an integer") from None
            if count < 0:
                raise InvalidInputError(f"{where}: element count is negative")
            if any(e.name == tok[1] for e in elements):
                raise InvalidInputError(f"{where}: element name repeats that of an earlier element")
            elements.append(PlyElement(tok[1], count, len(elements)))
        elif tok[0] == "property":
            if not elements:
                raise InvalidInputError(f"{where}: property before any element")
            el = elements[-1]
            if len(tok) >= 2 and tok[1] == "list":
                if len(tok) != 5 or tok[2] not in PLY_TYPES or tok[3] not in PLY_TYPES:
                    raise InvalidInputError(
                        f"{where}: expected 'property list COUNT_TYPE ITEM_TYPE NAME' with PLY types"
                    )
                if np.dtype(PLY_TYPES[tok[2]]).kind not in "ui":
                    raise InvalidInputError(f"{where}: a list's count type must be an integer type")
                prop = (tok[4], PLY_TYPES[tok[2]], PLY_TYPES[tok[3]])
            else:
                if len(tok) != 3 or tok[1] not in PLY_TYPES:
                    raise InvalidInputError(f"{where}: expected 'property TYPE NAME' with a PLY type")
                prop = (tok[2], PLY_TYPES[tok[1]])
            if any(p[0] == prop[0] for p in el.properties):
                raise InvalidInputError(f"{where}: {el.label} has two properties of the same name")
            el.properties.append(prop)
        else:
            raise InvalidInputError(f"{where}: not a PLY header keyword (format, element, property, comment)")
    if fmt is None:
        raise InvalidInputError(f"{path}: PLY header has no 'format' line")
    header_lines = len(raw[:body_start].splitlines())
    return PlyHeader(fmt, elements, body_start, header_lines)


def read_ply_file(path, *, what: str = "PLY") -> tuple[bytes, PlyHeader]:
    """The bytes of a PLY file and its header: magic and header checked on the first bytes, the
    whole file read only when its parse fits the memory limit."""
    with open(path, "rb") as fh:
        size = regular_file_size(fh, path)
        head = fh.read(MAX_HEADER_BYTES)
        if not head:
            raise ReconIOError(f"{path}: empty file")
        header = parse_header(head, path)
        factor = ASCII_BYTES_PER_BYTE if header.format == "ascii" else BINARY_BYTES_PER_BYTE
        check_read_budget(path, size, factor, f"{header.format} {what}")
        raw = head + fh.read(max(0, size - len(head)))
    return raw, header


# --------------------------------------------------------------------------- binary bodies


def binary_element(raw: bytes, offset: int, el: PlyElement, endian: str, path, want_list: str | None = None):
    """Walk one binary element from ``offset``.

    Returns
    -------
    end : int
        Offset just after the element.
    records : structured ndarray or None
        The records (a view of ``raw``) when the element has no list property.
    lists : (counts (n,) int64, items (sum counts,) int64) or None
        The list property named ``want_list``, when asked for (it must have integer items).

    Raises
    ------
    ReconIOError
        The file ends before the records the header declares (expected and found bytes named).
    InvalidInputError
        A negative list count (element, record and byte offset named).
    """
    n = el.count
    rem = len(raw) - offset
    if not el.has_lists:
        dt = np.dtype([(p[0], endian + p[1]) for p in el.properties])
        need = n * dt.itemsize
        if need > rem:
            raise ReconIOError(
                f"{path}: truncated binary PLY body: {el.label}: {n} records of {dt.itemsize} bytes need bytes "
                f"{offset}..{offset + need}, file has {len(raw)}"
            )
        return offset + need, np.frombuffer(raw, dt, n, offset), None
    least = n * el.min_record_bytes()
    if least > rem:
        raise ReconIOError(
            f"{path}: truncated binary PLY body: {el.label}: {n} records of at least {el.min_record_bytes()} "
            f"bytes need at least {least} bytes from byte {offset}, file has {rem} left"
        )
    if n == 0:
        return offset, None, ((np.zeros(0, np.int64), np.zeros(0, np.int64)) if want_list else None)
    got = _uniform_lists(raw, offset, el, endian, path, want_list)
    if got is None:
        got = _walk_lists(raw, offset, el, endian, path, want_list)
    return got[0], None, got[1]


def _read_count(raw, pos, ct: str, endian: str, el, i, path) -> int:
    size = np.dtype(ct).itemsize
    if pos + size > len(raw):
        raise ReconIOError(
            f"{path}: truncated binary PLY body: {el.label} record {i}: list count at byte {pos} "
            f"needs {size} bytes, file has {len(raw)}"
        )
    k = int.from_bytes(raw[pos:pos + size], "little" if endian == "<" else "big", signed=ct[0] == "i")
    if k < 0:
        raise InvalidInputError(f"{path}: {el.label} record {i}: negative list count at byte {pos}")
    return k


def _uniform_lists(raw, offset, el, endian, path, want_list):
    """Fast path: every record's lists as long as the first record's; None when they are not."""
    fields, pos = [], offset
    for j, p in enumerate(el.properties):
        if len(p) == 2:
            fields.append((f"s{j}", endian + p[1]))
            pos += np.dtype(p[1]).itemsize
        else:
            k = _read_count(raw, pos, p[1], endian, el, 0, path)
            if pos + np.dtype(p[1]).itemsize + k * np.dtype(p[2]).itemsize > len(raw):
                return None  # the first record alone overruns the file: the record walk says where
            fields.append((f"n{j}", endian + p[1]))
            fields.append((f"l{j}", endian + p[2], (k,)))
            pos += np.dtype(p[1]).itemsize + k * np.dtype(p[2]).itemsize
    dt = np.dtype(fields)
    n = el.count
    if n * dt.itemsize > len(raw) - offset:
        return None
    arr = np.frombuffer(raw, dt, n, offset)
    for j, p in enumerate(el.properties):
        if len(p) == 3 and not (arr[f"n{j}"] == dt[f"l{j}"].shape[0]).all():
            return None
    lists = None
    if want_list is not None:
        j = next(j for j, p in enumerate(el.properties) if p[0] == want_list)
        col = arr[f"l{j}"].reshape(n, -1)
        lists = (np.full(n, col.shape[1], dtype=np.int64), _as_index(col.ravel(), el, path))
    return offset + n * dt.itemsize, lists


def _walk_lists(raw, offset, el, endian, path, want_list):
    """Record by record; each record advances by at least its count fields, so this is linear."""
    props = [(len(p) == 3, np.dtype(p[1]).itemsize, p[1], np.dtype(p[2]).itemsize if len(p) == 3 else 0,
              p[0] == want_list) for p in el.properties]
    starts, counts = [], []
    pos, size = offset, len(raw)
    for i in range(el.count):
        for is_list, ts, ct, isz, wanted in props:
            if not is_list:
                pos += ts
                continue
            k = _read_count(raw, pos, ct, endian, el, i, path)
            pos += ts
            if pos + k * isz > size:
                raise ReconIOError(
                    f"{path}: truncated binary PLY body: {el.label} record {i}: a list of {k} items at byte "
                    f"{pos} needs {k * isz} bytes, file has {size - pos} left"
                )
            if wanted:
                starts.append(pos)
                counts.append(k)
            pos += k * isz
        if pos > size:
            raise ReconIOError(f"{path}: truncated binary PLY body: {el.label} record {i} ends past byte {size}")
    if want_list is None:
        return pos, None
    p = next(p for p in el.properties if p[0] == want_list)
    isz = np.dtype(p[2]).itemsize
    counts = np.asarray(counts, dtype=np.int64)
    starts = np.asarray(starts, dtype=np.int64)
    first = np.repeat(starts - np.concatenate([[0], np.cumsum(counts)[:-1]]) * isz, counts)
    item_pos = first + np.arange(int(counts.sum()), dtype=np.int64) * isz
    u8 = np.frombuffer(raw, np.uint8)
    items = u8[(item_pos[:, None] + np.arange(isz)).ravel()].view(endian + p[2])
    return pos, (counts, _as_index(items, el, path))


def _as_index(items: np.ndarray, el, path) -> np.ndarray:
    if items.dtype.kind not in "ui":
        raise InvalidInputError(f"{path}: {el.label}: vertex index lists must have an integer item type")
    return items.astype(np.int64)


def binary_walk(raw: bytes, header: PlyHeader, path, want: dict) -> dict:
    """Walk every element of a binary body; ``want`` maps element name -> list property name or None.

    Returns element name -> (records, lists) for the wanted elements.  Bytes after the last
    element other than padding (spaces, newlines, NULs) are refused: the header declares fewer
    records than the file holds.
    """
    endian = "<" if header.format == "binary_little_endian" else ">"
    offset, out = header.body_start, {}
    for el in header.elements:
        end, records, lists = binary_element(raw, offset, el, endian, path, want.get(el.name))
        if el.name in want:
            out[el.name] = (records, lists)
        offset = end
    tail = raw[offset:]
    if tail.strip(_PADDING):
        raise InvalidInputError(
            f"{path}: binary PLY body has {len(tail)} bytes after its last element (from byte {offset}): "
            f"the header declares fewer records than the file holds"
        )
    return out


# --------------------------------------------------------------------------- ascii bodies


def ascii_lines(raw: bytes, header: PlyHeader, path) -> dict:
    """Element name -> (its lines, file line number of its first line), every count checked.

    Each record is one line.  Blank lines after the last element are allowed; any other extra
    line is refused (the header declares fewer records than the file holds).
    """
    lines = raw[header.body_start:].splitlines()
    n_lines = len(lines)
    while lines and not lines[-1].strip():
        lines.pop()
    pos, out = 0, {}
    for el in header.elements:
        if el.count > len(lines) - pos:
            raise ReconIOError(
                f"{path}: truncated: {el.label} declares {el.count} lines, found {max(0, len(lines) - pos)} "
                f"(ASCII PLY body from line {header.header_lines + 1} has {n_lines} lines)"
            )
        out[el.name] = (lines[pos:pos + el.count], header.header_lines + pos + 1)
        pos += el.count
    if pos < len(lines):
        raise InvalidInputError(
            f"{path}: ASCII PLY body has {len(lines) - pos} lines after its last element (from line "
            f"{header.header_lines + pos + 1}): the header declares fewer records than the file holds"
        )
    return out


def ascii_table(lines: list, m: int, path, first_line: int, what: str) -> np.ndarray:
    """(len(lines), m) float64 from lines of ``m`` numbers each; the first bad line is named."""
    tokens = b" ".join(lines).split()
    if len(tokens) == len(lines) * m:
        try:
            return np.array(tokens, dtype=np.float64).reshape(len(lines), m)
        except ValueError:
            pass
    for i, line in enumerate(lines):
        tok = line.split()
        if len(tok) != m:
            raise InvalidInputError(f"{path}: line {first_line + i}: expected {m} {what} values, got {len(tok)}")
        try:
            [float(t) for t in tok]
        except ValueError:
            raise InvalidInputError(f"{path}: line {first_line + i}: a {what} value is not a number") from None
    raise InvalidInputError(f"{path}: {what} values are not numbers")  # unreachable: a line above fails


def ascii_lists(lines: list, el: PlyElement, path, first_line: int, want_list: str):
    """(counts, items) of the list ``want_list`` of an ascii element; every token of every line checked."""
    props = el.properties
    if len(props) == 1 and lines:
        tokens = b" ".join(lines).split()
        try:
            arr = np.array(tokens, dtype=np.int64)
        except (ValueError, OverflowError):
            arr = None
        if arr is not None and arr.size == 4 * len(lines) and (arr[0::4] == 3).all():
            return np.full(len(lines), 3, np.int64), arr.reshape(-1, 4)[:, 1:].ravel()
    counts, flat = [], []
    for i, line in enumerate(lines):
        tok = line.split()
        where = f"{path}: line {first_line + i}"
        j = 0
        for p in props:
            if j >= len(tok):
                raise InvalidInputError(f"{where}: {el.label} record has fewer values than its properties")
            if len(p) == 2:
                j += 1
                continue
            k = _int_token(tok[j], where, "list count")
            if k < 0 or k > len(tok) - j - 1:
                raise InvalidInputError(
                    f"{where}: {el.label} list count {k} does not match the {len(tok) - j - 1} values after it"
                )
            if p[0] == want_list:
                counts.append(k)
                flat.extend(_int_token(t, where, "vertex index") for t in tok[j + 1:j + 1 + k])
            j += 1 + k
        if j != len(tok):
            raise InvalidInputError(f"{where}: {el.label} record has {len(tok) - j} values more than its properties")
    return np.array(counts, np.int64), np.array(flat, np.int64)


_INT64_BOUND = 2**62


def _int_token(t: bytes, where: str, what: str) -> int:
    try:
        v = int(t)
    except ValueError:
        raise InvalidInputError(f"{where}: a {what} is not an integer") from None
    if abs(v) >= _INT64_BOUND:
        raise InvalidInputError(f"{where}: a {what} is out of range (|value| >= 2**62)")
    return v


# --------------------------------------------------------------------------- the point reader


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
    raw, header = read_ply_file(path, what="PLY")
    vert = header.element("vertex")
    if vert is None:
        raise InvalidInputError(f"{path}: PLY has no 'vertex' element ({len(header.elements)} other elements)")
    if vert.has_lists:
        raise InvalidInputError(f"{path}: list properties in the vertex element are not supported")
    pnames = [p[0] for p in vert.properties]
    for c in "xyz":
        if c not in pnames:
            raise InvalidInputError(f"{path}: vertex element has no '{c}' property ({len(pnames)} properties)")
    info = {"format": "ply", "encoding": header.format, "elements": {e.name: e.count for e in header.elements}}
    if header.format == "ascii":
        rows, first_line = ascii_lines(raw, header, path)["vertex"]
        table = ascii_table(rows, len(vert.properties), path, first_line, "vertex")
        # integer properties (colours) keep their type so their range is known; floats stay float64
        cols = {}
        for j, p in enumerate(vert.properties):
            col = table[:, j]
            if np.dtype(p[1]).kind in "ui":
                info_t = np.iinfo(p[1])
                bad = ~((col >= info_t.min) & (col <= info_t.max) & (col == np.floor(col)))
                if bad.any():
                    raise InvalidInputError(
                        f"{path}: line {first_line + int(np.flatnonzero(bad)[0])}: vertex property {j} is declared "
                        f"{np.dtype(p[1]).name} but holds a value outside its integers {info_t.min}..{info_t.max}"
                    )
                col = col.astype(p[1])
            cols[p[0]] = col
    else:
        rec = binary_walk(raw, header, path, {"vertex": None})["vertex"][0]
        cols = {p[0]: rec[p[0]].astype(np.dtype(p[1]).newbyteorder("=")) for p in vert.properties}
    if "face" in info["elements"]:
        info["faces"] = info["elements"]["face"]
    return cols, info
