"""PCD reader: ascii, binary and binary_compressed (LZF), organized or not.

Why our own: Open3D reads the data but drops the VIEWPOINT, returns an empty cloud on a corrupt or
truncated file, and cannot say what went wrong.  The LZF decoder is a few lines of numba.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from recon.errors import InvalidInputError, ReconIOError

# PCD TYPE letter + SIZE -> numpy type code
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4",
              ("U", 8): "u8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"}


@njit(cache=True)
def _lzf_decompress(src, dst):
    """Decode LZF ``src`` into ``dst``; return bytes written, or -1 on a malformed stream."""
    ip = 0
    op = 0
    n_in = src.shape[0]
    n_out = dst.shape[0]
    while ip < n_in:
        ctrl = np.int64(src[ip])
        ip += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            ln = ctrl + 1
            if ip + ln > n_in or op + ln > n_out:
                return -1
            for i in range(ln):
                dst[op + i] = src[ip + i]
            ip += ln
            op += ln
        else:  # back reference
            ln = ctrl >> 5
            ref = op - ((ctrl & 0x1F) << 8) - 1
            if ln == 7:
                if ip >= n_in:
                    return -1
                ln += np.int64(src[ip])
                ip += 1
            if ip >= n_in:
                return -1
            ref -= np.int64(src[ip])
            ip += 1
            ln += 2
            if ref < 0 or op + ln > n_out:
                return -1
            for i in range(ln):  # byte by byte: the reference may overlap the output
                dst[op + i] = dst[ref + i]
            op += ln
    return op


# the most one LZF byte can expand to: a 3-byte back reference copies 7 + 255 + 2 = 264 bytes
LZF_MAX_RATIO = 88
_HEADER_KEYS = ("VERSION", "FIELDS", "COLUMNS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT",
                "POINTS", "DATA")
_HEADER_BYTES = 1 << 16  # a PCD header is a few hundred bytes; more than this is not one
_HEADER_LINES = 50


def lzf_decompress(data, expected: int) -> np.ndarray | None:
    """LZF-decode ``data`` that should expand to exactly ``expected`` bytes; None if it does not."""
    out = np.empty(expected, np.uint8)
    n = _lzf_decompress(np.frombuffer(data, np.uint8), out)
    return out if n == expected else None


def _read_header(path, fh) -> tuple[dict[str, tuple[int, list[str]]], int, int]:
    """Header keyword -> (line number, values), the byte where the data starts, the DATA line number.

    Every line must start with a known keyword (or be a comment): the first that does not ends
    the read, so a file that is not a PCD is refused on its first line, whatever its size.
    """
    head = fh.read(_HEADER_BYTES)
    hdr: dict[str, tuple[int, list[str]]] = {}
    pos = 0
    lineno = 0
    while True:
        nl = head.find(b"\n", pos)
        if nl < 0:
            raise InvalidInputError(
                f"{path}: PCD header has no DATA line in its first {len(head)} bytes (header only or not a PCD)"
            )
        lineno += 1
        line = head[pos:nl].decode("latin-1").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            if lineno >= _HEADER_LINES:
                break
            continue
        tok = line.split()
        key = tok[0].upper()
        if key not in _HEADER_KEYS:
            raise InvalidInputError(
                f"{path}: line {lineno}: expected a PCD header keyword ({', '.join(_HEADER_KEYS)}): not a PCD file"
            )
        key = "FIELDS" if key == "COLUMNS" else key
        if key in hdr:
            raise InvalidInputError(f"{path}: line {lineno}: PCD header gives {key} twice (also line {hdr[key][0]})")
        hdr[key] = (lineno, tok[1:])
        if key == "DATA":
            return hdr, pos, lineno
        if lineno >= _HEADER_LINES:
            break
    raise InvalidInputError(f"{path}: no PCD DATA line in the first {_HEADER_LINES} lines")


def _ints(path, hdr, key, default=None, *, minimum=1) -> list[int]:
    if key not in hdr:
        if default is None:
            raise InvalidInputError(f"{path}: PCD header has no {key} line")
        return default
    lineno, vals = hdr[key]
    try:
        out = [int(v) for v in vals]
    except ValueError:
        out = None
    if not out or any(v < minimum for v in out):
        raise InvalidInputError(f"{path}: line {lineno}: PCD {key} expects integers >= {minimum}")
    return out


def _one_int(path, hdr, key, default=None, *, minimum=1) -> int:
    vals = _ints(path, hdr, key, None if default is None else [default], minimum=minimum)
    if len(vals) != 1:
        raise InvalidInputError(f"{path}: line {hdr[key][0]}: PCD {key} expects one integer, got {len(vals)} values")
    return vals[0]


def read_pcd(path: str, *, limit: int | None = None) -> tuple[dict, dict]:
    """Read a PCD file.

    The header is checked before any data is read: known keywords only, one SIZE/TYPE/COUNT per
    field, positive WIDTH/HEIGHT/COUNT, POINTS = WIDTH * HEIGHT; then the body's length against
    POINTS (truncated: `ReconIOError`), and what the data will take against ``limit`` bytes
    (`ResourceLimitError`; default: half the available memory), binary_compressed included,
    before decompressing.

    Returns
    -------
    columns : dict of str -> (N,) or (N, COUNT) ndarray
        One entry per FIELD (``_`` padding fields dropped), N = WIDTH * HEIGHT.
    info : dict
        ``format`` ("pcd"), ``encoding``, ``width``, ``height``, ``organized``,
        ``viewpoint`` (7 floats: tx ty tz qw qx qy qz).
    """
    import os

    from recon.io._ascii import iter_line_chunks, read_table
    from recon.io._limits import CLOUD_BYTES_PER_POINT, check_memory, memory_limit

    limit = memory_limit(limit)
    file_size = os.path.getsize(path)
    if file_size == 0:
        raise InvalidInputError(f"{path}: empty file")
    with open(path, "rb") as fh:
        hdr, pos, data_line = _read_header(path, fh)
        if "FIELDS" not in hdr or not hdr["FIELDS"][1]:
            raise InvalidInputError(f"{path}: PCD header has no FIELDS line")
        fields = hdr["FIELDS"][1]
        nf = len(fields)
        sizes = _ints(path, hdr, "SIZE")
        types = [t.upper() for t in hdr.get("TYPE", (0, []))[1]]
        if "TYPE" not in hdr:
            raise InvalidInputError(f"{path}: PCD header has no TYPE line")
        counts = _ints(path, hdr, "COUNT", [1] * nf)
        if not (nf == len(sizes) == len(types) == len(counts)):
            raise InvalidInputError(
                f"{path}: PCD header lists {nf} FIELDS but {len(sizes)} SIZE, {len(types)} TYPE, "
                f"{len(counts)} COUNT entries"
            )
        width = _one_int(path, hdr, "WIDTH")
        height = _one_int(path, hdr, "HEIGHT", 1)
        npts = _one_int(path, hdr, "POINTS", width * height)
        if width * height != npts:
            raise InvalidInputError(f"{path}: line {hdr['POINTS'][0]}: PCD POINTS {npts} != WIDTH*HEIGHT {width}*{height}")
        seen = set()
        for i, f in enumerate(fields):
            if f != "_" and f in seen:
                raise InvalidInputError(f"{path}: line {hdr['FIELDS'][0]}: PCD FIELDS names field {i + 1} twice")
            seen.add(f)
        for c in "xyz":
            if c not in fields:
                raise InvalidInputError(f"{path}: PCD has no '{c}' field (FIELDS line {hdr['FIELDS'][0]})")
            if counts[fields.index(c)] != 1:
                raise InvalidInputError(f"{path}: PCD field '{c}' must have COUNT 1 (COUNT line {hdr['COUNT'][0]})")
        dtypes = []
        for i, (t, s) in enumerate(zip(types, sizes)):
            if (t, s) not in _PCD_TYPES:
                raise InvalidInputError(
                    f"{path}: PCD field {i + 1}: unsupported TYPE/SIZE (expected F 4|8, U or I 1|2|4|8)"
                )
            dtypes.append(np.dtype(_PCD_TYPES[(t, s)]))
        viewpoint = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
        if "VIEWPOINT" in hdr:
            vl, vals = hdr["VIEWPOINT"]
            try:
                viewpoint = [float(v) for v in vals]
            except ValueError:
                viewpoint = []
            if len(viewpoint) != 7 or not np.all(np.isfinite(viewpoint)):
                raise InvalidInputError(f"{path}: line {vl}: PCD VIEWPOINT needs 7 finite numbers (tx ty tz qw qx qy qz)")
        dl, dvals = hdr["DATA"]
        encoding = dvals[0].lower() if len(dvals) == 1 else ""
        if encoding not in ("ascii", "binary", "binary_compressed"):
            raise InvalidInputError(f"{path}: line {dl}: PCD DATA expects ascii, binary or binary_compressed")
        info = {"format": "pcd", "encoding": encoding, "width": width, "height": height,
                "organized": height > 1, "viewpoint": viewpoint}
        body_len = file_size - pos
        ncol = sum(counts)
        point_size = sum(dt.itemsize * c for dt, c in zip(dtypes, counts))
        cols: dict[str, np.ndarray] = {}
        fh.seek(pos)
        if encoding == "ascii":
            # a value takes at least a digit and a separator: the body holds at most this many rows
            rows = min(npts, (body_len + 1) // (2 * ncol))
            check_memory(path, rows * (ncol * 8 * 2 + CLOUD_BYTES_PER_POINT), limit, f"{rows:,} points of {ncol} values")
            table = read_table(iter_line_chunks(fh, path, data_line + 1), path, ncol=ncol, limit=limit,
                               max_rows=npts, comments=(), what="values (FIELDS x COUNT)",
                               bytes_per_row=CLOUD_BYTES_PER_POINT)
            if len(table) < npts:
                raise ReconIOError(
                    f"{path}: truncated ASCII PCD: header says {npts} points, body has {len(table)} lines"
                )
            j = 0
            for f, c, dt in zip(fields, counts, dtypes):
                block = table[:, j:j + c]
                j += c
                if dt.kind in "ui" and f in ("rgb", "rgba"):
                    block = block.astype(dt)
                cols[f] = block[:, 0] if c == 1 else block
        elif encoding == "binary":
            need = npts * point_size
            if body_len < need:
                raise ReconIOError(
                    f"{path}: truncated binary PCD body: {npts} points x {point_size} bytes = {need} bytes "
                    f"from byte {pos}, file has {body_len}"
                )
            check_memory(path, 2 * need + npts * CLOUD_BYTES_PER_POINT, limit, f"{npts:,} points of {point_size} bytes")
            body = fh.read(need)
            rec_dt = np.dtype([(f"f{i}", dt.newbyteorder("<"), (c,)) for i, (dt, c) in enumerate(zip(dtypes, counts))])
            rec = np.frombuffer(body, rec_dt, npts)
            for i, f in enumerate(fields):
                a = np.ascontiguousarray(rec[f"f{i}"])
                cols[f] = a[:, 0] if counts[i] == 1 else a
        else:
            if body_len < 8:
                raise ReconIOError(f"{path}: truncated binary_compressed PCD: no size words at byte {pos}")
            csize, usize = (int(v) for v in np.frombuffer(fh.read(8), "<u4", 2))
            if usize != npts * point_size:
                raise InvalidInputError(
                    f"{path}: corrupt binary_compressed PCD: uncompressed size {usize} (byte {pos + 4}) != "
                    f"{npts} points x {point_size} bytes"
                )
            if body_len < 8 + csize:
                raise ReconIOError(
                    f"{path}: truncated binary_compressed PCD: {csize} compressed bytes declared at byte "
                    f"{pos}, file has {body_len - 8}"
                )
            if usize > LZF_MAX_RATIO * csize:
                raise ReconIOError(
                    f"{path}: corrupt binary_compressed PCD: {csize} compressed bytes (byte {pos}) cannot "
                    f"expand to the {usize} bytes declared (LZF expands at most {LZF_MAX_RATIO}x)"
                )
            check_memory(path, csize + 2 * usize + npts * CLOUD_BYTES_PER_POINT, limit,
                         f"{csize:,} compressed bytes expanding to {usize:,}")
            data = lzf_decompress(fh.read(csize), usize)
            if data is None:
                raise ReconIOError(f"{path}: corrupt binary_compressed PCD: LZF stream from byte {pos + 8} does not decode")
            # binary_compressed stores each field for all points contiguously (structure of arrays)
            off = 0
            for f, c, dt in zip(fields, counts, dtypes):
                nbytes = npts * c * dt.itemsize
                a = np.frombuffer(data, dt.newbyteorder("<"), npts * c, off).reshape(npts, c)
                off += nbytes
                cols[f] = a[:, 0].copy() if c == 1 else a.copy()
    cols.pop("_", None)
    return cols, info


def unpack_rgb(values: np.ndarray) -> np.ndarray:
    """Packed PCD rgb/rgba (float32 bit pattern or uint32) -> (N, 3) float64 in 0..1."""
    v = np.ascontiguousarray(values)
    if v.dtype.kind == "f":
        v = v.astype(np.float32).view(np.uint32)
    else:
        v = v.astype(np.uint32)
    rgb = np.stack([(v >> 16) & 255, (v >> 8) & 255, v & 255], axis=1)
    return rgb.astype(np.float64) / 255.0
