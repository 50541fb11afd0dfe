"""Tiled reconstruction (recon.jobs.tiles): the mesh is the untiled one, bit for bit, whatever the tiling,
the scheduler or a worker's death; bad input fails whole, naming the file; a rerun does nothing."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from recon.config import PipelineConfig
from recon.errors import InvalidInputError, ReconIOError
from recon.pipeline import reconstruct
from recon.synthetic import Sphere, Torus, sample_surface, scan
from recon.jobs.tiles import parse_tiles, reconstruct_tiled, stage_folder

CFG = PipelineConfig().replace(source="test", validation={"compare_skimage": False}, grid={"resolution": 48})


def _same_mesh(a, b, attributes=True):
    va, vb = np.asarray(a.vertices), np.asarray(b.vertices)
    assert va.shape == vb.shape
    assert np.array_equal(va.view(np.uint64), vb.view(np.uint64)), "vertex positions differ in some bit"
    assert np.array_equal(np.asarray(a.faces), np.asarray(b.faces))
    if not attributes:
        return
    # the vertex attributes too (normals from the field gradient, sample distance and density)
    attrs_a, attrs_b = a.vertex_attributes or {}, b.vertex_attributes or {}
    assert sorted(attrs_a) == sorted(attrs_b)
    for name in attrs_a:
        x, y = np.asarray(attrs_a[name]), np.asarray(attrs_b[name])
        assert x.shape == y.shape and np.array_equal(x.view(np.uint32), y.view(np.uint32)), name


@pytest.fixture(scope="module")
def xyz_torus(tmp_path_factory):
    """A torus sampled with noise, no viewpoint (normals oriented by propagation)."""
    pts, _ = sample_surface(Torus(1.0, 0.4), 6000, seed=3)
    pts = pts + np.random.default_rng(1).normal(scale=0.004, size=pts.shape)
    path = tmp_path_factory.mktemp("tiles") / "torus.xyz"
    np.savetxt(path, pts, fmt="%.17g")
    return path


@pytest.fixture(scope="module")
def pcd_scan(tmp_path_factory):
    """A range scan of a sphere from one sensor, as PCD with its VIEWPOINT (viewpoint orientation)."""
    sensor = np.array([2.5, 1.0, 0.5])
    pts, _, _ = scan(Sphere(1.0), sensor[None, :], rays=90, noise=0.002, seed=2)
    return _write_pcd(tmp_path_factory.mktemp("tiles") / "sphere.pcd", pts, sensor)


def _write_pcd(path, pts, sensor):
    """``pts`` as an ASCII PCD with its sensor as the VIEWPOINT."""
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 8 8 8\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {len(pts)}\n"
            f"HEIGHT 1\nVIEWPOINT {sensor[0]} {sensor[1]} {sensor[2]} 1 0 0 0\nPOINTS {len(pts)}\nDATA ascii\n")
    path.write_text(head + "\n".join(" ".join(repr(float(x)) for x in p) for p in pts) + "\n")
    return path


@pytest.fixture(scope="module")
def untiled(xyz_torus, pcd_scan):
    return {"mst": reconstruct(xyz_torus, None, config=CFG), "viewpoint": reconstruct(pcd_scan, None, config=CFG)}


@pytest.mark.parametrize("tiles", ["1x1x1", "2x2x1", "3x2x2"])
def test_tiled_equals_untiled_without_viewpoints(xyz_torus, untiled, tiles):
    res = reconstruct_tiled(xyz_torus, None, config=CFG, tiles=tiles, scheduler=None)
    assert untiled["mst"].report["normals"]["method"] == "mst"
    _same_mesh(untiled["mst"].mesh, res.mesh)
    for key in ("origin", "voxel_size", "shape", "spacing", "band", "components", "inside_regions",
                "outside_regions", "open_regions", "sign_resolved", "fill_dropped", "points_evaluated"):
        assert res.report["grid"][key] == untiled["mst"].report["grid"][key], key
    assert res.report["topology"] == untiled["mst"].report["topology"]
    assert res.report["mesh"]["attributes"] == untiled["mst"].report["mesh"]["attributes"]
    assert res.report["normals"] == untiled["mst"].report["normals"]


def test_tiled_propagation_over_parts_and_flips_equals_untiled(tmp_path):
    """The propagation's forest found from the tiles' candidates: a cloud of three parts (a torus,
    a sphere, a blob of 40 points), two of them flipped whole by the outward test, and a plate on
    a regular lattice (its edges' weights tie): the same signs as the untiled walk, so the same
    mesh and the same report of the orientation (components, flips, conflicting edges)."""
    rng = np.random.default_rng(1)
    torus, _ = sample_surface(Torus(1.0, 0.4), 5000, seed=3)
    ball, _ = sample_surface(Sphere(0.5), 2000, seed=4)
    blob = rng.normal(scale=0.05, size=(40, 3)) + [0, 3.2, 0.5]
    cloud = np.concatenate([torus, ball + [2.6, 0.3, 0.2], blob])
    cloud = cloud + rng.normal(scale=0.01, size=cloud.shape)
    g = np.stack(np.meshgrid(np.arange(30) * 0.05, np.arange(30) * 0.05, indexing="ij"), -1).reshape(-1, 2)
    cloud = np.concatenate([cloud, np.column_stack([g[:, 0] - 1.0, g[:, 1] - 3.0, np.full(len(g), -0.3)])])
    path = tmp_path / "parts.xyz"
    np.savetxt(path, cloud, fmt="%.17g")
    base = reconstruct(path, None, config=CFG)
    info = base.report["normals"]
    assert info["method"] == "mst" and info["components"] == 4 and info["component_flips"] >= 2, info
    assert info["conflicting_edges"] > 0, info
    for tiles in ("2x2x1", "3x2x2"):
        res = reconstruct_tiled(path, None, config=CFG, tiles=tiles, scheduler=None)
        _same_mesh(base.mesh, res.mesh)
        assert res.report["normals"] == info


@pytest.mark.parametrize("tiles", ["2x1x1", "2x2x2"])
def test_tiled_equals_untiled_with_viewpoints(pcd_scan, untiled, tiles):
    res = reconstruct_tiled(pcd_scan, None, config=CFG, tiles=tiles, scheduler=None)
    assert res.report["normals"]["method"] == "viewpoint"
    _same_mesh(untiled["viewpoint"].mesh, res.mesh)
    assert res.report["mesh"]["trim"] == untiled["viewpoint"].report["mesh"]["trim"]
    assert res.report["mesh"]["trim"]["faces_clipped"] > 0  # the trim's new vertices got attributes too
    assert res.report["mesh"]["attributes"] == untiled["viewpoint"].report["mesh"]["attributes"]



@pytest.fixture(scope="module")
def pcd_scan_with_islands(tmp_path_factory):
    """The sphere's range scan with three 4x4 patches of samples floating beside it: each leaves an
    island that the trim cuts free and drops as a fragment."""
    sensor = np.array([2.5, 1.0, 0.5])
    pts, _, _ = scan(Sphere(1.0), sensor[None, :], rays=90, noise=0.002, seed=2)
    g = np.stack(np.meshgrid(np.arange(4) * 0.04, np.arange(4) * 0.04, indexing="ij"), -1).reshape(-1, 2)
    patches = [np.column_stack([np.full(16, c[0]), c[1] + g[:, 0] - 0.06, c[2] + g[:, 1] - 0.06])
               for c in ([0.3, -1.4, 0.2], [1.2, 0.9, -0.9], [0.2, 1.3, 1.1])]
    pts = np.concatenate([pts] + patches)
    return _write_pcd(tmp_path_factory.mktemp("tiles") / "islands.pcd", pts, sensor)


@pytest.fixture(scope="module")
def untiled_islands(pcd_scan_with_islands):
    return reconstruct(pcd_scan_with_islands, None, config=CFG)


@pytest.mark.parametrize("tiles", ["2x1x1", "3x2x2"])
def test_tiles_trim_their_pieces_as_the_whole_mesh_is_trimmed(pcd_scan_with_islands, untiled_islands, monkeypatch,
                                                              tiles):
    """The trim made tile by tile (recon.jobs.tile_trim): the flap's components and the fragments
    united across tile faces, the faces and vertices put in the whole mesh's order; the same mesh
    bit for bit and the same trim report as the untiled run, which clips faces and drops fragments
    here; and the tiles' parts do meet across tile faces (else this would test nothing)."""
    import recon.jobs.tile_trim as tt

    seen = {}
    flaps, stitch = tt.tile_flaps, tt.stitch_trimmed

    def tile_flaps(preps):
        seen["preps"] = preps
        return flaps(preps)

    def stitch_trimmed(parts, min_area):
        seen["parts"] = parts
        return stitch(parts, min_area)

    monkeypatch.setattr(tt, "tile_flaps", tile_flaps)
    monkeypatch.setattr(tt, "stitch_trimmed", stitch_trimmed)
    base = untiled_islands
    res = reconstruct_tiled(pcd_scan_with_islands, None, config=CFG, tiles=tiles, scheduler=None)
    trim = base.report["mesh"]["trim"]
    assert trim["faces_clipped"] > 0 and trim["fragments_removed"] >= 3, trim
    assert res.report["tiled"]["trim"] == "tile by tile"
    _same_mesh(base.mesh, res.mesh)
    assert res.report["mesh"]["trim"] == trim
    assert res.report["topology"] == base.report["topology"]

    def in_two_tiles(parts, key):  # a name that two tiles hold
        names = [np.unique(np.asarray(p[key])) for p in parts]
        return len(np.concatenate(names)) > len(np.unique(np.concatenate(names)))

    assert in_two_tiles(seen["preps"], "so_key"), "no unsupported component runs across a tile face"
    assert in_two_tiles(seen["parts"], "s1") and sum(len(p["ba1"]) for p in seen["parts"]) > 0


@pytest.mark.parametrize("where", ["flaps", "fragments"])
def test_tiled_trim_falls_back_to_the_whole_mesh(pcd_scan_with_islands, untiled_islands, monkeypatch, where):
    """Where the tiles' parts cannot decide the trim (the stitched mesh not an oriented manifold, a
    fragment's area within rounding of the limit), the stitched mesh is trimmed whole: the same mesh."""
    import recon.jobs.tile_trim as tt

    monkeypatch.setattr(tt, "tile_flaps" if where == "flaps" else "stitch_trimmed", lambda *a: None)
    base = untiled_islands
    res = reconstruct_tiled(pcd_scan_with_islands, None, config=CFG, tiles="2x2x1", scheduler=None)
    assert res.report["tiled"]["trim"].startswith("the stitched mesh: ")
    assert ("manifold" in res.report["tiled"]["trim"]) == (where == "flaps")
    _same_mesh(base.mesh, res.mesh)
    assert res.report["mesh"]["trim"] == base.report["mesh"]["trim"]


def test_shared_vertices_are_those_beside_another_tiles_cells():
    """A vertex's name gives its grid edge; it is shared when one of the (up to four) cells around that
    edge lies in the grid but outside the tile's cells: checked against that rule written out cell by
    cell, on every edge of a small grid and a tile in its middle, at its corner and along its faces."""
    from recon.jobs.tile_trim import shared_vertices

    shape = (6, 5, 7)
    nx, ny, nz = shape
    for p0, c1 in (((2, 1, 2), (4, 3, 5)), ((0, 0, 0), (3, 4, 6)), ((1, 0, 3), (5, 4, 6))):
        keys, expect = [], []
        for i in range(nx):
            for j in range(ny):
                for k in range(nz):
                    for axis in range(3):
                        g = [i, j, k]
                        if g[axis] >= shape[axis] - 1 or not p0[axis] <= g[axis] < c1[axis]:
                            continue  # not an edge of one of the tile's cells along this axis
                        o = [b for b in range(3) if b != axis]
                        cells = []
                        for d0 in (-1, 0):
                            for d1 in (-1, 0):
                                c = list(g)
                                c[o[0]] += d0
                                c[o[1]] += d1
                                if all(0 <= c[b] <= shape[b] - 2 for b in range(3)):
                                    cells.append(c)
                        mine = [all(p0[b] <= c[b] < c1[b] for b in range(3)) for c in cells]
                        if not any(mine):
                            continue  # no cell of the tile has this edge: the tile makes no vertex there
                        for copy in (0, 1):
                            keys.append((((i * ny + j) * 3 + axis) * nz + k) * 2 + copy)
                            expect.append(not all(mine))
        got = shared_vertices(np.array(keys, np.int64), shape, p0, c1)
        assert got.tolist() == expect and any(expect) and not all(expect)

@pytest.mark.parametrize("source,tiles,box", [("xyz_torus", "2x2x1", None), ("xyz_torus", "1x1x1", 20_000),
                                              ("pcd_scan", "2x1x1", 8_000)])
def test_tiled_octree_equals_untiled_octree_up_to_order(request, monkeypatch, source, tiles, box):
    """An octree configuration runs tiled: each field tile evaluates its box densely (the octree's
    values bit for bit), boxes cut small enough (``OCTREE_BOX_POINTS``, here forced small: 8 to 64
    field tiles); the same vertices bit for bit and the same triangles as the untiled octree run,
    in the dense grid's order instead of the octree's."""
    import recon.jobs.tiles as tiles_mod

    path = request.getfixturevalue(source)
    cfg = CFG.replace(grid={"kind": "octree", "resolution": 64})
    want = reconstruct(path, None, config=cfg)
    if box:
        monkeypatch.setattr(tiles_mod, "OCTREE_BOX_POINTS", box)
    got = reconstruct_tiled(path, None, config=cfg, tiles=tiles, scheduler=None)
    if box:
        assert np.prod(got.report["tiled"]["tiles"]) >= 8
    assert got.report["grid"]["kind"] == "octree" and got.report["grid"]["depth"] == want.report["grid"]["depth"] == 6
    for key in ("origin", "voxel_size", "shape", "spacing", "band"):
        assert got.report["grid"][key] == want.report["grid"][key], key
    from recon.mesh.mesh import canonical_form

    for a, b in zip(canonical_form(got.mesh), canonical_form(want.mesh)):
        assert a.shape == b.shape and np.array_equal(a, b)
    assert got.report["mesh"]["trim"] == want.report["mesh"]["trim"]
    t_got, t_want = dict(got.report["topology"]), dict(want.report["topology"])
    # the volume is summed in the other order, and the located examples are indices in it
    assert t_got.pop("signed_volume") == pytest.approx(t_want.pop("signed_volume"), rel=1e-12)
    t_got.pop("where"), t_want.pop("where")
    assert t_got == t_want


def test_bounded_splits_keep_every_box_small():
    from recon.jobs.tiles import bounded_splits

    shape = (1025, 700, 300)
    cuts = bounded_splits([[], [350], []], shape, 1 << 25)
    assert 350 in cuts[1]
    for c, n in zip(cuts, shape):
        assert c == sorted(set(c)) and all(1 <= x <= n - 2 for x in c)
    longest = [max(b - a for a, b in zip([0, *c], [*c, n])) for c, n in zip(cuts, shape)]
    assert np.prod([x + 5 for x in longest]) <= 1 << 25
    assert bounded_splits([[10], [], []], (40, 30, 20), 1 << 25) == [[10], [], []]  # small already


@pytest.mark.parametrize("tiles", ["1x1x1", "3x2x2"])
def test_tiled_run_checks_itself_against_scikit_image(xyz_torus, tiles):
    """Each tile runs the untiled self-check on the cells it extracted: the same scikit-image faces,
    our area exactly, scikit-image's area and the Hausdorff distance to its float32 placement."""
    cfg = CFG.replace(validation={"compare_skimage": True})
    want = reconstruct(xyz_torus, None, config=cfg).report["validation"]
    got = reconstruct_tiled(xyz_torus, None, config=cfg, tiles=tiles, scheduler=None).report["validation"]
    assert got["reference"] == want["reference"] and got["skimage_faces"] == want["skimage_faces"] > 0
    assert got["area"] == want["area"]
    assert got["area_skimage"] == pytest.approx(want["area_skimage"], rel=1e-7)
    assert got["hausdorff_voxels"] < 1e-3 and abs(got["hausdorff_voxels"] - want["hausdorff_voxels"]) < 1e-4


def test_tiled_dask_worker_killed_same_mesh_then_rerun_does_nothing(xyz_torus, untiled, tmp_path, monkeypatch):
    """test_regression_tiled_worker_killed_mid_run: a SIGKILLed worker costs its tile's retry only."""
    marker = tmp_path / "killed"
    monkeypatch.setenv("RECON_TILES_KILL_ONCE", str(marker))
    out = tmp_path / "out" / "torus.ply"
    res = reconstruct_tiled(xyz_torus, out, config=CFG, tiles="2x2x1", scheduler="local", jobs=2)
    assert marker.exists(), "no worker was killed: the test did not test anything"
    _same_mesh(untiled["mst"].mesh, res.mesh)
    assert res.report["tiled"]["workers"] == 2 and not res.report["tiled"]["unchanged"]
    assert not stage_folder(out).exists()
    before = out.stat().st_mtime_ns
    again = reconstruct_tiled(xyz_torus, out, config=CFG, tiles="2x2x1", scheduler="local", jobs=2)
    assert again.report["tiled"]["unchanged"] and out.stat().st_mtime_ns == before
    assert json.loads(out.with_name("torus.report.json").read_text())["mesh"]["faces"] == res.mesh.n_faces


@pytest.mark.parametrize("fmt", ["ply", "las"])
def test_tiled_carries_colours_as_the_untiled_run(tmp_path, fmt):
    """The input's colours blended onto the vertices tile by tile, with the field's weights binned in
    the whole cloud's frame: the untiled colours bit for bit (PLY in 0..255; LAS 16-bit, scaled by
    the whole file's largest value, which the scan's first pass finds)."""
    pts, _ = sample_surface(Torus(1.0, 0.4), 6000, seed=7)
    pts = pts + np.random.default_rng(2).normal(scale=0.004, size=pts.shape)
    rgb = np.clip((pts - pts.min(axis=0)) / np.ptp(pts, axis=0), 0, 1)
    if fmt == "ply":
        path = tmp_path / "torus.ply"
        c8 = np.rint(rgb * 255).astype(int)
        head = (f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\nproperty double x\nproperty double y\n"
                "property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
        path.write_text(head + "\n".join(f"{float(p[0])!r} {float(p[1])!r} {float(p[2])!r} {c[0]} {c[1]} {c[2]}" for p, c in zip(pts, c8)) + "\n")
    else:
        laspy = pytest.importorskip("laspy")
        header = laspy.LasHeader(point_format=3, version="1.2")
        header.scales = np.array([1e-5, 1e-5, 1e-5])
        header.offsets = np.zeros(3)
        las = laspy.LasData(header)
        las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
        c16 = np.rint(rgb * 65535).astype(np.uint16)
        las.red, las.green, las.blue = c16[:, 0], c16[:, 1], c16[:, 2]
        path = tmp_path / "torus.las"
        las.write(str(path))
    base = reconstruct(path, None, config=CFG)
    assert "colors" in base.mesh.vertex_attributes
    for tiles in ("2x2x1", "3x2x2"):
        res = reconstruct_tiled(path, None, config=CFG, tiles=tiles, scheduler=None)
        _same_mesh(base.mesh, res.mesh)
        assert not any("colour" in n for n in res.report["notes"]), res.report["notes"]


@pytest.mark.parametrize("room, says", [(1e5, "propagation"), (None, "stitching the mesh")])
def test_tiled_client_short_of_memory_refused_with_the_figures(xyz_torus, tmp_path, monkeypatch, room, says):
    """The client's two big steps are refused before they start when the memory they need (the
    propagation's ~64 B a point, the stitched mesh's ~200 B a face) is not there: one line naming
    the file, nothing written, instead of an out-of-memory kill."""
    from recon.errors import ResourceLimitError
    import recon.jobs.tiles as tiles_mod

    if room is None:  # enough for the propagation, not for the mesh
        room = 1.05 * tiles_mod.CLIENT_BYTES_PER_POINT * 6000 / 0.9
    monkeypatch.setattr(tiles_mod, "available_memory", lambda: room)
    out = tmp_path / "out" / "torus.ply"
    with pytest.raises(ResourceLimitError) as err:
        reconstruct_tiled(xyz_torus, out, config=CFG, tiles="2x2x1", scheduler=None)
    msg = str(err.value)
    assert str(xyz_torus) in msg and says in msg and "GiB" in msg and "\n" not in msg
    assert not out.exists() and not stage_folder(out).exists()


def test_tiled_equals_untiled_with_duplicates_and_far_outliers(tmp_path):
    """Removed points (exact duplicates, far outliers) shift every later point's rank in the cleaned
    cloud: the propagation's rows, the spacing's picks and the colours must follow them exactly."""
    pts, _ = sample_surface(Torus(1.0, 0.4), 6000, seed=8)
    pts = pts + np.random.default_rng(3).normal(scale=0.004, size=pts.shape)
    rng = np.random.default_rng(4)
    dups = pts[rng.choice(len(pts), 300, replace=False)]
    far = np.array([[500.0, 0, 0], [0, -600.0, 0], [0, 0, 700.0], [-550.0, 20, 0], [300, 400, 0], [0, 0, -900.0]])
    cloud = np.concatenate([pts[:3000], dups, far[:3], pts[3000:], far[3:]])
    path = tmp_path / "torus_dups.xyz"
    np.savetxt(path, cloud, fmt="%.17g")
    base = reconstruct(path, None, config=CFG)
    clean = base.report["input"]["clean"]
    assert clean["duplicates"] == 300 and clean["far_outliers"] == 6, clean
    for tiles in ("2x2x1", "3x2x2"):
        res = reconstruct_tiled(path, None, config=CFG, tiles=tiles, scheduler=None)
        _same_mesh(base.mesh, res.mesh)
        got = res.report["input"]["clean"]
        assert (got["duplicates"], got["far_outliers"]) == (300, clean["far_outliers"])


def test_tiled_workers_of_one_core_give_the_same_mesh(xyz_torus, untiled):
    """``threads``: the cores each worker's tasks use (a cluster of one-core workers, emulated on
    one machine); the report says it, and the mesh does not depend on it."""
    res = reconstruct_tiled(xyz_torus, None, config=CFG, tiles="2x2x1", scheduler="local", jobs=1, threads=1)
    _same_mesh(untiled["mst"].mesh, res.mesh)
    assert res.report["tiled"]["workers"] == 1 and res.report["tiled"]["threads_per_worker"] == 1


def test_tiled_lattice_longer_than_one_process_allows(tmp_path, monkeypatch):
    """A tiled run's global lattice may be longer than MAX_RESOLUTION cells (only its tiles' boxes
    are allocated): a capped cylinder 2,200 voxels long, tiled 4x1x1, equals the untiled run made
    with the cap lifted (the only way to get it in one process), bit for bit."""
    from recon.sdf import grid as grid_mod
    from recon.synthetic import Cylinder

    h = 0.01
    pts, _ = sample_surface(Cylinder(radius=3.5 * h, half_height=1100 * h), 60_000, seed=4)
    pts = pts[:, [2, 0, 1]]  # along x
    path = tmp_path / "rod.xyz"
    np.savetxt(path, pts, fmt="%.17g")
    cfg = CFG.replace(grid={"voxel_size": h})
    with pytest.raises(InvalidInputError, match="at most 2048"):
        reconstruct(path, None, config=cfg)
    res = reconstruct_tiled(path, None, config=cfg, tiles="4x1x1", scheduler=None)
    assert res.report["grid"]["shape"][0] - 1 > grid_mod.MAX_RESOLUTION
    monkeypatch.setattr(grid_mod, "MAX_RESOLUTION", 4096)
    for fn in (grid_mod.grid_geometry, grid_mod.fit_band):
        monkeypatch.setitem(fn.__kwdefaults__, "max_cells", 4096)
    base = reconstruct(path, None, config=cfg)
    _same_mesh(base.mesh, res.mesh)
    assert res.report["topology"]["watertight"], res.report["topology"]


def test_regression_tiled_corrupt_laz_chunk_names_file_writes_nothing(tmp_path):
    laspy = pytest.importorskip("laspy")
    pts, _ = sample_surface(Torus(100.0, 40.0), 120_000, seed=5)
    header = laspy.LasHeader(point_format=0, version="1.2")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.zeros(3)
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    path = tmp_path / "scan.laz"
    las.write(str(path))
    raw = bytearray(path.read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 4096] = os.urandom(4096)  # garbage inside a compressed chunk
    path.write_bytes(bytes(raw))
    out = tmp_path / "out" / "scan.ply"
    with pytest.raises((ReconIOError, InvalidInputError)) as err:
        reconstruct_tiled(path, out, config=CFG, tiles="2x2x1", scheduler=None)
    msg = str(err.value)
    assert str(path) in msg and "\n" not in msg
    assert not out.exists() and not out.with_name("scan.report.json").exists()
    assert not stage_folder(out).exists()


def test_tiled_refuses_what_it_cannot_do_exactly(xyz_torus, tmp_path):
    with pytest.raises(InvalidInputError, match="close_holes"):
        reconstruct_tiled(xyz_torus, None, config=CFG.replace(sdf={"close_holes": True}), scheduler=None)
    for bad in ("0", "2x2", "axbxc", "-1", "2x2x0"):
        with pytest.raises(InvalidInputError):
            parse_tiles(bad)
    assert parse_tiles("auto") == "auto" and parse_tiles("2x3x1") == (2, 3, 1) and parse_tiles("4") == 4


@pytest.mark.parametrize("extra", [["--tiles", "2x2"], ["--scheduler", "local"], ["--tiles", "2", "--jobs", "0"],
                                   ["--tiles", "2", "--close-holes"], ["--threads", "1"],
                                   ["--tiles", "2", "--threads", "0"]])
def test_cli_tiles_options_refused_before_work(xyz_torus, tmp_path, capsys, extra):
    from cli.main import main

    out = tmp_path / "m.ply"
    assert main(["reconstruct", str(xyz_torus), "-o", str(out), *extra]) == 3
    err = capsys.readouterr().err.strip()
    assert err and "\n" not in err and not out.exists()


def test_auto_tiles_by_points_and_workers():
    from recon.jobs.tiles import AUTO_MIN_TILE_POINTS, TILE_POINTS, tile_dims

    ext = (100.0, 50.0, 10.0)
    assert tile_dims("auto", 200_000, ext) == (1, 1, 1)  # one worker: one tile up to TILE_POINTS
    assert tile_dims("auto", 3 * TILE_POINTS, ext) == (3, 1, 1)  # ceil(n / TILE_POINTS), along the longest side
    assert tile_dims("auto", 4 * AUTO_MIN_TILE_POINTS, ext, workers=2) == (2, 2, 1)  # two per worker
    assert tile_dims("auto", AUTO_MIN_TILE_POINTS, ext, workers=2) == (1, 1, 1)  # too few points to share


def test_batch_tiles_gives_the_untiled_mesh_and_a_rerun_skips(xyz_torus, pcd_scan, untiled, tmp_path):
    """``recon batch --tiles``: every scan tiled in its own process, each mesh the untiled one bit for
    bit; the summary's rows say ok, then skipped on a rerun; changing the tiles runs them again."""
    from recon.io.mesh import read_mesh
    from recon.jobs.batch import run_batch

    cfg = CFG.replace(output={"precision": "float64"})
    res = run_batch([xyz_torus, pcd_scan], tmp_path / "out", config=cfg, tiles="2x2x1")
    assert [r["status"] for r in res["scans"]] == ["ok", "ok"], res["scans"]
    for row, which in zip(res["scans"], ("mst", "viewpoint")):
        report = json.loads(open(row["report"], encoding="utf-8").read())
        assert report["tiled"]["tiles"] == [2, 2, 1]
        _same_mesh(untiled[which].mesh, read_mesh(row["output"]), attributes=False)  # (read_mesh: positions, faces)
        assert report["mesh"]["attributes"] == untiled[which].report["mesh"]["attributes"]
    again = run_batch([xyz_torus, pcd_scan], tmp_path / "out", config=cfg, tiles="2x2x1")
    assert [r["status"] for r in again["scans"]] == ["skipped", "skipped"]
    other = run_batch([xyz_torus], tmp_path / "out", config=cfg, tiles="1x1x2")
    assert [r["status"] for r in other["scans"]] == ["ok"]
    assert not list((tmp_path / "out").glob("*.tiles*")), "a tile stage folder was left behind"


@pytest.mark.parametrize("extra, says", [(["--tiles", "2x2"], "AxBxC"), (["--tiles", "2", "--close-holes"], "close_holes")])
def test_cli_batch_tiles_refused_before_work(xyz_torus, tmp_path, capsys, extra, says):
    from cli.main import main

    rc = main(["batch", str(xyz_torus), "-o", str(tmp_path / "out"), "-q", *extra])
    err = capsys.readouterr().err.strip()
    assert rc == 3 and "\n" not in err and says in err, err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_the_client_works_beside_the_tasks_only_with_a_core_to_spare(monkeypatch):
    """The topology check runs beside the attribute tasks on a cluster, or when a LocalCluster's
    workers leave this machine a core; else first (beside them it only takes their cores)."""
    from recon.jobs.tiles import _Runner

    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    r = _Runner("local", 2, 0, print)
    assert not r.spare_cores  # in this process: nothing runs beside
    r.client = object()
    r.workers, r.threads = 2, 1
    assert not r.spare_cores
    r.workers = 1
    assert r.spare_cores
    r.threads = 2
    assert not r.spare_cores
    r.scheduler = "tcp://head:8786"
    assert r.spare_cores


def test_a_tile_without_faces_has_the_empty_trim_part():
    """The extract task of a tile with no crossing hands over ``no_prep()``: what ``trim_prep`` gives for
    no faces, key for key and dtype for dtype (the client concatenates them with the others')."""
    from recon.jobs.tile_trim import no_prep, trim_prep

    want = trim_prep(np.zeros((0, 3), np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, bool))
    got = no_prep()
    assert sorted(got) == sorted(want)
    for k in want:
        assert np.asarray(got[k]).dtype == np.asarray(want[k]).dtype and np.array_equal(got[k], want[k]), k
