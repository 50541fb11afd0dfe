"""The main job end to end: points in, a checked mesh and its report out."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from recon.config import PipelineConfig
from recon.io.points import PointCloud
from recon.pipeline import reconstruct, report_path_for

FAST = {"grid": {"resolution": 40}}


def sphere_cloud(n=6000, radius=1.0, center=(0.2, -0.1, 0.3), cap=None, seed=0):
    """Fibonacci-sphere samples with exact outward normals; ``cap`` removes points with z > cap (a hole)."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i
    normals = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
    rng = np.random.default_rng(seed)
    normals = normals[rng.permutation(n)]
    if cap is not None:
        normals = normals[normals[:, 2] <= cap]
    points = np.asarray(center) + radius * normals
    return PointCloud(points=points, normals=normals, source="<sphere>")


def config(**sections):
    return PipelineConfig().replace(**{**FAST, **sections})


def test_sphere_closes_with_the_right_topology(tmp_path):
    out = tmp_path / "sphere.ply"
    res = reconstruct(sphere_cloud(), out, config=config())
    t = res.report["topology"]
    assert t["watertight"] and t["boundary_edges"] == 0 and t["nonmanifold_edges"] == 0
    assert t["components"] == 1 and t["euler"] == 2 and t["genus"] == 0
    # vertices lie on the sphere to a small fraction of a voxel
    h = res.report["grid"]["voxel_size"]
    r = np.linalg.norm(res.mesh.vertices - np.array([0.2, -0.1, 0.3]), axis=1)
    assert np.abs(r - 1.0).max() < 0.25 * h
    # the scikit-image cross-check ran and agrees
    v = res.report["validation"]
    assert v["hausdorff_voxels"] < 0.01 and v["area_rel_diff"] < 1e-3
    # the mesh and the report are on disk, the report says where
    from recon.io.mesh import read_mesh

    back = read_mesh(out)
    np.testing.assert_allclose(back.vertices, res.mesh.vertices, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(back.faces, res.mesh.faces)
    on_disk = json.loads(report_path_for(out).read_text())
    assert on_disk["mesh"]["path"] == str(out) and on_disk["mesh"]["faces"] == res.mesh.n_faces


REPORT_KEYS = {"input", "normals", "grid", "timings", "mesh", "topology", "validation", "peak_memory_mb"}


def test_report_has_the_documented_keys():
    rep = reconstruct(sphere_cloud(), config=config()).report
    assert REPORT_KEYS <= set(rep)
    assert {"path", "points_read", "dropped"} <= set(rep["input"])
    assert {"method", "components", "flips"} <= set(rep["normals"])
    assert {"kind", "resolution", "voxel_size", "points_evaluated"} <= set(rep["grid"])
    assert {"vertices", "faces", "path"} <= set(rep["mesh"])
    for key in ("watertight", "boundary_edges", "boundary_loops", "nonmanifold_edges", "nonmanifold_vertices",
                "oriented", "components", "euler", "genus"):
        assert key in rep["topology"]
    assert {"read", "normals", "sdf", "extract", "validate", "total"} <= set(rep["timings"])
    # sparse evaluation: far fewer grid points evaluated than the grid holds
    assert rep["grid"]["points_evaluated"] < 0.5 * np.prod(rep["grid"]["shape"])
    json.dumps(rep)  # JSON-ready as it is


def test_same_input_same_mesh():
    a = reconstruct(sphere_cloud(), config=config()).mesh
    b = reconstruct(sphere_cloud(), config=config()).mesh
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)


def test_without_the_grid_the_same_mesh_and_report():
    """keep_grid=False (the command line's and the batch's) lets the grid go before the topology
    check: the same mesh, attributes and report, and no grid in the result."""
    kept = reconstruct(sphere_cloud(), config=config())
    dropped = reconstruct(sphere_cloud(), config=config(), keep_grid=False)
    assert kept.grid is not None and dropped.grid is None
    np.testing.assert_array_equal(kept.mesh.vertices, dropped.mesh.vertices)
    np.testing.assert_array_equal(kept.mesh.faces, dropped.mesh.faces)
    for name, values in kept.mesh.vertex_attributes.items():
        np.testing.assert_array_equal(values, dropped.mesh.vertex_attributes[name])
    strip = ("timings", "peak_memory_mb")
    # the predicted memory starts from the process's resident size when the grid is made: the
    # process's history, not the run's (README: resident size plus the model), like its peak
    for r in (kept, dropped):
        r.report["grid"].pop("predicted_memory_mb")
    assert ({k: v for k, v in kept.report.items() if k not in strip}
            == {k: v for k, v in dropped.report.items() if k not in strip})
    assert dropped.report["grid"]["shape"] == list(kept.grid.values.shape)


def test_estimated_normals_are_oriented_and_close():
    cloud = sphere_cloud()
    cloud = PointCloud(points=cloud.points, normals=None, source="<sphere without normals>")
    res = reconstruct(cloud, config=config())
    assert res.report["normals"]["source"] == "estimated"
    assert res.report["topology"]["watertight"] and res.report["topology"]["genus"] == 0


def test_hole_in_data_stays_open_and_is_reported_then_closes_on_request():
    cloud = sphere_cloud(cap=0.6)  # a cap of radius 0.8 is missing: far wider than the band
    open_res = reconstruct(cloud, config=config())
    t = open_res.report["topology"]
    assert not t["watertight"] and t["boundary_loops"] >= 1
    assert any("open" in note for note in open_res.report["notes"])
    # no phantom surface: every vertex lies within the band of an input point
    band = open_res.report["grid"]["band"]
    d = cKDTree(cloud.points).query(open_res.mesh.vertices)[0]
    assert d.max() <= band * (1 + 1e-9)
    # nothing is drawn over the hole itself: the missing cap's pole stays far from the mesh
    pole = np.array([0.2, -0.1, 0.3 + 1.0])
    assert np.linalg.norm(open_res.mesh.vertices - pole, axis=1).min() > 0.3

    closed = reconstruct(cloud, config=config(sdf={"close_holes": True})).report["topology"]
    assert closed["watertight"] and closed["components"] == 1 and closed["genus"] == 0


def test_open_patch_gives_an_open_sheet_only_near_the_data():
    rng = np.random.default_rng(1)
    xy = rng.uniform(-1, 1, size=(4000, 2))
    points = np.column_stack([xy, 0.05 * np.sin(2 * xy[:, 0])])
    cloud = PointCloud(points=points, normals=None, source="<patch>")
    res = reconstruct(cloud, config=config())
    t = res.report["topology"]
    assert t["boundary_edges"] > 0 and t["nonmanifold_edges"] == 0 and t["nonmanifold_vertices"] == 0
    d = cKDTree(points).query(res.mesh.vertices)[0]
    assert d.max() <= res.report["grid"]["band"] * (1 + 1e-9)
    # the self-check agrees where cells are masked too (scikit-image given the same exclusion)
    v = res.report["validation"]
    assert v["hausdorff_voxels"] < 0.01 and v["area_rel_diff"] < 1e-3


def _sorted_vertices(mesh):
    v = np.asarray(mesh.vertices)
    return v[np.lexsort(v.T[::-1])]


def test_octree_grid_gives_the_regular_grids_mesh():
    cloud = sphere_cloud(cap=0.6)  # open, so the trim runs on both
    regular = reconstruct(cloud, config=config(grid={"resolution": 32}))
    octree = reconstruct(cloud, config=config(grid={"kind": "octree", "depth": 5}))
    assert octree.report["grid"]["kind"] == "octree" and octree.report["grid"]["resolution"] == 32
    assert octree.mesh.n_faces == regular.mesh.n_faces
    np.testing.assert_array_equal(_sorted_vertices(octree.mesh), _sorted_vertices(regular.mesh))
    keys = ("watertight", "boundary_edges", "boundary_loops", "components", "euler", "genus")
    assert {k: octree.report["topology"][k] for k in keys} == {k: regular.report["topology"][k] for k in keys}
    assert regular.report["topology"]["boundary_loops"] >= 1
    assert "nodes_per_level" in octree.report["grid"] and "skipped" in octree.report["validation"]


def test_octree_refuses_what_it_cannot_do():
    from recon.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="close_holes"):
        reconstruct(sphere_cloud(), config=config(grid={"kind": "octree", "depth": 5}, sdf={"close_holes": True}))
    with pytest.raises(InvalidInputError, match="voxel_size"):
        reconstruct(sphere_cloud(), config=config(grid={"kind": "octree", "voxel_size": 0.1}))


def test_self_check_in_blocks_equals_one_call(monkeypatch):
    import recon.pipeline as pipeline

    res = reconstruct(sphere_cloud(cap=0.6), config=config(validation={"compare_skimage": False}))
    whole = {}
    for slab in (10**6, 7):
        monkeypatch.setattr(pipeline, "SKIMAGE_SLAB", slab)
        whole[slab] = pipeline.compare_with_skimage(res.grid, res.mesh)
    a, b = whole[10**6], whole[7]
    assert a["skimage_faces"] == b["skimage_faces"] > 0
    # (scikit-image returns float32 vertices, within their block: rounded at float32 precision)
    assert a["area_skimage"] == pytest.approx(b["area_skimage"], rel=1e-7)
    assert a["hausdorff"] == pytest.approx(b["hausdorff"], abs=1e-6 * res.report["grid"]["voxel_size"])


def test_same_mesh_whatever_the_thread_count():
    """An open scan with estimated normals goes through every stage that cuts, clips and drops
    (adaptive widths, the support cut, fragments): 1 and 2 numba threads give the same bytes."""
    import numba

    rng = np.random.default_rng(5)
    cloud = sphere_cloud(n=8000, cap=0.5, seed=5)
    cloud = PointCloud(points=cloud.points + rng.normal(scale=0.004, size=cloud.points.shape), source="noisy cap")
    cfg = config(grid={"resolution": 64})
    meshes = []
    old = numba.get_num_threads()
    try:
        for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(threads)
            res = reconstruct(cloud, config=cfg)
            meshes.append(res.mesh)
    finally:
        numba.set_num_threads(old)
    assert res.report["mesh"]["trim"]["faces_clipped"] > 0
    np.testing.assert_array_equal(meshes[0].vertices, meshes[1].vertices)
    np.testing.assert_array_equal(meshes[0].faces, meshes[1].faces)


@pytest.mark.parametrize("cap", [0.5, 0.0])
def test_close_holes_closes_a_wide_opening(cap):
    """A sphere cut open at z = cap, far wider than the band: one closed genus-0 piece, the lid
    reported, nothing trimmed, nothing far outside the data's box."""
    cloud = sphere_cloud(n=8000, cap=cap)
    res = reconstruct(cloud, config=config(grid={"resolution": 64}, sdf={"close_holes": True}))
    g, t, lids = res.report["grid"], res.report["topology"], res.report["lids"]
    assert g["holes_closed"] and g["filled_points"] > 0
    assert t["watertight"] and t["components"] == 1 and t["genus"] == 0
    assert res.report["mesh"]["trim"]["faces_removed"] == 0  # closed: nothing to trim
    assert lids["lids"] == 1 and 0 < lids["filled_area_share"] < 0.5
    assert any("lid" in n for n in res.report["notes"])
    lo, hi = cloud.points.min(axis=0), cloud.points.max(axis=0)
    # (the band carries the sphere on past the rim by up to its width; the lid spans from there)
    reach = 2 * g["band"] + 2 * g["voxel_size"]
    assert (res.mesh.vertices > lo - reach).all() and (res.mesh.vertices < hi + reach).all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cloud_parts_are_the_weak_components_of_the_knn_graph(seed):
    # reference: scipy's weakly connected components of the same directed kNN graph, their sizes
    # and bounding-box diagonals, parts under 1 % and 20 points left out
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    from recon.normals.estimate import knn
    from recon.pipeline import cloud_parts

    rng = np.random.default_rng(seed)
    blobs = [rng.normal(c, s, (m, 3)) for c, s, m in
             [((0, 0, 0), 0.1, 3000), ((5, 0, 0), 0.3, 800), ((0, 9, 0), 0.05, 25), ((0, 0, -7), 0.01, 6)]]
    pts = np.concatenate(blobs)[rng.permutation(3831)]
    nb = knn(pts, 8)
    n, m = nb.shape
    graph = csr_matrix((np.ones(n * m), nb.reshape(-1), np.arange(0, n * m + 1, m)), shape=(n, n))
    count, label = connected_components(graph, directed=True, connection="weak")
    want = []
    for c in range(count):
        sel = pts[label == c]
        if len(sel) >= max(20, 0.01 * n):
            want.append((len(sel), float(np.linalg.norm(sel.max(axis=0) - sel.min(axis=0)))))
    sizes, spans = cloud_parts(pts, nb)
    assert sorted(zip(sizes.tolist(), spans.tolist())) == sorted(want)
    assert len(want) >= 2  # the case has separate parts to find
    # walked in the estimation's Morton order: the same parts in the same order, bit for bit
    from recon.normals.estimate import estimate_normals

    _, nb16, morton = estimate_normals(pts, k=16, return_neighbors=True, return_morton=True)
    by_input = cloud_parts(pts, nb16)
    by_morton = cloud_parts(pts, None, morton=morton)
    for a, b in zip(by_input, by_morton):
        np.testing.assert_array_equal(a, b)
    assert len(by_input[0]) >= 2
    # the propagation's own components (its walk's labels) stand in for the walk: the same labels
    from recon._unionfind import label_knn_components
    from recon.normals.orient import orient_normals

    normals = estimate_normals(pts, k=16)
    _, info, components = orient_normals(pts, normals, k=16, morton=morton, return_components=True)
    count, label = label_knn_components(np.ascontiguousarray(morton[1]))
    assert components[0] == count == info["components"] and count >= 2
    np.testing.assert_array_equal(components[1], label)
    for a, b in zip(by_input, cloud_parts(pts, None, morton=morton, components=components)):
        np.testing.assert_array_equal(a, b)


def test_vertex_to_mesh_distance_near_first_equals_the_whole_mesh():
    """The self-check's Hausdorff distance measured against the triangles near each point first
    (then the whole mesh where that is not within a voxel) equals the whole-mesh measurement, on a
    field with many ambiguous cells (scikit-image adds vertices inside them) and a mesh shifted by
    more than a voxel (every distance then comes from the fallback)."""
    from skimage.measure import marching_cubes as sk_marching_cubes

    from recon import marching_cubes
    from recon.mesh.mesh import Mesh
    from recon.pipeline import _vertex_to_mesh_max, grid_edge_keys

    x = np.linspace(0, 6 * np.pi, 40)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    values = (np.sin(X) * np.cos(Y) + np.sin(Y) * np.cos(Z) + np.sin(Z) * np.cos(X)).astype(np.float32)
    h, origin = 0.5, np.array([1.0, -2.0, 0.25])
    ours = marching_cubes(values, 0.0, spacing=(h, h, h), origin=origin)
    v, f, _, _ = sk_marching_cubes(values, 0.0, spacing=(h, h, h), method="lewiner")
    theirs = Mesh(v.astype(np.float64) + origin, f)
    shifted = Mesh(np.asarray(theirs.vertices) + [1.3 * h, 0, 0], f)
    diag = np.sqrt(3.0) * h * (1 + 1e-6)
    for a, b in ((ours, theirs), (theirs, ours), (shifted, ours)):
        ka = grid_edge_keys(a.vertices, origin, h, values.shape)
        kb = grid_edge_keys(b.vertices, origin, h, values.shape)
        near_first = _vertex_to_mesh_max(a.vertices, ka, b, kb, 1e-4 * h, diag, (origin, h))
        whole = _vertex_to_mesh_max(a.vertices, ka, b, kb, 1e-4 * h, diag)
        assert near_first == whole
    assert whole > h  # the shifted case went through the fallback


@pytest.mark.parametrize("chunk", [3, 4096])
def test_distance_to_faces_near_is_exact_within_a_voxel(monkeypatch, chunk):
    # the faces in the 5x5x5 cells around a point hold its nearest triangle when that lies within a
    # voxel: there the distance is the exact one (brute force over every face); beyond, never less
    from recon import marching_cubes, pipeline
    from recon.mesh.distance import _point_triangle_distance

    monkeypatch.setattr(pipeline, "_NEAR_CHUNK", chunk)
    x = np.linspace(-1.2, 1.2, 25)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    h, origin = float(x[1] - x[0]), np.array([-1.2, -1.2, -1.2])
    mesh = marching_cubes((np.sqrt(X**2 + Y**2 + Z**2) - 0.8).astype(np.float32), 0.0, spacing=(h, h, h),
                          origin=origin)
    rng = np.random.default_rng(5)
    d = rng.normal(size=(300, 3))
    pts = 0.8 * d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.4, 1.6, (300, 1))
    got = pipeline._distance_to_faces_near(pts, mesh, origin, h)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    exact = np.array([_point_triangle_distance(np.broadcast_to(p, (len(f), 3)), v[f[:, 0]], v[f[:, 1]],
                                               v[f[:, 2]]).min() for p in pts])
    within = got <= h * (1 - 1e-3)
    assert 50 < within.sum() < len(pts)  # both kinds of point
    np.testing.assert_array_equal(got[within], exact[within])
    assert np.all(got[~within] >= exact[~within])


def test_an_array_as_source_is_refused_by_name():
    """A bare array is neither a file nor a cloud: one clear error, not a search for a file named by its repr."""
    from recon.errors import InvalidInputError
    from recon.pipeline import reconstruct

    with pytest.raises(InvalidInputError, match=r"source must be a file path or a PointCloud, got an array of shape \(10, 3\)"):
        reconstruct(np.zeros((10, 3)))
    with pytest.raises(InvalidInputError, match="got int"):
        reconstruct(3)
