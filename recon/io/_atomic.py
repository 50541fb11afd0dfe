"""Safe outputs: atomic writes, sets of files committed together, inputs never overwritten.

- :func:`atomic_write`: a temporary file beside the target, then a rename.  A failed or interrupted
  write leaves the target as it was (absent or the old version), never half written.  Every writer
  in recon goes through here.
- :func:`atomic_file_set`: several files (a mesh and its report) written to a private temporary
  folder, then renamed onto their targets with SIGINT, SIGTERM and SIGHUP held back
  (:func:`deferred_signals`), so an interruption leaves the previous set or the complete new one.
- :func:`refuse_overwriting_inputs`: no command writes to a path that is (``os.path.samefile``) one
  of its inputs, including the scans a ``.conf`` names (:func:`input_files`).
- :func:`output_lock`: ``FOLDER/.recon.lock`` (``fcntl.flock``, non-blocking) for the commands that
  own a whole output folder (``batch``, ``sweep``): a second run on it is refused
  (:class:`OutputLockedError`, exit 4) instead of deleting the first one's temporary files.
- :func:`raise_on_signals`: SIGTERM and SIGHUP raise :class:`Interrupted` (a ``KeyboardInterrupt``),
  so they unwind like Ctrl-C and every ``finally`` removes its temporary files.

Test hook: with ``RECON_TEST_PAUSE_AT=<point>`` in the environment, :func:`pause_for_tests` at that named
point prints ``recon: test pause at <point>`` on stderr and waits (up to 20 s, or until a held-back
signal arrives), so tests can send a signal at a known moment.  The points are ``before-write``,
``before-rename`` (temporaries complete) and ``between-renames`` (the first file of a set renamed,
signals held).  Unset, it costs one dictionary lookup.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import IO, Iterable, Iterator, Sequence

from recon.errors import InvalidInputError, ReconIOError

HELD_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
LOCK_NAME = ".recon.lock"
TEST_PAUSE_ENV = "RECON_TEST_PAUSE_AT"
_TEST_PAUSE_MAX_S = 20.0


# ----------------------------------------------------------------------------------------------
# signals


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGHUP turned into an exception (it unwinds like Ctrl-C); ``signum`` says which."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


def _raise_interrupted(signum, frame) -> None:
    raise Interrupted(signum)


def raise_on_signals(signums: Iterable[int] = (signal.SIGTERM, signal.SIGHUP)) -> dict:
    """Make ``signums`` raise :class:`Interrupted` in this process's main thread (no-op elsewhere).

    Returns the previous handlers, ``{signum: handler}``, for :func:`restore_signals`.
    """
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {s: signal.signal(s, _raise_interrupted) for s in signums}


def restore_signals(previous: dict) -> None:
    for s, handler in previous.items():
        signal.signal(s, handler if handler is not None else signal.SIG_DFL)


@contextlib.contextmanager
def deferred_signals(signums: Sequence[int] = HELD_SIGNALS) -> Iterator[list[int]]:
    """Hold ``signums`` back during the block; deliver each one that arrived, once, at its end.

    Python runs signal handlers in the main thread only, so there the handlers are swapped for one
    that records; in any other thread no Python-level signal can interrupt the block anyway and
    this does nothing.  Yields the list of signals received so far (for :func:`pause_for_tests`).
    """
    if threading.current_thread() is not threading.main_thread():
        yield []
        return
    received: list[int] = []
    previous = {}
    for s in signums:
        previous[s] = signal.signal(s, lambda signum, frame: received.append(signum))
    try:
        yield received
    finally:
        restore_signals(previous)
        for s in dict.fromkeys(received):
            signal.raise_signal(s)  # the restored handler runs now: KeyboardInterrupt, Interrupted, ...


def pause_for_tests(point: str, received: Sequence[int] = ()) -> None:
    """Tests only: wait at ``point`` when ``RECON_TEST_PAUSE_AT`` names it (see the module docstring)."""
    if os.environ.get(TEST_PAUSE_ENV) != point:
        return
    print(f"recon: test pause at {point}", file=sys.stderr, flush=True)
    deadline = time.monotonic() + _TEST_PAUSE_MAX_S
    while time.monotonic() < deadline and not received:
        time.sleep(0.02)


# ----------------------------------------------------------------------------------------------
# writing


def _mkstemp_beside(path: Path) -> tuple[int, str]:
    directory = path.parent if str(path.parent) else Path(".")
    directory.mkdir(parents=True, exist_ok=True)
    return tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary file next to ``path``; on clean exit, fsync and rename it onto ``path``.

    On any exception (an interrupt included) the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    tmp = None
    try:
        fd, tmp = _mkstemp_beside(path)
        # mkstemp creates the file 0600; give it the permissions a plain open() would
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if tmp is not None:
            with deferred_signals(), contextlib.suppress(FileNotFoundError):  # a second Ctrl-C must not skip this
                os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_write(path, "wb") as fh:
        fh.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def _fsync_dir(directory: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_file_set(targets: Sequence[str | os.PathLike]) -> Iterator[list[Path]]:
    """Write several files of one folder as a set: all of the new ones, or none.

    Yields one temporary path per target (same file name, in a private folder
    ``.<first name>.<random>.tmp`` beside the targets); the block writes every one of them.  On
    clean exit they are renamed onto the targets, in the order given, with SIGINT, SIGTERM and
    SIGHUP held back (:func:`deferred_signals`) and delivered after; on any exception (an
    interrupt before the renames included) the temporaries are removed and the targets untouched.
    Only a SIGKILL or a power cut between two renames (microseconds) can split a set.
    """
    paths = [Path(t) for t in targets]
    if not paths:
        raise ValueError("atomic_file_set: no targets")
    directory = paths[0].parent if str(paths[0].parent) else Path(".")
    if any(p.parent.resolve() != directory.resolve() for p in paths) or len({p.name for p in paths}) != len(paths):
        raise ValueError("atomic_file_set: the targets must be distinct files of one folder")
    scratch = None
    try:
        try:
            directory.mkdir(parents=True, exist_ok=True)
            scratch = Path(tempfile.mkdtemp(prefix=f".{paths[0].name}.", suffix=".tmp", dir=directory))
        except OSError as exc:
            raise ReconIOError(f"{paths[0]}: cannot write into {directory}: {exc.strerror or exc}") from None
        tmps = [scratch / p.name for p in paths]
        yield tmps
        missing = [str(t.name) for t in tmps if not t.is_file()]
        if missing:
            raise RuntimeError(f"atomic_file_set: the block wrote no {', '.join(missing)}")
        for t in tmps:
            with open(t, "rb+") as fh:
                os.fsync(fh.fileno())
        pause_for_tests("before-rename")
        with deferred_signals() as received:
            for i, (t, p) in enumerate(zip(tmps, paths)):
                os.replace(t, p)
                if i == 0 and len(paths) > 1:
                    pause_for_tests("between-renames", received)
            _fsync_dir(directory)
    finally:
        if scratch is not None:
            with deferred_signals():  # a second Ctrl-C must not skip this
                shutil.rmtree(scratch, ignore_errors=True)


def remove_temporaries(folder: str | os.PathLike, names: Iterable[str]) -> int:
    """Delete the temporaries (``.<name>.<random>.tmp``, files or folders) a killed run left in ``folder``.

    Call it only holding :func:`output_lock` on ``folder``: another run's live temporaries look the same.
    """
    folder = Path(folder)
    removed = 0
    for name in names:
        for p in folder.glob(f".{_glob_escape(name)}.*.tmp"):
            try:
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
                else:
                    p.unlink()
                removed += 1
            except OSError:
                pass
    return removed


def _glob_escape(text: str) -> str:
    import glob

    return glob.escape(text)


# ----------------------------------------------------------------------------------------------
# inputs are never outputs


def input_files(source) -> list[Path]:
    """The files a command reads for ``source``: the file itself and, for a ``.conf``, every scan it names.

    A ``.conf`` that cannot be parsed lists only itself (its reader reports what is wrong with it).
    Its scans outside its folder are listed too (whether or not the reader may read them): this
    list is what must not be written over.
    """
    if not isinstance(source, (str, os.PathLike)):
        return []
    path = Path(source)
    files = [path]
    if path.suffix.lower() == ".conf" and path.is_file():
        from recon.io._conf import parse_conf

        with contextlib.suppress(OSError, ValueError, UnicodeError):
            files += [Path(scan) for scan, _, _ in parse_conf(str(path), allow_outside_conf=True)]
    return files


def _same(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return False


def refuse_overwriting_inputs(outputs: Iterable[str | os.PathLike], inputs: Iterable[str | os.PathLike],
                              *, what: str = "output") -> None:
    """Raise :class:`~recon.errors.InvalidInputError` when an output path is one of the inputs.

    "Is" means :func:`os.path.samefile` (symlinks, hard links, ``./`` and other spellings of one
    file); an output that does not exist yet cannot be an input.
    """
    existing = [Path(i) for i in inputs]
    for out in outputs:
        out = Path(out)
        if not os.path.lexists(out):
            continue
        for inp in existing:
            if _same(out, inp):
                raise InvalidInputError(
                    f"{out}: refusing to write the {what} there: it is the input {inp}; choose another output path"
                )


# ----------------------------------------------------------------------------------------------
# one run per output folder


class OutputLockedError(ReconIOError):
    """Another recon run holds the output folder's lock (exit 4)."""


_locks_lock = threading.Lock()
_locks: dict[str, list] = {}  # realpath of the lock file -> [fd, depth]


@contextlib.contextmanager
def output_lock(folder: str | os.PathLike, *, command: str = "recon") -> Iterator[Path]:
    """Hold ``FOLDER/.recon.lock`` (``fcntl.flock``, exclusive, non-blocking) for the block.

    Re-entrant within one process (the sweep's run and its summary share one).  The file stays
    (removing a lock file races with the next run taking it); it holds the owner's pid.

    Raises
    ------
    OutputLockedError
        Another process holds it: the message names the folder and that process's pid.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lock_path = folder / LOCK_NAME
    key = os.path.realpath(lock_path)
    with _locks_lock:
        if key in _locks:
            _locks[key][1] += 1
            fd = None
        else:
            try:
                fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
            except OSError as exc:
                raise ReconIOError(f"{lock_path}: cannot create the output folder's lock: {exc.strerror or exc}") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                owner = ""
                with contextlib.suppress(OSError, ValueError):
                    owner = os.pread(fd, 32, 0).decode("ascii").strip()
                os.close(fd)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise OutputLockedError(
                        f"{folder}: another recon batch or sweep is writing this folder"
                        + (f" (pid {int(owner)})" if owner.isdigit() else "")
                        + f"; wait for it to finish or choose another output folder (lock: {lock_path})"
                    ) from None
                raise ReconIOError(f"{lock_path}: cannot lock the output folder: {exc.strerror or exc}") from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            _locks[key] = [fd, 1]
    try:
        yield lock_path
    finally:
        with _locks_lock:
            entry = _locks[key]
            entry[1] -= 1
            if entry[1] == 0:
                del _locks[key]
                os.close(entry[0])  # closing the last descriptor releases the flock
