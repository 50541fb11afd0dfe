"""Mutation fuzzing of the PLY and mesh readers: whatever the bytes, a recon error or a result.

Small valid files of each format (point PLY ascii and binary, mesh PLY ascii and binary, OFF,
OBJ, ascii and binary STL) are mutated by :func:`tests.fuzz_util.mutate` with fixed seeds; each
case must come back as a result or a :class:`recon.errors.ReconError`, never another exception.
A longer run: ``RECON_FUZZ_CASES=5000 pytest tests/io/test_fuzz_ply_mesh.py``.
"""

from __future__ import annotations

import os
import random

import numpy as np
import pytest

from recon.errors import ReconError
from recon.io.mesh import read_mesh, write_mesh
from recon.io.points import read_points
from tests.fuzz_util import mutate
from tests.mesh_fixtures import FIXTURES

CASES_PER_FORMAT = int(os.environ.get("RECON_FUZZ_CASES", "34"))


def _point_ply(fmt: str) -> bytes:
    rng = np.random.default_rng(1)
    p = rng.normal(size=(6, 3)).astype("<f4")
    head = (f"ply\nformat {fmt} 1.0\nelement face 1\nproperty list uchar int vertex_indices\n"
            "element vertex 6\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\n"
            "element range_grid 2\nproperty list uchar int vertex_indices\nend_header\n").encode()
    if fmt == "ascii":
        body = b"3 0 1 2\n" + b"".join(f"{a:.4f} {b:.4f} {c:.4f} 7\n".encode() for a, b, c in p) + b"0\n1 5\n"
    else:
        rec = np.zeros(6, [("p", "<f4", (3,)), ("r", "u1")])
        rec["p"] = p
        body = bytes([3]) + np.arange(3, dtype="<i4").tobytes() + rec.tobytes() + bytes([0, 1]) + (5).to_bytes(4, "little")
    return head + body


def _mesh_file(tmp_path, ext, binary=True) -> bytes:
    return write_mesh(tmp_path / f"seed{ext}", FIXTURES["tetrahedron"](), binary=binary).read_bytes()


def _ascii_stl(tmp_path) -> bytes:
    m = FIXTURES["tetrahedron"]()
    lines = ["solid t"]
    for tri in m.vertices[m.faces]:
        lines += ["facet normal 0 0 0", "outer loop"] + [f"vertex {x:g} {y:g} {z:g}" for x, y, z in tri] + ["endloop", "endfacet"]
    return ("\n".join(lines + ["endsolid t"]) + "\n").encode()


SEEDS = {
    "point_ply_ascii": (".ply", read_points, lambda t: _point_ply("ascii")),
    "point_ply_binary": (".ply", read_points, lambda t: _point_ply("binary_little_endian")),
    "mesh_ply_ascii": (".ply", read_mesh, lambda t: _mesh_file(t, ".ply", binary=False)),
    "mesh_ply_binary": (".ply", read_mesh, lambda t: _mesh_file(t, ".ply")),
    "off": (".off", read_mesh, lambda t: _mesh_file(t, ".off")),
    "obj": (".obj", read_mesh, lambda t: _mesh_file(t, ".obj")),
    "obj_as_points": (".obj", read_points, lambda t: _mesh_file(t, ".obj")),
    "stl_ascii": (".stl", read_mesh, _ascii_stl),
    "stl_binary": (".stl", read_mesh, lambda t: _mesh_file(t, ".stl")),
}


@pytest.mark.timeout(60)
@pytest.mark.filterwarnings("error::RuntimeWarning")  # a stray warning on stderr counts as a failure too
@pytest.mark.parametrize("name", list(SEEDS))
def test_mutated_files_give_recon_errors_only(tmp_path, name):
    ext, read, make = SEEDS[name]
    seed = make(tmp_path)
    read(_write(tmp_path, "valid" + ext, seed))  # the seed itself is valid
    rng = random.Random(f"{name}-16")
    outcomes = {"ok": 0, "error": 0}
    for i in range(CASES_PER_FORMAT):
        data = mutate(seed, rng)
        p = _write(tmp_path, f"case{i}{ext}", data)
        try:
            read(p)
            outcomes["ok"] += 1
        except ReconError as exc:
            msg = str(exc)
            assert "\n" not in msg, (name, i, msg)
            outcomes["error"] += 1
        except Exception as exc:  # noqa: BLE001 - exactly what the fuzzer hunts
            pytest.fail(f"{name} case {i}: {type(exc).__name__}: {exc} (input {data[:200]!r})")
        p.unlink()
    assert outcomes["error"] > 0  # the mutations do reach the readers' checks


def _write(tmp_path, name, data):
    p = tmp_path / name
    p.write_bytes(data)
    return p
