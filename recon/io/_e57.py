"""E57 (ASTM E2807) point clouds: every scan of a file, moved into the file's world frame.

Read through pye57 (libE57Format, C++).  The library trusts the file's XML: a scan whose points
lack their ``prototype`` makes it dereference nothing and die on SIGSEGV (libE57Format PR #351,
fixed after the version pye57 0.4 bundles), so the decode runs in a child process
(`recon.io._isolated.decode_isolated`) after `check_e57_header` has checked the fixed header
against the file's length here.

What is read, per scan (the ``data3D`` vector's children):

- ``cartesianX/Y/Z``, or ``sphericalRange/Azimuth/Elevation`` (radians; x = r cos(el) cos(az),
  y = r cos(el) sin(az), z = r sin(el), the E57 standard's convention);
- ``pose``: a unit quaternion ``rotation`` (w, x, y, z) and a ``translation``; a point's world
  position is ``R @ p + t``, and ``t`` is where the scanner stood (its viewpoint).  No pose: the
  identity;
- ``cartesianInvalidState`` / ``sphericalInvalidState``: points with a non-zero state carry no
  position (1: a direction only, 2: nothing) and are dropped like non-finite ones;
- ``intensity`` (as stored) and ``colorRed/Green/Blue``, scaled to 0..1 by the scan's
  ``colorLimits`` (else the prototype's integer bounds).

Each scan's record count is checked against the memory limit before anything is allocated, and
against the records its data holds after reading (a count larger than the data is refused as
truncated, not padded with garbage).
"""

from __future__ import annotations

import os
import re
import struct

import numpy as np

from recon.errors import InvalidInputError, ReconIOError
from recon.io._limits import CLOUD_BYTES_PER_POINT, check_memory

SIGNATURE = b"ASTM-E57"
_HEADER = struct.Struct("<8sIIQQQQ")  # signature, major, minor, file length, XML offset, XML length, page size
PAGE_SIZE = 1024
# bytes held per record while decoding: coordinates, intensity as float64, colours, state, the
# world-frame copy, and what read_points returns
_BYTES_PER_RECORD = 8 * 3 + 8 + 3 * 8 + 1 + 8 * 3 + CLOUD_BYTES_PER_POINT
_CHUNK = 1 << 18  # records per read
_CARTESIAN = ("cartesianX", "cartesianY", "cartesianZ")
_SPHERICAL = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")
_COLOURS = ("colorRed", "colorGreen", "colorBlue")
_E57_CODE = re.compile(r"\((Error[A-Za-z]{1,60})\)")


def check_e57_header(path) -> dict:
    """The E57 file header (the first 48 bytes) checked against the file's length.

    Raises
    ------
    InvalidInputError
        Not an E57 file (no ``ASTM-E57`` signature), an unknown version or page size, the XML
        section outside the file.
    ReconIOError
        The file is shorter than its header says (truncated).
    """
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        raw = fh.read(_HEADER.size)
    if raw[:8] != SIGNATURE:
        raise InvalidInputError(f"{path}: not an E57 file (expected the signature ASTM-E57 at byte 0)")
    if len(raw) < _HEADER.size:
        raise ReconIOError(f"{path}: cannot read E57: truncated header: {len(raw)} bytes, an E57 header has 48")
    _, major, minor, length, xml_offset, xml_length, page = _HEADER.unpack(raw)
    if major != 1:
        raise InvalidInputError(f"{path}: E57 major version {major} (byte 8) is not 1")
    if page != PAGE_SIZE:
        raise InvalidInputError(f"{path}: E57 page size {page} (byte 40) is not {PAGE_SIZE}")
    if length != size:
        if length > size:
            raise ReconIOError(f"{path}: cannot read E57: truncated: the header (byte 16) says {length} bytes, "
                               f"the file has {size}")
        raise InvalidInputError(f"{path}: E57 file length {length} (byte 16) is not the file's {size} bytes")
    # the XML's logical bytes fill 1020 of every 1024-byte page (the last 4 are a checksum)
    pages_needed = xml_length * PAGE_SIZE // (PAGE_SIZE - 4)
    if xml_length == 0 or xml_offset < _HEADER.size or xml_offset + pages_needed > size + PAGE_SIZE:
        raise InvalidInputError(
            f"{path}: E57 XML section ({xml_length} bytes at byte {xml_offset}, header bytes 24-39) does not fit "
            f"the {size}-byte file"
        )
    return {"version": f"{major}.{minor}", "size": size}


def quaternion_matrix(q, path, scan: int) -> np.ndarray:
    """(3, 3) rotation of the quaternion ``q = (w, x, y, z)``, normalised; a zero or non-finite
    quaternion is refused."""
    q = np.asarray(q, dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not np.isfinite(q).all() or n < 1e-12:
        raise InvalidInputError(f"{path}: E57 scan {scan}: pose rotation is not a usable quaternion (norm {n:.3g})")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def spherical_to_cartesian(rae: np.ndarray) -> np.ndarray:
    """(N, 3) x, y, z of (N, 3) range, azimuth, elevation (radians)."""
    r, az, el = rae[:, 0], rae[:, 1], rae[:, 2]
    rc = r * np.cos(el)
    return np.stack([rc * np.cos(az), rc * np.sin(az), r * np.sin(el)], axis=1)


def _library_error(path, exc: BaseException, where: str) -> ReconIOError:
    """A libE57Format (or pye57) failure as one line: the library's error code, never its text
    (which quotes the file's XML context)."""
    m = _E57_CODE.search(str(exc))
    code = m.group(1) if m else type(exc).__name__
    return ReconIOError(f"{path}: cannot read E57: {where}: the E57 library refused it ({code})")


def _pose(node, path, scan: int) -> tuple[np.ndarray, np.ndarray]:
    if not node.isDefined("pose"):
        return np.eye(3), np.zeros(3)
    pose = node["pose"]
    q, t = [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    if pose.isDefined("rotation"):
        rot = pose["rotation"]
        q = [float(rot[k].value()) if rot.isDefined(k) else 0.0 for k in "wxyz"]
    if pose.isDefined("translation"):
        tr = pose["translation"]
        t = [float(tr[k].value()) if tr.isDefined(k) else 0.0 for k in "xyz"]
    t = np.asarray(t, dtype=np.float64)
    if not np.isfinite(t).all():
        raise InvalidInputError(f"{path}: E57 scan {scan}: pose translation is not finite")
    return quaternion_matrix(q, path, scan), t


def _colour_bounds(node, proto, path, scan: int) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the three channels: the scan's colorLimits, else the prototype's bounds."""
    lo, hi = np.zeros(3), np.full(3, 255.0)
    for j, c in enumerate(_COLOURS):
        limits = node["colorLimits"] if node.isDefined("colorLimits") else None
        if limits is not None and limits.isDefined(c + "Minimum") and limits.isDefined(c + "Maximum"):
            lo[j], hi[j] = float(limits[c + "Minimum"].value()), float(limits[c + "Maximum"].value())
        else:
            field = proto[c]
            if hasattr(field, "minimum") and hasattr(field, "maximum"):
                lo[j], hi[j] = float(field.minimum()), float(field.maximum())
    if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (hi > lo).all()):
        raise InvalidInputError(f"{path}: E57 scan {scan}: colour limits are empty or not finite")
    return lo, hi


def _read_records(image_file, points, fields: dict, n: int, path, scan: int) -> dict:
    """Every record of a scan's compressed vector, for ``fields`` (name -> dtype)."""
    from pye57 import libe57

    cap = max(1, min(n, _CHUNK))
    out = {name: np.empty(n, dt) for name, dt in fields.items()}
    bufs = {name: np.empty(cap, dt) for name, dt in fields.items()}
    vec = libe57.VectorSourceDestBuffer()
    for name, a in bufs.items():
        vec.append(libe57.SourceDestBuffer(image_file, name, a, cap, True, True))
    reader = points.reader(vec)
    got = 0
    try:
        while got < n:
            k = int(reader.read())
            if k <= 0:
                break
            k = min(k, n - got)
            for name, a in bufs.items():
                out[name][got:got + k] = a[:k]
            got += k
    finally:
        reader.close()
    if got < n:
        raise ReconIOError(f"{path}: cannot read E57: truncated: scan {scan} declares {n} points "
                           f"(its recordCount), its data holds {got}")
    return out


def e57_arrays(path, limit: int) -> tuple[dict, dict]:
    """Decode every scan (run in a child process by the point reader).

    Returns
    -------
    arrays : dict
        ``points`` (N, 3) world frame, invalid records set to NaN; ``scan_index`` (N,) int32;
        ``positions`` (S, 3) each scan's sensor position; ``intensity`` (N,) and ``colors``
        (N, 3) in 0..1 when every scan has them.
    info : dict
        ``format`` "e57", ``scans``, ``scan_points``, ``coordinates`` per scan, ``invalid_state``
        (records flagged invalid), ``intensity_limits`` per scan (or None).
    """
    import pye57
    from pye57 import libe57

    where = "opening the file"
    try:
        e57 = pye57.E57(str(path))
    except Exception as exc:
        raise _library_error(path, exc, where) from None
    try:
        return _decode(e57, libe57, path, limit)
    except (InvalidInputError, ReconIOError):
        raise
    except MemoryError:
        raise
    except Exception as exc:  # E57Exception, and pye57's own errors on a malformed tree
        raise _library_error(path, exc, "reading its scans") from None
    finally:
        e57.close()


def _decode(e57, libe57, path, limit: int) -> tuple[dict, dict]:
    root = e57.root
    if not root.isDefined("data3D"):
        raise InvalidInputError(f"{path}: E57 file has no data3D section (no scans)")
    data3d = root["data3D"]
    n_scans = int(data3d.childCount())
    if n_scans == 0:
        raise InvalidInputError(f"{path}: E57 file holds no scans (data3D is empty)")
    nodes, counts = [], []
    for i in range(n_scans):
        node = data3d[i]
        if not isinstance(node, libe57.StructureNode) or not node.isDefined("points"):
            raise InvalidInputError(f"{path}: E57 scan {i} is not a structure with points")
        points = node["points"]
        if not isinstance(points, libe57.CompressedVectorNode):
            raise InvalidInputError(f"{path}: E57 scan {i}: its points are not a CompressedVector")
        nodes.append((node, points))
        counts.append(int(points.childCount()))
    total = sum(counts)
    check_memory(path, total * _BYTES_PER_RECORD, limit, f"{total:,} points in {n_scans} scans")
    parts, index, positions, intensity, colours, systems, limits = [], [], [], [], [], [], []
    invalid = 0
    for i, ((node, points), n) in enumerate(zip(nodes, counts)):
        proto = libe57.StructureNode(points.prototype())
        names = {proto.get(j).elementName() for j in range(proto.childCount())}
        if all(c in names for c in _CARTESIAN):
            system, coords, state = "cartesian", _CARTESIAN, "cartesianInvalidState"
        elif all(c in names for c in _SPHERICAL):
            system, coords, state = "spherical", _SPHERICAL, "sphericalInvalidState"
        else:
            raise InvalidInputError(
                f"{path}: E57 scan {i} has neither cartesianX/Y/Z nor sphericalRange/Azimuth/Elevation fields"
            )
        fields = {c: np.float64 for c in coords}
        if "intensity" in names:
            fields["intensity"] = np.float64
        has_colour = all(c in names for c in _COLOURS)
        if has_colour:
            fields.update({c: np.float64 for c in _COLOURS})
        if state in names:
            fields[state] = np.int8
        rot, t = _pose(node, path, i)
        rec = _read_records(e57.image_file, points, fields, n, path, i)
        local = np.stack([rec[c] for c in coords], axis=1)
        if system == "spherical":
            local = spherical_to_cartesian(local)
        world = local @ rot.T + t
        if state in rec:
            bad = rec[state] != 0
            invalid += int(bad.sum())
            world[bad] = np.nan
        parts.append(world)
        index.append(np.full(n, i, np.int32))
        positions.append(t)
        systems.append(system)
        intensity.append(rec.get("intensity"))
        if has_colour:
            lo, hi = _colour_bounds(node, proto, path, i)
            rgb = np.stack([rec[c] for c in _COLOURS], axis=1)
            colours.append(np.clip((rgb - lo) / (hi - lo), 0.0, 1.0))
        else:
            colours.append(None)
        lim = None
        if node.isDefined("intensityLimits"):
            il = node["intensityLimits"]
            lim = [float(il[k].value()) if il.isDefined(k) else None for k in ("intensityMinimum", "intensityMaximum")]
        limits.append(lim)
    arrays = {"points": np.concatenate(parts), "scan_index": np.concatenate(index),
              "positions": np.asarray(positions, dtype=np.float64).reshape(-1, 3)}
    if all(a is not None for a in intensity):
        arrays["intensity"] = np.concatenate(intensity)
    if all(c is not None for c in colours):
        arrays["colors"] = np.concatenate(colours)
    info = {"format": "e57", "scans": n_scans, "scan_points": counts, "coordinates": systems,
            "invalid_state": invalid, "intensity_limits": limits}
    return arrays, info
