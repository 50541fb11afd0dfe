"""Hole closing by diffusion (recon.sdf.fill): closed, right genus, smooth lids, data untouched."""

import numba
import numpy as np
import pytest

from recon import synthetic
from recon.config import PipelineConfig
from recon.io.points import PointCloud
from recon.mesh.lids import vertex_observed
from recon.pipeline import grid_edge_keys, reconstruct
from recon.sdf import fill
from recon.sdf.grid import sample_sdf


def _fib(n=12000):
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    th = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], axis=1)


def _run(p, n, res=48, **kw):
    cloud = PointCloud(points=p, normals=n, source="<test>", **kw)
    cfg = PipelineConfig().replace(grid={"resolution": res})
    opened = reconstruct(cloud, config=cfg)
    closed = reconstruct(cloud, config=cfg.replace(sdf={"close_holes": True}))
    return opened, closed


def _sphere_with(keep_fn, n=12000):
    u = _fib(n)
    keep = keep_fn(u)
    return u[keep], u[keep]


CASES = {
    "small cap": lambda u: u[:, 2] <= 0.6,
    "hemisphere": lambda u: u[:, 2] <= 0.0,
    "three holes": lambda u: (np.linalg.norm(u - [1, 0, 0], axis=1) > 0.3)
    & (np.linalg.norm(u - [0, 1, 0], axis=1) > 0.5) & (np.linalg.norm(u - [0, 0, -1], axis=1) > 0.8),
    "hole with an island": lambda u: ~((np.degrees(np.arccos(u[:, 2])) > 20) & (np.degrees(np.arccos(u[:, 2])) < 45)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_sphere_with_holes_closes_with_genus_0_and_smooth_lids(case):
    p, n = _sphere_with(CASES[case])
    opened, closed = _run(p, n)
    assert opened.report["topology"]["boundary_loops"] > 0  # the data really has holes
    t, lids = closed.report["topology"], closed.report["lids"]
    assert t["watertight"] and t["components"] == 1 and t["genus"] == 0 and t["nonmanifold_edges"] == 0
    n_holes = {"small cap": 1, "hemisphere": 1, "three holes": 3, "hole with an island": 1}[case]
    assert lids["lids"] == n_holes
    assert 0 < lids["filled_area_share"] < 0.5
    # smooth: inside a lid the faces bend no more than the data's do (x 2, + 2 degrees at most);
    # no stair step anywhere in it (a seal's slabs show right angles)
    if lids["lid_bend_p95_deg"] is not None:
        assert lids["lid_bend_p95_deg"] <= 2 * lids["data_bend_p95_deg"] + 2.0
        assert lids["lid_bend_max_deg"] < 30.0
    assert lids["rim_bend_p95_deg"] < 45.0
    # the lid stays near the sphere's hull: no vertex outside the unit ball by more than the band
    assert np.linalg.norm(closed.mesh.vertices, axis=1).max() < 1 + closed.grid.info["band"]


def test_hemisphere_lid_is_a_membrane_over_the_opening():
    # A membrane spanning the equator is the flat disk z = 0: the lid lies within a few voxels of it.
    p, n = _sphere_with(CASES["hemisphere"])
    _, closed = _run(p, n)
    v = closed.mesh.vertices
    filled = ~vertex_observed(v, closed.grid)
    h = closed.grid.voxel_size
    inner = filled & (np.linalg.norm(v[:, :2], axis=1) < 0.7)
    assert inner.sum() > 100
    assert np.abs(v[inner, 2]).max() < 5 * h


def test_where_data_exists_the_mesh_is_the_open_mesh():
    p, n = _sphere_with(CASES["three holes"])
    opened, closed = _run(p, n)
    h = closed.grid.voxel_size
    assert np.array_equal(opened.grid.origin, closed.grid.origin) and opened.grid.voxel_size == h
    obs = vertex_observed(closed.mesh.vertices, closed.grid)
    ko = grid_edge_keys(opened.mesh.vertices, opened.grid.origin, h, opened.grid.values.shape)
    kc = grid_edge_keys(closed.mesh.vertices, closed.grid.origin, h, closed.grid.values.shape)
    ko = np.where(ko >= 0, ko, -2)  # trim's clip vertices are on no edge: not compared
    _, io, ic = np.intersect1d(ko, kc[obs], return_indices=True)
    # nearly every open vertex on an edge is an observed vertex of the closed mesh ...
    assert len(io) >= 0.95 * (ko >= 0).sum()
    # ... at the same place (the issue asks < 0.05 voxel)
    moved = np.abs(opened.mesh.vertices[io] - closed.mesh.vertices[np.flatnonzero(obs)[ic]]).max() / h
    assert moved < 0.05


@pytest.mark.parametrize("hole", [0.25, 0.5])
def test_torus_with_a_missing_patch_closes_with_genus_1(hole):
    torus = synthetic.Torus(1.0, 0.4)
    p, n, _ = synthetic.scan(torus, synthetic.viewpoints(torus, 14, seed=1), rays=72, hole=((1.4, 0, 0), hole))
    opened, closed = _run(p, n, res=56)
    assert opened.report["topology"]["boundary_loops"] >= 1
    t = closed.report["topology"]
    assert t["watertight"] and t["components"] == 1 and t["genus"] == 1
    # the lid follows the tube: within 3 voxels of the true surface everywhere
    assert np.abs(torus.sdf(closed.mesh.vertices)).max() < 3 * closed.grid.voxel_size


def test_open_input_still_gives_a_closed_manifold_and_says_it_is_mostly_lid():
    # one view of a wavy terrain: a sheet, open on every side
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, (8000, 2))
    z = 0.1 * np.sin(3 * xy[:, 0]) * np.cos(2 * xy[:, 1])
    g = np.stack([-0.3 * np.cos(3 * xy[:, 0]) * np.cos(2 * xy[:, 1]), 0.2 * np.sin(3 * xy[:, 0]) * np.sin(2 * xy[:, 1]),
                  np.ones(len(xy))], axis=1)
    n = g / np.linalg.norm(g, axis=1, keepdims=True)
    p = np.column_stack([xy, z])
    _, closed = _run(p, n, res=48, viewpoints=np.tile([0.0, 0.0, 5.0], (len(p), 1)))
    t, lids = closed.report["topology"], closed.report["lids"]
    assert t["watertight"] and t["nonmanifold_edges"] == 0 and t["components"] == 1
    assert lids["filled_area_share"] > 0.3
    assert any("lid" in note for note in closed.report["notes"])


def test_lines_of_sight_keep_a_seen_cavity_open():
    # A cup (a box with a deep round well) scanned from above and the four sides, steep walls
    # unseen (incidence > 60 degrees): the well's walls are a hole in the data.  The rays that
    # reached the well's floor crossed its mouth, so the space is empty and no lid may cross it;
    # without them the diffusion's guess puts surface inside the well.
    # (off the lattice: faces on grid planes put vertices on grid points, zero-area faces)
    cup = synthetic.Difference(synthetic.Box(half=(1.0, 1.0, 0.8), center=(0.013, 0.021, 0.017)),
                               synthetic.Cylinder(radius=0.6, half_height=1.0, center=(0.013, 0.021, 0.517)))
    sensors = np.array([[0, 0, 4.0], [4, 0, 1.0], [-4, 0, 1.0], [0, 4, 1.0], [0, -4, 1.0]])
    p, n, who = synthetic.scan(cup, sensors, rays=96, max_incidence=60)
    counts = {}
    for seen in (True, False):
        opened, closed = _run(p, n, res=48, **({"viewpoints": sensors[who]} if seen else {}))
        assert opened.report["topology"]["boundary_loops"] > 0
        v, h = closed.mesh.vertices, closed.grid.voxel_size
        well = (np.hypot(v[:, 0] - 0.013, v[:, 1] - 0.021) < 0.6 - 3 * h) & (v[:, 2] > -0.48 + 3 * h) & (v[:, 2] < 0.8)
        counts[seen] = int(well.sum())
        if seen:
            assert closed.report["grid"]["lines_of_sight"] == "viewpoints" and closed.report["grid"]["fill_carved"] > 0
            t = closed.report["topology"]
            assert t["watertight"] and t["components"] == 1 and t["genus"] == 0
            assert np.abs(cup.sdf(v)).max() < 5 * h  # the lid follows the unseen walls
    assert counts[True] == 0 and counts[False] > 0


def test_an_unseen_bore_wall_stays_a_tube_not_a_neck():
    # The bracket (a block with a round bore, radius 0.3, and a sphere on top) scanned from six
    # sensors: the bore's rims are seen, most of its wall is not.  The smoothed indicator only
    # ramps across the bore (no flux through the unseen wall), so trusting it near its level pinned
    # "inside" nodes in the empty bore and the diffusion pinched the tube to a neck near the axis
    # (0.09 from it, 8.8 voxels off the true wall).  Where the indicator is undecided
    # (``fill.CHI_MARGIN``) the diffusion decides, and the tube keeps near the true wall.
    shape = synthetic.bracket_with_hole()
    sensors = synthetic.viewpoints(shape, 6, seed=2)
    p, _, who = synthetic.scan(shape, sensors, rays=150, noise=0.002, max_incidence=70, seed=1)
    cloud = PointCloud(points=p, viewpoints=sensors[who], source="<test>")
    closed = reconstruct(cloud, config=PipelineConfig().replace(grid={"resolution": 96}, sdf={"close_holes": True}))
    t = closed.report["topology"]
    assert t["watertight"] and t["components"] == 1 and t["genus"] == 1
    v, h = closed.mesh.vertices, closed.grid.voxel_size
    r = np.hypot(v[:, 0] - 0.35, v[:, 1])
    mid = (np.abs(v[:, 2]) < 0.25) & (r < 0.3 + 2 * h)  # the tube's middle
    assert mid.sum() > 500 and r[mid].min() > 0.6 * 0.3  # a tube, not a neck
    assert np.abs(shape.sdf(v)).max() < 6 * h


def test_indicator_is_one_inside_a_closed_surface_and_zero_far_outside():
    u = _fib(20000)
    H = 0.1
    shape = (41, 41, 41)
    origin = np.full(3, -2.0)
    chi = fill.indicator(u, u * (4 * np.pi / len(u)), origin, H, shape)
    assert abs(chi[20, 20, 20] - 1.0) < 0.05  # the centre
    assert abs(chi[0, 0, 0]) < 0.05 and abs(chi[20, 20, 2]) < 0.05  # outside
    # crossing the sphere it passes 1/2
    line = chi[20, 20, :]
    z = origin[2] + H * np.arange(41)
    assert line[np.abs(z) < 0.7].min() > 0.8 and line[np.abs(z) > 1.3].max() < 0.2


def test_fill_is_the_same_whatever_the_thread_count():
    torus = synthetic.Torus(1.0, 0.4)
    p, n, _ = synthetic.scan(torus, synthetic.viewpoints(torus, 14, seed=1), rays=64, hole=((1.4, 0, 0), 0.4))
    before = numba.get_num_threads()
    grids = []
    try:
        for threads in (1, before):
            numba.set_num_threads(threads)
            grids.append(sample_sdf(p, n, resolution=64, close_holes=True))
    finally:
        numba.set_num_threads(before)
    a, b = grids
    assert np.isfinite(a.values).all() and a.info["filled_points"] > 0
    assert np.array_equal(a.values, b.values)
    drop = ("predicted_memory_mb",)  # from the process's resident memory, which the first run raised
    assert {k: v for k, v in a.info.items() if k not in drop} == {k: v for k, v in b.info.items() if k not in drop}


def test_evaluated_bits_mark_the_band():
    u = _fib(6000)
    keep = u[:, 2] < 0.5
    g = sample_sdf(u[keep], u[keep], resolution=32, close_holes=True)
    plain = sample_sdf(u[keep], u[keep], resolution=32)
    flat = np.arange(g.values.size)
    band = np.isfinite(plain.values.reshape(-1)) & (np.abs(plain.values.reshape(-1)) < plain.info["band"])
    ev = g.evaluated_at(flat)
    # the evaluated points hold the open run's values exactly; the open run's band is evaluated
    assert np.array_equal(g.values.reshape(-1)[ev], plain.values.reshape(-1)[ev])
    assert ev[band].all()


def test_bad_values_array_is_refused():
    from recon.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="float32"):
        fill.fill_undefined(np.zeros((4, 4, 4)), np.zeros(3), 1.0, 1.0, np.zeros((1, 3)), np.zeros((1, 3)), np.ones(1))


def test_closed_ply_says_which_vertices_were_observed(tmp_path):
    from recon.io.mesh import read_mesh_and_attributes

    p, n = _sphere_with(CASES["small cap"], n=6000)
    out = tmp_path / "closed.ply"
    res = reconstruct(PointCloud(points=p, normals=n, source="<test>"), out,
                      config=PipelineConfig().replace(grid={"resolution": 40}, sdf={"close_holes": True}))
    mesh, attrs = read_mesh_and_attributes(out)
    obs = attrs["observed"]
    assert obs.dtype == np.uint8 and set(np.unique(obs)) == {0, 1}
    assert np.array_equal(obs.astype(bool), vertex_observed(res.mesh.vertices, res.grid))
    # the filled vertices are the lid: over the missing cap (z > 0.6), not elsewhere
    assert (mesh.vertices[obs == 0, 2] > 0.5).all()
    assert int((obs == 0).sum()) == res.report["lids"]["filled_vertices"]
