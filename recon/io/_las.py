"""LAS/LAZ public header checks, done before laspy sees the file.

laspy trusts the header: a count of variable-length records (VLRs) larger than the file holds
makes it loop for hours reading empty records, and a point count it believes is allocated before
anything is read.  `check_las_header` reads the fixed header (LAS 1.0-1.4 layout, ASPRS R13/R15)
and the VLR and EVLR headers, and refuses what the file's length cannot hold, naming the field and
its byte offset.  Offsets below are those of the LAS specification.
"""

from __future__ import annotations

import os
import struct

from recon.errors import InvalidInputError, ReconIOError
from recon.io._limits import CLOUD_BYTES_PER_POINT, check_memory

# smallest header of each minor version: 1.0-1.2 end at the z minimum, 1.3 adds the waveform
# start, 1.4 the EVLRs and 64-bit counts, 1.5 the GPS time range
_MIN_HEADER = {0: 227, 1: 227, 2: 227, 3: 235, 4: 375, 5: 393}
# bytes of each point data record format's standard fields
_FORMAT_SIZE = {0: 20, 1: 28, 2: 26, 3: 34, 4: 57, 5: 63, 6: 30, 7: 36, 8: 38, 9: 59, 10: 67}
_VLR_HEADER = 54
_EVLR_HEADER = 60
_MAX_LAZ_RATIO = 1000  # what laszip could plausibly reach on the most redundant records


def _u(raw: bytes, fmt: str, off: int) -> int:
    return struct.unpack_from("<" + fmt, raw, off)[0]


def check_las_header(path, limit: int) -> dict:
    """Check a LAS/LAZ file's header against its length and ``limit``; return its key numbers.

    Raises
    ------
    ReconIOError
        The file is shorter than its header, VLRs or point records say (truncated).
    InvalidInputError
        Not a LAS file, or a header field inconsistent with another (named, with its byte offset).
    ResourceLimitError
        The points would take more than ``limit`` bytes.
    """
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        raw = fh.read(_MIN_HEADER[5])
        if raw[:4] != b"LASF":
            raise InvalidInputError(f"{path}: not a LAS/LAZ file (expected the signature LASF at byte 0)")
        if len(raw) < 227:
            raise ReconIOError(f"{path}: cannot read LAS/LAZ: truncated header: {len(raw)} bytes, a LAS header has at least 227")
        major, minor = raw[24], raw[25]
        if major != 1 or minor not in _MIN_HEADER:
            raise InvalidInputError(f"{path}: LAS version (bytes 24-25) must be 1.0 to 1.5")
        header_size = _u(raw, "H", 94)
        offset = _u(raw, "I", 96)
        n_vlrs = _u(raw, "I", 100)
        fmt_byte = raw[104]
        record_len = _u(raw, "H", 105)
        count = _u(raw, "I", 107)
        if header_size < _MIN_HEADER[minor]:
            raise InvalidInputError(
                f"{path}: LAS header size {header_size} (byte 94) is less than the {_MIN_HEADER[minor]} bytes "
                f"of a LAS 1.{minor} header"
            )
        if header_size > size:
            raise ReconIOError(f"{path}: cannot read LAS/LAZ: truncated: header size {header_size} (byte 94) > file size {size}")
        if offset < header_size:
            raise InvalidInputError(f"{path}: LAS offset to point data {offset} (byte 96) is inside the {header_size}-byte header")
        if offset > size:
            raise ReconIOError(f"{path}: cannot read LAS/LAZ: truncated: offset to point data {offset} (byte 96) > file size {size}")
        if n_vlrs * _VLR_HEADER > offset - header_size:
            raise InvalidInputError(
                f"{path}: LAS number of VLRs {n_vlrs} (byte 100) does not fit the {offset - header_size} bytes "
                f"between the header and the point data"
            )
        compressed = bool(fmt_byte & 0xC0)
        point_format = fmt_byte & 0x3F
        if point_format not in _FORMAT_SIZE:
            raise InvalidInputError(f"{path}: LAS point data format {point_format} (byte 104) is not 0-10")
        if record_len < _FORMAT_SIZE[point_format]:
            raise InvalidInputError(
                f"{path}: LAS point record length {record_len} (byte 105) is less than the {_FORMAT_SIZE[point_format]} "
                f"bytes of point format {point_format}"
            )
        count_field = 107
        if minor >= 4:
            big = _u(raw, "Q", 247)
            if big:
                count, count_field = big, 247
            evlr_start, n_evlrs = _u(raw, "Q", 235), _u(raw, "I", 243)
        else:
            evlr_start, n_evlrs = 0, 0
        # walk the VLR headers: each must end before the point data
        pos = header_size
        for i in range(n_vlrs):
            fh.seek(pos)
            vh = fh.read(_VLR_HEADER)
            if len(vh) < _VLR_HEADER:
                raise ReconIOError(f"{path}: cannot read LAS/LAZ: truncated: VLR {i + 1} header at byte {pos}")
            pos += _VLR_HEADER + _u(vh, "H", 20)
            if pos > offset:
                raise InvalidInputError(
                    f"{path}: LAS VLR {i + 1} of {n_vlrs} (header at byte {pos - _VLR_HEADER - _u(vh, 'H', 20)}) "
                    f"runs past the offset to point data {offset}"
                )
        if n_evlrs:
            if evlr_start < offset or evlr_start + n_evlrs * _EVLR_HEADER > size:
                raise InvalidInputError(
                    f"{path}: LAS EVLRs: {n_evlrs} (byte 243) starting at byte {evlr_start} (byte 235) do not fit "
                    f"the {size}-byte file after the point data"
                )
            pos = evlr_start
            for i in range(n_evlrs):
                fh.seek(pos)
                vh = fh.read(_EVLR_HEADER)
                if len(vh) < _EVLR_HEADER:
                    raise ReconIOError(f"{path}: cannot read LAS/LAZ: truncated: EVLR {i + 1} header at byte {pos}")
                pos += _EVLR_HEADER + _u(vh, "Q", 20)
                if pos > size:
                    raise ReconIOError(f"{path}: cannot read LAS/LAZ: truncated: EVLR {i + 1} at byte {pos} runs past the end")
        points_end = evlr_start if n_evlrs else size
        room = points_end - offset
        if not compressed:
            if count * record_len > room:
                raise ReconIOError(
                    f"{path}: cannot read LAS/LAZ: truncated: {count} points (byte {count_field}) x {record_len} bytes "
                    f"(byte 105) = {count * record_len} bytes from byte {offset}, the file has {room}"
                )
        else:
            if room < 8:
                raise ReconIOError(f"{path}: cannot read LAZ: truncated: no chunk table offset at byte {offset}")
            if count * record_len > _MAX_LAZ_RATIO * room:
                raise InvalidInputError(
                    f"{path}: LAZ point count {count} (byte {count_field}) x {record_len} bytes cannot come from "
                    f"{room} compressed bytes (more than {_MAX_LAZ_RATIO}x)"
                )
            _check_laz_chunk_table(path, fh, offset, size, count)
        check_memory(path, count * (2 * record_len + CLOUD_BYTES_PER_POINT), limit,
                     f"{count:,} points of {record_len} bytes")
    return {"version": (major, minor), "count": count, "compressed": compressed, "point_format": point_format}


def _check_laz_chunk_table(path, fh, offset: int, size: int, count: int) -> None:
    """The LAZ chunk table: where the point data's first 8 bytes say (or, when they hold -1, the
    file's last 8 bytes), a version 0 and a number of chunks no larger than the points or the
    compressed bytes.  The LAZ library allocates for that number before reading it: an absurd one
    aborts the process."""
    fh.seek(offset)
    at = offset
    table = struct.unpack("<q", fh.read(8))[0]
    if table == -1:
        at = size - 8
        fh.seek(at)
        table = struct.unpack("<q", fh.read(8))[0]
    if not (offset + 8 <= table <= size - 8):
        raise InvalidInputError(
            f"{path}: LAZ chunk table offset {table} (byte {at}) is outside the file's compressed data "
            f"(bytes {offset + 8}-{size - 8})"
        )
    fh.seek(table)
    version, n_chunks = struct.unpack("<II", fh.read(8))
    if version != 0:
        raise InvalidInputError(f"{path}: LAZ chunk table version {version} (byte {table}) is not 0")
    if n_chunks > max(count, 1) or n_chunks > table - offset:
        raise InvalidInputError(
            f"{path}: LAZ number of chunks {n_chunks} (byte {table + 4}) exceeds the {count} points "
            f"or the {table - offset} compressed bytes"
        )


def las_arrays(path) -> tuple[dict, dict]:
    """laspy's read of a checked file: ``{"points": (N, 3), "colors": (N, 3) or absent}`` and info."""
    import laspy
    import numpy as np

    try:
        las = laspy.read(path)
    except Exception as exc:  # laspy raises its own LaspyException and plain errors
        raise ReconIOError(f"{path}: cannot read LAS/LAZ (laspy: {type(exc).__name__})") from exc
    except BaseException as exc:  # a Rust panic of the LAZ decoder (pyo3 PanicException)
        if isinstance(exc, (KeyboardInterrupt, SystemExit)):
            raise
        raise ReconIOError(f"{path}: cannot read LAZ: the decoder failed on its compressed data") from None
    arrays = {"points": np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)}
    info = {"format": "las", "version": str(las.header.version),
            "point_format": int(las.header.point_format.id),
            "scale": las.header.scales.tolist(), "offset": las.header.offsets.tolist(),
            "units": las_units(las)}
    if "red" in set(las.point_format.dimension_names):
        rgb = np.stack([las.red, las.green, las.blue], axis=1).astype(np.float64)
        arrays["colors"] = rgb / (65535.0 if rgb.max(initial=0) > 255 else 255.0)
    return arrays, info


def las_units(las) -> str | None:
    """Linear units the file states (GeoTIFF ProjLinearUnitsGeoKey), or None when it says nothing."""
    try:
        crs = las.header.parse_crs()
    except Exception:
        crs = None
    if crs is not None:
        try:
            return crs.axis_info[0].unit_name
        except Exception:
            pass
    for vlr in las.header.vlrs:
        keys = getattr(vlr, "geo_keys", None)
        for key in keys or ():
            if getattr(key, "id", None) == 3076:
                return {9001: "metre", 9002: "foot", 9003: "US survey foot"}.get(key.value_offset, str(key.value_offset))
    return None


def las_arrays_isolated(path, limit: int) -> tuple[dict, dict]:
    """`las_arrays` in a child process (`recon.io._isolated.decode_isolated`): the LAZ decoder
    (Rust) aborts the whole process when a corrupt chunk makes it allocate absurdly (our header
    checks cannot see inside the arithmetic-coded chunk sizes)."""
    from recon.io._isolated import decode_isolated

    return decode_isolated("recon.io._las:las_arrays", path, limit, "the LAZ decoder")
