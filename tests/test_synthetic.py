"""Analytic shapes and the virtual scanner: exact surfaces, normals, occlusion, noise, holes, determinism."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from recon import synthetic as S
from recon.errors import InvalidInputError

SHAPES = {
    "sphere": S.Sphere(0.8, (0.1, -0.2, 0.3)),
    "torus": S.Torus(1.0, 0.3),
    "box": S.Box((0.5, 0.3, 0.2)),
    "cylinder": S.Cylinder(0.4, 0.6),
    "bracket": S.bracket_with_hole(),
}


@pytest.mark.parametrize("name", SHAPES)
def test_samples_lie_on_the_surface_with_gradient_normals(name):
    shape = SHAPES[name]
    p, n = S.sample_surface(shape, 4000, seed=1)
    assert p.shape == n.shape == (4000, 3)
    assert np.abs(shape.sdf(p)).max() < 1e-9
    assert np.allclose(np.linalg.norm(n, axis=1), 1)
    # normal = numerical gradient of the sdf (away from edges where it is undefined)
    e = 1e-6
    grad = np.stack([(shape.sdf(p + e * d) - shape.sdf(p - e * d)) / (2 * e) for d in np.eye(3)], axis=1)
    smooth = np.abs(np.linalg.norm(grad, axis=1) - 1) < 1e-4
    assert smooth.mean() > 0.9
    assert np.allclose(grad[smooth], n[smooth], atol=1e-4)
    assert np.allclose(shape.normal(p)[smooth], n[smooth], atol=1e-9)


def test_areas_match_closed_forms_and_trimesh():
    assert np.isclose(S.Torus(1.0, 0.3).area, 4 * np.pi**2 * 0.3)
    assert np.isclose(S.Box((0.5, 0.3, 0.2)).area, 2 * (1 * 0.6 + 0.6 * 0.4 + 1 * 0.4))
    # CSG: box with a bore = box - 2 discs + bore wall; the Monte Carlo estimate within 1%.
    shape = S.Difference(S.Box((1, 1, 1)), S.Cylinder(0.5, 2.0))
    exact = 24 - 2 * np.pi * 0.25 + 2 * np.pi * 0.5 * 2
    assert abs(shape.area - exact) / exact < 0.01
    mesh = trimesh.creation.box(extents=(1, 0.6, 0.4))
    assert np.isclose(S.Box((0.5, 0.3, 0.2)).area, mesh.area)


def test_torus_samples_are_uniform_in_area():
    torus = S.Torus(1.0, 0.5)
    p, _ = S.sample_surface(torus, 200000, seed=0)
    outer = np.hypot(p[:, 0], p[:, 1]) > 1.0
    # outer half of the tube has area fraction (pi R + 2 r) / (2 pi R)
    expected = (np.pi * 1.0 + 2 * 0.5) / (2 * np.pi * 1.0)
    assert abs(outer.mean() - expected) < 0.005


def test_scan_hits_are_first_hits_on_the_surface():
    shape = S.bracket_with_hole()
    sensors = S.viewpoints(shape, 6, seed=2)
    p, n, who = S.scan(shape, sensors, rays=48)
    assert len(p) > 1000 and p.shape == n.shape
    assert np.abs(shape.sdf(p)).max() < 1e-6
    # Visible from its sensor: normals face it, and the segment sensor->hit stays outside.
    to_sensor = sensors[who] - p
    assert (np.einsum("ij,ij->i", n, to_sensor) > 0).all()
    t = np.linspace(0.02, 0.98, 60)
    seg = p[:, None, :] + t[None, :, None] * to_sensor[:, None, :]
    assert (shape.sdf(seg.reshape(-1, 3)) > -1e-9).all()


def test_self_occlusion_leaves_unseen_surface():
    shape = S.bracket_with_hole()
    p, _, _ = S.scan(shape, S.viewpoints(shape, 3, seed=0), rays=64)
    q, _ = S.sample_surface(shape, 20000, seed=1)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(p).query(q)
    assert (d > 0.1).mean() > 0.05  # three sensors cannot see everything


def test_noise_is_along_the_ray_with_the_given_sd():
    sphere = S.Sphere(1.0)
    sensors = S.viewpoints(sphere, 4)
    clean, _, who = S.scan(sphere, sensors, rays=64, seed=5)
    noisy, _, _ = S.scan(sphere, sensors, rays=64, noise=0.01, seed=5)
    assert clean.shape == noisy.shape
    ray = clean - sensors[who]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    shift = noisy - clean
    along = np.einsum("ij,ij->i", shift, ray)
    assert np.allclose(shift, along[:, None] * ray, atol=1e-12)
    assert 0.0095 < np.std(along) < 0.0105 and abs(np.mean(along)) < 0.001


def test_hole_removes_the_region():
    torus = S.Torus()
    p, _, _ = S.scan(torus, S.viewpoints(torus, 8), rays=48, hole=((1.4, 0, 0), 0.3))
    assert (np.linalg.norm(p - [1.4, 0, 0], axis=1) > 0.3).all()


def test_deterministic():
    shape = S.bracket_with_hole()
    a = S.scan(shape, S.viewpoints(shape, 4, seed=1), rays=32, noise=0.01, seed=9)
    b = S.scan(shape, S.viewpoints(shape, 4, seed=1), rays=32, noise=0.01, seed=9)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    assert np.array_equal(S.sample_surface(shape, 500, seed=4)[0], S.sample_surface(shape, 500, seed=4)[0])


def test_bad_arguments():
    with pytest.raises(InvalidInputError, match="n must be a positive integer"):
        S.sample_surface(S.Sphere(), 0)
    with pytest.raises(InvalidInputError, match="rays must be an integer"):
        S.scan(S.Sphere(), [[3, 0, 0]], rays=1)
    with pytest.raises(InvalidInputError, match="inside the shape's bounding sphere"):
        S.scan(S.Sphere(), [[0.5, 0, 0]])
    with pytest.raises(InvalidInputError, match="noise must be"):
        S.scan(S.Sphere(), [[3, 0, 0]], noise=-1)


def test_make_samples_writes_readable_deterministic_files(tmp_path):
    import recon

    script = Path(__file__).resolve().parents[1] / "samples" / "make_samples.py"
    digests = []
    for out in (tmp_path / "a", tmp_path / "b"):
        subprocess.run([sys.executable, str(script), "--out", str(out), "--quiet"], check=True)
        digests.append({f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted(out.iterdir())})
    assert digests[0] == digests[1]
    assert set(digests[0]) == {"torus_scan.ply", "holey_scan.ply", "noisy_scan.ply", "csg_scan.xyz"}
    for name in digests[0]:
        f = tmp_path / "a" / name
        assert f.stat().st_size < 1.1 * 2**20
        cloud = recon.read_points(str(f))
        assert 20000 <= len(cloud.points) <= 40000
        if name.endswith(".ply"):
            assert np.allclose(np.linalg.norm(cloud.normals, axis=1), 1, atol=1e-5)
    torus = S.Torus(1.0, 0.4)
    pts = recon.read_points(str(tmp_path / "a" / "torus_scan.ply")).points
    assert np.abs(torus.sdf(pts)).max() < 1e-5
