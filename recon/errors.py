"""The few exception types users of recon catch.

Each subclasses the built-in exception a caller would already catch, so
``except ValueError`` keeps working around recon calls.  The CLI maps them to
documented exit codes (see ``cli/main.py`` and the README).
"""

from __future__ import annotations


class ReconError(Exception):
    """Base class of every error recon raises on purpose."""


class InvalidInputError(ReconError, ValueError):
    """An argument or a file's content is not what the stage accepts."""


class ReconIOError(ReconError, OSError):
    """A file could not be read or written (missing, unreadable, truncated, unknown format)."""


class NoSurfaceError(ReconError, RuntimeError):
    """The field has no crossing of the level: there is no surface to extract."""


class ResourceLimitError(ReconError, MemoryError):
    """A run would exceed a configured memory or size limit, and was refused before it started."""


def describe_bug(exc: BaseException) -> str:
    """One line for an unexpected exception (a bug in recon): its type and where it was raised.

    The exception's own text is left out on purpose: it may quote the input (a value, a token of
    the file), and error lines end up in terminals, logs and batch summaries.
    """
    import os
    import traceback

    frames = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in frames if f"{os.sep}recon{os.sep}" in f.filename or f"{os.sep}cli{os.sep}" in f.filename]
    f = (ours or frames or [None])[-1]
    where = "unknown place" if f is None else f"{os.path.basename(f.filename)}:{f.lineno}"
    return f"internal error: {type(exc).__name__} at {where} (a bug in recon: please report it)"
