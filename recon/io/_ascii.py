"""Whitespace (or comma) separated number tables, read linearly in bounded chunks.

Used by the text point readers (XYZ/PTS/TXT/CSV) and ASCII PCD.  The file is read a few MiB at a
time, so memory follows the parsed table, never the text; each chunk costs one ``split`` and one
numpy conversion.  Errors name the file line and what was expected there, never the line's text.
"""

from __future__ import annotations

import numpy as np

from recon.errors import InvalidInputError
from recon.io._limits import check_memory, mib

CHUNK = 1 << 22  # bytes read at a time
MAX_LINE = 1 << 20  # a longer line is not a table of numbers


def iter_line_chunks(fh, path, first_line: int = 1, chunk: int = CHUNK):
    """Yield ``(line number of the first line, [lines])`` for whole lines of a binary file object.

    Lines are split as ``bytes.splitlines`` does (LF, CRLF or CR).  A line longer than `MAX_LINE`
    is refused: the file is not text (or is a single endless line).
    """
    rest = b""
    lineno = first_line
    while True:
        buf = fh.read(chunk)
        if not buf:
            if rest:
                yield lineno, rest.splitlines()
            return
        buf = rest + buf
        cut = buf.rfind(b"\n")
        if cut < 0:
            cut = buf.rfind(b"\r")
        if cut < 0:
            if len(buf) > MAX_LINE:
                raise InvalidInputError(
                    f"{path}: line {lineno} is longer than {mib(MAX_LINE)}: not a text table of numbers"
                )
            rest = buf
            continue
        rest = buf[cut + 1:]
        if len(rest) > MAX_LINE:
            raise InvalidInputError(f"{path}: a line after line {lineno} is longer than {mib(MAX_LINE)}: not a text table of numbers")
        lines = buf[:cut].splitlines()
        yield lineno, lines
        lineno += len(lines)


class _LineNumbers:
    """File line numbers of a chunk's data lines, worked out only when asked (for an error)."""

    def __init__(self, lines, lineno: int, comments: tuple[bytes, ...]):
        self._args = (lines, lineno, comments)
        self._nums = None

    def _all(self):
        if self._nums is None:
            lines, lineno, comments = self._args
            nums = [lineno + i for i, ln in enumerate(lines)
                    if (s := ln.strip()) and not (comments and s.startswith(comments))]
            self._nums = nums
        return self._nums

    def __getitem__(self, i):
        if isinstance(i, slice):
            out = _LineNumbers(*self._args)
            out._nums = self._all()[i]
            return out
        return self._all()[i]

    def __iter__(self):
        return iter(self._all())


def data_lines(lines, lineno: int, comments: tuple[bytes, ...]):
    """The non-blank, non-comment lines (stripped) and their file line numbers (computed lazily)."""
    stripped = (ln.strip() for ln in lines)
    if comments:
        keep = [s for s in stripped if s and not s.startswith(comments)]
    else:
        keep = [s for s in stripped if s]
    return keep, _LineNumbers(lines, lineno, comments)


def _locate(path, keep, nums, ncol, comma, what):
    """Raise the error for the first line of ``keep`` that has the wrong count or a non-number."""
    for s, n in zip(keep, nums):
        toks = (s.replace(b",", b" ") if comma else s).split()
        if len(toks) != ncol:
            raise InvalidInputError(f"{path}: line {n}: expected {ncol} {what}, got {len(toks)}")
        for j, t in enumerate(toks):
            try:
                float(t)
            except ValueError:
                raise InvalidInputError(
                    f"{path}: line {n}, column {j + 1}: expected a number ({ncol} {what} per line)"
                ) from None
    raise InvalidInputError(f"{path}: lines {nums[0]}-{nums[-1]}: expected {ncol} numbers per line")


def parse_lines(path, keep, nums, ncol: int, *, comma: bool = False, what: str = "values") -> np.ndarray:
    """``(len(keep), ncol)`` float64 table of already-filtered data lines; errors name the line."""
    joined = b" ".join(keep)
    if comma:
        joined = joined.replace(b",", b" ")
    tokens = joined.split()
    if len(tokens) != ncol * len(keep):
        _locate(path, keep, nums, ncol, comma, what)
    try:
        arr = np.array(tokens, dtype=np.float64)
    except ValueError:
        _locate(path, keep, nums, ncol, comma, what)
        raise  # not reached: _locate raises
    return arr.reshape(len(keep), ncol)


def read_table(chunks, path, *, ncol: int, limit: int, max_rows: int | None = None,
               comma: bool = False, comments: tuple[bytes, ...] = (b"#", b"//"), what: str = "values",
               pending: tuple[list, list] | None = None, bytes_per_row: float = 0.0) -> np.ndarray:
    """Read the rest of a file as a table of ``ncol`` numbers per data line.

    Parameters
    ----------
    chunks : iterator from `iter_line_chunks`
    limit : int
        Memory limit in bytes; the table (and the copies read_points makes of it) is refused
        (`ResourceLimitError`) as soon as it would exceed it.
    max_rows : int, optional
        Stop after this many data lines (ASCII PCD: the header's POINTS); the rest is not read.
    pending : (lines, line numbers), optional
        Data lines already taken from the file (the text readers look at the first chunk first).
    bytes_per_row : float
        Extra bytes per row the caller will allocate (counted against ``limit``).
    """
    blocks = []
    rows = 0
    per_row = ncol * 8 * 2 + bytes_per_row  # the blocks, their concatenation, the caller's arrays

    def take(keep, nums):
        nonlocal rows
        if max_rows is not None:
            keep, nums = keep[:max_rows - rows], nums[:max_rows - rows]
        if not keep:
            return
        if (rows + len(keep)) * per_row > limit:
            check_memory(path, (rows + len(keep)) * per_row, limit,
                         f"{rows + len(keep):,} rows of {ncol} numbers by line {nums[-1]}")
        blocks.append(parse_lines(path, keep, nums, ncol, comma=comma, what=what))
        rows += len(keep)

    if pending is not None:
        take(*pending)
    for lineno, lines in chunks:
        if max_rows is not None and rows >= max_rows:
            break
        take(*data_lines(lines, lineno, comments))
    if not blocks:
        return np.empty((0, ncol), np.float64)
    return blocks[0] if len(blocks) == 1 else np.concatenate(blocks)
