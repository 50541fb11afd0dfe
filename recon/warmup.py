"""Compile recon's numba kernels ahead of use, and say so when a run will have to.

numba compiles each kernel on its first call and keeps the machine code in its
cache (``cache=True``): the first reconstruction on a fresh install pays about 4
minutes on a 2-core machine, every later run loads the cache (about 1.3 s of a run).  Two things
here:

* :func:`compile_kernels` runs every stage on tiny inputs (a regular grid, the
  octree, hole closing, the trim and the checks), so that the setup script
  (``scripts/setup.sh``) and ``python -m recon.warmup`` fill the cache once;
* :func:`announce_compilation` is called by the command line before a run: it
  listens to numba's compile events and prints one line on stderr ("compiling
  kernels, once, about N s") when the first of recon's kernels starts
  compiling, instead of a silent wait.  A warm run prints nothing.

The setup script skips the warm-up when a marker file written by a full
:func:`compile_kernels` is there: it is keyed by the recon version, the numba
and Python versions and a digest of every kernel source file, so an upgraded
or edited recon is warmed again.  The marker lives where numba keeps its
cache: ``$NUMBA_CACHE_DIR`` when set, otherwise the ``__pycache__`` folder of
the ``recon`` package (numba's default place).
"""

from __future__ import annotations

import hashlib
import os
import re
import sys
import time
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent
_DECORATOR = re.compile(r"^\s*@(numba\.)?n?jit\b", re.MULTILINE)
#: measured on this project's 2-core machine (2026-12-17, load ~1): the first ``recon reconstruct`` of the
#: bundled torus sample with an empty cache took 223 s (the next 6.4 s; 170 s in an earlier, idle
#: measurement with fewer kernels); told to the user as "about"
COMPILE_SECONDS = 223


def _about(seconds: float) -> str:
    """'about 3 minutes', 'about 40 s'."""
    return f"about {round(seconds / 60)} minutes" if seconds >= 90 else f"about {round(seconds)} s"


def _kernel_sources() -> list[Path]:
    """Every module of recon that defines numba kernels (their text decides whether the cache is valid)."""
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if "__pycache__" in path.parts:
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except OSError:
            continue
        if _DECORATOR.search(text):
            out.append(path)
    return out


def cache_key() -> str:
    """Digest of what the compiled kernels depend on: kernel sources, recon, numba and Python versions."""
    import numba

    from recon import __version__

    h = hashlib.sha256()
    h.update(f"{__version__}|{numba.__version__}|{sys.version_info[:3]}|{sys.platform}".encode())
    for path in _kernel_sources():
        h.update(str(path.relative_to(PACKAGE)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:20]


def _marker_dir() -> Path:
    env = os.environ.get("NUMBA_CACHE_DIR")
    return Path(env) if env else PACKAGE / "__pycache__"


def marker_path() -> Path:
    return _marker_dir() / f"recon-kernels-{cache_key()}.warm"


def is_warm() -> bool:
    try:
        return marker_path().is_file()
    except OSError:
        return False


def mark_warm() -> None:
    """Record that the kernels are compiled for these sources (silently skipped where nothing can be written)."""
    try:
        path = marker_path()
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(time.strftime("%Y-%m-%dT%H:%M:%S") + "\n", encoding="utf-8")
    except OSError:
        pass


class _CompileNotice:
    """numba event listener: one line on stderr when the first of recon's kernels starts compiling."""

    def __init__(self, stream):
        self.stream = stream
        self.said = False

    def on_start(self, event) -> None:
        if self.said:
            return
        data = event.data if isinstance(event.data, dict) else {}
        func = getattr(data.get("dispatcher"), "py_func", None)
        if not str(getattr(func, "__module__", "")).startswith("recon"):
            return
        self.said = True
        import recon

        if getattr(recon, "KERNEL_CACHE", "") == "uncached":
            text = (f"recon: compiling kernels ({_about(COMPILE_SECONDS)} on 2 cores): no folder for their cache can be "
                    "written, so every run compiles them; set NUMBA_CACHE_DIR to a writable folder")
        else:
            text = (f"recon: compiling kernels, once, {_about(COMPILE_SECONDS)} on 2 cores "
                    "(later runs load them in about a second)")
        try:
            print(text, file=self.stream if self.stream is not None else sys.stderr, flush=True)
        except (OSError, ValueError):
            pass

    def on_end(self, event) -> None:
        pass


def announce_compilation(stream=None) -> _CompileNotice:
    """Say so, once, when a run is about to wait for numba to compile one of recon's kernels.

    A kernel loaded from the cache starts no compilation, so a warm run prints nothing; a cold one
    prints the line at the moment compiling starts (after the inputs were read and checked: a bad
    file is refused at once, without waiting for kernels it would never use).
    """
    global _LISTENER
    if _LISTENER is None:
        from numba.core import event

        class Listener(_CompileNotice, event.Listener):
            pass

        _LISTENER = Listener(stream)
        event.register("numba:compile", _LISTENER)
    _LISTENER.stream, _LISTENER.said = stream, False
    return _LISTENER


_LISTENER = None  # one listener per process, however many commands run in it (the tests call main())


def compile_kernels(*, verbose: bool = False) -> float:
    """Run every stage once on tiny inputs so that numba compiles and caches its kernels; return the seconds.

    Covers what the commands call: reading a PLY, cleaning, normal estimation and both orientations
    (propagation and viewpoint), the regular grid with and without hole closing, the octree, marching
    cubes (dense and octree), the scikit-image self-check, the trim, the topology check, a tiled run
    (with colours), the self-intersection test and the compressed-PCD decoder.
    """
    import tempfile

    import numpy as np

    from recon import synthetic
    from recon.config import PipelineConfig
    from recon.io.mesh import read_mesh, write_mesh
    from recon.io.points import PointCloud, read_points
    from recon.mesh.stats import mesh_statistics
    from recon.mesh.topology import check_mesh
    from recon.pipeline import reconstruct

    t0 = time.perf_counter()

    def say(what: str) -> None:
        if verbose:
            print(f"recon warmup: {what} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)

    points, normals = synthetic.sample_surface(synthetic.Torus(), 3000, seed=0)
    base = PipelineConfig().replace(grid={"resolution": 32}, source="warmup")
    with tempfile.TemporaryDirectory(prefix="recon-warmup-") as tmp:
        scan = Path(tmp) / "scan.ply"  # with colours: the reader, the blend and the tiled run take them
        rgb = (np.abs(points) / np.abs(points).max() * 255).astype(np.uint8)
        rows = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"),
                                            ("green", "u1"), ("blue", "u1")])
        for i, c in enumerate("xyz"):
            rows[c] = points[:, i]
        rows["red"], rows["green"], rows["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        scan.write_bytes((f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\n"
                          + "".join(f"property float {c}\n" for c in "xyz")
                          + "".join(f"property uchar {c}\n" for c in ("red", "green", "blue"))
                          + "end_header\n").encode("ascii") + rows.tobytes())
        cloud = read_points(scan)
        say("read")
        result = reconstruct(cloud, Path(tmp) / "mesh.ply", config=base)  # estimated + propagated normals
        say("regular grid")
        mesh = read_mesh(Path(tmp) / "mesh.ply")
        check_mesh(mesh)
        mesh_statistics(mesh)
        say("check")
        from recon.mesh.mesh import Mesh
        from recon.mesh.trim import trim_unsupported

        m = result.mesh  # half of it, unsupported on one side: a flap to cut, fans, pieces, areas
        half = Mesh(m.vertices, m.faces[m.vertices[m.faces].mean(axis=1)[:, 0] < 0])
        trim_unsupported(half, None, 0.1, distances=np.maximum(half.vertices[:, 1], 0.0), min_fragment_area=1e-6)
        say("trim")
        from recon.pipeline import cloud_parts

        cloud_parts(np.concatenate([points, points + 10.0]))  # two separate parts: their boxes
        say("cloud parts")
        from recon.normals.estimate import knn

        knn(np.concatenate([points, [[50.0, 50.0, 50.0]]]), 16)  # an isolated point: the scan for it
        say("isolated points")
        viewed = PointCloud(points=points, normals=None, source="warmup",
                            viewpoints=np.tile([0.0, 0.0, 5.0], (len(points), 1)))
        reconstruct(viewed, None, config=base)
        say("viewpoint orientation")
        reconstruct(viewed, None, config=base.replace(sdf={"close_holes": True}, source="warmup"))
        say("hole closing along the lines of sight")
        given = PointCloud(points=points, normals=normals, source="warmup")
        reconstruct(given, None, config=base.replace(sdf={"close_holes": True}, source="warmup"))
        say("hole closing")
        reconstruct(given, None, config=base.replace(grid={"kind": "octree", "depth": 5},
                                                     source="warmup"))
        say("octree")
        write_mesh(Path(tmp) / "mesh.obj", result.mesh)
        from recon.mesh.intersect import self_intersections

        self_intersections(mesh.vertices, mesh.faces)
        say("self-intersections")
        from recon.jobs.tiles import reconstruct_tiled

        reconstruct_tiled(scan, None, config=base, tiles="2x1x1", scheduler=None)  # in this process
        say("tiled run")
        from recon.io._pcd import lzf_decompress

        lzf_decompress(b"\x02abc", 3)  # one literal run: the LZF decoder of compressed PCD
        say("compressed PCD")
    mark_warm()
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m recon.warmup", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quiet", action="store_true", help="print nothing but errors")
    args = parser.parse_args(argv)
    seconds = compile_kernels(verbose=not args.quiet)
    if not args.quiet:
        print(f"recon: kernels compiled and cached in {seconds:.1f} s ({marker_path().parent})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
