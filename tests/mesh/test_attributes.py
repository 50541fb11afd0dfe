"""Per-vertex attributes (recon.mesh.attributes): colours, normals and quality against analytic shapes,
the kernels against brute force, and the pipeline's attributes stage."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from recon import synthetic
from recon.config import PipelineConfig
from recon.io.points import PointCloud
from recon.mesh import attributes as A
from recon.mesh.mesh import Mesh
from recon.pipeline import reconstruct

RED, BLUE = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
FAST = PipelineConfig().replace(validation={"compare_skimage": False, "topology": False})  # the checks are not tested here

# Vertex colours on flat-coloured regions, farther than this many Gaussian widths (sigma) from the
# colour boundary, match the input colour to within COLOR_TOL (a 0..1 channel; 1/255 is one 8-bit step).
BOUNDARY_SIGMAS = 4.0
COLOR_TOL = 1.0 / 255.0


def _half_coloured(points):
    """Red above z = 0, blue below."""
    return np.where(points[:, 2:3] > 0, RED, BLUE)


@pytest.fixture(scope="module")
def sphere_run():
    p, n = synthetic.sample_surface(synthetic.Sphere(), 30000, seed=1)
    cfg = FAST.replace(grid={"resolution": 128})
    return p, reconstruct(PointCloud(points=p, normals=n, colors=_half_coloured(p)), None, config=cfg)


def test_colors_match_flat_input_colours_away_from_the_boundary(sphere_run):
    p, res = sphere_run
    mesh = res.mesh
    c = mesh.vertex_attributes["colors"]
    assert c.shape == (mesh.n_vertices, 3) and c.dtype == np.float32
    sigma = res.grid.info["sigma"]
    v = mesh.vertices
    away = np.abs(v[:, 2]) > BOUNDARY_SIGMAS * sigma
    assert away.mean() > 0.8
    nearest = _half_coloured(p)[cKDTree(p).query(v[away])[1]]  # the nearest input colours
    assert np.abs(c[away] - nearest).max() <= COLOR_TOL
    # across the boundary the colours blend (not the speckles of a nearest-point lookup): purple-ish
    at = np.abs(v[:, 2]) < 0.1 * sigma
    assert at.any() and ((c[at, 0] > 0.05) & (c[at, 0] < 0.95)).mean() > 0.9
    assert np.allclose(c.sum(axis=1), 1.0, atol=1e-5)  # a blend of red and blue, nothing else


def test_normals_match_the_analytic_sphere_at_resolution_128(sphere_run):
    _, res = sphere_run
    mesh = res.mesh
    n = mesh.vertex_attributes["normals"].astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    angle = np.degrees(np.arccos(np.clip((n * synthetic.Sphere().normal(mesh.vertices)).sum(axis=1), -1, 1)))
    assert angle.mean() < 1.0 and angle.max() < 10.0
    assert res.report["mesh"]["attributes"]["normals"] == {"source": "field gradient", "fallback": 0}


def test_normals_match_the_analytic_torus_at_resolution_128():
    torus = synthetic.Torus()
    p, n = synthetic.sample_surface(torus, 40000, seed=2)
    cfg = FAST.replace(grid={"resolution": 128}, output={"colors": False, "quality": False})
    mesh = reconstruct(PointCloud(points=p, normals=n), None, config=cfg).mesh
    assert list(mesh.vertex_attributes) == ["normals"]
    got = mesh.vertex_attributes["normals"].astype(np.float64)
    angle = np.degrees(np.arccos(np.clip((got * torus.normal(mesh.vertices)).sum(axis=1), -1, 1)))
    assert angle.mean() < 1.0


def test_quality_figures_on_a_densely_sampled_sphere(sphere_run):
    p, res = sphere_run
    attrs = res.mesh.vertex_attributes
    spacing = res.grid.info["spacing"]
    d = attrs["sample_distance"]
    np.testing.assert_allclose(d, cKDTree(p).query(res.mesh.vertices)[0], rtol=1e-6, atol=1e-9)
    assert np.percentile(d, 95) < spacing
    # 30,000 samples on a sphere of area 4 pi: the density is about 2,387 per unit area
    density = attrs["sample_density"]
    assert abs(np.median(density) / (len(p) / (4 * math.pi)) - 1) < 0.1
    q = res.report["mesh"]["attributes"]
    for name in ("sample_distance", "sample_density"):
        assert set(q[name]) == {"p5", "p50", "p95", "max"}
        assert q[name]["p5"] <= q[name]["p50"] <= q[name]["p95"] <= q[name]["max"]
    assert q["computed"] == ["colors", "normals", "sample_distance", "sample_density"]
    assert "attributes" in res.report["timings"]


def test_octree_normals_from_the_weighted_sample_normals():
    sphere = synthetic.Sphere()
    p, n = synthetic.sample_surface(sphere, 10000, seed=3)
    cfg = FAST.replace(grid={"kind": "octree", "depth": 5})
    res = reconstruct(PointCloud(points=p, normals=n, colors=_half_coloured(p)), None, config=cfg)
    got = res.mesh.vertex_attributes["normals"].astype(np.float64)
    angle = np.degrees(np.arccos(np.clip((got * sphere.normal(res.mesh.vertices)).sum(axis=1), -1, 1)))
    assert angle.mean() < 1.0
    assert res.report["mesh"]["attributes"]["normals"]["source"] == "weighted sample normals"
    assert "colors" in res.mesh.vertex_attributes


def _brute_blend(vertices, points, sigma, values, band):
    """The field's weights over every sample, by brute force: exp(-(arg - min arg)) with arg =
    d**2 / sigma**2 over the samples within band, those with arg above the minimum by more than 12 left out."""
    out = []
    for x in vertices:
        d2 = ((points - x) ** 2).sum(axis=1)
        arg = d2 / sigma**2
        ok = d2 <= band**2
        if not ok.any():
            out.append(values[np.argmin(d2)])
            continue
        ref = arg[ok].min()
        ok &= arg - ref <= 12.0
        w = np.exp(-(arg[ok] - ref))
        out.append((w[:, None] * values[ok]).sum(axis=0) / w.sum())
    return np.array(out)


def test_blend_equals_brute_force_with_mixed_widths():
    rng = np.random.default_rng(4)
    points = rng.random((3000, 3))
    sigma = 0.02 * np.exp(rng.random(3000) * 2.5)  # widths over more than three classes
    values = rng.random((3000, 4))
    vertices = np.concatenate([rng.random((300, 3)), rng.random((20, 3)) + 3.0])  # some far from every sample
    w = A.sample_weights(points, sigma, band=0.15, rho=0.05)
    assert len(w.cls_cell) >= 3
    mean, count = A.blend_samples(vertices, w, values)
    np.testing.assert_allclose(mean, _brute_blend(vertices, points, sigma, values, 0.15), rtol=1e-4, atol=1e-6)
    d = np.linalg.norm(vertices[:, None] - points[None], axis=2)
    np.testing.assert_array_equal(count[:300], (d[:300] <= 0.05).sum(axis=1))


def test_regression_nearest_sample_beyond_the_first_cells():
    """The cell search finds the exact nearest sample also when it lies beyond the cells searched
    first, or beyond the band (then through the tree)."""
    rng = np.random.default_rng(5)
    points = rng.random((2000, 3)) * [1.0, 1.0, 0.01]  # a thin slab
    w = A.sample_weights(points, np.full(2000, 0.01), band=0.2, rho=0.02)
    vertices = rng.random((500, 3)) * [1.0, 1.0, 0.6] - [0.0, 0.0, 0.3]  # up to 0.3 off the slab
    index, dist, count = A.nearest_samples(vertices, w)
    d, i = cKDTree(points).query(vertices)
    np.testing.assert_allclose(dist, d, rtol=1e-12)
    np.testing.assert_array_equal(index, i)
    assert (d > 0.2).any() and (d < 0.01).any()
    full = np.linalg.norm(vertices[:, None] - points[None], axis=2)
    np.testing.assert_array_equal(count, (full <= 0.02).sum(axis=1))


@pytest.mark.parametrize("reach", [0.15, 0.35])
def test_support_distances_are_the_trees_up_to_their_reach(reach):
    """The trim's distances from the binned samples: scipy's cKDTree's bit for bit within the band;
    beyond it inf when the reach lies within the band (0.15 < 0.2), else exact (0.35 > 0.2)."""
    rng = np.random.default_rng(6)
    points = rng.random((2000, 3)) * [1.0, 1.0, 0.01]
    w = A.sample_weights(points, np.full(2000, 0.01), band=0.2, rho=0.02)
    vertices = rng.random((800, 3)) * [1.0, 1.0, 0.8] - [0.0, 0.0, 0.4]
    got = A.support_distances(vertices, w, reach)
    want = cKDTree(points).query(vertices)[0]
    inside = want <= 0.2
    assert inside.any() and (~inside).any()
    np.testing.assert_array_equal(got[inside], want[inside])
    if reach <= 0.2:
        assert np.isinf(got[~inside]).all()
    else:
        np.testing.assert_array_equal(got, want)


def test_longest_edge():
    from recon.mesh.stats import longest_edge

    m = Mesh(np.array([[0, 0, 0], [3, 0, 0], [0, 4, 0], [0, 0, 1.0]]), np.array([[0, 1, 2], [0, 2, 3]]))
    assert longest_edge(m) == 5.0
    assert longest_edge(Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))) == 0.0


def test_gradient_normals_fall_back_to_face_normals_at_undefined_corners():
    grid = _plane_grid()
    verts = np.array([[0.5, 0.5, 1.5], [2.5, 2.5, 1.5]])  # the second's cell has a NaN corner
    mesh = Mesh(np.concatenate([verts, verts + [1e-3, 0, 0], verts + [0, 1e-3, 0]]),
                np.array([[0, 2, 4], [1, 3, 5]]))
    g = A.gradient_normals(mesh, grid)
    np.testing.assert_allclose(g[0], [0, 0, 1], atol=1e-9)
    assert np.isnan(g[1]).all()
    n, info = A.vertex_normals(mesh, grid)
    assert info == {"source": "field gradient", "fallback": 3}  # the three corners of the second face
    np.testing.assert_allclose(n[1], A.face_normals_at_vertices(mesh)[1], atol=1e-6)


def _plane_grid():
    from recon.sdf.grid import SDFGrid

    z = np.arange(4, dtype=np.float32)
    values = np.broadcast_to(z - 1.5, (4, 4, 4)).copy()  # the plane z = 1.5, normal +z
    values[3, 3, 1] = np.nan
    return SDFGrid(values=values, origin=np.zeros(3), voxel_size=1.0, resolution=3)


def test_mesh_vertex_attributes_are_validated():
    v = np.zeros((3, 3))
    f = np.array([[0, 1, 2]])
    Mesh(v, f, {"colors": np.zeros((3, 3)), "observed": np.ones(3, np.uint8)})
    with pytest.raises(ValueError, match=r"colors.*\(3, 3\) float"):
        Mesh(v, f, {"colors": np.zeros((2, 3))})
    with pytest.raises(ValueError, match=r"sample_distance.*\(3,\)"):
        Mesh(v, f, {"sample_distance": np.zeros((3, 2))})
    with pytest.raises(ValueError, match="dtype bool"):
        Mesh(v, f, {"observed": np.ones(3, bool)})
    with pytest.raises(ValueError, match="not a letter"):
        Mesh(v, f, {"bad name": np.zeros(3)})
    assert Mesh(v, f).vertex_attributes == {}


def test_attributes_off_and_colourless_inputs():
    p, n = synthetic.sample_surface(synthetic.Sphere(), 8000, seed=6)
    cfg = FAST.replace(grid={"resolution": 48})
    res = reconstruct(PointCloud(points=p, normals=n), None, config=cfg)
    assert list(res.mesh.vertex_attributes) == ["normals", "sample_distance", "sample_density"]
    off = cfg.replace(output={"colors": False, "normals": False, "quality": False})
    res = reconstruct(PointCloud(points=p, normals=n, colors=_half_coloured(p)), None, config=off)
    assert res.mesh.vertex_attributes == {} and res.report["mesh"]["attributes"] == {"computed": []}
    assert "attributes" not in res.report["timings"]


def test_thumbnail_is_painted_with_the_vertex_colours(tmp_path):
    from PIL import Image

    from recon.report.render import render_mesh_png
    from tests.mesh_fixtures import FIXTURES

    m = FIXTURES["sphere"]()
    red = m.with_attributes(colors=np.tile([0.9, 0.1, 0.1], (m.n_vertices, 1)))
    def red_share(mesh, name):
        render_mesh_png(mesh, tmp_path / name, size=96)
        rgb = np.asarray(Image.open(tmp_path / name).convert("RGB")).reshape(-1, 3).astype(int)
        painted = rgb[np.abs(rgb - 255).sum(axis=1) > 30]  # not the white background (edges are grey)
        return (painted[:, 0] > painted[:, 2] + 40).mean()

    assert red_share(red, "red.png") > 0.3
    assert red_share(m, "plain.png") < 0.05


def test_field_weights_take_the_grids_own_widths():
    """The regular grid keeps each sample's Gaussian width (in the caller's order); the attributes
    weigh with those, the same figures as recomputing them."""
    import dataclasses

    from recon.sdf.grid import sample_sdf

    p, n = synthetic.sample_surface(synthetic.Sphere(), 4000, seed=6)
    p = p * np.where(p[:, :1] > 0, 1.0, 1.6)  # sparser on one side: the adaptive widths differ
    grid = sample_sdf(p, n, resolution=24)
    assert grid.sample_sigma.shape == (len(p),) and np.ptp(grid.sample_sigma) > 0
    kept = A.field_weights(p, grid)
    recomputed = A.field_weights(p, dataclasses.replace(grid, sample_sigma=None))
    np.testing.assert_allclose(kept.sigma, recomputed.sigma, rtol=1e-12)
    np.testing.assert_array_equal(kept.order, recomputed.order)


def test_binned_samples_are_a_stable_sort_by_class_and_cell(monkeypatch):
    """The binned order, cell starts and classes against numpy's own: the classes computed in
    blocks (small ones here, so several), the starts counted in place of numpy's bincount."""
    monkeypatch.setattr(A, "_CLASS_BLOCK", 700)
    rng = np.random.default_rng(11)
    points = rng.random((5000, 3))
    sigma = 0.01 * np.exp(rng.random(5000) * 2.5)  # several width classes
    w = A.sample_weights(points, sigma, band=0.2, rho=0.05)
    present = np.unique(A.width_classes(sigma, float(sigma.min())))
    cls = np.searchsorted(present, A.width_classes(sigma, float(sigma.min())))
    q = np.clip(np.floor((points - w.cls_origin[cls]) / w.cls_cell[cls][:, None]).astype(np.int64), 0,
                w.cls_dims[cls] - 1)
    key = w.cls_offset[cls] + (q[:, 0] * w.cls_dims[cls, 1] + q[:, 1]) * w.cls_dims[cls, 2] + q[:, 2]
    np.testing.assert_array_equal(w.order, np.argsort(key, kind="stable"))
    want = np.concatenate([[0], np.cumsum(np.bincount(key, minlength=len(w.start) - 1))])
    np.testing.assert_array_equal(w.start, want)
    assert w.start.dtype == np.int32 and len(present) >= 3
    np.testing.assert_array_equal(w.rank[w.order], np.arange(5000))


def test_a_frame_missing_a_sample_class_is_refused_in_any_block(monkeypatch):
    from recon.errors import InvalidInputError

    monkeypatch.setattr(A, "_CLASS_BLOCK", 100)
    rng = np.random.default_rng(12)
    points = rng.random((1000, 3))
    sigma = np.full(1000, 0.01)
    frame = A.weight_frame(A.class_stats(points, sigma, 0.01), 0.01, 0.2)
    sigma[950] = 0.05  # a wider class the frame does not hold, in the last block
    with pytest.raises(InvalidInputError, match="not in the given frame"):
        A.sample_weights(points, sigma, band=0.2, frame=frame)
