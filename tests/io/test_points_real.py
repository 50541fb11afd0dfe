"""read_points on the real scans in ../shared/data, checked against Open3D, laspy and the reference mesh."""

from __future__ import annotations

import laspy
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from recon.io.points import read_points


def _o3d_points(path):
    pc = o3d.io.read_point_cloud(str(path), remove_nan_points=True, remove_infinite_points=True)
    return pc, np.asarray(pc.points)


def test_milk_binary_compressed(data_file):
    f = data_file("pcl/milk.pcd")
    cloud = read_points(f)
    _, ref = _o3d_points(f)
    assert cloud.n_points == 13704 and cloud.info["encoding"] == "binary_compressed"
    np.testing.assert_allclose(cloud.points, ref, atol=1e-6)
    np.testing.assert_array_equal(cloud.viewpoints[0], [0.0, 0.0, 0.0])


def test_table_scene_organized_nan_holes_rgba(data_file):
    f = data_file("pcl/table_scene_mug_stereo_textured.pcd")
    cloud = read_points(f)
    pc, ref = _o3d_points(f)
    assert cloud.info["organized"] and (cloud.info["width"], cloud.info["height"]) == (640, 480)
    assert cloud.n_points == 209_280 and cloud.info["non_finite_dropped"] == 307_200 - 209_280
    np.testing.assert_allclose(cloud.points, ref, atol=1e-6)
    np.testing.assert_allclose(cloud.colors, np.asarray(pc.colors), atol=1e-6)
    assert cloud.colors.std() > 0.05  # real texture, not a constant


def test_bun0_ascii_normals(data_file):
    f = data_file("pcl/bun0.pcd")
    cloud = read_points(f)
    pc, ref = _o3d_points(f)
    assert cloud.n_points == 397
    np.testing.assert_allclose(cloud.points, ref, atol=1e-7)
    np.testing.assert_allclose(cloud.normals, np.asarray(pc.normals), atol=1e-7)


def test_bunny_scan_crlf_with_range_grid(data_file):
    f = data_file("stanford_bunny/scans/bun000.ply")
    cloud = read_points(f)
    _, ref = _o3d_points(f)
    assert cloud.n_points == 40256 and cloud.info["elements"]["range_grid"] == 204800
    np.testing.assert_allclose(cloud.points, ref, atol=1e-7)


def test_las_autzen_feet(data_file):
    f = data_file("las/autzen-thin.las")
    cloud = read_points(f)
    las = laspy.read(f)
    assert cloud.n_points == 10653
    np.testing.assert_array_equal(cloud.points, np.c_[las.x, las.y, las.z])
    assert cloud.points[:, 0].min() > 6e5  # state-plane feet, kept as the header scales them
    assert "units" in cloud.info and cloud.colors is not None


def test_conf_aligns_scans_onto_reference(data_file):
    cloud = read_points(data_file("stanford_bunny/scans/bun3.conf"))
    assert cloud.info["scan_points"] == [40256, 40097, 30379]
    assert cloud.n_points == sum(cloud.info["scan_points"])
    assert cloud.scan_index.dtype == np.int32 and set(np.unique(cloud.scan_index)) == {0, 1, 2}
    np.testing.assert_allclose(np.linalg.norm(cloud.view_directions, axis=1), 1.0)
    # bun000 is the identity pose: viewed from +z; bun090 is turned ~90 degrees about y
    np.testing.assert_allclose(cloud.view_directions[cloud.scan_index == 0][0], [0, 0, 1])
    assert abs(cloud.view_directions[cloud.scan_index == 2][0][2]) < 0.01

    mesh = o3d.io.read_triangle_mesh(str(data_file("stanford_bunny/reference/bun_zipper_res2.ply")))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    dist = scene.compute_distance(o3d.core.Tensor(cloud.points.astype(np.float32))).numpy()
    for s in range(3):
        d = dist[cloud.scan_index == s]
        assert np.median(d) < 0.0003 and np.quantile(d, 0.99) < 0.002, (s, np.median(d))
    # the scans overlap each other closely where they overlap at all
    trees = [cKDTree(cloud.points[cloud.scan_index == s]) for s in range(3)]
    for a, b in [(0, 1), (1, 2), (0, 2)]:
        d, _ = trees[a].query(cloud.points[cloud.scan_index == b])
        near = d[d < 0.003]
        assert len(near) > 5000 and np.median(near) < 0.0006, (a, b, np.median(near))


def test_conf_scan_points_are_the_rotated_scan_files(data_file):
    cloud = read_points(data_file("stanford_bunny/scans/bun3.conf"))
    raw = read_points(data_file("stanford_bunny/scans/bun045.ply")).points
    got = cloud.points[cloud.scan_index == 1]
    # a rigid motion: pairwise distances are preserved
    i, j = np.arange(0, len(raw), 97), np.arange(5, len(raw), 97)[: len(np.arange(0, len(raw), 97))]
    i = i[: len(j)]
    np.testing.assert_allclose(np.linalg.norm(got[i] - got[j], axis=1), np.linalg.norm(raw[i] - raw[j], axis=1), atol=1e-12)
