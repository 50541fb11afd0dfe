"""read_points round trips on files written here, bad input, and clean_points."""

from __future__ import annotations

import struct

import laspy
import numpy as np
import open3d as o3d
import pytest

from recon.errors import InvalidInputError, ReconIOError
from recon.io.points import PointCloud, clean_points, read_points

RNG = np.random.default_rng(0)
P = RNG.normal(size=(200, 3))
N = P / np.linalg.norm(P, axis=1, keepdims=True)
C8 = RNG.integers(0, 256, size=(200, 3)).astype(np.uint8)


def _ply_header(fmt, n, props, extra=""):
    lines = ["ply", f"format {fmt} 1.0", "comment test", f"element vertex {n}"]
    lines += [f"property {t} {name}" for name, t in props]
    return ("\n".join(lines) + "\n" + extra + "end_header\n").encode()


def write_ply(path, fmt="ascii", eol=b"\n", face_before=False, range_grid=True, double=False):
    ft = "double" if double else "float"
    props = [("x", ft), ("y", ft), ("z", ft), ("nx", "float"), ("ny", "float"), ("nz", "float"),
             ("red", "uchar"), ("green", "uchar"), ("blue", "uchar")]
    lines = ["ply", f"format {fmt} 1.0", "obj_info is_cyberware_data 1"]
    if face_before:
        lines += ["element face 2", "property list uchar int vertex_indices"]
    lines += [f"element vertex {len(P)}"] + [f"property {t} {nm}" for nm, t in props]
    if range_grid:
        lines += ["element range_grid 5", "property list uchar int vertex_indices"]
    lines += ["end_header"]
    head = eol.join(ln.encode() for ln in lines) + eol
    if fmt == "ascii":
        body = b""
        if face_before:
            body += b"3 0 1 2" + eol + b"4 0 1 2 3" + eol
        for p, n, c in zip(P, N, C8):
            body += (" ".join(repr(float(v)) for v in (*p, *n)) + " " + " ".join(str(int(v)) for v in c)).encode() + eol
        if range_grid:
            body += eol.join([b"1 0", b"0", b"2 3 4", b"0", b"1 7"]) + eol
    else:
        e = "<" if fmt == "binary_little_endian" else ">"
        body = b""
        if face_before:
            body += struct.pack(e + "B3i", 3, 0, 1, 2) + struct.pack(e + "B4i", 4, 0, 1, 2, 3)
        dt = np.dtype([(nm, e + {"float": "f4", "double": "f8", "uchar": "u1"}[t]) for nm, t in props])
        rec = np.empty(len(P), dt)
        for j, c in enumerate("xyz"):
            rec[c] = P[:, j]
            rec["n" + c] = N[:, j]
        for j, c in enumerate(("red", "green", "blue")):
            rec[c] = C8[:, j]
        body += rec.tobytes()
        if range_grid:
            body += struct.pack(e + "B", 0) * 5
    path.write_bytes(head + body)
    return path


@pytest.mark.parametrize("fmt,eol,face_before,double", [
    ("ascii", b"\n", False, False),
    ("ascii", b"\r\n", False, False),
    ("ascii", b"\r\n", True, True),
    ("binary_little_endian", b"\n", False, False),
    ("binary_big_endian", b"\n", False, True),
    ("binary_little_endian", b"\n", True, True),
])
def test_ply_round_trip(tmp_path, fmt, eol, face_before, double):
    cloud = read_points(write_ply(tmp_path / "a.PLY", fmt, eol, face_before, double=double))
    tol = 0 if (double or fmt == "ascii") else 1e-6
    np.testing.assert_allclose(cloud.points, P, atol=tol, rtol=tol)
    np.testing.assert_allclose(cloud.normals, N, atol=1e-6)
    np.testing.assert_allclose(cloud.colors, C8 / 255.0)
    assert cloud.points.dtype == np.float64 and cloud.n_points == 200
    assert cloud.info["format"] == "ply" and cloud.info["elements"]["vertex"] == 200


def _pcd(fields, sizes, types, n, data, viewpoint="0 0 0 1 0 0 0", width=None, height=1, counts=None):
    counts = counts or ["1"] * len(fields)
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\n"
            f"TYPE {' '.join(types)}\nCOUNT {' '.join(counts)}\nWIDTH {width or n}\nHEIGHT {height}\n"
            f"VIEWPOINT {viewpoint}\nPOINTS {n}\nDATA {data}\n")
    return head.encode()


def test_pcd_ascii_viewpoint_rgb_and_nan_holes(tmp_path):
    packed = (C8[:, 0].astype(np.uint32) << 16) | (C8[:, 1].astype(np.uint32) << 8) | C8[:, 2]
    pts = P.copy()
    pts[[3, 7]] = np.nan
    rows = "\n".join(" ".join([*(repr(float(v)) for v in p), str(int(c))]) for p, c in zip(pts, packed))
    f = tmp_path / "a.pcd"
    f.write_bytes(_pcd(["x", "y", "z", "rgb"], [4, 4, 4, 4], ["F", "F", "F", "U"], 200, "ascii",
                       viewpoint="1 2 3 1 0 0 0", width=20, height=10) + rows.encode() + b"\n")
    cloud = read_points(f)
    keep = np.ones(200, bool)
    keep[[3, 7]] = False
    assert cloud.n_points == 198 and cloud.info["non_finite_dropped"] == 2 and cloud.info["organized"]
    np.testing.assert_allclose(cloud.points, P[keep])
    np.testing.assert_allclose(cloud.colors, C8[keep] / 255.0)
    np.testing.assert_allclose(cloud.viewpoints, np.tile([1.0, 2.0, 3.0], (198, 1)))


@pytest.mark.parametrize("compressed", [False, True])
def test_pcd_binary_written_by_open3d(tmp_path, compressed):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    pc.normals = o3d.utility.Vector3dVector(N)
    pc.colors = o3d.utility.Vector3dVector(C8 / 255.0)
    f = tmp_path / "b.pcd"
    assert o3d.io.write_point_cloud(str(f), pc, compressed=compressed)
    assert (b"binary_compressed" in f.read_bytes()[:400]) == compressed
    cloud = read_points(f)
    np.testing.assert_allclose(cloud.points, P, atol=1e-6)
    np.testing.assert_allclose(cloud.normals, N, atol=1e-6)
    np.testing.assert_allclose(cloud.colors, C8 / 255.0, atol=1e-9)


def test_pcd_binary_organized_with_count(tmp_path):
    body = np.concatenate([P.astype("<f4"), np.full((200, 1), 7, "<f4")], axis=1)
    body[5] = np.nan
    f = tmp_path / "c.pcd"
    f.write_bytes(_pcd(["x", "y", "z", "_"], [4, 4, 4, 4], ["F", "F", "F", "F"], 200, "binary",
                       width=10, height=20) + body.tobytes())
    cloud = read_points(f)
    assert cloud.n_points == 199 and cloud.info["height"] == 20
    np.testing.assert_allclose(cloud.points, np.delete(P, 5, axis=0), atol=1e-6)


def test_text_formats(tmp_path):
    np.savetxt(tmp_path / "a.xyz", P)
    np.testing.assert_allclose(read_points(tmp_path / "a.xyz").points, P)
    np.savetxt(tmp_path / "a.xyzn", np.c_[P, N])
    np.testing.assert_allclose(read_points(tmp_path / "a.xyzn").normals, N)
    np.savetxt(tmp_path / "b.xyz", np.c_[P, N])  # 6 unit-length extra columns: normals
    assert read_points(tmp_path / "b.xyz").normals is not None
    np.savetxt(tmp_path / "c.txt", np.c_[P, C8], fmt="%.17g")  # 6 columns 0..255: colours
    c = read_points(tmp_path / "c.txt")
    assert c.normals is None
    np.testing.assert_allclose(c.colors, C8 / 255.0)
    with open(tmp_path / "d.pts", "w") as fh:
        fh.write(f"{len(P)}\n")
        np.savetxt(fh, np.c_[P, np.zeros(len(P)), C8], fmt="%.17g")
    c = read_points(tmp_path / "d.pts")
    np.testing.assert_allclose(c.points, P)
    np.testing.assert_allclose(c.colors, C8 / 255.0)
    (tmp_path / "e.csv").write_text("X,Y,Z,nx,ny,nz\n" + "\n".join(",".join(map(repr, r)) for r in np.c_[P, N].tolist()) + "\r\n")
    c = read_points(tmp_path / "e.csv")
    np.testing.assert_allclose(c.points, P)
    np.testing.assert_allclose(c.normals, N)


def test_las_numpy_and_meshes(tmp_path):
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = [0.01, 0.01, 0.01]
    header.offsets = [600000.0, 4000000.0, 100.0]
    las = laspy.LasData(header)
    big = P * 100 + [600000.0, 4000000.0, 100.0]
    las.x, las.y, las.z = big[:, 0], big[:, 1], big[:, 2]
    las.red, las.green, las.blue = (C8.astype(np.uint16) * 257).T
    las.write(tmp_path / "a.las")
    c = read_points(tmp_path / "a.las")
    np.testing.assert_allclose(c.points, big, atol=0.005 + 1e-9)
    np.testing.assert_allclose(c.colors, C8 / 255.0)
    assert c.info["scale"] == [0.01, 0.01, 0.01]
    las.write(tmp_path / "a.laz")  # LAZ through laspy's lazrs backend
    np.testing.assert_array_equal(read_points(tmp_path / "a.laz").points, c.points)

    np.save(tmp_path / "a.npy", np.c_[P, N])
    np.testing.assert_array_equal(read_points(tmp_path / "a.npy").normals, N)
    np.savez(tmp_path / "a.npz", points=P, colors=C8 / 255.0)
    np.testing.assert_array_equal(read_points(tmp_path / "a.npz").points, P)

    mesh = o3d.geometry.TriangleMesh.create_tetrahedron()
    mesh.compute_triangle_normals()
    v = np.asarray(mesh.vertices)
    for ext in ("obj", "off", "stl", "ply"):
        f = tmp_path / f"m.{ext}"
        assert o3d.io.write_triangle_mesh(str(f), mesh, write_ascii=ext != "stl")
        got = read_points(f).points
        # STL stores three corners per face: the same four points, repeated
        np.testing.assert_allclose(np.unique(got.round(6), axis=0), np.unique(v.round(6), axis=0), atol=1e-6)


def test_format_override_and_case(tmp_path):
    np.savetxt(tmp_path / "pts.dat", P)
    np.testing.assert_allclose(read_points(tmp_path / "pts.dat", format="xyz").points, P)
    np.savetxt(tmp_path / "UP.XYZ", P)
    assert read_points(tmp_path / "UP.XYZ").n_points == 200


def _truncated_ply(tmp_path):
    data = write_ply(tmp_path / "t.ply", "binary_little_endian", range_grid=False).read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-100])


def _header_only_ply(tmp_path):
    (tmp_path / "t.ply").write_bytes(_ply_header("ascii", 10, [("x", "float"), ("y", "float"), ("z", "float")]))


def _ply_no_vertex(tmp_path):
    (tmp_path / "t.ply").write_bytes(b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n3 0 1 2\n")


def _ply_wrong_columns(tmp_path):
    (tmp_path / "t.ply").write_bytes(_ply_header("ascii", 2, [("x", "float"), ("y", "float"), ("z", "float")]) + b"1 2 3\n4 5\n")


def _ply_bad_magic(tmp_path):
    (tmp_path / "t.ply").write_bytes(b"solid x\nend_header\n")


def _pcd_header_only(tmp_path):
    (tmp_path / "t.pcd").write_bytes(_pcd(["x", "y", "z"], [4, 4, 4], ["F", "F", "F"], 10, "binary"))


def _pcd_truncated(tmp_path):
    (tmp_path / "t.pcd").write_bytes(_pcd(["x", "y", "z"], [4, 4, 4], ["F", "F", "F"], 10, "binary") + b"\0" * 100)


def _pcd_field_count(tmp_path):
    (tmp_path / "t.pcd").write_bytes(_pcd(["x", "y", "z"], [4, 4], ["F", "F", "F"], 1, "ascii") + b"1 2 3\n")


def _pcd_ascii_columns(tmp_path):
    (tmp_path / "t.pcd").write_bytes(_pcd(["x", "y", "z"], [4, 4, 4], ["F", "F", "F"], 2, "ascii") + b"1 2 3\n1 2\n")


def _pcd_corrupt_lzf(tmp_path):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    o3d.io.write_point_cloud(str(tmp_path / "t.pcd"), pc, compressed=True)
    raw = bytearray((tmp_path / "t.pcd").read_bytes())
    start = raw.index(b"binary_compressed\n") + len("binary_compressed\n") + 8
    raw[start] = 0xFF  # a back reference before the start of the output
    (tmp_path / "t.pcd").write_bytes(bytes(raw))


def _pcd_lzf_truncated(tmp_path):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    o3d.io.write_point_cloud(str(tmp_path / "t.pcd"), pc, compressed=True)
    raw = (tmp_path / "t.pcd").read_bytes()
    (tmp_path / "t.pcd").write_bytes(raw[:-50])


def _pcd_all_nan(tmp_path):
    (tmp_path / "t.pcd").write_bytes(_pcd(["x", "y", "z"], [4, 4, 4], ["F", "F", "F"], 2, "ascii") + b"nan nan nan\nnan nan nan\n")


def _empty(name):
    def make(tmp_path):
        (tmp_path / name).write_bytes(b"")
    make.__name__ = f"_empty_{name}"
    return make


def _xyz_two_columns(tmp_path):
    (tmp_path / "t.xyz").write_text("1 2\n3 4\n")


def _xyz_ragged(tmp_path):
    (tmp_path / "t.xyz").write_text("1 2 3\n3 4 5\n6 7\n")


def _xyz_comment_only(tmp_path):
    (tmp_path / "t.xyz").write_text("# nothing\n\n")


def _npy_wrong_shape(tmp_path):
    np.save(tmp_path / "t.npy", np.zeros((5, 4)))


def _npz_no_points(tmp_path):
    np.savez(tmp_path / "t.npz", xyz=np.zeros((5, 3)))


def _las_garbage(tmp_path):
    (tmp_path / "t.las").write_bytes(b"LASF" + b"\0" * 50)


def _obj_no_vertices(tmp_path):
    (tmp_path / "t.obj").write_text("# nothing here\n")


def _conf_bad_line(tmp_path):
    (tmp_path / "t.conf").write_text("camera 0 0 0 0 0 0 1\nbmesh a.ply 0 0 0\n")


def _conf_missing_scan(tmp_path):
    (tmp_path / "t.conf").write_text("bmesh nowhere.ply 0 0 0 0 0 0 1\n")


def _nothing(tmp_path):
    pass


def _unknown_ext(tmp_path):
    (tmp_path / "t.foo").write_text("1 2 3\n")


BAD = [
    ("missing.ply", _nothing, ReconIOError, "missing.ply: no such file"),
    ("t.foo", _unknown_ext, ReconIOError, "unknown point-cloud extension '.foo'"),
    ("t.ply", _empty("t.ply"), InvalidInputError, "t.ply: empty file"),
    ("t.pcd", _empty("t.pcd"), InvalidInputError, "t.pcd: empty file"),
    ("t.xyz", _empty("t.xyz"), InvalidInputError, "t.xyz: empty file"),
    ("t.las", _empty("t.las"), InvalidInputError, "t.las: empty file"),
    ("t.ply", _header_only_ply, ReconIOError, "truncated: element 'vertex' declares 10 lines, found 0"),
    ("t.ply", _truncated_ply, ReconIOError, "truncated binary PLY body: element 'vertex': 200 records of 27 bytes need bytes"),
    ("t.ply", _ply_no_vertex, InvalidInputError, "PLY has no 'vertex' element"),
    ("t.ply", _ply_wrong_columns, InvalidInputError, "line 10: expected 3 vertex values, got 2"),
    ("t.ply", _ply_bad_magic, InvalidInputError, "not a PLY file"),
    ("t.pcd", _pcd_header_only, ReconIOError, "truncated binary PCD body: 10 points x 12 bytes"),
    ("t.pcd", _pcd_truncated, ReconIOError, "truncated binary PCD body"),
    ("t.pcd", _pcd_field_count, InvalidInputError, "3 FIELDS but 2 SIZE"),
    ("t.pcd", _pcd_ascii_columns, InvalidInputError, "line 13: expected 3 values"),
    ("t.pcd", _pcd_corrupt_lzf, ReconIOError, "corrupt binary_compressed PCD: LZF stream from byte"),
    ("t.pcd", _pcd_lzf_truncated, ReconIOError, "truncated binary_compressed PCD"),
    ("t.pcd", _pcd_all_nan, InvalidInputError, "all 2 points are NaN or infinite"),
    ("t.xyz", _xyz_two_columns, InvalidInputError, "expected at least 3 columns"),
    ("t.xyz", _xyz_ragged, InvalidInputError, "line 3: expected 3 columns, got 2"),
    ("t.xyz", _xyz_comment_only, InvalidInputError, "empty file \\(no data lines\\)"),
    ("t.npy", _npy_wrong_shape, InvalidInputError, "must be \\(N, 3\\), \\(N, 6\\) or \\(N, 9\\), got \\(5, 4\\)"),
    ("t.npz", _npz_no_points, InvalidInputError, "NPZ needs a 'points' array"),
    ("t.las", _las_garbage, ReconIOError, "t.las: cannot read LAS/LAZ"),
    ("t.obj", _obj_no_vertices, InvalidInputError, "t.obj: no vertices read"),
    ("t.conf", _conf_bad_line, InvalidInputError, "line 2: expected 'bmesh FILE tx ty tz qx qy qz qw'"),
    ("t.conf", _conf_missing_scan, ReconIOError, "nowhere.ply: no such file"),
]


@pytest.mark.parametrize("name,make,exc,match", BAD, ids=[b[1].__name__.strip("_") for b in BAD])
def test_bad_input(tmp_path, name, make, exc, match):
    make(tmp_path)
    with pytest.raises(exc, match=match):
        read_points(tmp_path / name)


def test_unknown_format_argument(tmp_path):
    np.savetxt(tmp_path / "a.xyz", P)
    with pytest.raises(ReconIOError, match="unknown format 'rcp'"):
        read_points(tmp_path / "a.xyz", format="rcp")


def _cloud(points, **kw):
    return PointCloud(points=np.asarray(points, dtype=np.float64), **kw)


def test_clean_drops_non_finite_and_merges_duplicates_keeping_first():
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 0], [np.nan, 0, 0], [1, 0, 0], [2, np.inf, 0], [3, 3, 3.0]])
    col = np.arange(21, dtype=float).reshape(7, 3) / 21
    out, info = clean_points(_cloud(p, colors=col, scan_index=np.arange(7, dtype=np.int32)))
    assert info["non_finite"] == 2 and info["duplicates"] == 2 and info["n_points"] == 3
    np.testing.assert_array_equal(out.points, p[[0, 1, 6]])
    np.testing.assert_array_equal(out.colors, col[[0, 1, 6]])
    np.testing.assert_array_equal(out.scan_index, [0, 1, 6])


@pytest.mark.parametrize("n", [1, 2, 50, 20_000])
def test_duplicate_merge_keeps_what_a_sort_of_the_rows_keeps(n):
    # reference: numpy's row-wise unique (the first index of each set of equal rows, in order);
    # heavy duplication on a coarse lattice, and -0.0 beside 0.0 (equal values, other bits)
    rng = np.random.default_rng(n)
    p = rng.integers(-2, 3, (n, 3)).astype(np.float64) * 0.25
    p[rng.random(n) < 0.3] *= -1.0  # makes -0.0 out of some zeros
    if n >= 2:
        p[0], p[1] = [0.0, -0.0, 1.0], [-0.0, 0.0, 1.0]
    out, info = clean_points(_cloud(p, scan_index=np.arange(n, dtype=np.int32)), far_outlier_factor=None)
    _, first = np.unique(p, axis=0, return_index=True)
    first.sort()
    assert info["duplicates"] == n - len(first)
    np.testing.assert_array_equal(out.scan_index, first)
    np.testing.assert_array_equal(out.points, p[first])


def test_clean_voxel_centroids_match_a_direct_computation():
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 1, (5000, 3))
    nrm = rng.normal(size=(5000, 3))
    out, info = clean_points(_cloud(p, normals=nrm), voxel_size=0.25)
    keys = np.floor(p / 0.25).astype(int)
    expect = {}
    for key, q in zip(map(tuple, keys), p):
        expect.setdefault(key, []).append(q)
    assert out.n_points == len(expect) == 64 and info["voxel_merged"] == 5000 - 64
    got = {tuple(np.floor(c / 0.25).astype(int)): c for c in out.points}
    for key, qs in expect.items():
        np.testing.assert_allclose(got[key], np.mean(qs, axis=0), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(out.normals, axis=1), 1.0)


def test_clean_statistical_outliers():
    rng = np.random.default_rng(4)
    p = rng.normal(size=(3000, 3)) * 0.1
    far = rng.normal(size=(10, 3)) * 0.1 + 5.0 * rng.choice([-1, 1], size=(10, 3))
    out, info = clean_points(_cloud(np.concatenate([p, far])), outlier_k=8, outlier_std_ratio=3.0)
    assert info["outliers"] >= 10
    assert not np.any(np.abs(out.points) > 2.0)
    assert out.n_points > 2950


def test_clean_bad_arguments():
    with pytest.raises(InvalidInputError, match="all 2 points"):
        clean_points(_cloud(np.full((2, 3), np.nan)))
    with pytest.raises(InvalidInputError, match="voxel_size must be a positive"):
        clean_points(_cloud(P), voxel_size=0.0)
    with pytest.raises(InvalidInputError, match="outlier_k must be in"):
        clean_points(_cloud(P), outlier_k=500)
