"""The main job on every real scan in ../shared/data: manifold, no phantom surface, self-check agrees."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from recon.config import PipelineConfig
from recon.io.points import read_points
from recon.pipeline import reconstruct

REAL = [
    "stanford_bunny/scans/bun3.conf",
    "stanford_bunny/scans/bun000.ply",
    "pcl/bun0.pcd",
    "pcl/milk.pcd",
    "pcl/table_scene_mug_stereo_textured.pcd",
    "las/autzen-thin.las",
]


@pytest.mark.parametrize("rel", REAL)
def test_real_scan_reconstructs_to_a_manifold_near_its_data(data_file, rel):
    path = data_file(rel)
    res = reconstruct(path, config=PipelineConfig().replace(grid={"resolution": 64}))
    t = res.report["topology"]
    assert res.mesh.n_faces > 0
    assert t["nonmanifold_edges"] == 0 and t["nonmanifold_vertices"] == 0 and t["oriented"]
    assert t["degenerate_faces"] == 0 or t["degenerate_faces"] < 1e-3 * res.mesh.n_faces
    # no phantom sheets: every vertex within the data-proximity band of an input point
    cloud = read_points(path)
    finite = np.isfinite(cloud.points).all(axis=1)
    d = cKDTree(cloud.points[finite]).query(res.mesh.vertices)[0]
    assert d.max() <= res.report["grid"]["band"] * (1 + 1e-6)
    # the self-check: scikit-image on the same grid draws the same surface
    v = res.report["validation"]
    # (Lewiner splits ambiguous cells its own way, and noisy scans have many: measured up to
    # 0.8% area and 0.4 voxel at this resolution; a mask mismatch showed as 12% and 4 voxels)
    assert v["area_rel_diff"] < 1.5e-2 and v["hausdorff_voxels"] < 0.75
    if not t["watertight"]:
        assert any("open" in n for n in res.report["notes"])


def test_organized_cloud_reports_its_nan_holes_as_dropped(data_file):
    path = data_file("pcl/table_scene_mug_stereo_textured.pcd")
    rep = reconstruct(path, config=PipelineConfig().replace(grid={"resolution": 32},
                                                            validation={"compare_skimage": False})).report
    # 640 x 480 organized capture with 209,280 valid points (data README)
    assert rep["input"]["points_read"] == 640 * 480
    assert rep["input"]["non_finite_on_read"] == 640 * 480 - 209_280
    assert rep["input"]["dropped"] >= rep["input"]["non_finite_on_read"]
    assert rep["input"]["points_used"] == rep["input"]["points_read"] - rep["input"]["dropped"]
