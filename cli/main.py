"""The ``recon`` command line: parses argv, calls the library, prints.

Exit codes (documented in the README):

    0  success (for ``check``: every mesh watertight)
    1  the command ran but its verdict is negative (``check``: a mesh is not
       watertight; ``batch``: a scan failed)
    2  usage error (bad flags; argparse's own code)
    3  invalid input (a file's content or an argument value is refused)
    4  I/O error (missing, unreadable or unwritable file, unknown format; or the output folder of
       a ``batch`` / ``sweep`` is locked by another run: ``OUTDIR/.recon.lock``)
    5  no surface found
    6  a resource limit would be exceeded (refused before starting)
    70 internal error (a bug in recon: please report it)
    128+N interrupted by signal N, after removing its temporary files: 130 Ctrl-C (SIGINT),
       143 SIGTERM, 129 SIGHUP; outputs are the previous set or the complete new one
    141 the output pipe was closed (e.g. ``recon check ... | head``); nothing is printed
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import signal
import sys
import warnings

from recon.errors import (
    InvalidInputError,
    NoSurfaceError,
    ReconIOError,
    ResourceLimitError,
    describe_bug,
)

EXIT_OK = 0
EXIT_NEGATIVE = 1
EXIT_USAGE = 2
EXIT_INVALID_INPUT = 3
EXIT_IO = 4
EXIT_NO_SURFACE = 5
EXIT_RESOURCE = 6
EXIT_INTERNAL = 70
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141

# subcommand -> module in cli/ that provides add_parser(subparsers) and run(args) -> int
COMMANDS = {
    "reconstruct": "cli.reconstruct",
    "check": "cli.check",
    "sweep": "cli.sweep",
    "batch": "cli.batch",
}

# the commands that run numba kernels: on a cold cache, one line on stderr says that they compile
COMPILING_COMMANDS = frozenset({"reconstruct", "check", "sweep", "batch"})


def _available_commands():
    for name, module in COMMANDS.items():
        try:
            yield name, importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="recon",
        description="Surface reconstruction from scanned point clouds, with honest topology reports.",
    )
    from recon import __version__

    parser.add_argument("--version", action="version", version=f"recon {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for _, module in _available_commands():
        module.add_parser(sub)
    return parser


def error_line(exc: BaseException) -> str:
    """One line for stderr: the message of ``exc`` with newlines folded."""
    text = str(exc) or type(exc).__name__
    return "recon: error: " + " ".join(text.split())


def exit_code_for(exc: BaseException) -> int:
    if isinstance(exc, NoSurfaceError):
        return EXIT_NO_SURFACE
    if isinstance(exc, ResourceLimitError):
        return EXIT_RESOURCE
    if isinstance(exc, InvalidInputError):
        return EXIT_INVALID_INPUT
    if isinstance(exc, (ReconIOError, OSError)):
        return EXIT_IO
    return EXIT_INTERNAL


class _ClosedStdout:
    """Stands in for ``sys.stdout`` when the process started with file descriptor 1 closed (``>&-``).

    Python then sets ``sys.stdout`` to None and output would vanish or fail as an AttributeError
    (exit 70); this makes writing to it the I/O error it is (exit 4), after the work is done.
    """

    def write(self, text):
        raise OSError(errno.EBADF, "standard output is closed: the output cannot be written")

    def flush(self):  # nothing is ever buffered
        pass

    def isatty(self):
        return False


def main(argv: list[str] | None = None) -> int:
    from recon.io._atomic import raise_on_signals, restore_signals

    # numpy's floating-point warnings (overflow in a product on 1e300 coordinates...) are not for the
    # user's screen: every stage checks its inputs and results and says what is wrong in one line
    warnings.simplefilter("ignore", RuntimeWarning)

    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:  # Ctrl-C while the command line loads
        print("recon: interrupted (SIGINT)", file=sys.stderr)
        return 128 + signal.SIGINT
    # SIGTERM and SIGHUP unwind like Ctrl-C (every temporary file is removed on the way out)
    previous = raise_on_signals((signal.SIGTERM, signal.SIGHUP))
    try:
        try:
            return _run(args)
        finally:
            restore_signals(previous)
    except KeyboardInterrupt as exc:
        # a signal after the command's own handling: between its last output's rename and here (the
        # outputs are then whole), or while the handlers are put back; one line, not a traceback
        return _interrupted(exc)


def _run(args) -> int:
    try:
        if sys.stdout is None:
            sys.stdout = _ClosedStdout()
        if sys.stderr is None:  # (print(file=None) would write to stdout)
            sys.stderr = open(os.devnull, "w")
        if args.command in COMPILING_COMMANDS:
            from recon.warmup import announce_compilation

            announce_compilation()
        code = int(args.run(args) or 0)
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        # the reader went away (| head): stop quietly, and keep Python from complaining at exit
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except KeyboardInterrupt as exc:
        return _interrupted(exc)
    except (InvalidInputError, ReconIOError, NoSurfaceError, ResourceLimitError, OSError) as exc:
        print(error_line(exc), file=sys.stderr)
        return exit_code_for(exc)
    except Exception as exc:  # a bug: still one line, and a distinct code
        interrupt = _interrupt_in_chain(exc)
        if interrupt is not None:  # a signal's exception surfacing through C code (numba: SystemError)
            return _interrupted(interrupt)
        print(f"recon: {describe_bug(exc)}", file=sys.stderr)
        return EXIT_INTERNAL


def _interrupted(exc: BaseException) -> int:
    """The one line and the exit code (128 + the signal) of a run stopped by Ctrl-C, SIGTERM or SIGHUP."""
    signum = int(getattr(exc, "signum", signal.SIGINT))
    print(f"recon: interrupted ({signal.Signals(signum).name})", file=sys.stderr)
    return 128 + signum


def _interrupt_in_chain(exc: BaseException):
    """The KeyboardInterrupt (Ctrl-C, or SIGTERM/SIGHUP's Interrupted) that ``exc`` was raised over, if any.

    A signal handler that raises while a compiled kernel runs makes the call fail with a
    ``SystemError`` whose context is the handler's exception: that is an interruption, not a bug.
    """
    seen = set()
    e = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


if __name__ == "__main__":
    sys.exit(main())
