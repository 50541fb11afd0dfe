"""Hostile and careless PLY / OFF / OBJ / STL files (issue 16): every reader total and linear,
the right error type, and messages that name the place but never quote the file."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from cli.main import main
from recon.errors import InvalidInputError, ReconError, ReconIOError, ResourceLimitError
from recon.io.mesh import read_mesh, write_mesh
from recon.io.points import read_points
from tests.mesh_fixtures import FIXTURES

SECRET = b"api_key=SECRET123"

pytestmark = pytest.mark.timeout(10)


def _head(fmt, *elements, extra=b""):
    """A PLY header; each element is (name, count, [property lines])."""
    lines = [b"ply", b"format " + fmt.encode() + b" 1.0"]
    for name, count, props in elements:
        lines.append(f"element {name} {count}".encode())
        lines += [p.encode() for p in props]
    return b"\n".join(lines) + b"\n" + extra + b"end_header\n"


XYZ = ["property float x", "property float y", "property float z"]
FACE = ["property list char int vertex_indices"]


def _write(tmp_path, name, data):
    p = tmp_path / name
    p.write_bytes(data)
    return p


def _no_leak(exc_info):
    msg = str(exc_info.value)
    assert "SECRET" not in msg and "api_key" not in msg
    assert "\n" not in msg
    return msg


# --------------------------------------------------------------------------- PLY bodies


# a list of 1-byte items whose count is -1 advances by 1 + (-1) * 1 = 0 bytes: the old walkers
# stayed on one byte for every one of the element's (10**9) records, the mesh one collecting a
# count for each (memory climbing)
NO_PROGRESS = ["property list char uchar vertex_indices"]


def test_regression_ply_negative_list_count_hangs(tmp_path):
    head = _head("binary_little_endian", ("face", 10**9, NO_PROGRESS), ("vertex", 3, XYZ))
    p = _write(tmp_path, "hang.ply", head + b"\xff" + b"\0" * 40)
    with pytest.raises(ReconIOError, match=r"hang.ply: truncated binary PLY body: element 'face': 1000000000 records "
                                           r"of at least 1 bytes need at least 1000000000 bytes from byte \d+, file has 41"):
        read_points(p)
    # a count the file can hold, and a negative list count in it: refused where it is
    head = _head("binary_little_endian", ("face", 2, FACE), ("vertex", 3, XYZ))
    body = struct.pack("<b3i", 3, 0, 1, 2) + struct.pack("<b", -1) + b"\0" * 40
    p = _write(tmp_path, "neg.ply", head + body)
    with pytest.raises(InvalidInputError) as e:
        read_points(p)
    msg = _no_leak(e)
    assert f"element 'face' record 1: negative list count at byte {len(head) + 13}" in msg


def test_regression_mesh_ply_negative_list_count_hangs(tmp_path, capsys):
    head = _head("binary_little_endian", ("vertex", 3, XYZ), ("face", 10**9, NO_PROGRESS))
    p = _write(tmp_path, "hang.ply", head + np.zeros(9, "<f4").tobytes() + bytes([3, 0, 1, 2, 0xFF]) + b"\0" * 20)
    with pytest.raises(ReconIOError, match=r"element 'face': 1000000000 records of at least 1 bytes"):
        read_mesh(p)
    assert main(["check", str(p)]) == 4
    head = _head("binary_little_endian", ("vertex", 3, XYZ), ("face", 5, NO_PROGRESS))
    p = _write(tmp_path, "neg.ply", head + np.zeros(9, "<f4").tobytes() + bytes([3, 0, 1, 2, 0xFF]) + b"\0" * 20)
    with pytest.raises(InvalidInputError, match=r"neg.ply: element 'face' record 1: negative list count at byte \d+"):
        read_mesh(p)
    assert main(["check", str(p)]) == 3
    assert "negative list count" in capsys.readouterr().err


def test_regression_mesh_ply_list_longer_than_file(tmp_path):
    head = _head("binary_little_endian", ("vertex", 3, XYZ), ("face", 2, ["property list uint int vertex_indices"]))
    body = np.zeros(9, "<f4").tobytes() + struct.pack("<I3i", 3, 0, 1, 2) + struct.pack("<I", 2**31) + b"\0" * 8
    p = _write(tmp_path, "long.ply", head + body)
    with pytest.raises(ReconIOError, match=r"element 'face' record 1: a list of 2147483648 items at byte \d+ needs"):
        read_mesh(p)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_regression_ply_negative_element_count(tmp_path, fmt):
    head = _head(fmt, ("vertex", -1, XYZ), ("face", 1, FACE))
    body = b"3 0 1 2\n" if fmt == "ascii" else struct.pack("<b3i", 3, 0, 1, 2)
    p = _write(tmp_path, "neg.ply", head + body)
    for read in (read_points, read_mesh):
        with pytest.raises(InvalidInputError, match=r"neg.ply: PLY header line 3: element count is negative"):
            read(p)


def test_regression_ply_count_against_file_length(tmp_path):
    # binary: a count the file cannot hold is refused before anything is allocated
    p = _write(tmp_path, "big.ply", _head("binary_little_endian", ("vertex", 10**15, XYZ)) + b"\0" * 24)
    for read in (read_points, read_mesh):
        with pytest.raises(ReconIOError, match=r"element 'vertex': 1000000000000000 records of 12 bytes need bytes"):
            read(p)
    # ascii: more records declared than lines
    p = _write(tmp_path, "short.ply", _head("ascii", ("vertex", 3, XYZ)) + b"0 0 0\n1 0 0\n")
    with pytest.raises(ReconIOError, match=r"truncated: element 'vertex' declares 3 lines, found 2"):
        read_points(p)
    # ascii: fewer declared than the file holds (points no longer dropped silently)
    p = _write(tmp_path, "more.ply", _head("ascii", ("vertex", 2, XYZ)) + b"0 0 0\n1 0 0\n0 1 0\n\n")
    with pytest.raises(InvalidInputError, match=r"1 lines after its last element \(from line 10\)"):
        read_points(p)
    # binary: records past the declared ones
    p = _write(tmp_path, "moreb.ply", _head("binary_little_endian", ("vertex", 1, XYZ)) + b"\1" * 24)
    with pytest.raises(InvalidInputError, match=r"12 bytes after its last element"):
        read_points(p)
    # padding after the body is fine
    p = _write(tmp_path, "pad.ply", _head("binary_little_endian", ("vertex", 1, XYZ)) + b"\0" * 12 + b"\n")
    assert read_points(p).n_points == 1


def test_regression_ply_duplicate_property(tmp_path, capsys):
    head = _head("ascii", ("vertex", 3, XYZ + ["property float x"]), ("face", 1, FACE))
    p = _write(tmp_path, "dup.ply", head + b"0 0 0 0\n1 0 0 0\n0 1 0 0\n3 0 1 2\n")
    for read in (read_points, read_mesh):
        with pytest.raises(InvalidInputError, match=r"line 7: element 'vertex' has two properties of the same name"):
            read(p)
    assert main(["check", str(p)]) == 3
    dup_el = _head("ascii", ("vertex", 1, XYZ), ("vertex", 1, XYZ))
    with pytest.raises(InvalidInputError, match=r"element name repeats"):
        read_points(_write(tmp_path, "dupel.ply", dup_el + b"0 0 0\n0 0 0\n"))


BAD_HEADERS = [
    ("no_magic", SECRET + b"\nformat ascii 1.0\nend_header\n", r"not a PLY file"),
    ("magic_glued", b"ply" + SECRET + b"\n", r"not a PLY file"),
    ("unknown_format", b"ply\nformat " + SECRET + b" 1.0\nelement vertex 0\nend_header\n", r"line 2: unknown format"),
    ("wrong_endian_word", b"ply\nformat binary_middle_endian 1.0\nend_header\n", r"line 2: unknown format"),
    ("two_formats", b"ply\nformat ascii 1.0\nformat ascii 1.0\nend_header\n", r"line 3: a second 'format' line"),
    ("no_format", b"ply\nelement vertex 0\nend_header\n", r"no 'format' line"),
    ("unknown_type", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty " + SECRET + b" x\nend_header\n",
     r"line 4: expected 'property TYPE NAME' with a PLY type"),
    ("float_list_count", b"ply\nformat ascii 1.0\nelement face 1\nproperty list float int v\nend_header\n",
     r"line 4: a list's count type must be an integer type"),
    ("count_not_int", b"ply\nformat ascii 1.0\nelement vertex " + SECRET + b"\nend_header\n",
     r"line 3: element count is not an integer"),
    ("stray_keyword", b"ply\nformat ascii 1.0\n" + SECRET + b" 1 2\nend_header\n", r"line 3: not a PLY header keyword"),
    ("no_end_header", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", r"no 'end_header' line"),
    ("end_header_in_comment", b"ply\nformat ascii 1.0\ncomment end_header\n", r"no 'end_header' line"),
    ("huge_header", b"ply\nformat ascii 1.0\n" + b"comment padding\n" * 8000 + b"end_header\n",
     r"no 'end_header' line in its first 65536 bytes"),
    ("property_first", b"ply\nformat ascii 1.0\nproperty float x\nend_header\n", r"line 3: property before any element"),
]


@pytest.mark.parametrize("name,data,match", BAD_HEADERS, ids=[b[0] for b in BAD_HEADERS])
def test_regression_ply_bad_header(tmp_path, name, data, match):
    p = _write(tmp_path, "h.ply", data)
    with pytest.raises(InvalidInputError, match=match) as e:
        read_points(p)
    _no_leak(e)
    with pytest.raises(ReconError) as e:
        read_mesh(p)
    _no_leak(e)


def test_regression_ply_wrong_endian(tmp_path, capsys):
    # a little-endian mesh declared big-endian: indices out of range, not an internal error
    p = write_mesh(tmp_path / "le.ply", FIXTURES["torus"]())
    data = p.read_bytes().replace(b"binary_little_endian", b"binary_big_endian")
    q = _write(tmp_path, "be.ply", data)
    with pytest.raises(InvalidInputError):
        read_mesh(q)
    assert main(["check", str(q)]) == 3


def test_regression_ply_ascii_values_not_quoted(tmp_path):
    p = _write(tmp_path, "v.ply", _head("ascii", ("vertex", 2, XYZ)) + b"0 0 0\n1 " + SECRET + b" 0\n")
    with pytest.raises(InvalidInputError, match=r"v.ply: line 9: a vertex value is not a number") as e:
        read_points(p)
    _no_leak(e)
    head = _head("ascii", ("vertex", 3, XYZ), ("face", 1, FACE))
    p = _write(tmp_path, "f.ply", head + b"0 0 0\n1 0 0\n0 1 0\n3 0 1 " + SECRET + b"\n")
    with pytest.raises(InvalidInputError, match=r"f.ply: line 13: a vertex index is not an integer") as e:
        read_mesh(p)
    _no_leak(e)
    p = _write(tmp_path, "k.ply", head + b"0 0 0\n1 0 0\n0 1 0\n-3 0 1 2\n")
    with pytest.raises(InvalidInputError, match=r"line 13: element 'face' list count -3 does not match"):
        read_mesh(p)


# --------------------------------------------------------------------------- OFF, OBJ, STL


@pytest.mark.parametrize("counts", [b"3 -1 0", b"-3 1 0", b"3 1 " + SECRET, b"3", b"x y z"])
def test_regression_off_negative_or_malformed_counts(tmp_path, counts):
    p = _write(tmp_path, "c.off", b"OFF\n" + counts + b"\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    with pytest.raises(InvalidInputError, match=r"c.off: line 2: ") as e:
        read_mesh(p)
    _no_leak(e)


def test_regression_off_counts_against_file(tmp_path):
    p = _write(tmp_path, "big.off", b"OFF\n100000000000 1 0\n0 0 0\n")
    with pytest.raises(ReconIOError, match=r"truncated: OFF declares 100000000000 vertices and 1 faces, found 1 lines"):
        read_mesh(p)
    p = _write(tmp_path, "more.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n3 0 2 1\n")
    with pytest.raises(InvalidInputError, match=r"more.off: line 7: 1 lines more than"):
        read_mesh(p)


OBJ_V = b"v 0 0 0\nv 1 0 0\nv 0 1 0\n"


@pytest.mark.parametrize("face,exc,match", [
    (b"f 1 2 100000000000000000000", InvalidInputError, r"line 4: a face index is out of range"),
    (b"f 1 2 3/" + SECRET, None, None),
    (b"f 1 2 " + SECRET, InvalidInputError, r"line 4: a face index is not an integer"),
    (b"f 0 1 2", InvalidInputError, r"line 4: OBJ index 0"),
    (b"f -1 -2 -5", InvalidInputError, r"line 4: OBJ index -5 refers before the first vertex \(3 read so far\)"),
    (b"f 1 2 4", InvalidInputError, r"face 0 has vertex index 3"),
    (b"f 1 2", InvalidInputError, r"face 0 has 2 corners"),
])
def test_regression_obj_index_out_of_range(tmp_path, face, exc, match, capsys):
    p = _write(tmp_path, "i.obj", OBJ_V + face + b"\n")
    if exc is None:  # texture / normal indices after the slash are not ours to read
        assert read_mesh(p).n_faces == 1
        return
    with pytest.raises(exc, match=match) as e:
        read_mesh(p)
    _no_leak(e)
    assert main(["check", str(p)]) == 3


def test_regression_obj_vertex_malformed(tmp_path):
    p = _write(tmp_path, "v.obj", b"v 0 0 " + SECRET + b"\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(InvalidInputError, match=r"v.obj: line 1: an OBJ vertex value is not a number") as e:
        read_mesh(p)
    _no_leak(e)
    p = _write(tmp_path, "w.obj", b"v 0 0\nf 1 1 1\n")
    with pytest.raises(InvalidInputError, match=r"line 1: an OBJ vertex needs 3 coordinates, has 2"):
        read_mesh(p)
    # tabs separate OBJ tokens too
    assert read_mesh(_write(tmp_path, "t.obj", OBJ_V.replace(b" ", b"\t") + b"f\t1\t2\t3\n")).n_faces == 1


def test_regression_stl_count_against_length(tmp_path):
    s = write_mesh(tmp_path / "t.stl", FIXTURES["torus"]()).read_bytes()
    lying = s[:80] + struct.pack("<I", 10**9) + s[84:]
    with pytest.raises(ReconIOError, match=r"binary STL header declares 1000000000 triangles .* file has \d+"):
        read_mesh(_write(tmp_path, "lie.stl", lying))
    with pytest.raises(ReconIOError, match=r"needs at least 84 bytes, file has 10"):
        read_mesh(_write(tmp_path, "tiny.stl", b"\1" * 10))


@pytest.mark.parametrize("body,exc,match", [
    (b"facet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0\nvertex 0 1 0\nendloop\nendfacet\n",
     InvalidInputError, r"line 5: an ascii STL vertex needs 3 coordinates, has 2"),
    (b"facet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 " + SECRET + b"\nvertex 0 1 0\nendloop\nendfacet\n",
     InvalidInputError, r"line 5: an ascii STL vertex coordinate is not a number"),
    (b"facet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n", ReconIOError, r"truncated ascii STL: 2 vertex"),
    (b"outer loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\n", InvalidInputError,
     r"ascii STL has 0 facets but 3 vertex lines"),
    (b"", InvalidInputError, r"no faces"),
])
def test_regression_stl_ascii_malformed(tmp_path, body, exc, match):
    p = _write(tmp_path, "a.stl", b"solid x\n" + body + b"endsolid x\n")
    with pytest.raises(exc, match=match) as e:
        read_mesh(p)
    _no_leak(e)


# --------------------------------------------------------------------------- empty and non-mesh files


@pytest.mark.parametrize("ext", ["ply", "obj", "off", "stl"])
def test_regression_check_empty_or_non_mesh_file(tmp_path, ext, capsys):
    empty = _write(tmp_path, f"empty.{ext}", b"")
    with pytest.raises(ReconIOError, match=r"empty file"):
        read_mesh(empty)
    other = _write(tmp_path, f"other.{ext}", SECRET + b"\npassword=hunter2\n")
    with pytest.raises(ReconError) as e:
        read_mesh(other)
    msg = _no_leak(e)
    assert "hunter2" not in msg
    assert ("not a" in msg) if ext != "obj" else ("no faces (0 vertices)" in msg)
    good = write_mesh(tmp_path / "good.ply", FIXTURES["torus"]())
    code = main(["check", "--json", str(empty), str(other), str(good)])
    out = capsys.readouterr()
    assert code in (3, 4)
    assert "SECRET" not in out.out + out.err and "hunter2" not in out.out + out.err
    assert out.out.count('"error"') == 2 and '"topology"' in out.out


def test_regression_point_file_as_mesh_has_no_faces(tmp_path):
    p = _write(tmp_path, "pts.ply", _head("ascii", ("vertex", 2, XYZ)) + b"0 0 0\n1 0 0\n")
    with pytest.raises(InvalidInputError, match=r"pts.ply: no faces \(2 vertices\): not a surface mesh"):
        read_mesh(p)
    assert read_mesh(p, require_faces=False).n_vertices == 2
    # read_points keeps reading a mesh format's vertices, faces or not
    off = _write(tmp_path, "pts.off", b"OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n")
    assert read_points(off).n_points == 3
    obj = _write(tmp_path, "m.obj", OBJ_V + b"f 1 2 3\n")
    assert read_points(obj).n_points == 3
    with pytest.raises(InvalidInputError, match=r"line 4: OBJ index 0"):
        read_points(_write(tmp_path, "bad.obj", OBJ_V + b"f 0 1 2\n"))


def test_regression_huge_file_refused_before_reading(tmp_path, monkeypatch):
    import recon.io._limits as limits

    monkeypatch.setattr(limits, "read_limit_bytes", lambda: 1000.0)
    p = _write(tmp_path, "big.ply", _head("ascii", ("vertex", 100, XYZ)) + b"0 0 0\n" * 100)
    with pytest.raises(ResourceLimitError, match=r"big.ply: reading this \d+ bytes ascii PLY file needs about "
                                                 r"\d+ bytes of memory \(12 bytes per file byte\), over the limit"):
        read_points(p)
    with pytest.raises(ResourceLimitError, match=r"OBJ mesh file needs about"):
        read_mesh(_write(tmp_path, "big.obj", OBJ_V * 40))
    assert main(["check", str(tmp_path / "big.obj")]) == 6


def test_regression_mesh_vertices_read_by_our_reader_follow_no_paths(tmp_path):
    # Open3D's OBJ reader opened whatever `mtllib` names; ours reads the one file.  A FIFO there
    # would block any reader that opens it (the test's timeout catches that).
    os = pytest.importorskip("os")
    fifo = tmp_path / "trap.mtl"
    os.mkfifo(fifo)
    obj = _write(tmp_path, "m.obj", f"mtllib {fifo}\nusemtl x\n".encode() + OBJ_V + b"vn 0 0 1\n" * 3
                 + b"f 1//1 2//2 3//3\n")
    cloud = read_points(obj)
    assert cloud.n_points == 3 and np.array_equal(cloud.normals, np.tile([0.0, 0.0, 1.0], (3, 1)))
    # OBJ vertex colours, OFF normals and colours
    cobj = _write(tmp_path, "c.obj", b"v 0 0 0 255 0 0\nv 1 0 0 0 255 0\nv 0 1 0 0 0 255\n")
    assert np.array_equal(read_points(cobj).colors, np.eye(3))
    off = _write(tmp_path, "c.off", b"CNOFF\n3 0 0\n0 0 0 0 0 1 1 0 0\n1 0 0 0 0 1 0 1 0\n0 1 0 0 0 1 0 0 1\n")
    c = read_points(off)
    assert np.array_equal(c.colors, np.eye(3)) and np.array_equal(c.normals, np.tile([0.0, 0.0, 1.0], (3, 1)))
    with pytest.raises(ReconIOError, match=r"OFF variant .* is not supported"):
        read_mesh(_write(tmp_path, "four.off", b"4OFF\n1 0 0\n0 0 0 0\n"))


@pytest.mark.parametrize("value", [b"300", b"-1", b"nan", b"1.5", b"1e300"])
def test_regression_ply_ascii_integer_property_out_of_range(tmp_path, value):
    head = _head("ascii", ("vertex", 2, XYZ + ["property uchar red"]))
    p = _write(tmp_path, "c.ply", head + b"0 0 0 7\n1 0 0 " + value + b"\n")
    with pytest.raises(InvalidInputError, match=r"c.ply: line 10: vertex property 3 is declared uint8 but holds a "
                                                 r"value outside its integers 0..255"):
        read_points(p)


def test_regression_device_or_pipe_named_like_a_mesh(tmp_path):
    # a symlink named .ply to /dev/zero: its reads never end; refused before reading
    import os

    link = tmp_path / "zero.ply"
    os.symlink("/dev/zero", link)
    with pytest.raises(ReconIOError, match=r"zero.ply: not a regular file"):
        read_mesh(link)
    with pytest.raises(ReconError, match=r"zero.ply: "):  # read_points' own size check comes first
        read_points(link)
    obj = tmp_path / "zero.obj"
    os.symlink("/dev/zero", obj)
    with pytest.raises(ReconIOError, match=r"zero.obj: not a regular file"):
        read_mesh(obj)
