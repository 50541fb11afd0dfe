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


def lzf_decompress(data: bytes, expected: int) -> bytes | None:
    """LZF-decode ``data`` that should expand to exactly ``expected`` bytes; None if it does not."""
    out = np.empty(expected, np.uint8)
    n = _lzf_decompress(np.frombuffer(data, np.uint8), out)
    return out.tobytes() if n == expected else None


def read_pcd(path: str) -> tuple[dict, dict]:
    """Read a PCD file.

    Returns
    -------
    columns : dict of str -> (N,) or (N, COUNT) ndarray
        One entry per FIELD (``_`` padding fields dropped), N = WIDTH * HEIGHT.
    info : dict
        ``format`` ("pcd"), ``encoding``, ``width``, ``height``, ``organized``,
        ``viewpoint`` (7 floats: tx ty tz qw qx qy qz).
    """
    with open(path, "rb") as fh:
        raw = fh.read()
    if not raw:
        raise InvalidInputError(f"{path}: empty file")
    hdr: dict[str, list[str]] = {}
    pos = 0
    lineno = 0
    while True:
        nl = raw.find(b"\n", pos)
        if nl < 0:
            raise InvalidInputError(f"{path}: PCD header has no DATA line (header only or not a PCD)")
        lineno += 1
        line = raw[pos:nl].decode("latin-1").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        hdr[tok[0].upper()] = tok[1:]
        if tok[0].upper() == "DATA":
            break
        if lineno > 50:
            raise InvalidInputError(f"{path}: no PCD DATA line in the first 50 lines")
    try:
        fields = hdr["FIELDS"]
        sizes = [int(s) for s in hdr["SIZE"]]
        types = hdr["TYPE"]
        counts = [int(c) for c in hdr.get("COUNT", ["1"] * len(fields))]
        width = int(hdr["WIDTH"][0])
        height = int(hdr.get("HEIGHT", ["1"])[0])
        npts = int(hdr.get("POINTS", [width * height])[0])
        viewpoint = [float(v) for v in hdr.get("VIEWPOINT", "0 0 0 1 0 0 0".split())]
        encoding = hdr["DATA"][0].lower()
    except (KeyError, ValueError, IndexError) as exc:
        raise InvalidInputError(f"{path}: bad PCD header ({exc!r} missing or malformed)") from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise InvalidInputError(
            f"{path}: PCD header lists {len(fields)} FIELDS but {len(sizes)} SIZE, {len(types)} TYPE, "
            f"{len(counts)} COUNT entries"
        )
    if width * height != npts:
        raise InvalidInputError(f"{path}: PCD POINTS {npts} != WIDTH*HEIGHT {width}*{height}")
    for c in "xyz":
        if c not in fields:
            raise InvalidInputError(f"{path}: PCD has no '{c}' field (FIELDS {fields})")
    try:
        dtypes = [np.dtype(_PCD_TYPES[(t.upper(), s)]) for t, s in zip(types, sizes)]
    except KeyError as exc:
        raise InvalidInputError(f"{path}: unsupported PCD TYPE/SIZE {exc}") from None
    if len(viewpoint) != 7:
        raise InvalidInputError(f"{path}: PCD VIEWPOINT needs 7 numbers, got {len(viewpoint)}")
    info = {"format": "pcd", "encoding": encoding, "width": width, "height": height,
            "organized": height > 1, "viewpoint": viewpoint}
    body = raw[pos:]
    cols: dict[str, np.ndarray] = {}
    if encoding == "ascii":
        ncol = sum(counts)
        lines = body.splitlines()
        lines = [ln for ln in lines if ln.strip()]
        if len(lines) < npts:
            raise ReconIOError(f"{path}: truncated ASCII PCD: header says {npts} points, body has {len(lines)} lines")
        lines = lines[:npts]
        tokens = b" ".join(lines).split()
        if len(tokens) != npts * ncol:
            for i, ln in enumerate(lines):
                if len(ln.split()) != ncol:
                    raise InvalidInputError(
                        f"{path}: line {lineno + i + 1}: expected {ncol} values (FIELDS {fields} x COUNT), "
                        f"got {len(ln.split())}"
                    )
        try:
            table = np.array([float(t) for t in tokens], dtype=np.float64).reshape(npts, ncol)
        except ValueError as exc:
            raise InvalidInputError(f"{path}: non-numeric PCD value ({exc})") from None
        j = 0
        for f, c, dt in zip(fields, counts, dtypes):
            block = table[:, j:j + c]
            j += c
            if dt.kind in "ui" and f in ("rgb", "rgba"):
                block = block.astype(dt)
            cols[f] = block[:, 0] if c == 1 else block
    elif encoding in ("binary", "binary_compressed"):
        point_size = sum(dt.itemsize * c for dt, c in zip(dtypes, counts))
        if encoding == "binary":
            need = npts * point_size
            if len(body) < need:
                raise ReconIOError(
                    f"{path}: truncated binary PCD body: {npts} points x {point_size} bytes = {need} bytes "
                    f"from byte {pos}, file has {len(body)}"
                )
            rec_dt = np.dtype([(f"f{i}", dt.newbyteorder("<"), (c,)) for i, (dt, c) in enumerate(zip(dtypes, counts))])
            rec = np.frombuffer(body, rec_dt, npts)
            for i, f in enumerate(fields):
                a = np.ascontiguousarray(rec[f"f{i}"])
                cols[f] = a[:, 0] if counts[i] == 1 else a
        else:
            if len(body) < 8:
                raise ReconIOError(f"{path}: truncated binary_compressed PCD: no size words at byte {pos}")
            csize, usize = (int(v) for v in np.frombuffer(body, "<u4", 2))
            if usize != npts * point_size:
                raise InvalidInputError(
                    f"{path}: corrupt binary_compressed PCD: uncompressed size {usize} != "
                    f"{npts} points x {point_size} bytes"
                )
            if len(body) < 8 + csize:
                raise ReconIOError(
                    f"{path}: truncated binary_compressed PCD: {csize} compressed bytes declared at byte "
                    f"{pos + 8}, file has {len(body) - 8}"
                )
            data = lzf_decompress(body[8:8 + csize], usize)
            if data is None:
                raise ReconIOError(f"{path}: corrupt binary_compressed PCD: LZF stream from byte {pos + 8} does not decode")
            # binary_compressed stores each field for all points contiguously (structure of arrays)
            off = 0
            for f, c, dt in zip(fields, counts, dtypes):
                nbytes = npts * c * dt.itemsize
                a = np.frombuffer(data, dt.newbyteorder("<"), npts * c, off).reshape(npts, c)
                off += nbytes
                cols[f] = a[:, 0].copy() if c == 1 else a.copy()
    else:
        raise InvalidInputError(f"{path}: unknown PCD DATA encoding {encoding!r}")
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
