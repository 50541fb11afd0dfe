"""The memory bound a reader checks before it reads a whole file.

A reader that parses text holds each line, its tokens and their numbers at once: many bytes of
memory per byte of file.  ``check_read_budget`` refuses, before reading, a file whose parse
would pass the limit (:func:`recon.pipeline.default_memory_limit`, half the available memory),
with the figures; ``regular_file_size`` refuses devices and pipes, whose reads need not end.
"""

from __future__ import annotations

import os
import stat

from recon.errors import ReconIOError, ResourceLimitError


def regular_file_size(fh, path) -> int:
    """The size of an open file, refusing what is not a regular file (a FIFO, /dev/zero, a
    terminal: their reads need not end)."""
    st = os.fstat(fh.fileno())
    if not stat.S_ISREG(st.st_mode):
        raise ReconIOError(f"{path}: not a regular file (a device, pipe or socket)")
    return st.st_size


def read_limit_bytes() -> float:
    from recon.pipeline import default_memory_limit

    return default_memory_limit()


def _size(x: float) -> str:
    if x >= 2**30:
        return f"{x / 2**30:.2f} GiB"
    if x >= 2**20:
        return f"{x / 2**20:.1f} MiB"
    return f"{x:.0f} bytes"


def check_read_budget(path, nbytes: int, bytes_per_byte: float, what: str) -> None:
    """Raise ResourceLimitError when parsing ``nbytes`` of ``what`` would need more than the limit."""
    need = float(nbytes) * bytes_per_byte
    limit = read_limit_bytes()
    if need > limit:
        raise ResourceLimitError(
            f"{path}: reading this {_size(nbytes)} {what} file needs about {_size(need)} of memory "
            f"({bytes_per_byte:g} bytes per file byte), over the limit of {_size(limit)}"
        )
