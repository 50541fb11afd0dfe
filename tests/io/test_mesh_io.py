"""Mesh files: exact round trips, the real bunny, CRLF, polygons, and bad input named."""

from __future__ import annotations

import numpy as np
import pytest

from recon.errors import InvalidInputError, ReconIOError
from recon.io.mesh import read_mesh, write_mesh
from recon.mesh import Mesh
from recon.mesh.halfedge import validate_connectivity
from recon.mesh.topology import analyze_mesh
from tests.mesh_fixtures import FIXTURES, torus


@pytest.mark.parametrize("ext", ["ply", "obj", "off"])
@pytest.mark.parametrize("name", ["torus", "open_cone", "isolated_vertex", "empty"])
def test_indexed_formats_round_trip_exactly(tmp_path, ext, name):
    m = FIXTURES[name]()
    p = write_mesh(tmp_path / f"m.{ext}", m)
    r = read_mesh(p, require_faces=name != "empty")
    validate_connectivity(r)
    assert np.array_equal(r.vertices, m.vertices) and np.array_equal(r.faces, m.faces)


def test_ascii_ply_and_float32_round_trip(tmp_path):
    m = torus(9, 7)
    r = read_mesh(write_mesh(tmp_path / "a.ply", m, binary=False))
    assert np.array_equal(r.vertices, m.vertices) and np.array_equal(r.faces, m.faces)
    m32 = Mesh(m.vertices.astype(np.float32), m.faces)
    r = read_mesh(write_mesh(tmp_path / "b.ply", m32))
    assert np.array_equal(r.vertices, m32.vertices.astype(np.float64))


def test_stl_is_a_face_set_welded_exactly(tmp_path):
    m = torus(12, 8)
    r = read_mesh(write_mesh(tmp_path / "t.stl", m))
    assert r.n_vertices == m.n_vertices and r.n_faces == m.n_faces
    assert np.array_equal(r.vertices[r.faces], m.vertices[m.faces].astype(np.float32).astype(np.float64))
    assert analyze_mesh(r)["genus"] == 1
    # the same triangles as ascii STL
    lines = ["solid t"]
    for tri in m.vertices[m.faces].astype(np.float32):
        lines += ["facet normal 0 0 0", "outer loop"] + [f"vertex {x!r} {y!r} {z!r}" for x, y, z in tri.tolist()]
        lines += ["endloop", "endfacet"]
    (tmp_path / "a.stl").write_text("\n".join(lines + ["endsolid t"]))
    a = read_mesh(tmp_path / "a.stl")
    assert np.array_equal(a.vertices, r.vertices) and np.array_equal(a.faces, r.faces)


def test_real_bunny_reads_like_open3d(data_file):
    import open3d as o3d

    p = data_file("stanford_bunny/reference/bun_zipper_res2.ply")
    m = read_mesh(p)
    assert m.n_vertices == 8171 and m.n_faces == 16301
    o = o3d.io.read_triangle_mesh(str(p))
    assert np.array_equal(np.asarray(o.triangles), m.faces)
    assert np.allclose(np.asarray(o.vertices), m.vertices)


def test_crlf_ascii_ply_off_obj(tmp_path):
    ply = "ply\r\nformat ascii 1.0\r\nelement vertex 4\r\nproperty float x\r\nproperty float y\r\nproperty float z\r\n" \
          "element face 4\r\nproperty list uchar int vertex_indices\r\nend_header\r\n" \
          "0 0 0\r\n1 0 0\r\n0 1 0\r\n0 0 1\r\n3 0 2 1\r\n3 0 1 3\r\n3 0 3 2\r\n3 1 2 3\r\n"
    (tmp_path / "t.ply").write_bytes(ply.encode())
    off = "OFF\r\n# a comment\r\n4 4 6\r\n0 0 0\r\n1 0 0\r\n0 1 0\r\n0 0 1\r\n3 0 2 1\r\n3 0 1 3\r\n3 0 3 2\r\n3 1 2 3\r\n"
    (tmp_path / "t.off").write_bytes(off.encode())
    obj = "v 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nv 0 0 1\r\nf 1/1/1 3/3/3 2/2/2\r\nf 1 2 4\r\nf -4 -1 -2\r\nf 2 3 4\r\n"
    (tmp_path / "t.obj").write_bytes(obj.encode())
    want = FIXTURES["tetrahedron"]()
    for ext in ("ply", "off", "obj"):
        m = read_mesh(tmp_path / f"t.{ext}")
        assert np.array_equal(m.faces, want.faces), ext
        assert np.array_equal(m.vertices, want.vertices), ext


def _quad_cube_off():
    v = "\n".join(f"{x} {y} {z}" for x in (0, 1) for y in (0, 1) for z in (0, 1))
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    return f"OFF\n8 6 12\n{v}\n" + "\n".join("4 " + " ".join(map(str, q)) for q in quads) + "\n"


def test_quads_triangulated_or_refused(tmp_path):
    p = tmp_path / "c.off"
    p.write_text(_quad_cube_off())
    m = read_mesh(p)
    assert m.n_faces == 12
    d = analyze_mesh(m)
    assert d["watertight"] and d["genus"] == 0 and abs(d["signed_volume"]) == pytest.approx(1.0)
    with pytest.raises(InvalidInputError, match=r"c.off: face 0 has 4 corners; only triangles"):
        read_mesh(p, polygons="refuse")
    # a pentagon and a triangle as binary PLY (variable-length lists)
    hdr = b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty double x\nproperty double y\nproperty double z\n" \
          b"element face 2\nproperty list uchar int vertex_indices\nend_header\n"
    body = np.random.default_rng(0).normal(size=(5, 3)).astype("<f8").tobytes()
    body += bytes([5]) + np.arange(5, dtype="<i4").tobytes() + bytes([3]) + np.array([0, 2, 4], "<i4").tobytes()
    (tmp_path / "p.ply").write_bytes(hdr + body)
    m = read_mesh(tmp_path / "p.ply")
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 2, 4]]


def test_big_endian_ply_with_extra_properties(tmp_path):
    m = torus(5, 4)
    hdr = (f"ply\nformat binary_big_endian 1.0\nelement vertex {m.n_vertices}\nproperty float x\nproperty float y\n"
           f"property float z\nproperty uchar red\nelement face {m.n_faces}\nproperty list uchar uint vertex_index\n"
           "property float quality\nend_header\n").encode()
    vd = np.zeros(m.n_vertices, dtype=[("p", ">f4", (3,)), ("r", "u1")])
    vd["p"] = m.vertices
    fd = np.zeros(m.n_faces, dtype=[("n", "u1"), ("i", ">u4", (3,)), ("q", ">f4")])
    fd["n"], fd["i"] = 3, m.faces
    (tmp_path / "be.ply").write_bytes(hdr + vd.tobytes() + fd.tobytes())
    r = read_mesh(tmp_path / "be.ply")
    assert np.array_equal(r.faces, m.faces) and np.allclose(r.vertices, m.vertices, atol=1e-6)


def _ply_ascii(verts, faces):
    s = f"ply\nformat ascii 1.0\nelement vertex {len(verts)}\nproperty float x\nproperty float y\nproperty float z\n"
    s += f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    s += "".join(" ".join(map(str, v)) + "\n" for v in verts)
    return s + "".join(f"{len(f)} " + " ".join(map(str, f)) + "\n" for f in faces)


TRI = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]


@pytest.mark.parametrize(
    "name, content, error, match",
    [
        ("neg.ply", _ply_ascii(TRI, [[0, 1, -2]]), InvalidInputError, r"neg.ply: face 0 has vertex index -2"),
        ("big.ply", _ply_ascii(TRI, [[0, 1, 3]]), InvalidInputError, r"big.ply: face 0 has vertex index 3, expected"),
        ("nan.ply", _ply_ascii([[0, 0, 0], ["nan", 0, 0], [0, 1, 0]], [[0, 1, 2]]), InvalidInputError,
         r"nan.ply: vertex 1 is not finite"),
        ("short.ply", _ply_ascii(TRI, [[0, 1, 2]]).rsplit("\n", 2)[0], ReconIOError,
         r"short.ply: truncated: element 'face' declares 1 lines, found 0"),
        ("two.ply", _ply_ascii(TRI, [[0, 1]]), InvalidInputError, r"two.ply: face 0 has 2 corners"),
        ("nomagic.ply", "hello\n", ReconIOError, r"nomagic.ply: not a PLY file"),
        ("big.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", InvalidInputError, r"big.off: face 0 has vertex index 7"),
        ("short.off", "OFF\n3 2 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", ReconIOError, r"short.off: truncated"),
        ("zero.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", InvalidInputError, r"zero.obj: line 4: OBJ index 0"),
        ("rel.obj", "v 0 0 0\nf -1 -2 -3\n", InvalidInputError, r"rel.obj: line 2: OBJ index -2 refers before"),
        ("big.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", InvalidInputError, r"big.obj: face 0 has vertex index 3"),
        ("bad.stl", "not an stl", ReconIOError, r"bad.stl: not an STL file"),
        ("mesh.xyz", "", ReconIOError, r"mesh.xyz: unknown mesh format '.xyz'"),
    ],
)
def test_bad_files_are_named(tmp_path, name, content, error, match):
    p = tmp_path / name
    p.write_text(content)
    with pytest.raises(error, match=match):
        read_mesh(p)


def test_truncated_binary_ply_and_stl(tmp_path):
    m = torus(6, 5)
    p = write_mesh(tmp_path / "t.ply", m)
    (tmp_path / "cut.ply").write_bytes(p.read_bytes()[:-7])
    with pytest.raises(ReconIOError, match=r"cut.ply: truncated"):
        read_mesh(tmp_path / "cut.ply")
    s = write_mesh(tmp_path / "t.stl", m)
    (tmp_path / "cut.stl").write_bytes(s.read_bytes()[:-10])
    with pytest.raises(ReconIOError, match=r"cut.stl: not an STL file"):
        read_mesh(tmp_path / "cut.stl")


def test_missing_file_and_unknown_write_extension(tmp_path):
    with pytest.raises(ReconIOError, match=r"nothere.ply: cannot read mesh"):
        read_mesh(tmp_path / "nothere.ply")
    with pytest.raises(ReconIOError, match=r"out.vtk: unknown mesh format"):
        write_mesh(tmp_path / "out.vtk", torus(4, 3))
    assert not (tmp_path / "out.vtk").exists()


def test_failed_write_leaves_the_old_file(tmp_path):
    p = write_mesh(tmp_path / "m.ply", torus(4, 3))
    before = p.read_bytes()
    bad = Mesh(np.array([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    with pytest.raises(InvalidInputError, match="vertex 1 is not finite"):
        write_mesh(p, bad)
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["m.ply"]


def test_written_files_read_by_peers(tmp_path):
    import open3d as o3d
    import trimesh

    m = torus(10, 6)
    for ext in ("ply", "obj", "off", "stl"):
        p = write_mesh(tmp_path / f"m.{ext}", m)
        t = trimesh.load(p, process=False, force="mesh")
        assert len(t.faces) == m.n_faces, ext
        if ext != "stl":
            assert np.allclose(t.vertices, m.vertices), ext
        o = o3d.io.read_triangle_mesh(str(p))
        assert len(o.triangles) == m.n_faces, ext
