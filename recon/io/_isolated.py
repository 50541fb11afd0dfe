"""Decoding in a child process, for readers whose native library can take the process down.

Some readers hand a file to a compiled library that trusts it: the LAZ decoder (Rust) aborts on a
corrupt chunk, libE57Format (C++, through pye57) dereferences a missing prototype and dies on
SIGSEGV.  Our own checks cannot see every such case, so the decode runs in a child interpreter
whose address space is capped near the memory limit; the arrays come back in a temporary ``.npz``,
the info as JSON.  A recon error raised in the child comes back as the same type and one line; a
child that runs out of memory is a `ResourceLimitError`; one that dies is a `ReconIOError` naming
the signal, never our crash.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from recon import errors
from recon.errors import ReconIOError, ResourceLimitError

# what the interpreter, numpy and a decoding library take beyond the data itself
_OVERHEAD = 3 * 2**30
_EXIT_RECON_ERROR = 3
_EXIT_MEMORY = 4

_CHILD = """
import importlib, json, resource, sys
try:
    resource.setrlimit(resource.RLIMIT_AS, (int(sys.argv[3]), int(sys.argv[3])))
except (ValueError, OSError):
    pass
import numpy as np
from recon.errors import ReconError
module, name = sys.argv[4].rsplit(":", 1)
decode = getattr(importlib.import_module(module), name)
try:
    arrays, info = decode(sys.argv[1], *json.loads(sys.argv[5]))
except ReconError as exc:  # to a file: the library may have written anything to stdout and stderr
    with open(sys.argv[2] + "/error.txt", "w") as fh:
        fh.write(type(exc).__name__ + "\\n" + str(exc).splitlines()[0])
    sys.exit(3)
except MemoryError:
    sys.exit(4)
np.savez(sys.argv[2] + "/arrays.npz", **arrays)
with open(sys.argv[2] + "/info.json", "w") as fh:
    json.dump(info, fh)
"""

# the recon error types a child may report (by name; anything else becomes a ReconIOError)
_TYPES = {t.__name__: t for t in (errors.InvalidInputError, errors.ReconIOError, errors.ResourceLimitError,
                                  errors.NoSurfaceError)}


def decode_isolated(decoder: str, path, limit: int, what: str, args: tuple = ()) -> tuple[dict, dict]:
    """``decoder(path, *args) -> (arrays, info)`` run in a child process capped near ``limit`` bytes.

    Parameters
    ----------
    decoder : str
        ``"module:function"``; the function returns a dict of ndarrays and a JSON-able dict.
    path : path of the file to decode
    limit : int
        The read's memory limit in bytes; the child's address space is capped at it plus the
        interpreter's own (3 GiB).
    what : str
        The decoder, for messages ("the LAZ decoder").
    args : tuple
        Further JSON-able arguments of the decoder.
    """
    import recon

    root = str(Path(recon.__file__).resolve().parents[1])
    cap = int(limit) + _OVERHEAD
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
               RUST_BACKTRACE="0")
    with tempfile.TemporaryDirectory(prefix="recon-decode-") as tmp:
        out = Path(tmp) / "arrays.npz"
        proc = subprocess.run([sys.executable, "-c", _CHILD, str(path), tmp, str(cap), decoder,
                               json.dumps(list(args))], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env=env, stdin=subprocess.DEVNULL)
        error = Path(tmp) / "error.txt"
        if proc.returncode == _EXIT_RECON_ERROR and error.exists():
            kind, _, line = error.read_text().partition("\n")
            raise _TYPES.get(kind, ReconIOError)(line.strip() or f"{path}: cannot read it ({what} failed)")
        if proc.returncode == _EXIT_MEMORY:
            raise ResourceLimitError(
                f"{path}: {what} ran out of memory decoding it (memory limit {limit / 2**20:,.0f} MiB)"
            )
        if proc.returncode != 0 or not out.exists():
            how = f"signal {-proc.returncode}" if proc.returncode < 0 else f"exit {proc.returncode}"
            raise ReconIOError(f"{path}: cannot read it: {what} died on its content ({how})")
        with np.load(out, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        return arrays, json.loads((Path(tmp) / "info.json").read_text())
