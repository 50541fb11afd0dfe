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
