"""Many scans at once: ``recon batch``.

:func:`run_batch` expands the inputs (files, folders, globs), plans one output name per scan, skips
the scans whose outputs are complete for an unchanged input and config, and reconstructs the rest,
each in its own fresh process (:mod:`recon.jobs._worker`) so that a crash, a kill or an
out-of-memory death fails that scan only.  The processes run either from a local pool of ``jobs``
slots or as one task per scan on a Dask distributed cluster (``scheduler="local"`` starts a
``LocalCluster``; ``"tcp://host:port"`` joins an existing one).  It ends by writing the summary:
``summary.csv``, ``summary.json`` and ``index.html`` (a thumbnail per mesh) in the output folder.

Per scan, in the output folder::

    <name>.ply           the mesh (or .obj/.stl/.off)
    <name>.report.json   the run report (see the README, "The run report")
    <name>.png           the thumbnail
    <name>.view.html     the mesh in an interactive 3D view (WebGL, self-contained, offline)
    <name>.done.json     the manifest, written last: input hash, config hash, file hashes

A scan is *complete* when its manifest's key (sha256 of the input bytes, the config and the recon
version) matches and every file it lists still has its recorded sha256.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import csv
import glob
import hashlib
import html
import io
import json
import logging
import os
import re
import stat
import threading
import time
import urllib.parse
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

from recon import __version__
from recon.config import PipelineConfig
from recon.errors import InvalidInputError, ReconIOError
from recon.io._atomic import (
    LOCK_NAME,
    atomic_write_text,
    input_files,
    output_lock,
    refuse_overwriting_inputs,
    remove_temporaries,
)
from recon.jobs._worker import (
    DEFAULT_RECONSTRUCT,
    ScanSpec,
    cancel_all,
    file_sha256,
    output_paths,
    reset_cancel,
    run_isolated,
)

SUMMARY_FILES = ("summary.csv", "summary.json", "index.html")
CSV_COLUMNS = (
    "name", "input", "status", "error", "output", "attempts", "watertight", "vertices", "faces",
    "genus", "components", "boundary_edges", "seconds", "wall_seconds", "peak_memory_mb", "thumbnail", "report",
)


@dataclass(frozen=True)
class PlannedScan:
    """One input and where its outputs go."""

    input: Path
    name: str
    input_sha256: str | None
    key: str | None
    error: str | None = None
    """Why the scan cannot run (its input cannot be read): it becomes a failed row, the others run."""


# ----------------------------------------------------------------------------------------------
# inputs, names, keys


def _point_suffixes() -> frozenset[str]:
    from recon.io.points import FORMATS

    return frozenset(FORMATS)


def _inside(path: Path, folder: Path | None) -> bool:
    if folder is None:
        return False
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


def gather_inputs(inputs: Iterable[str | os.PathLike], *,
                  exclude: str | os.PathLike | None = None) -> list[tuple[Path, str | None]]:
    """Every input the arguments name, each with ``None`` or why that argument yields no scan.

    An argument is judged by ``os.stat`` (which follows symbolic links) before anything is opened:
    a regular file is taken as given (whatever its extension: the reader judges it); a folder gives
    its regular files whose extension a reader knows (not recursing: ``'dir/**/*.ply'`` does); a
    name that does not exist is a glob (``**`` recursive) and gives the regular files it matches.
    An argument that yields nothing comes back once as ``(Path(argument), reason)``: a dangling
    symbolic link, a name that matches nothing, a folder with no point-cloud file, a FIFO, a
    device or a socket (never opened: reading a FIFO or ``/dev/zero`` need not end), one that
    cannot be looked up.  Folders and globs skip what is not a regular file, and never yield what
    lies in ``exclude`` (the batch's output folder, so a rerun does not take last run's meshes for
    scans).

    Returns
    -------
    list of (Path, str or None)
        Sorted within each argument, in argument order, each file once.

    Raises
    ------
    InvalidInputError
        No arguments at all.
    """
    from recon.io._limits import file_kind

    exclude_dir = Path(exclude) if exclude is not None else None
    suffixes = _point_suffixes()
    seen: set = set()
    out: list[tuple[Path, str | None]] = []

    def add(p: Path, why: str | None = None) -> None:
        key = p.resolve() if why is None else ("unusable", os.fspath(p))
        if key not in seen:
            seen.add(key)
            out.append((p, why))

    args = [os.fspath(a) for a in inputs]
    if not args:
        raise InvalidInputError("batch: no inputs given; expected files, folders or globs")
    for arg in args:
        p = Path(arg)
        try:
            mode = os.stat(p).st_mode
        except (FileNotFoundError, NotADirectoryError):
            mode = None
        except OSError as exc:  # a parent folder that cannot be searched, a symbolic-link loop
            add(p, f"{arg}: cannot look it up ({exc.strerror or type(exc).__name__})")
            continue
        except ValueError:  # a NUL byte in the path
            add(p, f"{arg!r}: cannot look it up (the path holds a NUL byte)")
            continue
        if mode is not None and stat.S_ISREG(mode):
            add(p)
        elif mode is not None and stat.S_ISDIR(mode):
            try:
                found = sorted(c for c in p.iterdir() if c.is_file() and c.suffix.lower() in suffixes
                               and not c.name.startswith(".") and not _inside(c, exclude_dir))
            except OSError as exc:
                add(p, f"{arg}: cannot list the folder ({exc.strerror or type(exc).__name__})")
                continue
            if not found:
                add(p, f"{arg}: folder holds no point-cloud file (extensions: {', '.join(sorted(suffixes))})")
            for c in found:
                add(c)
        elif mode is not None:
            add(p, f"{arg}: {file_kind(mode)}, not a point-cloud file: not opened (its input may never end)")
        elif os.path.lexists(p):
            add(p, f"{arg}: a symbolic link to a file that does not exist")
        else:
            found = sorted(Path(m) for m in glob.glob(arg, recursive=True))
            found = [m for m in found if m.is_file() and not _inside(m, exclude_dir)]
            if not found:
                add(p, f"{arg}: no such file or folder, and no file matches it as a glob")
            for m in found:
                add(m)
    return out


def expand_inputs(inputs: Iterable[str | os.PathLike], *, exclude: str | os.PathLike | None = None) -> list[Path]:
    """The files :func:`gather_inputs` finds, refusing any argument that yields none.

    Raises
    ------
    ReconIOError
        An argument that yields no file (see :func:`gather_inputs`), the first such.
    InvalidInputError
        No inputs at all.
    """
    found = gather_inputs(inputs, exclude=exclude)
    for _, why in found:
        if why is not None:
            raise ReconIOError(why)
    return [p for p, _ in found]


_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]+")


def _safe(text: str) -> str:
    return _UNSAFE.sub("_", text).strip("._") or "scan"


def output_names(paths: Sequence[Path]) -> list[str]:
    """One output stem per input, unique (case-insensitively), the same for the same input list.

    A stem used once stays as it is (``scans/bunny.ply -> bunny``).  Inputs sharing a stem get the
    folders that tell them apart (relative to their common folder) and, when those do not, their
    extension: ``a/scan.ply, b/scan.ply -> scan-a, scan-b``; ``x/scan.ply, x/scan.xyz -> scan-ply,
    scan-xyz``.  A name still clashing gets 8 hex digits of its path's hash.
    """
    stems = [_safe(p.stem) for p in paths]
    groups: dict[str, list[int]] = defaultdict(list)
    for i, s in enumerate(stems):
        groups[s.lower()].append(i)
    names = list(stems)
    for members in groups.values():
        if len(members) == 1:
            continue
        resolved = [paths[i].resolve() for i in members]
        common = Path(os.path.commonpath([str(r.parent) for r in resolved]))
        exts = [r.suffix.lower().lstrip(".") for r in resolved]
        ext_differs = len(set(exts)) > 1
        for i, r, ext in zip(members, resolved, exts):
            bits = [_safe(part) for part in r.parent.relative_to(common).parts]
            if ext_differs or not bits:
                bits.append(_safe(ext) if ext else "noext")
            names[i] = f"{stems[i]}-{'_'.join(bits)}"
    counts = Counter(n.lower() for n in names)
    for i, n in enumerate(names):
        if counts[n.lower()] > 1:
            names[i] = f"{n}-{hashlib.sha256(str(paths[i].resolve()).encode()).hexdigest()[:8]}"
    return names


def input_sha256(path: str | os.PathLike, *, allow_outside_conf: bool = False) -> str:
    """sha256 of a scan's bytes; for a scanalyze ``.conf``, of it and of every scan file it names
    (those outside its folder too with ``allow_outside_conf``, as the reader will read them).
    Refuses (`ReconIOError`) what is not a regular file, without reading it."""
    path = Path(path)
    try:
        digest = file_sha256(path)
    except ReconIOError:
        raise  # names the file and what it is already
    except OSError as exc:
        raise ReconIOError(f"{path}: cannot read input: {exc.strerror or exc}") from None
    if path.suffix.lower() != ".conf":
        return digest
    h = hashlib.sha256(digest.encode())
    try:
        from recon.io._conf import parse_conf

        for scan, _, _ in parse_conf(str(path), allow_outside_conf=allow_outside_conf):
            h.update(file_sha256(scan).encode())
    except (OSError, ValueError):
        pass  # the worker's reader reports what is wrong with it; the key covers the .conf bytes
    return h.hexdigest()


def config_sha256(config: PipelineConfig) -> str:
    text = json.dumps(config.to_dict(), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def scan_key(input_digest: str, config: PipelineConfig, *, suffix: str = ".ply", thumbnail_size: int = 256,
             tiles: str | None = None) -> str:
    """What a scan's outputs depend on: its input bytes, the config, the output format and recon's version
    (and the tiles, when tiled: the mesh is the same, the report says how it was made)."""
    what = {"input": input_digest, "config": config_sha256(config), "suffix": suffix,
            "thumbnail": thumbnail_size, "recon": __version__}
    if tiles is not None:
        what["tiles"] = str(tiles)
    text = json.dumps(what, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def plan_scans(
    inputs: Sequence[Path], config: PipelineConfig, *, suffix: str = ".ply", thumbnail_size: int = 256,
    outdir: str | os.PathLike | None = None, unusable: Sequence[str | None] | None = None, tiles: str | None = None,
) -> list[PlannedScan]:
    """Name, hash and key every input (reading each input once, in full).

    An input that cannot be read, or whose ``unusable`` entry gives a reason (from
    :func:`gather_inputs`), gets a plan with ``error`` set (a failed row; the others run).
    With ``outdir``, names whose outputs would land on an input are changed
    (:func:`spare_inputs`).
    """
    names = output_names(inputs)
    if outdir is not None:
        names = spare_inputs(inputs, names, outdir, suffix)
    reasons = list(unusable) if unusable is not None else [None] * len(inputs)
    plans = []
    for path, name, why in zip(inputs, names, reasons):
        if why is not None:
            plans.append(PlannedScan(path, name, None, None, error=f"{ReconIOError.__name__}: {why}"))
            continue
        try:
            digest = input_sha256(path, allow_outside_conf=config.input.allow_outside_conf)
        except ReconIOError as exc:
            plans.append(PlannedScan(path, name, None, None, error=f"{type(exc).__name__}: {exc}"))
            continue
        plans.append(PlannedScan(path, name, digest, scan_key(digest, config, suffix=suffix,
                                                                 thumbnail_size=thumbnail_size, tiles=tiles)))
    return plans


def spare_inputs(inputs: Sequence[Path], names: Sequence[str], outdir: str | os.PathLike, suffix: str) -> list[str]:
    """The output names, changed where a scan's outputs would overwrite an input.

    ``recon batch d/scan.ply -o d`` would write its mesh onto its own input: such a scan's name gets
    ``-out`` (``d/scan-out.ply``, ``d/scan-out.report.json``, ...; then 8 hex digits of its path's hash
    if that clashes too).  The same inputs always give the same names, so a rerun finds its outputs.
    The inputs include the scans every ``.conf`` names.

    Raises
    ------
    InvalidInputError
        An input is one of the folder-wide outputs (``summary.csv``, ``summary.json``, ``index.html``,
        the lock ``.recon.lock``), which cannot be renamed.
    """
    outdir = Path(outdir)
    every_input = [f for p in inputs for f in input_files(p)]
    refuse_overwriting_inputs([outdir / n for n in (*SUMMARY_FILES, LOCK_NAME)], every_input,
                              what="batch summary")
    taken = {n.lower() for n in names}
    out = list(names)

    def collides(name: str) -> bool:
        try:
            refuse_overwriting_inputs(output_paths(outdir, name, suffix).values(), every_input)
        except InvalidInputError:
            return True
        return False

    for i, name in enumerate(names):
        if not collides(name):
            continue
        for candidate in (f"{name}-out",
                          f"{name}-out-{hashlib.sha256(str(inputs[i].resolve()).encode()).hexdigest()[:8]}"):
            if candidate.lower() not in taken and not collides(candidate):
                break
        else:  # pragma: no cover - would need inputs named like both candidates' outputs
            raise InvalidInputError(f"{inputs[i]}: no output name in {outdir} that spares the inputs")
        taken.add(candidate.lower())
        out[i] = candidate
    return out


def earlier_outputs(outdir: str | os.PathLike) -> dict[str, str]:
    """Files an earlier batch wrote in ``outdir``, from its manifests: real path -> sha256."""
    outdir = Path(outdir)
    found: dict[str, str] = {}
    if not outdir.is_dir():
        return found
    for manifest_path in outdir.glob("*.done.json"):
        try:
            manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
            files = manifest.get("files") or {}
            for info in files.values():
                name, digest = info.get("name"), info.get("sha256")
                if isinstance(name, str) and isinstance(digest, str) and "/" not in name:
                    found[os.path.realpath(outdir / name)] = digest
        except (OSError, ValueError, AttributeError):
            continue
    return found


def drop_earlier_outputs(paths: Sequence[Path], outdir: str | os.PathLike) -> tuple[list[Path], list[Path]]:
    """``(inputs, dropped)``: the inputs without the meshes (and other files) an earlier batch wrote in
    ``outdir`` (listed in its manifests, bytes unchanged), so ``recon batch d/* -o d`` does not re-mesh
    its own meshes on every rerun."""
    ours = earlier_outputs(outdir)
    keep, dropped = [], []
    for p in paths:
        digest = ours.get(os.path.realpath(p))
        try:
            is_ours = digest is not None and file_sha256(p) == digest
        except OSError:
            is_ours = False
        (dropped if is_ours else keep).append(p)
    return keep, dropped


def completed_row(outdir: str | os.PathLike, plan: PlannedScan, suffix: str) -> dict[str, Any] | None:
    """The stored summary row when the scan's outputs are complete and current, else ``None``."""
    if plan.key is None:
        return None
    paths = output_paths(outdir, plan.name, suffix)
    try:
        manifest = json.loads(paths["done"].read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(manifest, dict) or manifest.get("key") != plan.key:
        return None
    files = manifest.get("files") or {}
    if "mesh" not in files:
        return None
    for role, info in files.items():
        p = paths.get(role)
        try:
            if p is None or file_sha256(p) != info.get("sha256"):
                return None
        except OSError:
            return None
    row = dict(manifest.get("row") or {})
    row.update(
        status="skipped",
        error=None,
        output=str(paths["mesh"]),
        report=str(paths["report"]) if "report" in files else None,
        thumbnail=str(paths["thumbnail"]) if "thumbnail" in files else None,
        attempts=0,
        wall_seconds=0.0,
    )
    return row


def remove_stale_temporaries(outdir: str | os.PathLike, names: Iterable[str]) -> int:
    """Delete the temporaries (``.<file>.<random>.tmp``, files or folders) a killed run left beside our
    outputs.  Only under the folder's lock (:func:`recon.io._atomic.output_lock`): a second batch's
    live temporaries look the same."""
    return remove_temporaries(outdir, [*names, *SUMMARY_FILES])


# ----------------------------------------------------------------------------------------------
# running


class _Events:
    """Fan-in of progress events from worker threads (or the Dask loop) to one reporter."""

    def __init__(self, progress) -> None:
        self.progress = progress
        self.lock = threading.Lock()

    def start(self, name: str, attempt: int) -> None:
        if self.progress is not None:
            with self.lock:
                self.progress.start(name, attempt)

    def finish(self, name: str, row: dict[str, Any]) -> None:
        if self.progress is not None:
            with self.lock:
                self.progress.finish(name, row)


def _spec(plan: PlannedScan, outdir: Path, config: PipelineConfig, opts: dict[str, Any], stage: bool) -> ScanSpec:
    return ScanSpec(
        input=str(plan.input if stage else plan.input.resolve()),
        name=plan.name,
        outdir=str(outdir.resolve()),
        config=config.to_dict(),
        key=plan.key,
        input_sha256=plan.input_sha256,
        suffix=opts["suffix"],
        thumbnail_size=opts["thumbnail_size"],
        reconstruct=opts["reconstruct"],
        tiles=opts["tiles"],
        staged_input=plan.input.read_bytes() if stage else None,
    )


def _run_local(todo, outdir, config, opts, events, rows) -> None:
    jobs = opts["jobs"]
    threads = max(1, (os.cpu_count() or 1) // jobs)
    reset_cancel()
    pool = cf.ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="recon-batch")
    futures = {}
    try:
        for i, plan in todo:
            fut = pool.submit(
                run_isolated, _spec(plan, outdir, config, opts, False), timeout=opts["timeout"],
                retries=opts["retries"], threads=threads, on_start=events.start,
            )
            futures[fut] = (i, plan)
        pending = set(futures)
        while pending:
            # a bounded wait keeps the main thread responsive to Ctrl-C
            done, pending = cf.wait(pending, timeout=0.5, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                i, plan = futures[fut]
                rows[i] = _finish_row(plan, fut.result())
                events.finish(plan.name, rows[i])
    except BaseException:
        cancel_all()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _write_staged(outdir: Path, plan: PlannedScan, outcome: dict[str, Any], suffix: str) -> None:
    """Staged mode: write what a remote worker sent back, manifest last."""
    files = outcome.pop("files", None) or {}
    manifest = outcome.pop("manifest", None)
    paths = output_paths(outdir, plan.name, suffix)
    from recon.io._atomic import atomic_file_set, atomic_write_bytes

    files = dict(files)
    if "report" in files:  # the report names the worker's scratch paths: point them at ours
        report = json.loads(files["report"])
        report.setdefault("input", {})["path"] = str(plan.input)
        report.setdefault("mesh", {})["path"] = str(paths["mesh"])
        report["report_path"] = str(paths["report"])
        files["report"] = (json.dumps(report, indent=2) + "\n").encode()
        if manifest is not None:
            manifest["files"]["report"]["sha256"] = hashlib.sha256(files["report"]).hexdigest()
    pair = [role for role in ("mesh", "report") if role in files]
    if pair:  # the mesh and its report as one set, as the pipeline writes them
        with atomic_file_set([paths[role] for role in pair]) as tmps:
            for role, tmp in zip(pair, tmps):
                tmp.write_bytes(files[role])
    for role, data in files.items():
        if role not in pair:
            atomic_write_bytes(paths[role], data)
    for role in ("output", "report", "thumbnail"):
        key = "mesh" if role == "output" else role
        if outcome.get(role):
            outcome[role] = str(paths[key])
    if manifest is not None:
        manifest["input"] = str(plan.input)
        atomic_write_text(paths["done"], json.dumps(manifest, indent=2) + "\n")


@contextlib.contextmanager
def dask_client(scheduler: str, jobs: int, retries: int, *, connect_timeout: float = 30, threads: int | None = None):
    """``(client, threads)`` for ``scheduler`` ("local": a ``LocalCluster`` of ``jobs`` one-thread
    worker processes; else the address of a running scheduler), closed on exit.  ``threads``: the
    cores each task may use (an int locally, per host otherwise).  Shared by ``recon batch`` and
    the tiled runs (:mod:`recon.jobs.tiles`).  ``threads`` given: the cores each task may use, instead
    of the machine's cores shared among the local workers (the same, capped, on a cluster)."""
    import dask
    from distributed import Client, LocalCluster

    cluster = None
    # A LocalCluster's nannies set distributed.nanny.pre-spawn-environ (OMP_NUM_THREADS=1, ...) in this
    # process to pass it on to the workers they spawn; it is put back when the cluster closes.
    environ = {k: os.environ.get(k) for k in dask.config.get("distributed.nanny.pre-spawn-environ", {}) or {}}
    # A worker that dies mid-task makes the scheduler rerun the task elsewhere; a task that kills
    # every worker it lands on is given up after this many deaths (its own retries come on top).
    # Dask's nannies give their workers MALLOC_TRIM_THRESHOLD_=65536, which also turns off glibc's
    # adaptive mmap threshold: every array over 128 KiB is then mapped fresh and faulted in page by
    # page (measured: the tiled run's tasks +44% CPU); recon's workers keep glibc's defaults.
    with dask.config.set({"distributed.scheduler.allowed-failures": max(3, retries + 2),
                          "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        if scheduler == "local":
            cluster = LocalCluster(
                n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None,
                silence_logs=logging.WARNING,  # not a line per worker start on the user's terminal
            )
            client = Client(cluster)
            threads = max(1, (os.cpu_count() or 1) // jobs) if threads is None else max(1, int(threads))
        else:
            client = Client(scheduler, timeout=connect_timeout)
            share = _threads_by_host(client)
            if threads is not None:
                share = {host: max(1, min(int(threads), c)) for host, c in share.items()}
            threads = share
    try:
        yield client, threads
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
        for k, v in environ.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _run_dask(todo, outdir, config, opts, events, rows) -> None:
    from distributed import as_completed

    with dask_client(opts["scheduler"], opts["jobs"], opts["retries"],
                     connect_timeout=opts.get("connect_timeout", 30)) as (client, threads):
        _run_dask_on(client, threads, todo, outdir, config, opts, events, rows, as_completed)


def _run_dask_on(client, threads, todo, outdir, config, opts, events, rows, as_completed) -> None:
    stage = opts["stage"]
    futures = {}

    def submit(i, plan):
        fut = client.submit(
            run_isolated, _spec(plan, outdir, config, opts, stage), timeout=opts["timeout"],
            retries=opts["retries"], threads=threads,
            key=f"recon-scan-{plan.name}-{plan.key[:12]}-{os.urandom(4).hex()}", pure=False,
        )
        futures[fut] = (i, plan)
        return fut

    queue = list(todo)
    try:
        # Staged specs carry the input's bytes: keep a few per task slot in flight, not the whole batch.
        slots = sum(int(w.get("nthreads") or 1) for w in client.scheduler_info().get("workers", {}).values())
        window = max(2 * slots, 4) if stage else len(queue)
        running = as_completed([submit(*queue.pop(0)) for _ in range(min(window, len(queue)))])
        for fut in running:
            i, plan = futures[fut]
            if queue:
                running.add(submit(*queue.pop(0)))
            try:
                outcome = fut.result()
            except Exception as exc:  # KilledWorker: the scan took down allowed-failures workers
                outcome = {"status": "failed", "attempts": None, "wall_seconds": None,
                           "error": f"Dask gave up on this scan: {type(exc).__name__}: {' '.join(str(exc).split())}"}
            if stage and outcome.get("status") == "ok":
                _write_staged(outdir, plan, outcome, opts["suffix"])
            rows[i] = _finish_row(plan, outcome)
            events.finish(plan.name, rows[i])
            fut.release()
    except BaseException:
        client.cancel(list(futures))
        raise


def _threads_by_host(client) -> dict[str, int]:
    """Per worker host, its cores divided among the task slots of all its workers (several workers
    on one machine must not each take every core)."""
    from recon.jobs._worker import _host_of

    workers = client.scheduler_info().get("workers", {})
    cores = client.run(os.cpu_count)
    slots: Counter = Counter()
    host_cores: dict[str, int] = {}
    for address, info in workers.items():
        host = _host_of(address)
        slots[host] += int(info.get("nthreads") or 1)
        host_cores[host] = max(host_cores.get(host, 1), int(cores.get(address) or 1))
    return {host: max(1, host_cores[host] // slots[host]) for host in slots}


def _finish_row(plan: PlannedScan, outcome: dict[str, Any]) -> dict[str, Any]:
    outcome = dict(outcome)
    outcome.pop("files", None)
    outcome.pop("manifest", None)
    return {"name": plan.name, "input": str(plan.input), **outcome}


def run_batch(
    inputs: Iterable[str | os.PathLike],
    outdir: str | os.PathLike,
    *,
    config: PipelineConfig | None = None,
    jobs: int = 1,
    scheduler: str | None = None,
    timeout: float | None = None,
    retries: int = 1,
    suffix: str = ".ply",
    thumbnail_size: int = 256,
    force: bool = False,
    stage: bool = False,
    progress=None,
    reconstruct: str = DEFAULT_RECONSTRUCT,
    tiles: str | int | None = None,
) -> dict[str, Any]:
    """Reconstruct many scans, each in its own process, and write the summary.

    Parameters
    ----------
    inputs : iterable of str or path
        Files, folders and globs (see :func:`expand_inputs`).
    outdir : str or path
        The output folder (created).
    config : PipelineConfig, default: the built-in defaults
    jobs : int, default: 1
        Scans running at once (local pool slots, or ``LocalCluster`` workers with ``scheduler="local"``).
    scheduler : str, optional
        ``None``: local process pool; ``"local"``: a Dask ``LocalCluster`` of ``jobs`` workers;
        ``"tcp://host:port"``: an existing Dask scheduler.
    timeout : float, optional
        Seconds one attempt of one scan may take; its process is then killed.
    retries : int, default: 1
        Further attempts after a crash, out-of-memory or timeout (not after a scan's own error).
    suffix : str, default: ".ply"
        Mesh format of the outputs (``.ply .obj .stl .off``).
    thumbnail_size : int, default: 256
        Thumbnail width and height in pixels.
    force : bool, default: False
        Redo scans whose outputs are complete and current.
    stage : bool, default: False
        Dask only: send each input's bytes to the worker and write its outputs from here, for workers
        that do not share this machine's filesystem.
    progress : object, optional
        Receives ``begin(names, skipped)``, ``start(name, attempt)``, ``finish(name, row)``, ``end(totals)``
        (see ``recon.jobs.progress``).
    reconstruct : str, default: "recon.pipeline:reconstruct"
        ``module:function`` the workers call as ``f(input, output, config=cfg)``.
    tiles : "auto", N or "AxBxC", optional
        Reconstruct each scan in tiles (:func:`recon.jobs.tiles.reconstruct_tiled`, in the scan's own
        process, tile after tile), for scans too large for one piece: the same mesh as untiled.

    Returns
    -------
    dict
        ``{"scans": [row, ...], "totals": {...}}``; a row has ``name``, ``input``, ``status``
        (``"ok"``, ``"failed"`` or ``"skipped"``), ``output``, ``error``, ``attempts``, ``watertight``,
        ``vertices``, ``faces``, ``genus``, ``seconds``, ``wall_seconds``, ``thumbnail``, ``report``, ...

    Raises
    ------
    KeyboardInterrupt
        After stopping the running scans (no partial file is left) and writing the summary of the
        scans finished so far, the rest marked failed with ``error`` "interrupted".
    """
    from recon.pipeline import check_output_path

    t0 = time.perf_counter()
    config = config or PipelineConfig()
    if jobs < 1:
        raise InvalidInputError(f"jobs: expected 1 or more, got {jobs}")
    if retries < 0:
        raise InvalidInputError(f"retries: expected 0 or more, got {retries}")
    if timeout is not None and timeout <= 0:
        raise InvalidInputError(f"timeout: expected a positive number of seconds, got {timeout}")
    suffix = suffix if suffix.startswith(".") else "." + suffix
    check_output_path(Path("scan" + suffix))
    if scheduler is not None and scheduler != "local" and "://" not in scheduler:
        raise InvalidInputError(f"scheduler: expected 'local' or an address like tcp://host:8786, got {scheduler!r}")
    if stage and scheduler is None:
        raise InvalidInputError("stage: staged inputs need a Dask scheduler (--scheduler)")
    if tiles is not None:  # refused here, once, rather than by every scan
        from recon.jobs.tiles import check_tiled_config, parse_tiles

        parsed = parse_tiles(tiles)
        tiles = "x".join(map(str, parsed)) if isinstance(parsed, tuple) else str(parsed)
        check_tiled_config(config)
    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise ReconIOError(f"{outdir}: output folder is a file")
    found = gather_inputs(inputs, exclude=outdir)
    unusable = [why for _, why in found if why is not None]
    if len(unusable) == len(found):  # nothing to run at all: a usage error, before any work
        more = len(unusable) - 1
        raise ReconIOError(unusable[0] + (f" (and {more} more input{'s' if more > 1 else ''} yield no scan)"
                                          if more else ""))
    refuse_overwriting_inputs([outdir / LOCK_NAME], [f for p, _ in found for f in input_files(p)], what="lock")
    with output_lock(outdir):
        kept, ignored = drop_earlier_outputs([p for p, why in found if why is None], outdir)
        if not kept:
            raise InvalidInputError(f"batch: every input is an output an earlier batch wrote in {outdir}")
        keep = set(kept)
        found = [(p, why) for p, why in found if why is not None or p in keep]
        plans = plan_scans([p for p, _ in found], config, suffix=suffix, thumbnail_size=thumbnail_size,
                           outdir=outdir, unusable=[why for _, why in found], tiles=tiles)
        remove_stale_temporaries(outdir, [p.name for p in plans])
        return _run_locked(plans, outdir, config, ignored=ignored, t0=t0, jobs=jobs, scheduler=scheduler,
                           timeout=timeout, retries=retries, suffix=suffix, thumbnail_size=thumbnail_size,
                           force=force, stage=stage, progress=progress, reconstruct=reconstruct, tiles=tiles)


def _run_locked(plans, outdir, config, *, ignored, t0, jobs, scheduler, timeout, retries, suffix, thumbnail_size,
                force, stage, progress, reconstruct, tiles=None) -> dict[str, Any]:
    rows: list[dict[str, Any] | None] = [None] * len(plans)
    todo = []
    for i, plan in enumerate(plans):
        if plan.error is not None:
            rows[i] = {"name": plan.name, "input": str(plan.input), "status": "failed", "error": plan.error,
                       "output": None, "attempts": 0}
            continue
        row = None if force else completed_row(outdir, plan, suffix)
        if row is not None:
            rows[i] = {"name": plan.name, "input": str(plan.input), **row}
        else:
            # a stale manifest (other input or config) must not outlive the outputs it described
            output_paths(outdir, plan.name, suffix)["done"].unlink(missing_ok=True)
            todo.append((i, plan))
    opts = dict(jobs=jobs, scheduler=scheduler, timeout=timeout, retries=retries, suffix=suffix,
                thumbnail_size=thumbnail_size, reconstruct=reconstruct, stage=stage, tiles=tiles)
    events = _Events(progress)
    if progress is not None:
        progress.begin([p.name for p in plans],
                       [r["name"] for r in rows if r is not None and r["status"] == "skipped"])
        for plan, row in zip(plans, rows):
            if plan.error is not None:
                events.finish(plan.name, row)
    interrupted = None
    try:
        if todo:
            runner = _run_local if scheduler is None else _run_dask
            runner(todo, outdir, config, opts, events, rows)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM / SIGHUP under the CLI (recon.io._atomic.Interrupted)
        interrupted = exc
    except BaseException:  # e.g. no Dask scheduler at that address: stop the live display, then report it
        if progress is not None:
            progress.end(_totals([r for r in rows if r], jobs=jobs, scheduler=scheduler,
                                 seconds=time.perf_counter() - t0, outdir=outdir))
        raise
    for i, plan in enumerate(plans):
        if rows[i] is None:
            rows[i] = {"name": plan.name, "input": str(plan.input), "status": "failed", "error": "interrupted",
                       "output": None, "attempts": None}
    totals = _totals(rows, jobs=jobs, scheduler=scheduler, seconds=time.perf_counter() - t0, outdir=outdir)
    totals["interrupted"] = interrupted is not None
    totals["ignored_inputs"] = [str(p) for p in ignored]
    result = {"scans": rows, "totals": totals}
    write_summary(outdir, result)
    if progress is not None:
        progress.end(totals)
    if interrupted is not None:
        raise interrupted
    return result


def _totals(rows, *, jobs, scheduler, seconds, outdir) -> dict[str, Any]:
    status = Counter(r["status"] for r in rows)
    return {
        "scans": len(rows),
        "ok": status["ok"],
        "failed": status["failed"],
        "skipped": status["skipped"],
        "attempts": sum(r.get("attempts") or 0 for r in rows),
        "seconds": round(seconds, 3),
        "jobs": jobs,
        "scheduler": scheduler or "processes",
        "outdir": str(outdir),
        "recon_version": __version__,
    }


def batch_exit_code(result: dict[str, Any]) -> int:
    """0 when every scan is ok or skipped, else 1 (the README's "negative verdict")."""
    return 0 if all(r["status"] in ("ok", "skipped") for r in result["scans"]) else 1


# ----------------------------------------------------------------------------------------------
# summary


def _rel(path: str | None, outdir: Path) -> str | None:
    if not path:
        return None
    try:
        return os.path.relpath(path, outdir)
    except ValueError:
        return path


_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def spreadsheet_cell(value) -> Any:
    """A CSV cell a spreadsheet will not run: text starting with ``= + - @``, a tab or a carriage
    return gets a leading apostrophe (OWASP, "CSV Injection"); numbers and None pass as they are
    (None as the empty cell)."""
    if value is None:
        return ""
    if isinstance(value, str) and value.startswith(_FORMULA_START):
        return "'" + value
    return value


def summary_csv(result: dict[str, Any]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in result["scans"]:
        writer.writerow({k: spreadsheet_cell(row.get(k)) for k in CSV_COLUMNS})
    return buf.getvalue()


def _fmt(value, spec: str = "") -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    return format(value, spec) if spec else str(value)


def href(path: str | None) -> str:
    """A relative path as an HTML attribute value: percent-encoded, so no name reads as a scheme."""
    return html.escape(urllib.parse.quote(path or "", safe="/"))


def summary_html(result: dict[str, Any], outdir: str | os.PathLike) -> str:
    """The summary as one self-contained page (thumbnails linked relative to ``outdir``)."""
    outdir = Path(outdir)
    t = result["totals"]
    esc = html.escape

    rows_html = []
    for row in result["scans"]:
        thumb = _rel(row.get("thumbnail"), outdir)
        mesh = _rel(row.get("output"), outdir)
        report = _rel(row.get("report"), outdir)
        viewer = None  # the interactive page the worker writes beside the thumbnail
        if thumb and (outdir / Path(thumb).with_suffix(".view.html")).is_file():
            viewer = str(Path(thumb).with_suffix(".view.html"))
        img = (f'<a href="{href(viewer or mesh or thumb)}"><img src="{href(thumb)}" alt="{esc(row["name"])}" '
               'width="160"></a>' if thumb else "")
        wt = row.get("watertight")
        wt_cls = "" if wt is None else ("yes" if wt else "no")
        links = " ".join(
            f'<a href="{href(target)}">{label}</a>'
            for target, label in ((viewer, "3D view"), (mesh, "mesh"), (report, "report")) if target
        )
        rows_html.append(
            "<tr>"
            f"<td>{img}</td>"
            f'<td><b>{esc(str(row["name"]))}</b><br><small>{esc(str(row["input"]))}</small><br>{links}</td>'
            f'<td class="{esc(str(row["status"]))}">{esc(str(row["status"]))}</td>'
            f'<td class="{wt_cls}">{_fmt(wt)}</td>'
            f'<td class="n">{_fmt(row.get("vertices"), ",")}</td>'
            f'<td class="n">{_fmt(row.get("faces"), ",")}</td>'
            f'<td class="n">{_fmt(row.get("genus"))}</td>'
            f'<td class="n">{_fmt(row.get("components"))}</td>'
            f'<td class="n">{_fmt(row.get("seconds"), ".2f")}</td>'
            f'<td class="n">{_fmt(row.get("attempts"))}</td>'
            f'<td class="err">{esc(str(row.get("error") or ""))}</td>'
            "</tr>"
        )
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>recon batch: {esc(str(outdir))}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; }}
table {{ border-collapse: collapse; }}
td, th {{ border: 1px solid #ccc; padding: 4px 8px; vertical-align: middle; }}
th {{ background: #eee; }}
td.n {{ text-align: right; font-variant-numeric: tabular-nums; }}
td.ok, td.yes {{ color: #186a1e; }} td.failed, td.no {{ color: #a31515; font-weight: bold; }}
td.skipped {{ color: #666; }} td.err {{ max-width: 30em; font-size: 90%; }}
</style></head><body>
<h1>recon batch</h1>
<p>{t["scans"]} scans: {t["ok"]} ok, {t["failed"]} failed, {t["skipped"]} skipped (unchanged) in {t["seconds"]:.1f} s,
{t["jobs"]} job(s), scheduler {esc(str(t["scheduler"]))}, recon {esc(t["recon_version"])}.</p>
<table>
<tr><th>mesh</th><th>scan</th><th>status</th><th>watertight</th><th>vertices</th><th>faces</th><th>genus</th>
<th>components</th><th>time (s)</th><th>attempts</th><th>error</th></tr>
{chr(10).join(rows_html)}
</table></body></html>
"""


def write_summary(outdir: str | os.PathLike, result: dict[str, Any]) -> dict[str, Path]:
    """Write ``summary.csv``, ``summary.json`` and ``index.html`` into ``outdir``, atomically."""
    from recon.pipeline import to_json

    outdir = Path(outdir)
    out = {name: outdir / name for name in SUMMARY_FILES}
    atomic_write_text(out["summary.csv"], summary_csv(result))
    atomic_write_text(out["summary.json"], to_json(result))
    atomic_write_text(out["index.html"], summary_html(result, outdir))
    return out
