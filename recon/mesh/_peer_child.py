"""Child process of :mod:`recon.mesh.peers`: one peer library's checks on one mesh.

Run by path (``python _peer_child.py PEER ARRAYS.npz TASK,TASK,...``), so that it
imports neither recon nor anything but numpy and the peer.  It prints one JSON
line before each task (``{"start": task}``) and one after (``{"task": task,
"value": ...}`` or ``{"task": task, "error": "..."}``), flushed, so that the
parent knows what finished and where a crash or a timeout struck.

``RECON_PEER_FAULT=PEER:MODE`` (tests only) makes the child for ``PEER`` fail
on purpose before its first task: ``abort`` (SIGABRT), ``segv`` (SIGSEGV),
``hang`` (sleeps until killed) or ``exit`` (exit status 3).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time

import numpy as np

#: most pairs / vertices a list-valued task sends back (the count is always exact)
MAX_ITEMS = 100_000


def _emit(obj) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def _fault(peer: str) -> None:
    spec = os.environ.get("RECON_PEER_FAULT", "")
    who, _, mode = spec.partition(":")
    if who != peer:
        return
    if mode == "abort":
        os.abort()
    if mode == "segv":
        os.kill(os.getpid(), signal.SIGSEGV)
    if mode == "hang":
        while True:
            time.sleep(3600)
    if mode == "exit":
        os._exit(3)


def _open3d_tasks(v, f):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    state = {}

    def pairs():
        p = np.asarray(m.get_self_intersecting_triangles()).reshape(-1, 2)
        state["n_pairs"] = int(p.shape[0])
        return {"count": int(p.shape[0]), "pairs": p[:MAX_ITEMS].tolist()}

    def watertight():
        # Open3D: is_watertight = is_edge_manifold(False) and is_vertex_manifold() and not is_self_intersecting();
        # it stops at the first False, so only a mesh that passes both manifold tests needs the all-pairs test
        closed = state["closed"] if "closed" in state else closed_manifold()
        vm = state["vm"] if "vm" in state else vertex_manifold()
        if not (closed and vm):
            return False
        if "n_pairs" in state:
            return state["n_pairs"] == 0
        return None

    # Open3D's is_edge_manifold(b) is "get_non_manifold_edges(b) is empty" and is_vertex_manifold is
    # "get_non_manifold_vertices() is empty" (same traversal): each is asked once, the flag derived
    def nm_edges():
        state["nme"] = int(len(np.asarray(m.get_non_manifold_edges(allow_boundary_edges=True))))
        return state["nme"]

    def edge_manifold():
        return state["nme"] == 0 if "nme" in state else bool(m.is_edge_manifold(allow_boundary_edges=True))

    def closed_manifold():
        state["closed"] = len(np.asarray(m.get_non_manifold_edges(allow_boundary_edges=False))) == 0
        return state["closed"]

    def nm_vertices():
        x = np.asarray(m.get_non_manifold_vertices())
        state["vm"] = bool(x.shape[0] == 0)
        return {"count": int(x.shape[0]), "vertices": sorted(int(i) for i in x[:MAX_ITEMS])}

    def vertex_manifold():
        if "vm" not in state:
            state["vm"] = bool(m.is_vertex_manifold())
        return state["vm"]

    return {
        "is_edge_manifold": edge_manifold,
        "non_manifold_edges": nm_edges,
        "is_edge_manifold_closed": closed_manifold,
        "is_vertex_manifold": vertex_manifold,
        "non_manifold_vertices": nm_vertices,
        "is_orientable": lambda: bool(m.is_orientable()),
        "euler": lambda: int(m.euler_poincare_characteristic()),
        "self_intersecting_pairs": pairs,
        "is_watertight": watertight,
    }


def _trimesh_tasks(v, f):
    import trimesh

    t = trimesh.Trimesh(v, f, process=False, validate=False)
    return {
        "is_watertight": lambda: bool(t.is_watertight),
        "is_winding_consistent": lambda: bool(t.is_winding_consistent),
        "euler_number": lambda: int(t.euler_number),
    }


PEERS = {"open3d": _open3d_tasks, "trimesh": _trimesh_tasks}


def main(argv: list[str]) -> int:
    peer, path, tasks = argv[0], argv[1], [t for t in argv[2].split(",") if t]
    with np.load(path) as z:
        v = np.ascontiguousarray(z["vertices"], dtype=np.float64)
        f = np.ascontiguousarray(z["faces"], dtype=np.int32)
    _emit({"start": "import"})
    try:
        table = PEERS[peer](v, f)
    except ImportError as exc:
        _emit({"task": "import", "error": f"{peer} is not installed ({type(exc).__name__})"})
        return 0
    _emit({"task": "import", "value": True})
    _fault(peer)
    for task in tasks:
        _emit({"start": task})
        t0 = time.perf_counter()
        try:
            value = table[task]()
        except Exception as exc:  # the peer's own error: reported, the other tasks still run
            _emit({"task": task, "error": f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}"})
            continue
        _emit({"task": task, "value": value, "seconds": time.perf_counter() - t0})
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
