"""Marching cubes against analytic shapes, scikit-image, and its own guarantees."""

from __future__ import annotations

import numpy as np
import pytest
import skimage.measure
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

import recon
from recon.errors import InvalidInputError, NoSurfaceError
from recon.extract import tables as T
from recon.extract.marching_cubes import marching_cubes
from recon.mesh.topology import analyze_mesh

from ._edges import edge_check


def grid(n, center=None):
    x = np.mgrid[:n, :n, :n].astype(np.float64)
    return x if center is None else x - np.reshape(center, (3, 1, 1, 1))


def sphere(n=32, c=(15.3, 15.6, 15.1), r=10.2):
    return np.sqrt((grid(n, c) ** 2).sum(0)) - r


def torus(n=32, c=15.5, big=9.0, small=3.5):
    x, y, z = grid(n, (c, c, c))
    return np.sqrt((np.sqrt(x**2 + y**2) - big) ** 2 + z**2) - small


def gyroid(n=40, period=12.0):
    x, y, z = grid(n) * (2 * np.pi / period)
    g = np.sin(x) * np.cos(y) + np.sin(y) * np.cos(z) + np.sin(z) * np.cos(x)
    box = np.abs(grid(n, ((n - 1) / 2,) * 3)).max(0) - (n - 1) / 2 + 2.5  # positive near the border
    return np.maximum(g, box)


def area(v, f):
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()


def signed_volume(v, f):
    t = v[f]
    return np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6


def assert_closed(mesh):
    """Closed, consistently oriented 2-manifold, by two independent checks."""
    check = edge_check(mesh.faces, mesh.n_vertices)
    assert check["closed_oriented"], check
    assert check["nonmanifold_vertices"] == 0 and check["unreferenced_vertices"] == 0, check
    report = analyze_mesh(mesh)
    for key in ("boundary_edges", "nonmanifold_edges", "nonmanifold_vertices", "inconsistent_edges"):
        assert report[key] == 0, (key, report[key])
    assert report["oriented"]
    return report


def crossing_vertices(vol, level):
    """One vertex per crossing grid edge, from numpy: the reference for the kernel."""
    out = []
    v = vol.astype(np.float64)
    inside = v < level
    for axis in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(0, -1), slice(1, None)
        a, b = v[tuple(lo)], v[tuple(hi)]
        cross = inside[tuple(lo)] != inside[tuple(hi)]
        idx = np.argwhere(cross).astype(np.float64)
        t = (level - a[cross]) / (b[cross] - a[cross])
        idx[:, axis] += t
        out.append(idx)
    return np.concatenate(out)


def same_rows(a, b):
    a = a[np.lexsort(a.T[::-1])]
    b = b[np.lexsort(b.T[::-1])]
    return a.shape == b.shape and np.array_equal(a, b)


# ------------------------------------------------------------- analytic shapes


def test_sphere_is_a_closed_sphere_with_the_right_area_and_volume():
    r = 10.2
    mesh = marching_cubes(sphere(r=r))
    report = assert_closed(mesh)
    assert report["euler"] == 2 and report["genus"] == 0 and report["components"] == 1
    assert report["watertight"]
    assert area(mesh.vertices, mesh.faces) == pytest.approx(4 * np.pi * r**2, rel=0.01)
    assert signed_volume(mesh.vertices, mesh.faces) == pytest.approx(4 / 3 * np.pi * r**3, rel=0.02)


def test_sphere_area_error_falls_with_resolution():
    errors = []
    for n, s in ((24, 1.0), (47, 0.5)):
        # the same sphere of radius 8 sampled at spacing s
        x = np.mgrid[:n, :n, :n] * s - 11.7
        d = np.sqrt((x**2).sum(0)) - 8.0
        m = marching_cubes(d, spacing=(s, s, s))
        errors.append(abs(area(m.vertices, m.faces) - 4 * np.pi * 64) / (4 * np.pi * 64))
    assert errors[1] < errors[0] / 2.5


def test_normals_point_toward_increasing_values():
    mesh = marching_cubes(sphere())
    t = mesh.vertices[mesh.faces]
    normal = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    outward = t.mean(1) - np.array([15.3, 15.6, 15.1])
    assert np.all(np.einsum("ij,ij->i", normal, outward) > 0)
    # and the opposite field (negative outside) gives the inward winding
    flipped = marching_cubes(-sphere())
    assert signed_volume(flipped.vertices, flipped.faces) < 0


def test_torus_has_genus_one():
    report = assert_closed(marching_cubes(torus()))
    assert report["genus"] == 1 and report["euler"] == 0 and report["components"] == 1


def test_gyroid_in_a_box_is_closed():
    mesh = marching_cubes(gyroid())
    report = assert_closed(mesh)
    # the gyroid's many handles: each component's genus is well defined, total large
    assert report["genus"] is not None and report["genus"] > 5


# ------------------------------------------------------------- scikit-image


def smooth_random(n, seed):
    rng = np.random.default_rng(seed)
    coarse = rng.standard_normal((4, 4, 4))
    from scipy.ndimage import zoom

    return zoom(coarse, n / 4, order=3)[:n, :n, :n]


def ambiguous_cells(vol, level):
    """Number of cells with an ambiguous face (two diagonal inside corners)."""
    inside = vol < level
    count = 0
    for axis in range(3):
        a = np.moveaxis(inside, axis, 0)
        f00, f11 = a[:, :-1, :-1], a[:, 1:, 1:]
        f10, f01 = a[:, 1:, :-1], a[:, :-1, 1:]
        count += int(np.sum((f00 == f11) & (f10 == f01) & (f00 != f10)))
    return count


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_vertex_set_equals_scikit_image_lorensen(seed, dtype):
    # at most 16 points a side: scikit-image's float32 vertices are exact to < 1e-6 there
    vol = smooth_random(16, seed).astype(dtype)
    level = float(np.median(vol))
    ours = marching_cubes(vol, level)
    ref, _, _, _ = skimage.measure.marching_cubes(vol, level, method="lorensen", allow_degenerate=True)
    assert ours.n_vertices == len(ref)
    dist, _ = cKDTree(ref.astype(np.float64)).query(ours.vertices)
    assert dist.max() < 1e-6
    dist, _ = cKDTree(ours.vertices).query(ref.astype(np.float64))
    assert dist.max() < 1e-6


@pytest.mark.parametrize("field", ["sphere", "torus"])
def test_area_matches_scikit_image_without_ambiguous_cells(field):
    vol = sphere() if field == "sphere" else torus()
    assert ambiguous_cells(vol, 0.0) == 0
    ours = marching_cubes(vol)
    v, f, _, _ = skimage.measure.marching_cubes(vol, 0.0, method="lorensen")
    # same vertices; the two tables may split a quad (or pentagon) along different diagonals, which
    # moves the area by far less than the discretisation error (about 0.5 % here)
    assert area(ours.vertices, ours.faces) == pytest.approx(area(v.astype(np.float64), f), rel=1e-4)


@pytest.mark.parametrize("field", ["sphere", "torus", "smooth"])
def test_hausdorff_to_scikit_image_lewiner_is_tiny(field):
    vol = {"sphere": sphere, "torus": torus, "smooth": lambda: smooth_random(32, 7)}[field]()
    level = 0.0 if field != "smooth" else float(np.median(vol))
    ours = marching_cubes(vol, level)
    v, _, _, _ = skimage.measure.marching_cubes(vol, level, method="lewiner")
    v = v.astype(np.float64)
    h = max(cKDTree(v).query(ours.vertices)[0].max(), cKDTree(ours.vertices).query(v)[0].max())
    assert h < 0.01


def test_spacing_and_origin_map_grid_indices_to_world():
    vol = sphere(24, (11.2, 11.7, 11.4), 7.3)
    unit = marching_cubes(vol)
    spacing, origin = np.array([0.5, 2.0, 1.25]), np.array([-3.0, 10.0, 0.5])
    world = marching_cubes(vol, spacing=tuple(spacing), origin=tuple(origin))
    np.testing.assert_array_equal(world.faces, unit.faces)
    np.testing.assert_allclose(world.vertices, origin + unit.vertices * spacing, rtol=0, atol=1e-12)
    ref, _, _, _ = skimage.measure.marching_cubes(vol, 0.0, spacing=tuple(spacing), method="lorensen")
    dist, _ = cKDTree(ref.astype(np.float64) + origin).query(world.vertices)
    assert dist.max() < 1e-4


# ------------------------------------------------------------- vertices


def test_one_vertex_per_crossing_edge_bit_identical_to_the_edge_formula():
    vol = smooth_random(20, 11)
    level = float(np.median(vol))
    mesh = marching_cubes(vol, level)
    assert same_rows(mesh.vertices, crossing_vertices(vol, level))


def test_thread_count_does_not_change_the_output():
    import numba

    vol = gyroid(30)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = marching_cubes(vol)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        many = marching_cubes(vol)
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(one.vertices, many.vertices)
    np.testing.assert_array_equal(one.faces, many.faces)


# ------------------------------------------------------------- property tests

VALUES = st.sampled_from([0.0, -0.0, 1.0, -1.0, 1e-30, -1e-30, 1e30, -1e30, 0.5, -2.5, 3e-39])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    shape=st.tuples(*[st.integers(1, 5)] * 3),
    data=st.data(),
    dtype=st.sampled_from([np.float32, np.float64]),
)
def test_random_fields_with_outside_border_are_closed(shape, data, dtype):
    inner = np.array(data.draw(st.lists(VALUES | st.floats(-2, 2, width=32), min_size=int(np.prod(shape)),
                                        max_size=int(np.prod(shape)))), dtype=dtype).reshape(shape)
    vol = np.ones(tuple(s + 2 for s in shape), dtype=dtype)
    vol[1:-1, 1:-1, 1:-1] = inner
    if not np.any(vol < 0):
        # nothing inside: the level is either below the data (refused) or equal to its minimum
        with pytest.raises(InvalidInputError if vol.min() > 0 else NoSurfaceError):
            marching_cubes(vol, 0.0)
        return
    mesh = marching_cubes(vol, 0.0)
    assert mesh.vertices.dtype == np.float64 and np.all(np.isfinite(mesh.vertices))
    check = edge_check(mesh.faces, mesh.n_vertices)
    assert check["closed_oriented"], check
    assert check["nonmanifold_vertices"] == 0 and check["unreferenced_vertices"] == 0
    report = analyze_mesh(mesh)
    assert report["boundary_edges"] == report["nonmanifold_edges"] == report["nonmanifold_vertices"] == 0
    assert report["inconsistent_edges"] == 0
    assert same_rows(mesh.vertices, crossing_vertices(vol, 0.0))


def test_negative_zero_is_the_level():
    vol = np.ones((5, 5, 5))
    vol[2, 2, 2] = -1.0
    vol[2, 2, 1] = 0.0
    plus = marching_cubes(vol, 0.0)
    vol[2, 2, 1] = -0.0
    minus = marching_cubes(vol, -0.0)
    np.testing.assert_array_equal(plus.vertices, minus.vertices)
    np.testing.assert_array_equal(plus.faces, minus.faces)
    assert_closed(plus)  # a vertex sits on the grid point holding the level value


@pytest.mark.parametrize("scale", [1e-300, 1e-30, 1.0, 1e30, 1e300])
def test_huge_and_tiny_magnitudes_give_the_same_surface(scale):
    vol = sphere(16, (7.3, 7.6, 7.1), 4.2)
    ref = marching_cubes(vol)
    scaled = marching_cubes(vol * scale)
    np.testing.assert_array_equal(scaled.faces, ref.faces)
    np.testing.assert_allclose(scaled.vertices, ref.vertices, atol=1e-9)


def test_opposite_huge_values_interpolate_finitely():
    vol = np.full((3, 3, 3), 1.7e308)
    vol[1, 1, 1] = -1.7e308
    mesh = marching_cubes(vol)
    assert_closed(mesh)
    np.testing.assert_allclose(np.sort(np.abs(mesh.vertices - 1).max(1)), 0.5)


# ------------------------------------------------------------- mask and NaN


def test_mask_leaves_an_open_manifold():
    vol = sphere()
    mask = np.ones(vol.shape, dtype=bool)
    mask[:, :, 20:] = False
    mesh = marching_cubes(vol, mask=mask)
    report = analyze_mesh(mesh)
    assert report["boundary_loops"] == 1 and report["boundary_edges"] > 0
    assert report["nonmanifold_edges"] == report["nonmanifold_vertices"] == report["inconsistent_edges"] == 0
    assert report["euler"] == 1  # a disk
    assert mesh.vertices[:, 2].max() <= 19 + 1e-12  # cells are dropped when any corner is masked
    check = edge_check(mesh.faces, mesh.n_vertices)
    assert check["unreferenced_vertices"] == 0 and check["nonmanifold_vertices"] == 0


def test_nan_counts_as_masked():
    vol = sphere()
    mask = np.ones(vol.shape, dtype=bool)
    mask[:, 8:11, :] = False
    masked = marching_cubes(vol, mask=mask)
    with_nan = vol.copy()
    with_nan[:, 8:11, :] = np.nan
    nan = marching_cubes(with_nan)
    np.testing.assert_array_equal(nan.vertices, masked.vertices)
    np.testing.assert_array_equal(nan.faces, masked.faces)
    report = analyze_mesh(nan)
    assert report["boundary_loops"] == 2 and report["components"] == 2
    assert report["nonmanifold_edges"] == report["nonmanifold_vertices"] == 0


def test_diagonal_kept_cells_do_not_pinch_a_vertex():
    # one layer of 2 x 2 cells around the axis-0 edge at (., 1, 1); keep only two diagonal cells
    vol = np.ones((2, 3, 3))
    vol[0, 1, 1] = -1.0
    mask = np.ones(vol.shape, dtype=bool)
    mask[:, 2, 0] = False  # drops cell (0, 1, 0)
    mask[:, 0, 2] = False  # drops cell (0, 0, 1)
    mesh = marching_cubes(vol, mask=mask)
    assert mesh.n_faces == 2 and mesh.n_vertices == 6  # the shared edge's vertex, once per cell
    report = analyze_mesh(mesh)
    assert report["nonmanifold_vertices"] == 0 and report["components"] == 2
    # the two copies of the vertex sit at the same place
    assert len(np.unique(mesh.vertices, axis=0)) == 5


@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_random_masks_keep_the_mesh_manifold(data):
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    vol = rng.standard_normal((6, 6, 6))
    mask = rng.random(vol.shape) > data.draw(st.floats(0.0, 0.3))
    try:
        mesh = marching_cubes(vol, 0.0, mask=mask)
    except NoSurfaceError:
        return
    check = edge_check(mesh.faces, mesh.n_vertices)
    assert check["nonmanifold_edges"] == check["misoriented_edges"] == 0, check
    assert check["nonmanifold_vertices"] == 0 and check["unreferenced_vertices"] == 0, check


# ------------------------------------------------------------- bad input

GOOD = sphere(8, (3.5, 3.5, 3.5), 2.0)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"volume": np.zeros((4, 4))}, InvalidInputError, "volume must be 3-D, got 2-D"),
        ({"volume": np.zeros((4, 4, 4, 1))}, InvalidInputError, "volume must be 3-D, got 4-D"),
        ({"volume": np.zeros((4, 1, 4))}, InvalidInputError, "at least 2 points along every axis"),
        ({"volume": GOOD.astype(complex)}, InvalidInputError, "real numbers.*complex"),
        ({"volume": GOOD > 0}, InvalidInputError, "real numbers.*bool"),
        ({"volume": np.full((3, 3, 3), "a")}, InvalidInputError, "real numbers"),
        ({"volume": [[[1, 2], [3]]]}, InvalidInputError, "volume must be"),
        ({"level": 100.0}, InvalidInputError, r"level must lie within the data range \[.*\], got 100"),
        ({"level": -100.0}, InvalidInputError, "level must lie within the data range"),
        ({"level": np.nan}, InvalidInputError, "level must be finite"),
        ({"level": "0"}, InvalidInputError, "level must be a real number"),
        ({"level": True}, InvalidInputError, "level must be a real number"),
        ({"spacing": (1, 1)}, InvalidInputError, r"spacing must be 3 numbers .*shape \(2,\)"),
        ({"spacing": (1, 0, 1)}, InvalidInputError, "spacing must be positive"),
        ({"spacing": (1, -1, 1)}, InvalidInputError, "spacing must be positive"),
        ({"spacing": (1, np.inf, 1)}, InvalidInputError, "spacing must be finite"),
        ({"spacing": "abc"}, InvalidInputError, "spacing must be 3 numbers"),
        ({"origin": (0, 0)}, InvalidInputError, "origin must be 3 numbers"),
        ({"origin": (0, np.nan, 0)}, InvalidInputError, "origin must be finite"),
        ({"mask": np.ones((3, 3, 3), bool)}, InvalidInputError, r"mask must have the volume's shape"),
        ({"mask": np.ones(GOOD.shape)}, InvalidInputError, "mask must be a bool array"),
        ({"mask": np.zeros(GOOD.shape, bool)}, InvalidInputError, "no unmasked finite values"),
        ({"volume": np.full((4, 4, 4), np.nan)}, InvalidInputError, "no finite values"),
        ({"volume": np.ones((4, 4, 4)), "level": 1.0}, NoSurfaceError, "no surface found at level 1"),
        ({"level": float(GOOD.min())}, NoSurfaceError, "no surface found"),
    ],
)
def test_bad_input_is_refused_clearly(kwargs, error, match):
    args = {"volume": GOOD, "level": 0.0, **kwargs}
    volume, level = args.pop("volume"), args.pop("level")
    with pytest.raises(error, match=match):
        marching_cubes(volume, level, **args)


def test_errors_are_the_documented_types():
    assert issubclass(InvalidInputError, ValueError) and issubclass(NoSurfaceError, RuntimeError)


def test_package_exports_marching_cubes_and_integer_volumes_work():
    assert recon.marching_cubes is marching_cubes
    ints = (sphere(12, (5.5, 5.5, 5.5), 3.0) * 10).round().astype(np.int16)
    mesh = marching_cubes(ints, 0.5)
    assert_closed(mesh)
    assert T.case_table()[0].sum() > 0


# ------------------------------------------------------------- the packed-sign fast path

@pytest.mark.parametrize("n2", [63, 64, 65, 127, 128, 129, 191, 192, 193])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_fast_path_equals_the_masked_path_across_word_boundaries(n2, dtype):
    """Finite unmasked grids take the packed-sign path (64 points a word along axis 2); an
    all-True mask takes the per-value path.  Same vertices and faces, bit for bit, at every
    last-axis length around the word size."""
    rng = np.random.default_rng(n2)
    base = rng.standard_normal((6, 5, n2)).cumsum(axis=2) * 0.3
    vol = np.pad(base, 1, constant_values=5.0).astype(dtype)  # outside border: closed surfaces
    vol[2, 2, ::7] = 0.0  # values exactly at the level
    fast = marching_cubes(vol, 0.0)
    kept = marching_cubes(vol, 0.0, mask=np.ones(vol.shape, dtype=bool))
    np.testing.assert_array_equal(fast.vertices, kept.vertices)
    np.testing.assert_array_equal(fast.faces, kept.faces)
    assert same_rows(fast.vertices, crossing_vertices(vol, 0.0))
    assert_closed(fast)
