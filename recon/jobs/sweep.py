"""Resolution sweep: the full pipeline at several grid resolutions, its error and cost at each.

A piecewise-linear surface extracted from a grid of spacing ``h`` is within ``O(h^2)``
of the surface the grid samples: doubling the resolution should quarter the error.
:func:`run_sweep` measures that on the user's own scan and picks the smallest
resolution that meets a target error.

Per run it records the stage timings, the peak memory, the mesh's counts and
topology, and its error (see :func:`measure_errors`):

- with a reference mesh: the two-sided distance to it;
- always: the distance from the input points to the mesh (one way only: from a
  mesh back to a point set the distance measures the spacing of the samples as
  much as the surface);
- without a reference: also the two-sided distance to the finest run.

All errors are also given relative to the bounding-box diagonal of the input
points (``*_rel``).  The primary error (used for the convergence order and the
recommendation) is the reference distance when there is a reference, else the
points distance.

Convergence order between successive runs ``i-1, i`` (see :func:`convergence_order`)::

    order = log(err[i-1] / err[i]) / log(h[i-1] / h[i])      (log2 of the ratio when h halves)

with ``h`` the voxel size each run actually had.  Not the resolution ratio: the
sampler spends a few cells on padding around the data at every resolution, so
doubling the resolution shrinks the voxel by more than 2 (2.7x from 24 to 48 on
a sphere), and the resolution ratio would overstate the order.

Memory: each run is predicted from its grid size before it starts
(:func:`predict_memory`); a run predicted over the limit is refused (status
``"refused"``) and the others go on.  Each run executes in a fresh spawned
subprocess, so its peak resident memory is its own (a process's peak only ever
grows, so runs sharing one process could not be told apart); a run that raises
or whose worker dies is recorded as ``"failed"`` with the reason, and the others
go on.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from recon.config import PipelineConfig
from recon.errors import InvalidInputError, ResourceLimitError
from recon.io._atomic import (
    LOCK_NAME,
    input_files,
    output_lock,
    raise_on_signals,
    refuse_overwriting_inputs,
    remove_temporaries,
)
from recon.mesh.mesh import Mesh

METRICS = ("mean", "p99", "hausdorff")
STATUSES = ("ok", "failed", "refused")
DEFAULT_MEMORY_FRACTION = 0.5
DEFAULT_SAMPLES = 100_000
SWEEP_FILES = ("sweep.csv", "sweep.json", "summary.md", "index.html", "error.png", "cost.png", "renders.png")
THUMBNAIL_SIZE = (180, 180)  # pixels of each run's render (res_<N>.png): small, so the renders stay cheap
_KILL_GRACE_S = 3.0  # between SIGTERM (the run removes its temporary files) and SIGKILL

# The memory model is the sampler's (recon.sdf.grid.predict_memory: grid points, samples, band
# points, faces); a run adds, before sampling starts, the modules and kernels it loads and the
# cloud with its normals and neighbours:
BYTES_PER_POINT = 400  # points, normals, neighbour indices and the k-d trees
RUNTIME_OVERHEAD = 150 * 2**20  # what a run adds at any size: numba kernels loaded, first-call allocations


def predict_geometry(bbox_min, bbox_max, resolution: int, *, spacing: float, band: float | None = None):
    """The grid :func:`recon.sdf.grid.sample_sdf` will lay over a box at ``resolution``.

    Follows the sampler's own rule (:func:`recon.sdf.grid.grid_geometry`, the padding
    grown until the grid border lies two layers beyond the band, the band
    ``band_factor * spacing + band_voxels * h`` unless given), from the box alone.

    Parameters
    ----------
    bbox_min, bbox_max : (3,) float
    resolution : int
    spacing : float
        Sample spacing, as :func:`recon.sdf.grid.estimate_spacing` gives it.
    band : float, optional
        World units; default: the sampler's rule.

    Returns
    -------
    shape : tuple of 3 int
        Nodes per axis.
    voxel_size : float
    band : float
    """
    import inspect

    from recon.sdf.grid import grid_geometry, sample_sdf

    defaults = inspect.signature(sample_sdf).parameters
    band_factor = defaults["band_factor"].default
    band_voxels = defaults["band_voxels"].default
    corners = np.stack([np.asarray(bbox_min, dtype=np.float64), np.asarray(bbox_max, dtype=np.float64)])
    padding = 4
    for _ in range(8):
        _, h, shape = grid_geometry(corners, resolution=int(resolution), padding=padding)
        bw = float(band) if band is not None else band_factor * spacing + band_voxels * h
        need = int(math.ceil(bw / h)) + 2
        if need <= padding:
            break
        padding = need
    return tuple(int(x) for x in shape), float(h), float(bw)


def predict_memory(
    shape: Sequence[int], n_points: int, n_faces: float, *, band_cells: float = 5.0
) -> int:
    """Predicted peak extra memory of one pipeline run (above the worker's baseline), in bytes.

    ``RUNTIME_OVERHEAD + BYTES_PER_POINT * points`` (loading, the cloud and its normals) plus
    :func:`recon.sdf.grid.predict_memory` (sampling and every later stage), whose band points
    fill a shell ``2 * band`` thick around a surface of about ``faces / 2`` cell areas, i.e.
    ``faces * band_cells`` of them: the model of the pipeline's own refusal.

    Parameters
    ----------
    shape : (3,) int
        Nodes per axis.
    n_points : int
    n_faces : float
        Expected faces of the mesh (see :func:`expected_faces`).
    band_cells : float, default: 5.0
        The band's half-width in voxels.

    Returns
    -------
    int
    """
    from recon.sdf.grid import predict_memory as sampler_memory

    return int(RUNTIME_OVERHEAD + BYTES_PER_POINT * int(n_points)
               + sampler_memory(shape, int(n_points), float(n_faces), n_band=float(n_faces) * float(band_cells)))


def expected_faces(voxel_size: float, *, n_points: int, spacing: float, measured: tuple[int, int] | None = None,
                   resolution: int | None = None) -> float:
    """Faces a run will make: scaled as ``resolution^2`` from a measured run when there is one.

    Before any run, from the data: ``n_points`` samples at mean spacing ``spacing``
    cover an area of about ``n_points * spacing^2``, and marching cubes makes about two
    triangles per ``voxel_size^2`` of it.

    Parameters
    ----------
    voxel_size : float
    n_points : int
    spacing : float
    measured : (resolution, faces), optional
    resolution : int, optional
        This run's, with ``measured``.
    """
    if measured is not None and resolution is not None and measured[1] > 0:
        return float(measured[1]) * (resolution / measured[0]) ** 2
    return 2.0 * n_points * spacing**2 / voxel_size**2


def available_memory() -> int:
    """Memory available to a new process now, in bytes (psutil, else /proc/meminfo)."""
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except ImportError:  # psutil comes with dask's distributed; be robust without it
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
        raise


def default_memory_limit(fraction: float = DEFAULT_MEMORY_FRACTION) -> int:
    """``fraction`` of :func:`available_memory`, in bytes."""
    return int(fraction * available_memory())


# --------------------------------------------------------------------------------------------
# errors, orders, recommendation


def measure_errors(
    mesh: Mesh,
    points: np.ndarray,
    *,
    diagonal: float,
    reference: Mesh | None = None,
    finest: Mesh | None = None,
    n_samples: int = DEFAULT_SAMPLES,
    seed: int = 0,
) -> dict[str, Any]:
    """The error dict of one run.

    Returns
    -------
    dict
        ``points`` (points -> mesh summary), ``reference`` (two-sided, when a reference is
        given), ``finest`` (two-sided to the finest run, when given and not this run),
        ``primary`` (the name of the one used for orders), and the primary's ``mean``,
        ``p99``, ``hausdorff``, ``mean_rel``, ``p99_rel``, ``hausdorff_rel`` copied to the top.
        Each summary is as :func:`recon.mesh.distance.points_to_mesh_distance` returns.
    """
    from recon.mesh.distance import points_to_mesh_distance, two_sided_distance

    err: dict[str, Any] = {"points": points_to_mesh_distance(points, mesh, diagonal=diagonal)}
    if reference is not None:
        err["reference"] = two_sided_distance(mesh, reference, n_samples=n_samples, seed=seed, diagonal=diagonal)
    if finest is not None and finest is not mesh:
        err["finest"] = two_sided_distance(mesh, finest, n_samples=n_samples, seed=seed, diagonal=diagonal)
    primary = "reference" if reference is not None else "points"
    err["primary"] = primary
    for m in METRICS:
        err[m] = err[primary][m]
        err[f"{m}_rel"] = err[primary][f"{m}_rel"]
    return err


def convergence_order(err_coarse: float, err_fine: float, h_coarse: float, h_fine: float) -> float | None:
    """Observed order ``log(err_coarse / err_fine) / log(h_coarse / h_fine)``; None where undefined.

    ``h`` is the voxel size (or anything proportional to it, such as 1 / resolution
    when no cells go to padding).
    """
    vals = (err_coarse, err_fine, h_coarse, h_fine)
    if any(v is None or not math.isfinite(v) or v <= 0 for v in vals) or h_coarse == h_fine:
        return None
    return math.log(err_coarse / err_fine) / math.log(h_coarse / h_fine)


def add_convergence_orders(runs: list[dict[str, Any]], metric: str = "mean") -> None:
    """Set ``order`` (of ``metric``) and ``orders`` (of every metric) on each run, against the previous ok run."""
    _check_metric(metric)
    prev = None
    for run in runs:
        run["order"] = None
        run["orders"] = {m: None for m in METRICS}
        if run["status"] != "ok":
            continue
        if prev is not None:
            for m in METRICS:
                run["orders"][m] = convergence_order(
                    prev["error"][m], run["error"][m], prev["voxel_size"], run["voxel_size"]
                )
            run["order"] = run["orders"][metric]
        prev = run


def recommend_resolution(
    runs: list[dict[str, Any]], target_error: float | None, metric: str = "mean", *, memory_for=None
) -> dict[str, Any]:
    """The smallest ok resolution whose relative ``metric`` error is at most ``target_error``.

    When none meets it, the resolution that would (extrapolated with the last observed
    order, when that is positive) is given as ``estimated_resolution``, with its
    predicted memory when ``memory_for(resolution) -> bytes`` is given.

    Returns
    -------
    dict
        ``target_error``, ``metric`` (e.g. ``"mean_rel"``), ``resolution`` (or None),
        ``error``, ``reason``, and possibly ``estimated_resolution``,
        ``estimated_memory_mb``, ``plateau`` (a note when the error stopped falling).
    """
    _check_metric(metric)
    key = f"{metric}_rel"
    ok = [r for r in runs if r["status"] == "ok" and r["error"].get(key) is not None]
    rec: dict[str, Any] = {"target_error": target_error, "metric": key, "resolution": None, "error": None}
    if len(ok) >= 2 and ok[-1]["order"] is not None and ok[-1]["order"] < 1.0:
        rec["plateau"] = (
            f"the error fell with order {ok[-1]['order']:.2f} (< 1) from {ok[-2]['resolution']} to "
            f"{ok[-1]['resolution']}: beyond that something other than the grid limits accuracy (the signed "
            "distance's sample spacing, noise or smoothing, or, against a reference, parts of it the data "
            "does not cover: compare error.reference.a_to_b with b_to_a)"
        )
    if not ok:
        rec["reason"] = "no run succeeded"
        return rec
    if target_error is None:
        rec["reason"] = "no target error given"
        return rec
    for run in ok:
        if run["error"][key] <= target_error:
            rec.update(
                resolution=run["resolution"],
                error=run["error"][key],
                reason=f"smallest resolution with {key} <= {target_error:g}",
            )
            return rec
    last = ok[-1]
    rec["reason"] = f"no run reached {key} <= {target_error:g} (best: {last['error'][key]:.3g} at {last['resolution']})"
    order = last["order"]
    if order is not None and order > 0.5:
        est = last["resolution"] * (last["error"][key] / target_error) ** (1.0 / order)
        est = int(8 * math.ceil(est / 8))
        rec["estimated_resolution"] = est
        rec["estimated_from_order"] = order
        if memory_for is not None:
            rec["estimated_memory_mb"] = round(memory_for(est) / 2**20, 1)
    return rec


def _check_metric(metric: str) -> None:
    if metric not in METRICS:
        raise InvalidInputError(f"error metric must be one of {', '.join(METRICS)}, got {metric!r}")


def _last_measured(runs: list[dict[str, Any]]) -> tuple[int, int] | None:
    """(resolution, faces) of the finest ok run so far."""
    ok = [r for r in runs if r["status"] == "ok" and r.get("faces")]
    return (ok[-1]["resolution"], ok[-1]["faces"]) if ok else None


# --------------------------------------------------------------------------------------------
# running


@dataclass
class SweepResult:
    """What :func:`run_sweep` returns.

    Attributes
    ----------
    runs : list of dict
        One per resolution, ascending (keys in :data:`RUN_KEYS`).
    recommendation : dict
        As :func:`recommend_resolution` returns.
    info : dict
        ``input``, ``points``, ``diagonal``, ``reference``, ``metric``, ``memory_limit_mb``,
        ``memory_measured``, ``grid_kind``.
    meshes : dict of int to Mesh
        The mesh of every ok run, by resolution.
    """

    runs: list[dict[str, Any]]
    recommendation: dict[str, Any]
    info: dict[str, Any]
    meshes: dict[int, Mesh] = field(default_factory=dict, repr=False)

    @property
    def ok(self) -> bool:
        return all(r["status"] == "ok" for r in self.runs)

    def to_dict(self) -> dict[str, Any]:
        return {"info": self.info, "runs": self.runs, "recommendation": self.recommendation}


RUN_KEYS = (
    "resolution", "status", "message", "voxel_size", "grid_shape", "error", "order", "orders", "timings",
    "wall_s", "peak_memory_mb", "baseline_memory_mb", "memory_delta_mb", "predicted_memory_mb", "vertices", "faces", "watertight",
    "components", "genus", "boundary_loops", "mesh_path",
)


def _current_rss_mb() -> float:
    try:
        with open("/proc/self/statm", encoding="ascii") as fh:
            return round(int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20, 1)
    except (OSError, ValueError):
        return float("nan")


def _warm_imports() -> None:
    # What every run loads anyway, so the baseline excludes it (the numba kernels load from cache).
    import recon.extract.marching_cubes  # noqa: F401
    import recon.io.points  # noqa: F401
    import recon.mesh.topology  # noqa: F401
    import recon.pipeline  # noqa: F401
    import recon.sdf.grid  # noqa: F401


def _run_in_worker(conn, reconstruct_fn, source, output, cfg) -> None:
    """Spawned child: one pipeline run; sends ("ok", payload) or ("error", type, message)."""
    from recon.pipeline import peak_memory_mb

    try:
        raise_on_signals()  # the parent's SIGTERM (interrupted, or a timeout) unwinds: no temporary file stays
        _warm_imports()
        baseline = _current_rss_mb()
        result = reconstruct_fn(source, output, config=cfg)
        payload = {
            "report": result.report,
            "peak_memory_mb": peak_memory_mb(),
            "vertices": np.ascontiguousarray(result.mesh.vertices),
            "faces": np.ascontiguousarray(result.mesh.faces),
            "vertex_attributes": dict(result.mesh.vertex_attributes),  # the renders show the scan's colours
            "voxel_size": float(result.grid.voxel_size),
            "grid_shape": [int(n) for n in result.report["grid"]["shape"]],
            "baseline_memory_mb": baseline,
        }
        conn.send(("ok", payload))
    except BaseException as exc:  # reported to the parent, which records the run as failed
        conn.send(("error", type(exc).__name__, " ".join(str(exc).split()) or type(exc).__name__))
    finally:
        conn.close()


def _run_isolated(reconstruct_fn, source, output, cfg: PipelineConfig, timeout: float | None):
    """One run in a fresh spawned process; returns the worker's message, or ("error", ...) when it died."""
    ctx = multiprocessing.get_context("spawn")
    parent_conn, child_conn = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_run_in_worker, args=(child_conn, reconstruct_fn, source, output, cfg))
    proc.start()
    child_conn.close()
    t0 = time.monotonic()
    msg = None
    try:
        while True:
            # receive before joining: a large mesh would otherwise fill the pipe and deadlock
            if parent_conn.poll(0.1):
                try:
                    msg = parent_conn.recv()
                except EOFError:
                    msg = None
                break
            if not proc.is_alive():
                if parent_conn.poll(0):
                    continue
                break
            if timeout is not None and time.monotonic() - t0 > timeout:
                _stop(proc)
                return ("error", "TimeoutError", f"timed out after {timeout:g} s")
        proc.join()
    except BaseException:
        _stop(proc)
        raise
    finally:
        parent_conn.close()
    if msg is None:
        code = proc.exitcode
        if code is not None and code < 0:
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal {-code}"
            why = f"the worker process died ({name})"
            if -code == signal.SIGKILL:
                why += ", possibly killed by the kernel for lack of memory"
        else:
            why = f"the worker process exited with code {code} without a result"
        return ("error", "WorkerDied", why)
    return msg


def _stop(proc) -> None:
    """SIGTERM (the run unwinds and removes its temporary files), SIGKILL after a grace period."""
    proc.terminate()
    proc.join(_KILL_GRACE_S)
    if proc.is_alive():
        proc.kill()
        proc.join()


def _run_inline(reconstruct_fn, source, output, cfg: PipelineConfig):
    try:
        result = reconstruct_fn(source, output, config=cfg)
    except Exception as exc:
        return ("error", type(exc).__name__, " ".join(str(exc).split()) or type(exc).__name__)
    return (
        "ok",
        {
            "report": result.report,
            "vertices": result.mesh.vertices,
            "faces": result.mesh.faces,
            "vertex_attributes": dict(result.mesh.vertex_attributes),
            "voxel_size": float(result.grid.voxel_size),
            "grid_shape": [int(n) for n in result.report["grid"]["shape"]],
            # a shared process has no per-run baseline: its peak only grows
            "baseline_memory_mb": float("nan"),
        },
    )


def _grid_kinds() -> tuple[str, ...]:
    import typing

    from recon.config import GridConfig

    return tuple(typing.get_args(typing.get_type_hints(GridConfig)["kind"]))


class _Progress:
    """A bar redrawn in place on a terminal; one line per finished run otherwise."""

    def __init__(self, total: int, stream=None, width: int = 24):
        self.total = total
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.width = width
        self.done = 0

    def _bar(self) -> str:
        filled = round(self.width * self.done / max(self.total, 1))
        return "[" + "#" * filled + "-" * (self.width - filled) + f"] {self.done}/{self.total}"

    def start(self, resolution: int) -> None:
        if self.tty:
            self.stream.write(f"\r\x1b[Ksweep {self._bar()}  resolution {resolution}: running")
            self.stream.flush()

    def finish(self, run: dict[str, Any]) -> None:
        self.done += 1
        what = _run_line(run)
        if self.tty:
            # the finished run's line stays above the bar
            self.stream.write(f"\r\x1b[K  {what}\n")
            self.stream.write(f"sweep {self._bar()}" + ("\n" if self.done == self.total else ""))
        else:
            self.stream.write(f"sweep {self.done}/{self.total}: {what}\n")
        self.stream.flush()


def _run_line(run: dict[str, Any]) -> str:
    head = f"resolution {run['resolution']}: {run['status']}"
    if run["status"] != "ok":
        return f"{head}: {run['message']}"
    return (
        f"{head}, {run['faces']:,} faces, {run['timings'].get('total', float('nan')):.2f} s, "
        f"peak {run['peak_memory_mb']:.0f} MiB"
    )


def run_sweep(
    source,
    resolutions: Sequence[int],
    *,
    config: PipelineConfig | None = None,
    reference: Mesh | str | os.PathLike | None = None,
    target_error: float | None = None,
    metric: str = "mean",
    grid_kind: str = "regular",
    max_memory: int | None = None,
    out_dir: str | os.PathLike | None = None,
    n_samples: int = DEFAULT_SAMPLES,
    isolate: bool = True,
    timeout: float | None = None,
    progress: bool | Any = False,
    reconstruct_fn: Callable | None = None,
) -> SweepResult:
    """Run the pipeline at each resolution; measure error, order, time and memory.

    Parameters
    ----------
    source : str or Path
        The point cloud (any format :func:`recon.io.points.read_points` reads).
    resolutions : sequence of int
        Cells along the longest side; run in ascending order, duplicates dropped.
    config : PipelineConfig, default: the built-in defaults
        Everything but ``grid.resolution`` / ``grid.voxel_size`` / ``grid.kind`` is kept.
    reference : Mesh or path, optional
        The true surface; errors are two-sided distances to it.
    target_error : float, optional
        Relative to the input's bounding-box diagonal (``1e-3`` = 0.1 %): the recommendation
        is the smallest resolution whose ``metric`` error meets it.
    metric : {"mean", "p99", "hausdorff"}, default: "mean"
        The error the order and the recommendation use.
    grid_kind : str, default: "regular"
        One of the kinds :class:`recon.config.GridConfig` accepts.
    max_memory : int, optional
        Bytes; a run predicted above it is refused.  Default: half the available memory.
    out_dir : str or Path, optional
        Where each run's mesh goes (``res_<N>.ply`` and its report); None writes nothing.
    n_samples : int, default: 100_000
        Surface samples per mesh for the two-sided distances.
    isolate : bool, default: True
        Run each resolution in a fresh spawned process (honest per-run peak memory, and a
        crashing run cannot take the sweep down).  False runs them in this process: faster
        to start, but ``peak_memory_mb`` is then the process's peak so far.
    timeout : float, optional
        Seconds per run (isolated runs only); a run over it is killed and recorded as failed.
    progress : bool or text stream, default: False
        Show progress on stderr (True) or on the given stream.
    reconstruct_fn : callable, default: :func:`recon.pipeline.reconstruct`
        What one run calls, with the signature of ``reconstruct``; picklable when isolated.

    Returns
    -------
    SweepResult

    Raises
    ------
    InvalidInputError
        An output in ``out_dir`` (``res_<N>.ply``, its report, the tables and plots) would overwrite
        the input, a scan its ``.conf`` names, or the reference: refused before any work.
    recon.io._atomic.OutputLockedError
        Another sweep or batch is writing ``out_dir`` (its ``.recon.lock`` is held).
    """
    if out_dir is None:
        return _run_sweep(
            source, resolutions, config=config, reference=reference, target_error=target_error, metric=metric,
            grid_kind=grid_kind, max_memory=max_memory, out_dir=out_dir, n_samples=n_samples, isolate=isolate,
            timeout=timeout, progress=progress, reconstruct_fn=reconstruct_fn,
        )
    out = Path(out_dir)
    res = sorted({int(r) for r in resolutions})
    check_sweep_outputs(source, res, out, reference=reference)
    with output_lock(out):
        remove_temporaries(out, [f"res_{n}" for n in res] + list(SWEEP_FILES))
        return _run_sweep(
            source, resolutions, config=config, reference=reference, target_error=target_error, metric=metric,
            grid_kind=grid_kind, max_memory=max_memory, out_dir=out_dir, n_samples=n_samples, isolate=isolate,
            timeout=timeout, progress=progress, reconstruct_fn=reconstruct_fn,
        )


def check_sweep_outputs(source, resolutions: Sequence[int], out_dir: str | os.PathLike, *, reference=None) -> None:
    """Refuse (InvalidInputError) a sweep whose outputs in ``out_dir`` would overwrite the input, a
    scan its ``.conf`` names, or the reference mesh."""
    inputs = input_files(source) + ([Path(reference)] if isinstance(reference, (str, os.PathLike)) else [])
    refuse_overwriting_inputs(sweep_outputs(out_dir, resolutions), inputs, what="sweep output")


def sweep_outputs(out_dir: str | os.PathLike, resolutions: Sequence[int]) -> list[Path]:
    """Every file a sweep writes into ``out_dir`` (the meshes, their reports, renders and 3D views, the
    tables and plots, the lock)."""
    out = Path(out_dir)
    files = [out / name for name in (*SWEEP_FILES, LOCK_NAME)]
    for n in resolutions:
        files += [out / f"res_{int(n)}{ext}" for ext in (".ply", ".report.json", ".png", ".view.html")]
    return files


def _run_sweep(
    source,
    resolutions: Sequence[int],
    *,
    config: PipelineConfig | None = None,
    reference: Mesh | str | os.PathLike | None = None,
    target_error: float | None = None,
    metric: str = "mean",
    grid_kind: str = "regular",
    max_memory: int | None = None,
    out_dir: str | os.PathLike | None = None,
    n_samples: int = DEFAULT_SAMPLES,
    isolate: bool = True,
    timeout: float | None = None,
    progress: bool | Any = False,
    reconstruct_fn: Callable | None = None,
) -> SweepResult:
    """:func:`run_sweep` itself, once the outputs are checked and the folder locked."""
    from recon.io.points import read_points
    from recon.mesh.distance import bounding_box_diagonal
    from recon.sdf.grid import estimate_spacing

    _check_metric(metric)
    res = sorted({int(r) for r in resolutions})
    if not res:
        raise InvalidInputError("resolutions: expected at least one, got none")
    if res[0] < 8:
        raise InvalidInputError(f"resolutions: each must be at least 8, got {res[0]}")
    kinds = _grid_kinds()
    if grid_kind not in kinds:
        raise InvalidInputError(
            f"grid kind {grid_kind!r} is not available in this version of recon (available: {', '.join(kinds)})"
        )
    if target_error is not None and not target_error > 0:
        raise InvalidInputError(f"target error must be positive (relative to the bounding-box diagonal), got {target_error}")
    if reconstruct_fn is None:
        from recon.pipeline import reconstruct as reconstruct_fn
    cfg = config or PipelineConfig()
    limit = int(max_memory) if max_memory is not None else default_memory_limit()
    if limit <= 0:
        raise InvalidInputError(f"max_memory must be positive, got {limit} bytes")

    cloud = read_points(source, allow_outside_conf=cfg.input.allow_outside_conf, max_memory=limit)
    points = np.asarray(cloud.points, dtype=np.float64)
    lo, hi = points.min(axis=0), points.max(axis=0)
    diagonal = bounding_box_diagonal(points)
    spacing = estimate_spacing(points, k=cfg.sdf.k)

    def predict_at(n: int, measured) -> int:
        shape, h, bw = predict_geometry(lo, hi, n, spacing=spacing, band=cfg.sdf.band)
        faces = expected_faces(h, n_points=len(points), spacing=spacing, measured=measured, resolution=n)
        return predict_memory(shape, len(points), faces, band_cells=bw / h)
    if isinstance(reference, (str, os.PathLike)):
        from recon.io.mesh import read_mesh

        ref_path = str(reference)
        reference = read_mesh(reference)
    else:
        ref_path = None if reference is None else "<mesh>"
    if reference is not None and reference.n_faces == 0:
        raise InvalidInputError(f"reference {ref_path}: the mesh has no faces")
    out = None if out_dir is None else Path(out_dir)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)

    bar = None
    if progress:
        bar = _Progress(len(res), stream=None if progress is True else progress)

    runs: list[dict[str, Any]] = []
    meshes: dict[int, Mesh] = {}
    for n in res:
        run: dict[str, Any] = {k: None for k in RUN_KEYS}
        run.update(resolution=n, error={}, timings={})
        shape, _, _ = predict_geometry(lo, hi, n, spacing=spacing, band=cfg.sdf.band)
        predicted = predict_at(n, _last_measured(runs))
        run["predicted_memory_mb"] = round(predicted / 2**20, 1)
        run["grid_shape"] = list(shape)
        if bar is not None:
            bar.start(n)
        if predicted > limit:
            run.update(
                status="refused",
                message=(
                    f"predicted memory {predicted / 2**20:,.0f} MiB for a {'x'.join(map(str, shape))} grid exceeds "
                    f"the limit of {limit / 2**20:,.0f} MiB (raise it with --max-memory)"
                ),
            )
            runs.append(run)
            if bar is not None:
                bar.finish(run)
            continue
        # dataclasses.replace, not cfg.replace: the config given was validated when it was built,
        # and this keeps a config built directly from the dataclasses as it is
        run_cfg = dataclasses.replace(
            cfg,
            grid=dataclasses.replace(
                cfg.grid, resolution=n, voxel_size=None, kind=grid_kind, max_memory_gb=limit / 2**30
            ),
        )
        mesh_path = None if out is None else out / f"res_{n}.ply"
        t0 = time.perf_counter()
        if isolate:
            msg = _run_isolated(reconstruct_fn, str(source), mesh_path, run_cfg, timeout)
        else:
            msg = _run_inline(reconstruct_fn, str(source), mesh_path, run_cfg)
        run["wall_s"] = round(time.perf_counter() - t0, 3)
        if msg[0] != "ok":
            _, etype, text = msg
            status = "refused" if etype == ResourceLimitError.__name__ else "failed"
            run.update(status=status, message=f"{etype}: {text}")
        else:
            _fill_run(run, msg[1], mesh_path)
            meshes[n] = Mesh(msg[1]["vertices"], msg[1]["faces"], msg[1].get("vertex_attributes") or {})
            try:
                run["error"] = measure_errors(
                    meshes[n], points, diagonal=diagonal, reference=reference, n_samples=n_samples
                )
            except InvalidInputError as exc:  # e.g. an empty mesh: no distance to it
                run.update(status="failed", message=f"error measurement: {exc}")
                del meshes[n]
        runs.append(run)
        if bar is not None:
            bar.finish(run)

    ok = [r for r in runs if r["status"] == "ok"]
    if reference is None and len(ok) >= 2:
        from recon.mesh.distance import two_sided_distance

        finest = meshes[ok[-1]["resolution"]]
        for r in ok[:-1]:
            r["error"]["finest"] = two_sided_distance(
                meshes[r["resolution"]], finest, n_samples=n_samples, diagonal=diagonal
            )
    add_convergence_orders(runs, metric)
    recommendation = recommend_resolution(
        runs, target_error, metric, memory_for=lambda r: predict_at(r, _last_measured(runs))
    )
    info = {
        "input": str(source),
        "points": int(len(points)),
        "diagonal": diagonal,
        "bbox_min": [float(x) for x in lo],
        "bbox_max": [float(x) for x in hi],
        "reference": ref_path,
        "metric": metric,
        "primary_error": "reference" if reference is not None else "points",
        "grid_kind": grid_kind,
        "memory_limit_mb": round(limit / 2**20, 1),
        "memory_measured": (
            "per run, in a fresh spawned process: peak_memory_mb is that process's peak RSS (VmHWM), "
            "baseline_memory_mb its RSS after imports, before the run, memory_delta_mb the difference "
            "(what predicted_memory_mb predicts)"
            if isolate
            else "in this process: peak_memory_mb is the process's peak RSS so far (monotone across runs); "
            "no per-run delta"
        ),
        "n_samples": int(n_samples),
        "config": cfg.to_dict(),
    }
    return SweepResult(runs=runs, recommendation=recommendation, info=info, meshes=meshes)


def _fill_run(run: dict[str, Any], payload: dict[str, Any], mesh_path: Path | None) -> None:
    report = payload["report"]
    topo = report.get("topology") or {}
    run.update(
        status="ok",
        voxel_size=payload["voxel_size"],
        grid_shape=payload["grid_shape"],
        timings=report.get("timings", {}),
        peak_memory_mb=payload.get("peak_memory_mb") or report.get("peak_memory_mb"),
        baseline_memory_mb=payload["baseline_memory_mb"],
        memory_delta_mb=(
            None
            if payload.get("peak_memory_mb") is None or not math.isfinite(payload["baseline_memory_mb"])
            else round(payload["peak_memory_mb"] - payload["baseline_memory_mb"], 1)
        ),
        vertices=int(len(payload["vertices"])),
        faces=int(len(payload["faces"])),
        watertight=topo.get("watertight"),
        components=topo.get("components"),
        genus=topo.get("genus"),
        boundary_loops=topo.get("boundary_loops"),
        mesh_path=None if mesh_path is None else str(mesh_path),
    )


# --------------------------------------------------------------------------------------------
# writing


TABLE_COLUMNS = (
    ("resolution", "resolution"),
    ("status", "status"),
    ("voxel_size", "voxel"),
    ("vertices", "vertices"),
    ("faces", "faces"),
    ("watertight", "watertight"),
    ("components", "components"),
    ("genus", "genus"),
    ("error.mean_rel", "mean/diag"),
    ("error.p99_rel", "p99/diag"),
    ("error.hausdorff_rel", "hausdorff/diag"),
    ("order", "order"),
    ("timings.total", "time s"),
    ("peak_memory_mb", "peak MiB"),
    ("memory_delta_mb", "run MiB"),
    ("predicted_memory_mb", "predicted MiB"),
)


def _get(run: dict[str, Any], dotted: str):
    value: Any = run
    for part in dotted.split("."):
        if not isinstance(value, dict):
            return None
        value = value.get(part)
    return value


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, int):
        return f"{value:,}" if abs(value) >= 10_000 else str(value)
    return str(value)


def flat_row(run: dict[str, Any]) -> dict[str, Any]:
    """One CSV row: scalar keys as they are, nested dicts flattened with dots (``error.points.mean``)."""
    row: dict[str, Any] = {}

    def walk(prefix: str, value) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        elif isinstance(value, (list, tuple)):
            row[prefix] = "x".join(str(v) for v in value)
        else:
            row[prefix] = value

    walk("", run)
    return row


def format_table(result: SweepResult, *, markdown: bool = False) -> str:
    """The sweep as a text (or Markdown) table, one row per run."""
    heads = [h for _, h in TABLE_COLUMNS]
    rows = [[_fmt(_get(r, key)) for key, _ in TABLE_COLUMNS] for r in result.runs]
    if markdown:
        lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
        lines += ["| " + " | ".join(row) + " |" for row in rows]
        return "\n".join(lines)
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(heads)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(heads, widths))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in rows]
    return "\n".join(lines)


def format_recommendation(rec: dict[str, Any]) -> str:
    if rec.get("resolution") is not None:
        text = f"recommended resolution: {rec['resolution']} ({rec['metric']} {rec['error']:.3g}; {rec['reason']})"
    else:
        text = f"no recommendation: {rec.get('reason')}"
        if rec.get("estimated_resolution"):
            text += (
                f"; extrapolating with order {rec['estimated_from_order']:.2f}, about {rec['estimated_resolution']}"
                + (f" (predicted {rec['estimated_memory_mb']:,.0f} MiB)" if rec.get("estimated_memory_mb") else "")
                + " would"
            )
    if rec.get("plateau"):
        text += f"\nnote: {rec['plateau']}"
    return text


def format_summary(result: SweepResult) -> str:
    """What the CLI prints without ``--json``: the table, the failures, the recommendation."""
    lines = [
        f"recon sweep: {result.info['input']} ({result.info['points']:,} points, diagonal "
        f"{result.info['diagonal']:.4g}); error: {result.info['primary_error']}"
        + (f" {result.info['reference']}" if result.info.get("reference") else "")
        + f", order of the {result.info['metric']}",
        format_table(result),
    ]
    for r in result.runs:
        if r["status"] != "ok":
            lines.append(f"resolution {r['resolution']} {r['status']}: {r['message']}")
    lines.append(format_recommendation(result.recommendation))
    return "\n".join(lines)


def write_sweep_outputs(result: SweepResult, out_dir: str | os.PathLike, *, renders: bool = True) -> dict[str, Path]:
    """Write ``sweep.csv``, ``sweep.json``, ``summary.md``, ``index.html`` and the pictures into ``out_dir``.

    Plots (:mod:`recon.report.plots`): ``error.png`` (error against voxel size, log-log,
    with a slope-2 line) and ``cost.png`` (time per stage and memory against resolution).
    With ``renders``, each ok run's mesh also gets ``res_<N>.png`` (a small offscreen render,
    :func:`recon.report.render.render_mesh_png`, as the batch's thumbnails) and
    ``res_<N>.view.html`` (its interactive 3D view, :mod:`recon.report.viewer`), and the renders
    are put side by side in ``renders.png``.  A render that fails (no renderer at all) is noted
    and the rest stands.  ``index.html`` shows the error plot beside the renders, then the cost
    plot and the table; it links only files in ``out_dir`` (relative), so it works offline from
    the folder.  Every file goes through :func:`recon.io._atomic.atomic_write`.

    Returns
    -------
    dict of str to Path
        What was written, by kind (``csv``, ``json``, ``summary``, ``html``, ``error_plot``,
        ``cost_plot``, ``renders``, ``render_<N>``, ``view_<N>``).
    """
    out = Path(out_dir)
    with output_lock(out):
        return _write_sweep_outputs(result, out, renders=renders)


def _render_runs(result: SweepResult, out: Path) -> tuple[dict[int, dict[str, Path]], list[str]]:
    """Each mesh's ``res_<N>.png`` and ``res_<N>.view.html``; the files by resolution, and notes on failed renders."""
    from recon.report.render import render_mesh_png
    from recon.report.viewer import write_viewer_html

    files: dict[int, dict[str, Path]] = {}
    notes: list[str] = []
    name = Path(str(result.info.get("input", "scan"))).name
    for n, mesh in sorted(result.meshes.items()):
        files[n] = {}
        png = out / f"res_{n}.png"
        try:
            render_mesh_png(mesh, png, size=THUMBNAIL_SIZE)
            files[n]["render"] = png
        except Exception as exc:  # no renderer at all (render_mesh_png already falls back): the rest stands
            notes.append(f"resolution {n}: render skipped: {type(exc).__name__}: {' '.join(str(exc).split())}")
        view = out / f"res_{n}.view.html"
        write_viewer_html(mesh, view, title=f"{name} at resolution {n}")
        files[n]["view"] = view
    return files, notes


def _write_sweep_outputs(result: SweepResult, out: Path, *, renders: bool) -> dict[str, Path]:
    import csv
    import io

    from recon.io._atomic import atomic_write_text
    from recon.pipeline import to_json
    from recon.report import plots
    from recon.jobs.batch import spreadsheet_cell

    written: dict[str, Path] = {}

    rows = [flat_row(r) for r in result.runs]
    fieldnames: list[str] = []
    for row in rows:
        fieldnames += [k for k in row if k not in fieldnames]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fieldnames, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: spreadsheet_cell(v) for k, v in row.items()})
    atomic_write_text(out / "sweep.csv", buf.getvalue())
    written["csv"] = out / "sweep.csv"
    atomic_write_text(out / "sweep.json", to_json(result.to_dict()))
    written["json"] = out / "sweep.json"

    pictures: list[tuple[str, str]] = []
    notes: list[str] = []
    per_run: dict[int, dict[str, Path]] = {}
    if any(r["status"] == "ok" for r in result.runs):
        written["error_plot"] = plots.plot_error_convergence(result.runs, out / "error.png", metric=result.info["metric"])
        pictures.append(("Error against voxel size", "error.png"))
        written["cost_plot"] = plots.plot_cost(result.runs, out / "cost.png")
        pictures.append(("Time and memory against resolution", "cost.png"))
        if renders and result.meshes:
            per_run, notes = _render_runs(result, out)
            for n, files in per_run.items():
                written.update({f"{kind}_{n}": p for kind, p in files.items()})
            panels = [(f["render"], f"resolution {n}\n{result.meshes[n].n_faces:,} faces")
                      for n, f in per_run.items() if "render" in f]
            if panels:
                written["renders"] = plots.panels_side_by_side(panels, out / "renders.png")
                pictures.append(("The meshes", "renders.png"))

    md = [
        f"# Resolution sweep: {result.info['input']}",
        "",
        _error_sentence(result),
        "",
        format_table(result, markdown=True),
        "",
        format_recommendation(result.recommendation).replace("\n", "\n\n"),
        "",
    ]
    for r in result.runs:
        if r["status"] != "ok":
            md.append(f"- resolution {r['resolution']} **{r['status']}**: {r['message']}")
    md.append("")
    md.append(f"Memory: {result.info['memory_measured']}; limit {result.info['memory_limit_mb']:,.0f} MiB.")
    md.append("")
    for title, name in pictures:
        md += [f"## {title}", "", f"![{title}]({name})", ""]
    for note in notes:
        md += [f"- {note}", ""]
    atomic_write_text(out / "summary.md", "\n".join(md))
    written["summary"] = out / "summary.md"
    atomic_write_text(out / "index.html", sweep_html(result, out, per_run, notes))
    written["html"] = out / "index.html"
    return written


def _error_sentence(result: SweepResult) -> str:
    info = result.info
    return (
        f"{info['points']:,} input points; errors are the **{info['primary_error']}** distance"
        + (f" (to `{info['reference']}`)" if info.get("reference") else " (input points to each mesh)")
        + f", relative to the bounding-box diagonal {info['diagonal']:.4g}; the order is that of the "
        f"{info['metric']} between successive resolutions (2 = error falls 4x when the resolution doubles)."
    )


def sweep_html(result: SweepResult, out_dir: str | os.PathLike, per_run: dict[int, dict[str, Path]],
               notes: Sequence[str] = ()) -> str:
    """The sweep as one page: the error plot beside one card per run (its render, linked to its 3D
    view), then the cost plot and the table.  Links are relative to ``out_dir``: the files given
    (``per_run``: resolution -> ``render`` / ``view`` paths), each ok run's mesh, and the plots
    (written whenever a run is ok), so the page works from the folder, offline."""
    import html

    from recon.jobs.batch import href

    out = Path(out_dir)
    esc = html.escape
    info, rec = result.info, result.recommendation

    def rel(p) -> str:
        return os.path.relpath(p, out)

    cards = []
    for r in result.runs:
        n = r["resolution"]
        files = per_run.get(n, {})
        cls = "card rec" if rec.get("resolution") == n else "card"
        if "render" in files:
            pic = f'<img src="{href(rel(files["render"]))}" alt="resolution {n}" width="{THUMBNAIL_SIZE[0]}" ' \
                  f'height="{THUMBNAIL_SIZE[1]}">'
            if "view" in files:
                pic = f'<a href="{href(rel(files["view"]))}" title="3D view">{pic}</a>'
        else:
            pic = f'<div class="none">{esc(r["status"] if r["status"] != "ok" else "no render")}</div>'
        if r["status"] == "ok":
            order = "" if r.get("order") is None else f", order {r['order']:.2f}"
            facts = (f'{r["faces"]:,} faces, {r["timings"].get("total", float("nan")):.2f} s<br>'
                     f'{esc(info["metric"])}/diag {_fmt(r["error"].get(info["metric"] + "_rel"))}{esc(order)}')
        else:
            facts = f'<span class="msg">{esc(str(r.get("message") or ""))}</span>'
        mesh = r.get("mesh_path") if r["status"] == "ok" else None
        links = [(files.get("view"), "3D view"), (mesh if mesh and Path(mesh).is_file() else None, "mesh")]
        link_html = " ".join(f'<a href="{href(rel(p))}">{label}</a>' for p, label in links if p)
        tag = " (recommended)" if rec.get("resolution") == n else ""
        cards.append(f'<div class="{cls}">{pic}<div><b>resolution {n}</b>{tag}<br>{facts}<br>{link_html}</div></div>')

    plotted = any(x["status"] == "ok" for x in result.runs)  # the plots are written when a run is ok

    def figure(name: str, alt: str, cls: str) -> str:
        return f'<img class="{cls}" src="{href(name)}" alt="{esc(alt)}">' if plotted else ""

    heads = [h for _, h in TABLE_COLUMNS]
    table = ["<tr>" + "".join(f"<th>{esc(h)}</th>" for h in heads) + "</tr>"]
    for r in result.runs:
        table.append("<tr>" + "".join(f'<td class="n">{esc(_fmt(_get(r, key)))}</td>' for key, _ in TABLE_COLUMNS) + "</tr>")
    failures = "".join(f"<li>resolution {r['resolution']} <b>{esc(r['status'])}</b>: {esc(str(r['message']))}</li>"
                       for r in result.runs if r["status"] != "ok")
    note_html = "".join(f"<li>{esc(n)}</li>" for n in notes)
    sentence = esc(_error_sentence(result)).replace("**", "")
    recommendation = esc(format_recommendation(rec)).replace("\n", "<br>")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>recon sweep: {esc(info["input"])}</title>
<style>
body {{ font-family: sans-serif; margin: 1.2em; }}
.side {{ display: flex; flex-wrap: wrap; gap: 14px; align-items: flex-start; }}
img.plot {{ width: 480px; max-width: 100%; border: 1px solid #ddd; }}
img.wide {{ max-width: 100%; border: 1px solid #ddd; }}
.cards {{ display: flex; flex-wrap: wrap; gap: 8px; flex: 1 1 420px; }}
.card {{ border: 1px solid #ccc; padding: 4px; width: {THUMBNAIL_SIZE[0]}px; font-size: 85%; }}
.card.rec {{ border: 2px solid #186a1e; }}
.card img {{ display: block; }}
.none {{ width: {THUMBNAIL_SIZE[0]}px; height: {THUMBNAIL_SIZE[1]}px; display: flex; align-items: center;
  justify-content: center; background: #f4f4f4; color: #a31515; }}
.msg {{ color: #a31515; }}
table {{ border-collapse: collapse; margin-top: 1em; }}
td, th {{ border: 1px solid #ccc; padding: 3px 6px; }}
th {{ background: #eee; }} td.n {{ text-align: right; font-variant-numeric: tabular-nums; }}
</style></head><body>
<h1>Resolution sweep: {esc(Path(str(info["input"])).name)}</h1>
<p>{sentence}</p>
<p><b>{recommendation}</b></p>
<div class="side">
{figure("error.png", "error against voxel size", "plot")}
<div class="cards">
{chr(10).join(cards)}
</div>
</div>
<ul>{failures}{note_html}</ul>
{figure("cost.png", "time and memory against resolution", "wide")}
<table>
{chr(10).join(table)}
</table>
<p><small>Memory: {esc(info["memory_measured"])}; limit {info["memory_limit_mb"]:,.0f} MiB. Input: {esc(str(info["input"]))}.
Click a render for its 3D view (drag to turn, wheel to zoom).</small></p>
</body></html>
"""
