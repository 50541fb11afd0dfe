"""gzip-compressed inputs (``scan.ply.gz``, ``scan.xyz.gz``, ...): inflated as a stream, with a cap.

A gzip file says nothing trustworthy about its decompressed size (the trailer's ISIZE is modulo
2**32 and a liar's to set), and deflate reaches about 1032:1, so a few megabytes can inflate to
gigabytes.  `inflate_capped` decompresses in 1 MiB pieces into a file and stops, with
`ResourceLimitError`, as soon as the output passes the cap; the point reader then reads that file
with its own checks.  Errors name the compressed file and the decompressed offset, never its bytes.
"""

from __future__ import annotations

import gzip
import zlib

from recon.errors import InvalidInputError, ReconIOError
from recon.io._limits import check_memory, open_regular

MAGIC = b"\x1f\x8b"
# the least memory any point reader holds per byte of its file (binary PLY / NPY / LAS: the
# records and the cloud made of them): a decompressed size above limit / 2 cannot be read
BYTES_PER_BYTE = 2
_PIECE = 1 << 20


def inflate_capped(path, dest, limit: int) -> int:
    """Decompress the gzip file ``path`` (every member) into ``dest``; its decompressed size.

    Raises
    ------
    InvalidInputError
        Not a gzip file (no ``1f 8b`` signature).
    ReconIOError
        Truncated or corrupt compressed data (the decompressed offset named).
    ResourceLimitError
        The decompressed data passes ``limit / BYTES_PER_BYTE`` bytes: refused there, before more
        is inflated.
    """
    with open_regular(path) as raw:
        if raw.read(2) != MAGIC:
            raise InvalidInputError(f"{path}: not a gzip file (expected the gzip signature 1f 8b at byte 0)")
        raw.seek(0)
        total = 0
        try:
            with gzip.GzipFile(fileobj=raw, mode="rb") as gz, open(dest, "wb") as out:
                while True:
                    piece = gz.read(_PIECE)
                    if not piece:
                        break
                    total += len(piece)
                    check_memory(path, BYTES_PER_BYTE * total, limit,
                                 f"its data inflates past {total:,} bytes, {BYTES_PER_BYTE} bytes of memory each")
                    out.write(piece)
        except EOFError:
            raise ReconIOError(f"{path}: truncated gzip data: the compressed stream ends early "
                               f"({total:,} decompressed bytes read whole before it)") from None
        except (gzip.BadGzipFile, zlib.error):
            raise ReconIOError(
                f"{path}: corrupt gzip data (a bad header, deflate block or checksum) after {total:,} decompressed bytes"
            ) from None
    return total
