"""PLY ``tristrips`` (issue 14): Stanford / Cyberware meshes store their faces as triangle strips
(``vertex_indices`` lists with -1 between strips); the mesh reader turns them into consistently
oriented triangles (it read 0 faces before)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from recon.errors import InvalidInputError
from recon.io.mesh import read_mesh, strip_triangles
from recon.mesh.mesh import Mesh
from recon.mesh.topology import analyze_mesh

ROOT = Path(__file__).resolve().parents[2]

# a unit cube; each side's corners counter-clockwise seen from outside
CUBE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
CUBE_QUADS = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]


def _canon(tri) -> set:
    """Triangles up to rotation of their corners (orientation kept)."""
    out = set()
    for t in np.asarray(tri).tolist():
        k = t.index(min(t))
        out.add(tuple(t[k:] + t[:k]))
    return out


def _ply(v, strips: list, fmt: str = "ascii", faces=None, count_type: str = "int") -> bytes:
    """A PLY whose faces are one ``tristrips`` record per list of ``strips`` (each with -1 restarts)."""
    head = (f"ply\nformat {fmt} 1.0\ncomment tristrips test\nelement vertex {len(v)}\nproperty float x\n"
            f"property float y\nproperty float z\n")
    if faces is not None:
        head += f"element face {len(faces)}\nproperty list uchar int vertex_indices\n"
    head += f"element tristrips {len(strips)}\nproperty list {count_type} int vertex_indices\nend_header\n"
    if fmt == "ascii":
        body = "".join(f"{a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in v)
        body += "".join("3 " + " ".join(map(str, f)) + "\n" for f in (faces if faces is not None else []))
        body += "".join(f"{len(s)} " + " ".join(map(str, s)) + "\n" for s in strips)
        return (head + body).encode()
    e = "<" if fmt == "binary_little_endian" else ">"
    body = np.asarray(v, e + "f4").tobytes()
    for f in faces if faces is not None else []:
        body += np.array([3], "u1").tobytes() + np.asarray(f, e + "i4").tobytes()
    for s in strips:
        body += np.array([len(s)], e + "i4").tobytes() + np.asarray(s, e + "i4").tobytes()
    return head.encode() + body


def _cube_strips() -> list:
    """The cube as one list of six 2-triangle strips (quad a b c d -> strip a b d c), -1 between."""
    out = []
    for a, b, c, d in CUBE_QUADS:
        out += [a, b, d, c, -1]
    return out[:-1]


def _grid(n: int = 6, m: int = 5):
    """An n x m vertex grid in the plane z = 0, its triangles (normal +z) and one strip per row
    of quads."""
    v = np.array([[i, j, 0.0] for j in range(m) for i in range(n)])
    tris, rows = [], []
    for j in range(m - 1):
        row = []
        for i in range(n):
            row += [(j + 1) * n + i, j * n + i]  # top, bottom, top, bottom, ...: counter-clockwise from +z
        rows.append(row)
        for i in range(n - 1):
            a, b, c, d = j * n + i, j * n + i + 1, (j + 1) * n + i + 1, (j + 1) * n + i
            tris += [(a, c, d), (a, b, c)]
    return v, np.array(tris), rows


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_regression_ply_tristrips_read_as_zero_faces(tmp_path, fmt):
    """The cube as strips reads as its 12 triangles, watertight and consistently oriented outward."""
    f = tmp_path / "cube.ply"
    f.write_bytes(_ply(CUBE_V, [_cube_strips()], fmt))
    mesh = read_mesh(f)
    expect = [t for a, b, c, d in CUBE_QUADS for t in ((a, b, d), (b, c, d))]
    assert _canon(mesh.faces) == _canon(expect) and mesh.n_faces == 12
    rep = analyze_mesh(mesh)
    assert rep["watertight"] and rep["oriented"] and rep["unreferenced_vertices"] == 0
    assert rep["volume_sign"] > 0 and np.isclose(rep["signed_volume"], 1.0)


def test_tristrips_grid_rows_and_one_long_strip_match_the_face_list(tmp_path):
    v, tris, rows = _grid()
    # one record per row strip (each starts a strip), or all rows in one list separated by -1
    per_row = read_mesh(_write(tmp_path / "rows.ply", _ply(v, rows)))
    joined = sum(([*r, -1] for r in rows), [])[:-1]
    one_list = read_mesh(_write(tmp_path / "one.ply", _ply(v, [joined], "binary_little_endian")))
    # Stanford style: one strip, the rows joined by repeating a vertex (degenerate triangles,
    # dropped); an odd length so far takes one more repeat to keep the next row's parity
    long = list(rows[0])
    for r in rows[1:]:
        pad = [long[-1], r[0]] if len(long) % 2 == 0 else [long[-1], long[-1], r[0]]
        long += pad + r
    stanford = read_mesh(_write(tmp_path / "long.ply", _ply(v, [long])))
    for mesh in (per_row, one_list):
        assert _canon(mesh.faces) == _canon(tris)
    assert _canon(stanford.faces) == _canon(tris)
    for mesh in (per_row, one_list, stanford):
        rep = analyze_mesh(mesh)
        assert rep["oriented"] and rep["degenerate_faces"] == 0 and rep["boundary_loops"] == 1


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def test_tristrips_beside_a_face_element(tmp_path):
    quads = CUBE_QUADS
    faces = [t for a, b, c, d in quads[:3] for t in ((a, b, d), (b, c, d))]
    strips = sum(([a, b, d, c, -1] for a, b, c, d in quads[3:]), [])[:-1]
    mesh = read_mesh(_write(tmp_path / "mixed.ply", _ply(CUBE_V, [strips], faces=faces)))
    assert analyze_mesh(mesh)["watertight"] and mesh.n_faces == 12


def test_strip_triangles_alternates_winding_and_drops_degenerates():
    tri = strip_triangles(np.array([7]), np.array([0, 1, 2, 3, 3, 4, 5]), 6, "x")
    # 0 1 2 | (2 1 3) | 2 3 3 dropped | (3 3 4) dropped | 3 4 5 at t=4 (even)
    assert tri.tolist() == [[0, 1, 2], [2, 1, 3], [3, 4, 5]]
    assert strip_triangles(np.array([2, 0]), np.array([0, 1]), 2, "x").shape == (0, 3)
    assert strip_triangles(np.array([3]), np.array([-1, -1, -1]), 2, "x").shape == (0, 3)


def _bad() -> dict:
    s = _cube_strips()
    return {
        "index_out_of_range.ply": (_ply(CUBE_V, [s[:5] + [8] + s[6:]]), r"index 8 \(item 5 of its lists\)"),
        "index_below_minus_one.ply": (_ply(CUBE_V, [s[:2] + [-2] + s[3:]], "binary_little_endian"),
                                      r"index -2 \(item 2"),
        "negative_count.ply": (_ply(CUBE_V, [s]).replace(f"\n{len(s)} ".encode(), b"\n-3 "), "list count"),
    }


def test_regression_tristrips_bad_lists_refused(tmp_path):
    for name, (data, match) in _bad().items():
        with pytest.raises(InvalidInputError, match=match) as info:
            read_mesh(_write(tmp_path / name, data))
        assert str(tmp_path / name) in str(info.value) and "\n" not in str(info.value)


def test_regression_tristrips_bad_index_cli_exit_code(tmp_path):
    """`recon check` and `recon reconstruct` on a strip with an out-of-range index: one line, exit 3
    (the point reader walks the strips element too, so reconstruct reads the vertices and goes on)."""
    name = "index_out_of_range.ply"
    _write(tmp_path / name, _bad()[name][0])
    proc = subprocess.run([sys.executable, "-m", "cli.main", "check", name], cwd=tmp_path, capture_output=True,
                          text=True, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 3, proc.stderr
    assert len(lines) == 1 and name in lines[0] and "tristrips" in lines[0], proc.stderr
