"""One scan in one fresh process: the kernel of ``recon batch``.

The parent side, :func:`run_isolated`, starts ``python -m recon.jobs._worker SCRATCH PARENT_PID``
with the scan's :class:`ScanSpec` pickled in ``SCRATCH/spec.pkl``, waits for it (killing it when
its time is up), and reads the outcome from ``SCRATCH/result.pkl``.  A child that dies without
writing one (segfault, SIGKILL from the OOM killer or a user, abort) fails its scan only, with
the signal named; the same function serves the local pool (one thread per running scan) and
Dask workers (one task per scan), so both isolate faults the same way.

The child side, :func:`execute_scan`, runs the pipeline, renders the thumbnail, and writes the
scan's manifest ``<name>.done.json`` last, atomically: its presence with a matching key is what
makes a later run skip the scan.

A subprocess rather than ``multiprocessing``: Dask runs tasks inside daemonic worker processes,
which ``multiprocessing`` forbids to have children, and a ``ProcessPoolExecutor`` breaks as a
whole when one of its workers dies.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import os
import pickle
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# Thread pools the pipeline's libraries size from the environment when they load.
THREAD_ENV_VARS = (
    "OMP_NUM_THREADS", "NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS",
)
DEFAULT_RECONSTRUCT = "recon.pipeline:reconstruct"
TILED_RECONSTRUCT = "recon.jobs.tiles:reconstruct_tiled"
_KILL_GRACE_S = 3.0  # between SIGTERM (the child cleans up its temporary files) and SIGKILL
_STDERR_TAIL = 2000  # characters of a dead child's stderr kept in its error message


@dataclass(frozen=True)
class ScanSpec:
    """Everything a worker needs for one scan (picklable, paths as the worker sees them)."""

    input: str
    """The point-cloud file (in staged mode: its original name, for the format)."""
    name: str
    """Output stem: the worker writes ``<outdir>/<name><suffix>``, ``.report.json``, ``.png``, ``.view.html``,
    ``.done.json``."""
    outdir: str
    config: dict
    """``PipelineConfig.to_dict()``."""
    key: str
    """Content hash of the input, the config and the recon version (see ``recon.jobs.batch.scan_key``)."""
    input_sha256: str
    suffix: str = ".ply"
    thumbnail_size: int = 256
    reconstruct: str = DEFAULT_RECONSTRUCT
    """``module:function`` called as ``f(input, output, config=cfg)``; tests point it at a wrapper that crashes."""
    tiles: str | None = None
    """``recon batch --tiles``: reconstruct in these tiles (:func:`recon.jobs.tiles.reconstruct_tiled`,
    in the scan's own process, one tile after another: its memory is a tile's plus the stitched mesh);
    the mesh is the untiled one.  None: in one piece."""
    staged_input: bytes | None = field(default=None, repr=False)
    """Staged mode: the input's bytes.  The worker then writes into its scratch folder and returns the
    output files' bytes instead of writing ``outdir`` (which it need not be able to see)."""


def output_paths(outdir: str | Path, name: str, suffix: str) -> dict[str, Path]:
    """The files one scan produces, by role; ``done`` is written last."""
    outdir = Path(outdir)
    return {
        "mesh": outdir / f"{name}{suffix}",
        "report": outdir / f"{name}.report.json",
        "thumbnail": outdir / f"{name}.png",
        "viewer": outdir / f"{name}.view.html",
        "done": outdir / f"{name}.done.json",
    }


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    """sha256 of a regular file's bytes.  Anything else (a FIFO, ``/dev/zero``, a folder) raises
    `OSError` without a read: it is opened non-blocking (a FIFO's open would wait for a writer)
    and judged by ``fstat`` of what was opened, so a swap after an earlier ``stat`` cannot fool it."""
    from recon.io._limits import open_regular

    with open_regular(path) as fh:
        h = hashlib.sha256()
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def _resolve(dotted: str):
    module, _, attr = dotted.partition(":")
    if not module or not attr:
        raise ValueError(f"reconstruct: expected 'module:function', got {dotted!r}")
    return getattr(importlib.import_module(module), attr)


def summary_row(report: dict[str, Any]) -> dict[str, Any]:
    """The key figures of a run report that the batch summary shows."""
    topo = report.get("topology") or {}
    return {
        "watertight": topo.get("watertight"),
        "vertices": report["mesh"]["vertices"],
        "faces": report["mesh"]["faces"],
        "genus": topo.get("genus"),
        "components": topo.get("components"),
        "boundary_edges": topo.get("boundary_edges"),
        "seconds": report["timings"]["total"],
        "peak_memory_mb": report.get("peak_memory_mb"),
        "notes": list(report.get("notes") or []),
    }


def staged_input_path(workdir: str | Path, spec: ScanSpec) -> Path:
    """Where a staged input is written in the worker: its own name, so messages still name it."""
    return Path(workdir) / "staged" / Path(spec.input).name


def execute_scan(spec: ScanSpec, workdir: str | Path | None = None) -> dict[str, Any]:
    """Reconstruct one scan, render its thumbnail and write its manifest (in this process).

    ``workdir`` (staged mode only; default: a new temporary folder) receives the staged input and
    the outputs before they are returned.

    Returns
    -------
    dict
        A summary row: ``status`` ``"ok"``, the output paths, :func:`summary_row`'s figures, and in
        staged mode ``files`` (role -> bytes) for the caller to write.
    """
    from recon.config import config_from_dict
    from recon.io._atomic import atomic_write_text

    cfg = config_from_dict(spec.config, source=f"{spec.name}: config")
    reconstruct = _resolve(TILED_RECONSTRUCT if spec.tiles is not None and spec.reconstruct == DEFAULT_RECONSTRUCT
                           else spec.reconstruct)
    scratch = None
    source, outdir = spec.input, spec.outdir
    if spec.staged_input is not None:
        scratch = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="recon-staged-"))
        staged = staged_input_path(scratch, spec)
        staged.parent.mkdir(parents=True, exist_ok=True)
        staged.write_bytes(spec.staged_input)
        source = str(staged)
        outdir = str(scratch / "out")
    try:
        paths = output_paths(outdir, spec.name, spec.suffix)
        if spec.tiles is not None:
            # the batch has decided this scan runs: no second "unchanged" check
            result = reconstruct(source, paths["mesh"], config=cfg, tiles=spec.tiles, scheduler=None, force=True)
        else:
            # the pipeline's own reconstruct lets the grid go before its topology check (a hook keeps its signature)
            extra = {"keep_grid": False} if spec.reconstruct == DEFAULT_RECONSTRUCT else {}
            result = reconstruct(source, paths["mesh"], config=cfg, **extra)
        from recon.report.render import render_mesh_png  # VTK loads only for scans that made a mesh

        renderer = render_mesh_png(result.mesh, paths["thumbnail"], size=spec.thumbnail_size)
        from recon.report.viewer import write_viewer_html

        write_viewer_html(result.mesh, paths["viewer"], title=spec.name)
        row = {
            "status": "ok",
            "output": str(paths["mesh"]),
            "report": str(paths["report"]) if cfg.output.write_report else None,
            "thumbnail": str(paths["thumbnail"]),
            "renderer": renderer,
            **summary_row(result.report),
        }
        manifest = {
            "key": spec.key,
            "input": spec.input,
            "input_sha256": spec.input_sha256,
            "files": {
                role: {"name": p.name, "sha256": file_sha256(p)}
                for role, p in paths.items()
                if role != "done" and p.is_file()
            },
            "row": {k: v for k, v in row.items() if k not in ("status", "output", "report", "thumbnail")},
        }
        if scratch is None:
            atomic_write_text(paths["done"], json.dumps(manifest, indent=2) + "\n")
        else:
            row["files"] = {role: p.read_bytes() for role, p in paths.items() if role != "done" and p.is_file()}
            row["manifest"] = manifest
        return row
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


# ----------------------------------------------------------------------------------------------
# child side


def _die_with_parent(parent_pid: int) -> None:
    """Linux: have the kernel SIGKILL this process when its parent dies (a killed Dask worker
    must not leave its scan running on as an orphan)."""
    with contextlib.suppress(Exception):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(137)


def _failure(error: str, *, retryable: bool) -> dict[str, Any]:
    return {"status": "failed", "error": error, "retryable": retryable}


def _child_main(scratch: str, parent_pid: int) -> int:
    import faulthandler

    _die_with_parent(parent_pid)
    # SIGTERM (the parent cancelling us) and SIGHUP (the terminal closed: it reaches the whole
    # process group) unwind like an exception, so atomic writes remove their temporary files;
    # SIGINT already does (KeyboardInterrupt).
    for signum in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, lambda signum, frame: sys.exit(128 + signum))
    faulthandler.enable(file=sys.stderr)
    scratch_path = Path(scratch)
    spec: ScanSpec = pickle.loads((scratch_path / "spec.pkl").read_bytes())
    from recon.errors import ReconError, describe_bug

    try:
        outcome = execute_scan(spec, scratch_path / "work")
    except MemoryError as exc:  # also ResourceLimitError: another scan in parallel may have held the memory
        outcome = _failure(f"out of memory: {type(exc).__name__}: {exc}", retryable=True)
    except (ReconError, ValueError, OSError) as exc:  # the scan's own fault: the same again next time
        outcome = _failure(f"{type(exc).__name__}: {' '.join(str(exc).split())}", retryable=False)
    except Exception as exc:  # a bug in recon
        outcome = _failure(describe_bug(exc), retryable=False)
    if spec.staged_input is not None and outcome.get("error"):  # name the input as the user knows it
        outcome["error"] = outcome["error"].replace(str(staged_input_path(scratch_path / "work", spec)), spec.input)
    from recon.io._atomic import atomic_write_bytes

    atomic_write_bytes(scratch_path / "result.pkl", pickle.dumps(outcome))
    return 0


# ----------------------------------------------------------------------------------------------
# parent side

_live_lock = threading.Lock()
_live: set[subprocess.Popen] = set()
_cancelled = threading.Event()


def cancel_all() -> None:
    """Stop every running scan child of this process (SIGTERM, then SIGKILL after a grace period)
    and refuse to start new ones until :func:`reset_cancel`."""
    _cancelled.set()
    with _live_lock:
        procs = list(_live)
    for p in procs:
        with contextlib.suppress(ProcessLookupError):
            p.terminate()
    deadline = time.monotonic() + _KILL_GRACE_S
    for p in procs:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                p.kill()
            p.wait()


def reset_cancel() -> None:
    _cancelled.clear()


def default_threads(by_host: dict[str, int] | None = None) -> int:
    """Threads per scan inside a Dask worker: ``by_host[this worker's host]`` when given (the host's
    cores shared among the task slots of all workers on it), else this worker's cores over its slots."""
    slots = 1
    with contextlib.suppress(Exception):
        from distributed import get_worker

        worker = get_worker()
        if by_host:
            host = _host_of(worker.address)
            if host in by_host:
                return max(1, int(by_host[host]))
        slots = int(worker.state.nthreads)
    return max(1, (os.cpu_count() or 1) // max(1, slots))


def _host_of(address: str) -> str:
    """``tcp://10.0.0.5:40123`` -> ``10.0.0.5``."""
    return address.split("://", 1)[-1].rsplit(":", 1)[0]


def _signal_reason(rc: int) -> str:
    signum = -rc
    try:
        name = signal.Signals(signum).name
    except ValueError:
        name = f"signal {signum}"
    if signum == signal.SIGKILL:
        return "worker killed by SIGKILL (the out-of-memory killer, or an external kill)"
    if signum == signal.SIGSEGV:
        return "worker crashed: segmentation fault (SIGSEGV)"
    if signum == signal.SIGABRT:
        return "worker crashed: aborted (SIGABRT)"
    return f"worker killed by {name}"


def _attempt(spec: ScanSpec, timeout: float | None, threads: int) -> dict[str, Any]:
    scratch = Path(tempfile.mkdtemp(prefix=f"recon-batch-{spec.name[:40]}-"))
    try:
        (scratch / "spec.pkl").write_bytes(pickle.dumps(spec))
        env = dict(os.environ)
        env.update({var: str(threads) for var in THREAD_ENV_VARS})
        with open(scratch / "stderr.log", "wb") as err:
            with _live_lock:
                if _cancelled.is_set():
                    return _failure("interrupted before it started", retryable=False)
                proc = subprocess.Popen(
                    [sys.executable, "-m", "recon.jobs._worker", str(scratch), str(os.getpid())],
                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, env=env,
                )
                _live.add(proc)
            try:
                try:
                    rc = proc.wait(timeout=timeout)
                    timed_out = False
                except subprocess.TimeoutExpired:
                    timed_out = True
                    proc.terminate()
                    try:
                        proc.wait(timeout=_KILL_GRACE_S)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait()
                    rc = proc.returncode
            finally:
                with _live_lock:
                    _live.discard(proc)
        if timed_out:
            return _failure(f"timed out after {timeout:g} s (worker killed)", retryable=True)
        result_file = scratch / "result.pkl"
        if rc == 0 and result_file.is_file():
            return pickle.loads(result_file.read_bytes())
        if _cancelled.is_set():
            return _failure("interrupted", retryable=False)
        tail = (scratch / "stderr.log").read_bytes()[-_STDERR_TAIL:].decode("utf-8", "replace").strip()
        reason = _signal_reason(rc) if rc < 0 else f"worker exited with status {rc} without a result"
        if "MemoryError" in tail and rc >= 0:
            reason = "out of memory (MemoryError in the worker)"
        return _failure(reason + (f"; last output: {' '.join(tail.split()[-40:])}" if tail else ""), retryable=True)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def run_isolated(
    spec: ScanSpec,
    *,
    timeout: float | None = None,
    retries: int = 1,
    threads: int | dict[str, int] | None = None,
    on_start=None,
) -> dict[str, Any]:
    """Run one scan in a fresh child process, retrying crashes and timeouts.

    Parameters
    ----------
    spec : ScanSpec
    timeout : float, optional
        Seconds one attempt may take (start-up included) before its process is killed; ``None``: no limit.
    retries : int, default: 1
        Further attempts after a crash (signal, non-zero exit), an out-of-memory failure or a timeout.
        Failures the scan itself causes (unreadable or corrupt input, no surface) are not retried.
    threads : int or dict, optional
        Thread count for the child's numba/OpenMP/BLAS pools; a dict maps Dask worker hosts to counts;
        ``None`` (or a host not in the dict): :func:`default_threads`.
    on_start : callable, optional
        Called as ``on_start(spec.name, attempt)`` before each attempt (progress display).

    Returns
    -------
    dict
        The summary row: ``status`` (``"ok"`` or ``"failed"``), ``error`` (None when ok),
        ``attempts``, ``wall_seconds`` (all attempts, process start-up included) and the scan's figures.
    """
    if retries < 0:
        raise ValueError(f"retries: expected 0 or more, got {retries}")
    if timeout is not None and timeout <= 0:
        raise ValueError(f"timeout: expected a positive number of seconds, got {timeout}")
    threads = default_threads(threads) if threads is None or isinstance(threads, dict) else max(1, int(threads))
    t0 = time.perf_counter()
    errors = []
    for attempt in range(1, retries + 2):
        if on_start is not None:
            on_start(spec.name, attempt)
        outcome = _attempt(spec, timeout, threads)
        if outcome["status"] == "ok" or not outcome.get("retryable"):
            break
        errors.append(outcome["error"])
    outcome.pop("retryable", None)
    outcome.setdefault("error", None)
    if outcome["status"] != "ok" and len(errors) > 1:
        outcome["error"] = f"{outcome['error']} (all {len(errors)} attempts failed)"
    outcome["attempts"] = attempt
    outcome["wall_seconds"] = round(time.perf_counter() - t0, 6)
    outcome["worker_pid"] = os.getpid()
    return outcome


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1], int(sys.argv[2])))
