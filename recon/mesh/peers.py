"""Run peer libraries' mesh checks (Open3D, trimesh) where their crash cannot take recon down.

Each peer runs in its own child process (:mod:`recon.mesh._peer_child`, started
with the current interpreter; the arrays travel in a temporary ``.npz``), all
peers at once, under one wall-clock limit.  A child that dies on a signal is
reported as ``"crashed (SIGSEGV)"``, one that outlives the limit is killed and
reported as ``"timed out after 30 s"``; the tasks it finished before are kept.
Nothing a peer does changes recon's own verdict.

Open3D's self-intersection test compares every pair of triangles
(``F^2 / 2`` pairs); :func:`all_pairs_seconds` is the least time it can take,
and :func:`peer_tasks` leaves it out when even that exceeds the limit.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

_CHILD = Path(__file__).with_name("_peer_child.py")

#: the least time an all-pairs triangle test takes per pair (Open3D's AABB prefilter on a fast core;
#: measured 4-70 ns per pair), used to skip it only when it surely cannot finish in time
ALL_PAIRS_SECONDS_PER_PAIR = 4e-9

#: the default limit is this multiple of recon's own check time ...
PEER_TIMEOUT_FACTOR = 9.0  # with recon's own check, the whole cross-checked run stays within 10x it
#: ... but at least this many seconds (starting Python and importing Open3D takes 2-6 s)
PEER_TIMEOUT_MIN_S = 30.0

CHEAP_TASKS = {
    "open3d": ["non_manifold_edges", "is_edge_manifold", "is_edge_manifold_closed", "non_manifold_vertices",
               "is_vertex_manifold", "euler", "is_orientable"],
    "trimesh": ["is_watertight", "is_winding_consistent", "euler_number"],
}


def default_peer_timeout(recon_seconds: float) -> float:
    """The limit for the peers when the user gives none: ``max(30 s, 9 x recon's own check time)``."""
    return max(PEER_TIMEOUT_MIN_S, PEER_TIMEOUT_FACTOR * float(recon_seconds))


def all_pairs_seconds(n_faces: int) -> float:
    """Lower bound of the time of an all-pairs triangle test on ``n_faces`` faces, in seconds."""
    return ALL_PAIRS_SECONDS_PER_PAIR * n_faces * (n_faces - 1) / 2


def peer_tasks(n_faces: int, timeout: float) -> tuple[dict, list]:
    """Tasks for each peer within ``timeout`` seconds: ``({peer: [task, ...]}, skipped)``.

    ``skipped`` lists ``{"peer", "test", "why"}`` for each test left out.
    """
    tasks = {p: list(t) for p, t in CHEAP_TASKS.items()}
    skipped = []
    need = all_pairs_seconds(n_faces)
    if need > timeout:
        skipped.append({
            "peer": "open3d",
            "test": "self-intersection",
            "why": f"open3d self-intersection test skipped: {_faces(n_faces)} faces, all-pairs "
                   f"(at least {need:.0f} s, limit {timeout:.0f} s); use --peer-timeout",
        })
    else:
        tasks["open3d"].append("self_intersecting_pairs")
    tasks["open3d"].append("is_watertight")
    return tasks, skipped


def _faces(n: int) -> str:
    return f"{n / 1e6:.3g}M" if n >= 1_000_000 else f"{n / 1e3:.3g}k" if n >= 10_000 else str(n)


def _signal_name(rc: int) -> str:
    try:
        return signal.Signals(-rc).name
    except ValueError:
        return f"signal {-rc}"


def _parse(out: str) -> tuple[dict, dict, str | None, dict]:
    """Values, errors, the task running last (started, never finished) and task seconds from the child's lines."""
    values, errors, running, seconds = {}, {}, None, {}
    for line in out.splitlines():
        try:
            msg = json.loads(line)
        except ValueError:
            continue  # a peer printed on stdout itself
        if not isinstance(msg, dict):
            continue
        if "start" in msg:
            running = msg["start"]
        elif "task" in msg:
            (errors if "error" in msg else values)[msg["task"]] = msg.get("error", msg.get("value"))
            if "seconds" in msg:
                seconds[msg["task"]] = round(float(msg["seconds"]), 3)
            running = None
    return values, errors, running, seconds


def run_peers(vertices: np.ndarray, faces: np.ndarray | dict, tasks: dict, timeout: float) -> dict:
    """Run ``tasks`` (``{peer: [task, ...]}``) in one child process per peer, all within ``timeout`` s.

    ``faces`` is one (F, 3) array for every peer, or ``{peer: faces}`` (a peer may be
    given a filtered face array).

    Returns
    -------
    dict
        ``{peer: {"status": ..., "values": {task: value}, "errors": {task: message},
        "task_seconds": {task: seconds}, "seconds": float}}``; ``status`` is ``"ok"``, ``"crashed (SIGSEGV) in TASK"``,
        ``"timed out after N s in TASK"``, ``"not installed"`` or ``"failed (exit N)"``.
    """
    out = {}
    with tempfile.TemporaryDirectory(prefix="recon-peers-") as tmp:
        start = time.monotonic()
        procs = {}
        for peer, todo in tasks.items():
            path = os.path.join(tmp, f"{peer}.npz")
            f = faces[peer] if isinstance(faces, dict) else faces
            np.savez(path, vertices=np.asarray(vertices, dtype=np.float64), faces=np.asarray(f, dtype=np.int32))
            procs[peer] = subprocess.Popen(
                [sys.executable, str(_CHILD), peer, path, ",".join(todo)],
                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, text=True,
            )
        try:
            _collect(procs, tasks, start, timeout, out)
        finally:  # an interrupt (or a bug) leaves no child behind
            for proc in procs.values():
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
    return out


def _collect(procs: dict, tasks: dict, start: float, timeout: float, out: dict) -> None:
    """Wait for each child within the common deadline and read what it said into ``out[peer]``."""
    for peer, proc in procs.items():
        timed_out = False
        try:
            text, _ = proc.communicate(timeout=max(0.0, timeout - (time.monotonic() - start)))
        except subprocess.TimeoutExpired:
            timed_out = proc.poll() is None  # a child that already ended is read, not blamed
            proc.kill()
            text, _ = proc.communicate()
        values, errors, running, task_seconds = _parse(text or "")
        where = f" in {running}" if running and running != "import" else " while starting" if running else ""
        if timed_out and set(tasks[peer]) <= set(values) | set(errors):
            timed_out = False  # every answer arrived; the child was only slow to exit
        if "import" in errors:
            status = "not installed"
        elif timed_out:
            status = f"timed out after {timeout:.3g} s{where}"
        elif proc.returncode < 0:
            status = f"crashed ({_signal_name(proc.returncode)}){where}"
        elif proc.returncode:
            status = f"failed (exit {proc.returncode}){where}"
        else:
            status = "ok"
        values.pop("import", None)
        errors.pop("import", None)
        out[peer] = {"status": status, "values": values, "errors": errors, "task_seconds": task_seconds,
                     "seconds": round(time.monotonic() - start, 3)}
