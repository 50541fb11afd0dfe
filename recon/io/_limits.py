"""Memory bounds of the readers: what a read may allocate, checked before it allocates.

A reader works out from the header (or the file's size) how many bytes it is about to hold and
calls :func:`check_memory` first; over the limit it raises `ResourceLimitError` (CLI exit 6) with
the figure, so a decompression bomb or a header claiming billions of points never gets to allocate.
"""

from __future__ import annotations

from recon.errors import ResourceLimitError

# bytes per point of what read_points returns: points, normals, colours, viewpoints as float64 (N, 3)
# (a copy when non-finite points are dropped comes while the reader's own buffers are gone)
CLOUD_BYTES_PER_POINT = 8 * 3 * 4


def memory_limit(max_memory: float | None = None) -> int:
    """``max_memory`` in bytes, or the pipeline's default (half the available memory) when None."""
    if max_memory is not None:
        return int(max_memory)
    from recon.pipeline import default_memory_limit

    return int(default_memory_limit())


def mib(nbytes: float) -> str:
    return f"{nbytes / 2**20:,.1f} MiB"


def check_memory(path, need: float, limit: int, what: str) -> None:
    """Refuse (`ResourceLimitError`) when ``need`` bytes exceed ``limit``; ``what`` says what needs them."""
    if need > limit:
        raise ResourceLimitError(
            f"{path}: reading it needs about {mib(need)} ({what}), over the memory limit of {mib(limit)}"
        )
