"""Memory bounds of the readers: what a read may allocate, checked before it allocates.

A reader works out from the header (or the file's size) how many bytes it is about to hold and
calls :func:`check_memory` first (or :func:`check_read_budget` for a text parse, which holds many
bytes of memory per byte of file); over the limit it raises `ResourceLimitError` (CLI exit 6) with
the figures, so a decompression bomb or a header claiming billions of points never gets to
allocate.  The limit is :func:`recon.pipeline.default_memory_limit` (half the available memory)
unless the caller gives one.
"""

from __future__ import annotations

import os
import stat

from recon.errors import ReconIOError, ResourceLimitError

# bytes per point of what read_points returns: points, normals, colours, viewpoints as float64 (N, 3)
# (a copy when non-finite points are dropped comes while the reader's own buffers are gone)
CLOUD_BYTES_PER_POINT = 8 * 3 * 4


def open_regular(path):
    """Open ``path`` for binary reading without blocking on a FIFO, refusing what is not a regular file.

    ``open()`` on a named pipe waits for a writer, forever; opening with ``O_NONBLOCK`` returns at once
    (the flag does nothing to a regular file's reads), and the type is then checked on the open file.
    """
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise ReconIOError(f"{path}: not a regular file ({file_kind(mode)}): not opened for reading")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def file_kind(mode: int) -> str:
    """What a file of this ``st_mode`` is, for messages: "a regular file", "a folder", "a FIFO", ..."""
    for test, kind in ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return kind
    return "not a regular file"


def regular_file_size(fh, path) -> int:
    """The size of an open file, refusing what is not a regular file (a FIFO, /dev/zero, a
    terminal: their reads need not end)."""
    st = os.fstat(fh.fileno())
    if not stat.S_ISREG(st.st_mode):
        raise ReconIOError(f"{path}: not a regular file (a device, pipe or socket)")
    return st.st_size


def memory_limit(max_memory: float | None = None) -> int:
    """``max_memory`` in bytes, or the pipeline's default (half the available memory) when None."""
    if max_memory is not None:
        return int(max_memory)
    from recon.pipeline import default_memory_limit

    return int(default_memory_limit())


def read_limit_bytes() -> float:
    return memory_limit()


def _size(x: float) -> str:
    if x >= 2**30:
        return f"{x / 2**30:.2f} GiB"
    if x >= 2**20:
        return f"{x / 2**20:.1f} MiB"
    return f"{x:.0f} bytes"


def mib(nbytes: float) -> str:
    return f"{nbytes / 2**20:,.1f} MiB"


def check_memory(path, need: float, limit: int, what: str) -> None:
    """Refuse (`ResourceLimitError`) when ``need`` bytes exceed ``limit``; ``what`` says what needs them."""
    if need > limit:
        raise ResourceLimitError(
            f"{path}: reading it needs about {mib(need)} ({what}), over the memory limit of {mib(limit)}"
        )


def check_read_budget(path, nbytes: int, bytes_per_byte: float, what: str) -> None:
    """Raise ResourceLimitError when parsing ``nbytes`` of ``what`` would need more than the limit."""
    need = float(nbytes) * bytes_per_byte
    limit = read_limit_bytes()
    if need > limit:
        raise ResourceLimitError(
            f"{path}: reading this {_size(nbytes)} {what} file needs about {_size(need)} of memory "
            f"({bytes_per_byte:g} bytes per file byte), over the limit of {_size(limit)}"
        )
