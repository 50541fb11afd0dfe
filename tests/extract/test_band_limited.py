"""The kept path (NaN outside a band, masks, +-inf) over packed bits: the same
mesh, bit for bit, as the per-value implementation it replaced.

The digests below were recorded from that implementation (commit 03a1e75) on
these fields: NaN bands of a sphere and a gyroid, random masks with pinched
edges (two diagonally opposite kept cells), NaN and +-inf scattered, float32
and float64, levels off zero, and last-axis lengths across the 64-point words.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from recon.extract.marching_cubes import marching_cubes
from recon.mesh.topology import analyze_mesh


def reference_fields():
    """name -> (volume, level, mask)."""
    out = {}
    x, y, z = np.indices((40, 41, 70), dtype=np.float64)
    d = np.sqrt((x - 19.3) ** 2 + (y - 20.1) ** 2 + (z - 33.7) ** 2) - 14.2
    band = d.copy()
    band[np.abs(d) > 2.5] = np.nan
    out["sphere_band_f32"] = (band.astype(np.float32), 0.0, None)
    out["sphere_band_f64_level"] = (band, 0.4, None)
    x, y, z = np.indices((37, 30, 131), dtype=np.float64) * (2 * np.pi / 11.0)
    g = np.sin(x) * np.cos(y) + np.sin(y) * np.cos(z) + np.sin(z) * np.cos(x)
    gb = g.copy()
    gb[np.abs(g) > 1.0] = np.nan
    out["gyroid_band_f64"] = (gb, 0.0, None)
    rng = np.random.default_rng(13)
    r = rng.standard_normal((21, 23, 130)).cumsum(axis=2) * 0.3
    m = rng.random(r.shape) > 0.2
    out["random_mask"] = (r, 0.0, m)
    r2 = r.astype(np.float32).copy()
    r2[rng.random(r.shape) < 0.05] = np.nan
    r2[rng.random(r.shape) < 0.01] = np.inf
    r2[rng.random(r.shape) < 0.01] = -np.inf
    out["random_nan_inf_mask"] = (r2, 0.1, rng.random(r.shape) > 0.1)
    out["random_nan_f32"] = (np.where(rng.random(r.shape) < 0.1, np.nan, r).astype(np.float32), -0.2, None)
    return out


def digest(mesh):
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()[:32]


# (vertices, faces, digest) from the per-value kept path of commit 03a1e75
RECORDED = {
    "sphere_band_f32": (3804, 7604, "9cdecb069a3da8087f5250adf377b0ca"),
    "sphere_band_f64_level": (4022, 8040, "f4d5f8e3627886e264a72cb0069782b8"),
    "gyroid_band_f64": (76775, 89911, "4740fc39802748b9b4094a83f562465e"),
    "random_mask": (25243, 20477, "608cd1f636f978044c03d79a33b73a5d"),
    "random_nan_inf_mask": (32781, 29908, "16b8b4f1a0aaf3a772fbdec73c37c4fa"),
    "random_nan_f32": (46300, 53021, "e788e341e49e30a1f2380307ae9e9257"),
}

FIELDS = reference_fields()


@pytest.mark.parametrize("name", sorted(RECORDED))
def test_regression_band_limited_extraction_slow_path_same_mesh(name):
    vol, level, mask = FIELDS[name]
    mesh = marching_cubes(vol, level, mask=mask)
    assert (mesh.n_vertices, mesh.n_faces, digest(mesh)) == RECORDED[name]
    report = analyze_mesh(mesh)
    assert report["nonmanifold_edges"] == 0 and report["nonmanifold_vertices"] == 0


def test_pinched_edges_get_two_vertices_at_one_position():
    """The random masks make pinches: some positions are shared by two vertices, never by faces' edges."""
    vol, level, mask = FIELDS["random_mask"]
    mesh = marching_cubes(vol, level, mask=mask)
    assert mesh.n_vertices - len(np.unique(mesh.vertices, axis=0)) > 0


def test_band_limited_equals_the_filled_grid_on_the_band():
    """NaN beyond the band against the same grid with NaN replaced by a large value of the
    right sign (the unmasked path): the same triangles, vertex for vertex, when every
    crossing lies deep inside the band."""
    x, y, z = np.indices((34, 30, 140), dtype=np.float64)
    d = np.sqrt((x - 16.2) ** 2 + (y - 14.7) ** 2 + ((z - 70.3) / 3.5) ** 2) - 11.1
    banded = np.where(np.abs(d) > 3.0, np.nan, d)
    filled = np.where(np.isnan(banded), np.copysign(1e6, d), banded)
    a = marching_cubes(banded)
    b = marching_cubes(filled)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)


def test_kept_path_does_not_depend_on_the_thread_count():
    import numba

    vol, level, mask = FIELDS["random_nan_inf_mask"]
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = marching_cubes(vol, level, mask=mask)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        many = marching_cubes(vol, level, mask=mask)
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(one.vertices, many.vertices)
    np.testing.assert_array_equal(one.faces, many.faces)
