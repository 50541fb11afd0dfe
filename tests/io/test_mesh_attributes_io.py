"""Vertex attributes in the mesh files: recon's writers and readers, Open3D, trimesh and pyvista reading
them back, float32 positions, determinism, and coloured inputs of every kind giving a coloured mesh."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial import cKDTree

from recon import synthetic
from recon.config import PipelineConfig
from recon.io.mesh import read_mesh_and_attributes, unwritable_attributes, write_mesh
from recon.io.points import PointCloud, read_points
from recon.mesh.mesh import Mesh
from recon.pipeline import reconstruct
from tests.conftest import ROOT
from tests.mesh_fixtures import FIXTURES

FAST = PipelineConfig().replace(grid={"resolution": 40}, validation={"compare_skimage": False, "topology": False})


def _attributed(seed=0) -> Mesh:
    m = FIXTURES["torus"]()
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(m.n_vertices, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    colors = rng.integers(0, 256, size=(m.n_vertices, 3)) / 255.0  # 8-bit steps: stored exactly
    return Mesh(m.vertices, m.faces, {
        "colors": colors, "normals": n.astype(np.float32),
        "sample_distance": rng.random(m.n_vertices).astype(np.float32),
        "sample_density": rng.random(m.n_vertices),  # float64 -> double
        "observed": (rng.random(m.n_vertices) > 0.3).astype(np.uint8),
        "scan": rng.integers(-5, 5, m.n_vertices).astype(np.int32),
    })


@pytest.mark.parametrize("ext,binary", [("ply", True), ("ply", False), ("obj", True), ("off", True)])
def test_attributes_round_trip(tmp_path, ext, binary):
    m = _attributed()
    p = write_mesh(tmp_path / f"m.{ext}", m, binary=binary, precision="float32")
    got, attrs = read_mesh_and_attributes(p)
    # 9 significant digits name the float32 exactly
    np.testing.assert_array_equal(got.vertices.astype(np.float32), m.vertices.astype(np.float32))
    np.testing.assert_array_equal(got.faces, m.faces)
    np.testing.assert_allclose(attrs["colors"], m.vertex_attributes["colors"], atol=1e-6)
    np.testing.assert_allclose(attrs["normals"], m.vertex_attributes["normals"], atol=1e-7)
    if ext == "ply":
        for name in ("sample_distance", "sample_density", "observed", "scan"):
            assert attrs[name].dtype == m.vertex_attributes[name].dtype
            np.testing.assert_array_equal(attrs[name], m.vertex_attributes[name])
        assert unwritable_attributes(p, m) == []
    else:
        assert unwritable_attributes(p, m) == ["sample_distance", "sample_density", "observed", "scan"]


def test_ply_header_lists_the_properties_in_order(tmp_path):
    p = write_mesh(tmp_path / "m.ply", _attributed(), precision="float32")
    head = p.read_bytes().split(b"end_header")[0].decode()
    props = [ln.split()[1:] for ln in head.splitlines() if ln.startswith("property") and "list" not in ln]
    assert props == [["float", "x"], ["float", "y"], ["float", "z"], ["float", "nx"], ["float", "ny"],
                     ["float", "nz"], ["uchar", "red"], ["uchar", "green"], ["uchar", "blue"],
                     ["float", "sample_distance"], ["double", "sample_density"], ["uchar", "observed"],
                     ["int", "scan"]]
    p64 = write_mesh(tmp_path / "d.ply", _attributed(), precision="float64")
    assert b"property double x" in p64.read_bytes()[:400]


def test_text_formats_say_what_they_carry(tmp_path):
    m = _attributed()
    obj = write_mesh(tmp_path / "m.obj", m).read_text().splitlines()
    assert obj[1].startswith("v ") and len(obj[1].split()) == 7
    assert any(ln.startswith("vn ") for ln in obj)
    assert next(ln for ln in obj if ln.startswith("f ")).count("//") == 3
    assert write_mesh(tmp_path / "m.off", m).read_text().startswith("CNOFF\n")
    colours_only = Mesh(m.vertices, m.faces, {"colors": m.vertex_attributes["colors"]})
    assert write_mesh(tmp_path / "c.off", colours_only).read_text().startswith("COFF\n")
    assert "vn" not in write_mesh(tmp_path / "c.obj", colours_only).read_text()
    stl = tmp_path / "m.stl"
    write_mesh(stl, m)
    assert unwritable_attributes(stl, m) == list(m.vertex_attributes)


def _match(ours: np.ndarray, theirs: np.ndarray) -> np.ndarray:
    """Index into ``theirs`` of each of ``ours`` (readers may reorder vertices)."""
    d, i = cKDTree(theirs).query(ours)
    assert d.max() < 1e-6
    return i


def test_open3d_reads_colours_and_normals(tmp_path):
    o3d = pytest.importorskip("open3d")
    m = _attributed()
    for ext in ("ply", "obj", "off"):
        p = write_mesh(tmp_path / f"m.{ext}", m, precision="float32")
        got = o3d.io.read_triangle_mesh(str(p))
        assert got.has_vertex_colors() and got.has_vertex_normals(), ext
        i = _match(m.vertices, np.asarray(got.vertices))
        np.testing.assert_allclose(np.asarray(got.vertex_colors)[i], m.vertex_attributes["colors"], atol=1e-6)
        np.testing.assert_allclose(np.asarray(got.vertex_normals)[i], m.vertex_attributes["normals"], atol=1e-6)


def test_trimesh_reads_colours_normals_and_qualities(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    m = _attributed()
    p = write_mesh(tmp_path / "m.ply", m, precision="float32")
    got = trimesh.load(p, process=False)
    np.testing.assert_allclose(got.vertices, m.vertices, atol=1e-6)
    np.testing.assert_array_equal(got.visual.vertex_colors[:, :3], np.rint(m.vertex_attributes["colors"] * 255))
    np.testing.assert_allclose(got.vertex_normals, m.vertex_attributes["normals"], atol=1e-6)
    raw = got.metadata["_ply_raw"]["vertex"]["data"]
    for name in ("sample_distance", "sample_density", "observed", "scan"):
        np.testing.assert_array_equal(raw[name].ravel(), m.vertex_attributes[name])
    obj = trimesh.load(write_mesh(tmp_path / "m.obj", m), process=False)
    i = _match(m.vertices, obj.vertices)
    np.testing.assert_allclose(obj.visual.vertex_colors[i, :3], np.rint(m.vertex_attributes["colors"] * 255), atol=1)


def test_pyvista_reads_colours_normals_and_qualities(tmp_path):
    pv = pytest.importorskip("pyvista")
    meshio = pytest.importorskip("meshio")
    m = _attributed()
    p = write_mesh(tmp_path / "m.ply", m, precision="float32")
    got = pv.read(p)  # VTK's PLY reader: colours and normals
    i = _match(m.vertices, np.asarray(got.points))
    np.testing.assert_array_equal(got.point_data["RGB"][i], np.rint(m.vertex_attributes["colors"] * 255))
    np.testing.assert_allclose(got.point_data["Normals"][i], m.vertex_attributes["normals"], atol=1e-6)
    # VTK's PLY reader keeps only the standard properties; through meshio pyvista gets every one
    full = pv.from_meshio(meshio.read(p))
    for name in ("sample_distance", "sample_density", "observed", "scan"):
        np.testing.assert_array_equal(np.asarray(full.point_data[name]), m.vertex_attributes[name])


def _bunny_mesh(data_file):
    from recon.io.mesh import read_mesh

    return read_mesh(data_file("stanford_bunny/reference/bun_zipper_res2.ply"))


def _ply_body(path) -> int:
    data = path.read_bytes()
    return len(data) - (data.index(b"end_header\n") + len(b"end_header\n"))


def test_float32_positions_halve_the_vertex_bytes(tmp_path, data_file):
    """The bunny mesh: float32 positions take 12 bytes a vertex against float64's 24, and its faces
    (8,171 vertices: uint16 indices) 7 bytes each: the file is (12 V + 7 F) / (24 V + 13 F) of the
    float64 file with int indices that recon wrote before, at most 0.6x."""
    m = _bunny_mesh(data_file)
    f64 = write_mesh(tmp_path / "d.ply", m, precision="float64")
    f32 = write_mesh(tmp_path / "f.ply", m, precision="float32")
    V, F = m.n_vertices, m.n_faces
    assert f64.stat().st_size - f32.stat().st_size == 12 * V + 3  # and "double" -> "float" in the three property lines
    assert _ply_body(f32) == 12 * V + 7 * F and _ply_body(f64) == 24 * V + 7 * F
    before = (f64.stat().st_size - _ply_body(f64) - len("uint16") + len("int")) + 24 * V + 13 * F
    ratio = f32.stat().st_size / before
    assert abs(ratio - (12 * V + 7 * F) / (24 * V + 13 * F)) < 1e-3 and ratio < 0.6


def test_regression_ply_face_index_wider_than_needed(tmp_path):
    """Binary PLY faces take uint16 indices up to 65,536 vertices (every reader the tests use reads
    them: the other tests here write such files), int above; ascii keeps int."""
    import trimesh

    from recon.io.mesh import read_mesh

    small = trimesh.creation.icosphere(subdivisions=3)
    big = trimesh.creation.icosphere(subdivisions=7)  # 163,842 vertices
    for mesh, index, size in ((small, "uint16", 7), (big, "int", 13)):
        m = Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces))
        p = write_mesh(tmp_path / f"{index}.ply", m, precision="float32")
        assert f"property list uchar {index} vertex_indices\n".encode() in p.read_bytes()[:400]
        assert _ply_body(p) == 12 * m.n_vertices + size * m.n_faces
        got = read_mesh(p)
        np.testing.assert_array_equal(got.faces, m.faces)
    a = write_mesh(tmp_path / "a.ply", Mesh(np.asarray(small.vertices), np.asarray(small.faces)), binary=False)
    assert b"property list uchar int vertex_indices" in a.read_bytes()[:400]


def test_regression_reconstruct_output_is_deterministic(tmp_path):
    p, n = synthetic.sample_surface(synthetic.Sphere(), 6000, seed=7)
    cloud = PointCloud(points=p, normals=n, colors=np.where(p[:, :1] > 0, [1.0, 0.5, 0.0], [0.0, 0.5, 1.0]))
    a = reconstruct(cloud, tmp_path / "a.ply", config=FAST)
    b = reconstruct(cloud, tmp_path / "b.ply", config=FAST)
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()
    assert a.report["mesh"]["attributes"] == b.report["mesh"]["attributes"]


def test_stl_output_notes_what_it_cannot_hold(tmp_path):
    p, n = synthetic.sample_surface(synthetic.Sphere(), 6000, seed=8)
    res = reconstruct(PointCloud(points=p, normals=n, colors=np.ones((6000, 3))), tmp_path / "m.stl", config=FAST)
    notes = [x for x in res.report["notes"] if "not written" in x]
    assert notes == ["colors, normals, sample_distance, sample_density not written: STL cannot hold vertex "
                     "attributes; write .ply to keep them"]
    res = reconstruct(PointCloud(points=p, normals=n), tmp_path / "m.obj", config=FAST)
    assert [x for x in res.report["notes"] if "not written" in x] == [
        "sample_distance, sample_density not written: OBJ cannot hold per-vertex scalars; write .ply to keep them"]
    res = reconstruct(PointCloud(points=p, normals=n), tmp_path / "m.ply", config=FAST)
    assert not [x for x in res.report["notes"] if "not written" in x]


# --------------------------------------------------------------------------- coloured inputs


def _coloured_sphere(n=6000, seed=9):
    p, nrm = synthetic.sample_surface(synthetic.Sphere(), n, seed=seed)
    c8 = np.where(p[:, 2:3] > 0, [230, 20, 10], [10, 40, 220]).astype(np.uint8)
    return p, nrm, c8


def _check_coloured(mesh, c8, points):
    c = mesh.vertex_attributes["colors"]
    away = np.abs(mesh.vertices[:, 2]) > 0.3
    want = c8[cKDTree(points).query(mesh.vertices[away])[1]] / 255.0
    assert np.abs(c[away] - want).max() <= 1.0 / 255.0


def _write_ply(path, p, c8, color_type="uchar"):
    cols = c8 if color_type == "uchar" else c8 / 255.0
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")] +
                  [(k, "u1" if color_type == "uchar" else "<f4") for k in ("red", "green", "blue")])
    rec = np.empty(len(p), dt)
    for j, k in enumerate("xyz"):
        rec[k] = p[:, j]
    for j, k in enumerate(("red", "green", "blue")):
        rec[k] = cols[:, j]
    head = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(p)}\n" + "".join(
        f"property {'float' if k in 'xyz' else color_type} {k}\n" for k in dt.names) + "end_header\n"
    path.write_bytes(head.encode() + rec.tobytes())


def _write_pcd(path, p, c8):
    packed = ((c8[:, 0].astype(np.uint32) << 16) | (c8[:, 1].astype(np.uint32) << 8) | c8[:, 2]).view(np.float32)
    rec = np.empty(len(p), np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")]))
    rec["x"], rec["y"], rec["z"], rec["rgb"] = p[:, 0], p[:, 1], p[:, 2], packed
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
            f"WIDTH {len(p)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(p)}\nDATA binary\n")
    path.write_bytes(head.encode() + rec.tobytes())


def _write_las(path, p, c8):
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = [1e-5, 1e-5, 1e-5]
    las = laspy.LasData(header)
    las.x, las.y, las.z = p[:, 0], p[:, 1], p[:, 2]
    las.red, las.green, las.blue = (c8.astype(np.uint16) * 257).T  # 16-bit channels
    las.write(path)


def _write_xyzrgb(path, p, c8):
    np.savetxt(path, np.column_stack([p, c8]), fmt=["%.8f"] * 3 + ["%d"] * 3)


@pytest.mark.parametrize("name,write", [("a.ply", _write_ply), ("b.ply", lambda f, p, c: _write_ply(f, p, c, "float")),
                                        ("c.pcd", _write_pcd), ("d.las", _write_las), ("e.xyz", _write_xyzrgb)])
def test_coloured_inputs_give_coloured_meshes(tmp_path, name, write):
    p, _, c8 = _coloured_sphere()
    f = tmp_path / name
    write(f, p, c8)
    cloud = read_points(f)
    np.testing.assert_allclose(cloud.colors, c8 / 255.0, atol=1e-6)
    res = reconstruct(f, tmp_path / "out.ply", config=FAST)
    _check_coloured(res.mesh, c8, cloud.points)
    _, attrs = read_mesh_and_attributes(tmp_path / "out.ply")
    np.testing.assert_allclose(attrs["colors"], np.rint(res.mesh.vertex_attributes["colors"] * 255) / 255, atol=1e-9)


def test_regression_float_ply_colours_in_0_255_are_scaled(tmp_path):
    p, _, c8 = _coloured_sphere(500)
    _write_ply(tmp_path / "f.ply", p, c8, "float")  # float channels in 0..1 (the writer divides by 255)
    np.testing.assert_allclose(read_points(tmp_path / "f.ply").colors, c8 / 255.0, atol=1e-6)
    rec_path = tmp_path / "g.ply"
    _write_ply(rec_path, p, c8.astype(np.float64) * 255.0, "float")  # float channels in 0..255
    np.testing.assert_allclose(read_points(rec_path).colors, c8 / 255.0, atol=1e-6)


def test_voxel_merging_averages_the_colours():
    from recon.io.points import clean_points

    pts = np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [1.5, 0.1, 0.1], [0.3, 0.1, 0.2]])
    col = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0, 0, 1.0]])
    out, info = clean_points(PointCloud(points=pts, colors=col), voxel_size=1.0, far_outlier_factor=None)
    assert info["voxel_merged"] == 2
    np.testing.assert_allclose(out.colors, [[1 / 3, 1 / 3, 1 / 3], [0, 0, 1.0]])
    dup = np.concatenate([pts, pts[:1]])
    out, info = clean_points(PointCloud(points=dup, colors=np.concatenate([col, [[0.5, 0.5, 0.5]]])))
    assert info["duplicates"] == 1
    np.testing.assert_allclose(out.colors, col)  # the first of the duplicates kept, with its colour


def test_cli_precision_option(tmp_path):
    p, n, c8 = _coloured_sphere(4000)
    _write_ply(tmp_path / "in.ply", p, c8)
    out = tmp_path / "out.ply"
    cmd = [sys.executable, "-m", "cli.main", "reconstruct", str(tmp_path / "in.ply"), "-o", str(out),
           "--resolution", "32", "--precision", "float64", "--json"]
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)
    assert report["config"]["output"]["precision"] == "float64"
    assert b"property double x" in out.read_bytes()[:300]
    bad = subprocess.run(cmd[:-3] + ["--precision", "half"], cwd=ROOT, capture_output=True, text=True,
                         timeout=300, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert bad.returncode == 2 and "precision" in bad.stderr


def test_regression_ascii_ply_attribute_out_of_its_type_is_left_out(tmp_path):
    p = tmp_path / "q.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                 "property uchar q\nproperty int s\nelement face 1\nproperty list uchar int vertex_indices\n"
                 "end_header\n0 0 0 300 1\n1 0 0 2 2\n0 1 0 3 3\n3 0 1 2\n")
    mesh, attrs = read_mesh_and_attributes(p)  # 300 is no uchar: that property is not returned, wrapped
    assert mesh.n_faces == 1 and "q" not in attrs
    np.testing.assert_array_equal(attrs["s"], [1, 2, 3])


def test_regression_float32_would_round_georeferenced_positions(tmp_path):
    """A mesh far from the origin (UTM-like coordinates) is written in float64 whatever output.precision
    asks, with a note, where float32 would round its positions by more than a thousandth of a voxel."""
    p, n = synthetic.sample_surface(synthetic.Sphere(), 6000, seed=10)
    far = p + [500000.0, 5000000.0, 100.0]
    res = reconstruct(PointCloud(points=far, normals=n), tmp_path / "utm.ply", config=FAST)
    assert b"property double x" in (tmp_path / "utm.ply").read_bytes()[:300]
    assert any(x.startswith("positions written as float64") for x in res.report["notes"])
    res = reconstruct(PointCloud(points=p, normals=n), tmp_path / "near.ply", config=FAST)
    assert b"property float x" in (tmp_path / "near.ply").read_bytes()[:300]
    assert not any(x.startswith("positions written as float64") for x in res.report["notes"])


def test_regression_float32_rounding_collapses_faces(tmp_path):
    """Two corners of a face closer than float32's step (marching cubes' vertices beside a grid point
    whose value is nearly 0) rounded to one point: the written mesh had zero-area faces its report
    did not, and ``recon check`` called the file not watertight.  The writer now rounds such a
    corner the other way (one step), and every face keeps an area."""
    from recon.io.mesh import _zero_area_faces, float32_positions, read_mesh

    # corner 2 rounds by more than the merged pair: the merged corners are the ones to move
    v = np.array([[1.0, 0.0, 0.0], [1.0 + 1e-9, 0.0, 0.0], [0.0, 1.0 + 5e-8, 0.0], [1.0 - 2e-9, 0.0, 0.0], [0.0, 0.0, 1.0]])
    f = np.array([[0, 1, 2], [0, 3, 4], [1, 2, 4]])
    assert not _zero_area_faces(v, f).any()
    assert _zero_area_faces(v.astype(np.float32), f)[:2].all()  # plain rounding collapses both
    v32 = float32_positions(v, f)
    assert v32.dtype == np.float32 and not _zero_area_faces(v32, f).any()
    assert np.abs(v32 - v).max() <= np.spacing(np.float32(1.0))  # within one float32 step
    p = write_mesh(tmp_path / "m.ply", Mesh(v, f), precision="float32")
    assert not _zero_area_faces(read_mesh(p).vertices, f).any()
