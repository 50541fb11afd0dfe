"""Small valid files of every format recon reads, built from bytes (no recon writer involved), and
the seeded mutators the corpus and the fuzzer apply to them."""

from __future__ import annotations

import io
import math
import zipfile

import numpy as np

SECRET = "SECRET_TOKEN_93b1"


# ------------------------------------------------------------------------------------------ shapes


def sphere_points(n: int = 300, seed: int = 0, radius: float = 1.0, center=(0.0, 0.0, 0.0)):
    """``n`` points on a sphere (Fibonacci lattice, jittered by ``seed``) and their unit normals."""
    rng = np.random.default_rng(seed)
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = math.pi * (1 + 5 ** 0.5) * i + rng.uniform(0, 2 * math.pi)
    nrm = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
    return nrm * radius + np.asarray(center, dtype=np.float64), nrm


def icosphere(subdivisions: int = 1):
    """A closed, consistently oriented triangle mesh of the unit sphere: (V, 3) float64, (F, 3) int64."""
    t = (1 + 5 ** 0.5) / 2
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
         (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
         (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = [np.array(p, dtype=np.float64) / np.linalg.norm(p) for p in v]
    faces = list(f)
    for _ in range(subdivisions):
        cache: dict = {}

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    return np.array(verts), np.array(faces, dtype=np.int64)


# ------------------------------------------------------------------------------------------ writers


def ply_points(points, fmt: str = "binary_little_endian", normals=None, pre: str = "", pre_body: bytes = b"",
               count: int | None = None, dtype: str = "float") -> bytes:
    """A PLY of vertices (x y z [nx ny nz]); ``pre``/``pre_body``: header lines and body of elements before."""
    cols = [points] + ([normals] if normals is not None else [])
    table = np.concatenate(cols, axis=1)
    names = ["x", "y", "z", "nx", "ny", "nz"][: table.shape[1]]
    head = "ply\nformat %s 1.0\ncomment hostile corpus\n" % fmt + pre
    head += "element vertex %d\n" % (len(table) if count is None else count)
    head += "".join(f"property {dtype} {n}\n" for n in names) + "end_header\n"
    np_t = {"float": "f4", "double": "f8"}[dtype]
    if fmt == "ascii":
        body = "".join(" ".join(f"{x:.9g}" for x in row) + "\n" for row in table).encode()
    else:
        e = "<" if fmt == "binary_little_endian" else ">"
        body = table.astype(e + np_t).tobytes()
    return head.encode() + pre_body + body


def ply_mesh(v, f, fmt: str = "ascii") -> bytes:
    head = (f"ply\nformat {fmt} 1.0\nelement vertex {len(v)}\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    if fmt == "ascii":
        body = "".join(f"{a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in v)
        body += "".join(f"3 {a} {b} {c}\n" for a, b, c in f)
        return (head + body).encode()
    e = "<" if fmt == "binary_little_endian" else ">"
    rec = np.zeros(len(f), dtype=[("n", "u1"), ("i", e + "i4", (3,))])
    rec["n"] = 3
    rec["i"] = f
    return head.encode() + np.asarray(v, e + "f4").tobytes() + rec.tobytes()


def lzf_literal(data: bytes) -> bytes:
    """A valid LZF stream of ``data`` (literal runs only)."""
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def pcd_points(points, encoding: str = "ascii", header: dict | None = None) -> bytes:
    n = len(points)
    h = {"VERSION": ".7", "FIELDS": "x y z", "SIZE": "4 4 4", "TYPE": "F F F", "COUNT": "1 1 1",
         "WIDTH": str(n), "HEIGHT": "1", "VIEWPOINT": "0 0 0 1 0 0 0", "POINTS": str(n), "DATA": encoding}
    h.update(header or {})
    text = "# .PCD v0.7 - hostile corpus\n" + "".join(f"{k} {v}\n" for k, v in h.items() if v is not None)
    p = np.asarray(points, "<f4")
    if encoding == "ascii":
        body = "".join(f"{a:.7g} {b:.7g} {c:.7g}\n" for a, b, c in p).encode()
    elif encoding == "binary":
        body = p.tobytes()
    else:
        soa = np.ascontiguousarray(p.T).tobytes()
        comp = lzf_literal(soa)
        body = np.array([len(comp), len(soa)], "<u4").tobytes() + comp
    return text.encode() + body


def las_points(points, version: str = "1.2") -> bytes:
    import laspy

    hdr = laspy.LasHeader(point_format=0, version=version)
    hdr.scales = np.array([1e-4, 1e-4, 1e-4])
    hdr.offsets = np.array([0.0, 0.0, 0.0])
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    buf = io.BytesIO()
    las.write(buf)
    return buf.getvalue()


def npy_bytes(a, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=allow_pickle)
    return buf.getvalue()


def npz_bytes(arrays: dict, compress: bool = True) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compress else np.savez)(buf, **arrays)
    return buf.getvalue()


def npz_members(members: dict[str, bytes]) -> bytes:
    """An NPZ (zip) with the given raw member bytes, deflated."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return buf.getvalue()


def npz_zero_bomb(n_rows: int, name: str = "points.npy") -> bytes:
    """An NPZ whose member declares (n_rows, 3) float64 and inflates to that many zero bytes
    (streamed into the zip, so building it never holds the inflated bytes)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        with z.open(name, "w", force_zip64=True) as fh:
            fh.write(npy_header((n_rows, 3)))
            left, chunk = n_rows * 24, b"\0" * (1 << 22)
            while left > 0:
                fh.write(chunk[: min(left, len(chunk))])
                left -= len(chunk)
    return buf.getvalue()


def npy_header(shape, descr: str = "<f8", fortran: bool = False) -> bytes:
    """A version-1.0 .npy header declaring ``shape`` (no data after it)."""
    d = "{'descr': '%s', 'fortran_order': %s, 'shape': %s, }" % (descr, fortran, tuple(shape))
    pad = 64 - (10 + len(d) + 1) % 64
    d = d + " " * pad + "\n"
    return b"\x93NUMPY\x01\x00" + np.array([len(d)], "<u2").tobytes() + d.encode("latin-1")


def xyz_text(points, sep: str = " ", fmt: str = "{:.9g}") -> bytes:
    return "".join(sep.join(fmt.format(x) for x in row) + "\n" for row in points).encode()


def obj_mesh(v, f) -> bytes:
    return ("".join(f"v {a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in v)
            + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f)).encode()


def off_mesh(v, f) -> bytes:
    return (f"OFF\n{len(v)} {len(f)} 0\n" + "".join(f"{a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in v)
            + "".join(f"3 {a} {b} {c}\n" for a, b, c in f)).encode()


def stl_binary(v, f) -> bytes:
    rec = np.zeros(len(f), dtype=[("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
    rec["corners"] = np.asarray(v)[np.asarray(f)]
    return b"hostile corpus".ljust(80, b" ") + np.array([len(f)], "<u4").tobytes() + rec.tobytes()


def stl_ascii(v, f) -> bytes:
    out = ["solid hostile"]
    for tri in np.asarray(v)[np.asarray(f)]:
        out.append("facet normal 0 0 0\n outer loop")
        out += [f"  vertex {a:.9g} {b:.9g} {c:.9g}" for a, b, c in tri]
        out.append(" endloop\nendfacet")
    out.append("endsolid hostile\n")
    return "\n".join(out).encode()


def e57_scans(scans, spherical: bool = False) -> bytes:
    """An E57 file (pye57) of ``scans``: dicts with ``points`` (N, 3) in the scan's own frame and
    optionally ``rotation`` (w, x, y, z), ``translation``, ``intensity``, ``colors`` (N, 3) uint8,
    ``invalid`` (N,) int8 (cartesianInvalidState).  ``spherical``: each scan's ``points`` are
    (range, azimuth, elevation); the file names its fields sphericalRange/Azimuth/Elevation
    (pye57 writes Cartesian fields only, so their names are changed in the XML)."""
    import tempfile

    import pye57

    with tempfile.TemporaryDirectory() as tmp:
        path = f"{tmp}/scan.e57"
        with pye57.E57(path, "w") as e57:
            for s in scans:
                p = np.asarray(s["points"], dtype=np.float64)
                data = {"cartesianX": p[:, 0], "cartesianY": p[:, 1], "cartesianZ": p[:, 2]}
                if "intensity" in s:
                    data["intensity"] = np.asarray(s["intensity"], np.float32)
                if "colors" in s:
                    c = np.asarray(s["colors"], np.uint8)
                    data.update(colorRed=c[:, 0], colorGreen=c[:, 1], colorBlue=c[:, 2])
                if "invalid" in s:
                    data["cartesianInvalidState"] = np.asarray(s["invalid"], np.int8)
                e57.write_scan_raw(data, rotation=s.get("rotation"), translation=s.get("translation"))
        with open(path, "rb") as fh:
            data = fh.read()
    if spherical:
        xml = e57_xml(data)
        for a, b in (("cartesianX", "sphericalRange"), ("cartesianY", "sphericalAzimuth"),
                     ("cartesianZ", "sphericalElevation"), ("cartesianInvalidState", "sphericalInvalidState")):
            xml = xml.replace(f"<{a} ".encode(), f"<{b} ".encode()).replace(f"</{a}>".encode(), f"</{b}>".encode())
        data = e57_with_xml(data, xml)
    return data


def _crc32c(data: bytes) -> int:
    table = _crc32c_table()
    c = 0xFFFFFFFF
    for x in data:
        c = table[(c ^ x) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


_CRC32C: list = []


def _crc32c_table() -> list:
    if not _CRC32C:
        for i in range(256):
            c = i
            for _ in range(8):
                c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
            _CRC32C.append(c)
    return _CRC32C


def e57_xml(data: bytes) -> bytes:
    """The XML section of an E57 file (its logical bytes: 1020 of every 1024-byte page)."""
    import struct

    _, _, _, _, off, length, _ = struct.unpack("<8sIIQQQQ", data[:48])
    xml, pos = b"", off
    while len(xml) < length:
        page = pos // 1024 * 1024
        xml += data[pos:page + 1020]
        pos = page + 1024
    return xml[:length]


def e57_with_xml(data: bytes, xml: bytes) -> bytes:
    """``data`` with its XML section replaced by ``xml`` (the section is the file's tail), the
    header's lengths and every page's CRC-32C updated: a file libE57Format accepts as intact."""
    import struct

    sig, major, minor, _, off, _, page = struct.unpack("<8sIIQQQQ", data[:48])
    out = bytearray(data[:off])
    rest = bytes(xml)
    while rest:
        room = len(out) // 1024 * 1024 + 1020 - len(out)
        out += rest[:room]
        rest = rest[room:]
        if len(out) % 1024 == 1020:
            out += b"\0" * 4
    if len(out) % 1024:
        out += b"\0" * (1020 - len(out) % 1024) + b"\0" * 4
    out[:48] = struct.pack("<8sIIQQQQ", sig, major, minor, len(out), off, len(xml), page)
    for p in range(0, len(out), 1024):
        out[p + 1020:p + 1024] = struct.pack(">I", _crc32c(bytes(out[p:p + 1020])))
    return bytes(out)


# ------------------------------------------------------------------------------------------ mutators

_INTERESTING_BYTES = (0x00, 0xFF, 0x7F, 0x80, 0x01, 0x20, 0x0A, 0x2D)
_INTERESTING_TOKENS = (b"-1", b"0", b"-2147483648", b"2147483647", b"4294967296", b"99999999999999999999",
                       b"nan", b"-inf", b"1e308", b"-0", b"1e-320", b"3.", b"", b"\x00", b"0x10")


def _number_spans(data: bytes):
    spans, i, n = [], 0, len(data)
    while i < n:
        if 48 <= data[i] <= 57:
            j = i
            while j < n and (48 <= data[j] <= 57 or data[j] in b".eE+-"):
                j += 1
            spans.append((i, j))
            i = j
        else:
            i += 1
    return spans


def mutate(data: bytes, rng: np.random.Generator, n_ops: int | None = None) -> bytes:
    """One seeded mutant of ``data``: a few of bit flips, interesting bytes, number tokens swapped for
    edge values, chunks deleted / duplicated / inserted, 32-bit fields set to edge values, truncation."""
    b = bytearray(data)
    ops = int(rng.integers(1, 4)) if n_ops is None else n_ops
    for _ in range(ops):
        if not b:
            b += bytes(rng.integers(0, 256, 8, dtype=np.uint8))
            continue
        kind = int(rng.integers(0, 8))
        pos = int(rng.integers(0, len(b)))
        if kind == 0:  # bit flip
            b[pos] ^= 1 << int(rng.integers(0, 8))
        elif kind == 1:  # interesting byte
            b[pos] = _INTERESTING_BYTES[int(rng.integers(0, len(_INTERESTING_BYTES)))]
        elif kind == 2:  # number token -> edge value (text formats and headers)
            spans = _number_spans(bytes(b[: 1 << 16]))
            if spans:
                i, j = spans[int(rng.integers(0, len(spans)))]
                b[i:j] = _INTERESTING_TOKENS[int(rng.integers(0, len(_INTERESTING_TOKENS)))]
        elif kind == 3:  # delete a chunk
            ln = int(rng.integers(1, max(2, min(64, len(b) // 4 + 1))))
            del b[pos:pos + ln]
        elif kind == 4:  # duplicate a chunk (a header line twice, a record twice)
            ln = int(rng.integers(1, max(2, min(64, len(b) - pos + 1))))
            b[pos:pos] = b[pos:pos + ln]
        elif kind == 5:  # insert random bytes
            b[pos:pos] = bytes(rng.integers(0, 256, int(rng.integers(1, 16)), dtype=np.uint8))
        elif kind == 6:  # a 32-bit field to an edge value (binary headers: counts, sizes, offsets)
            pos -= pos % 4
            val = (0xFFFFFFFF, 0x7FFFFFFF, 0x80000000, 0, 1, 0x10000000)[int(rng.integers(0, 6))]
            b[pos:pos + 4] = int(val).to_bytes(4, "little")
        else:  # truncate
            del b[pos:]
    return bytes(b)
