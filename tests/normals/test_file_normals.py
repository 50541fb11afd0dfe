"""Normals read from a file are checked by the outward test: inward ones are flipped, and said so."""

from __future__ import annotations

import numpy as np

from recon.config import PipelineConfig
from recon.mesh.stats import mesh_statistics
from recon.normals.orient import check_outward
from recon.pipeline import reconstruct
from tests.mesh_fixtures import icosphere, torus

FAST = PipelineConfig().replace(grid={"resolution": 40})


def write_ply(path, points, normals, faces=None):
    """ASCII PLY: vertices with nx ny nz, and faces when given."""
    lines = ["ply", "format ascii 1.0", f"element vertex {len(points)}",
             "property float x", "property float y", "property float z",
             "property float nx", "property float ny", "property float nz"]
    if faces is not None:
        lines += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    lines += [" ".join(f"{x:.9g}" for x in row) for row in np.hstack([points, normals])]
    if faces is not None:
        lines += [f"3 {a} {b} {c}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


def vertex_normals(v, f):
    """Area-weighted vertex normals of faces ``f`` (their winding decides the side)."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def sphere_points(n=5000):
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i
    nrm = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
    return 0.8 * nrm + [0.1, 0.0, -0.2], nrm


def test_check_outward_flips_inward_keeps_outward_reorients_random():
    p, n = sphere_points()
    out, info = check_outward(p, -n, k=16)
    assert info["file_normals_flipped"] and info["file_normals_flipped_points"] == len(p)
    assert np.allclose(out, n)
    out, info = check_outward(p, n, k=16)
    assert not info["file_normals_flipped"] and not info["file_normals_reoriented"]
    assert np.allclose(out, n)
    signs = np.random.default_rng(0).choice([-1.0, 1.0], size=(len(p), 1))
    out, info = check_outward(p, n * signs, k=16)
    assert info["file_normals_reoriented"] and info["file_normals_conflicting_share"] > 0.2
    assert (np.einsum("ij,ij->i", out, n) > 0).mean() > 0.99
    # two separate parts, one of them inward: only that one flips
    p2 = np.concatenate([p, p + [5.0, 0, 0]])
    n2 = np.concatenate([n, -n])
    out, info = check_outward(p2, n2, k=16)
    assert info["file_normals_components"] == 2 and info["file_normals_components_flipped"] == 1
    assert np.allclose(out, np.concatenate([n, n]))


def test_regression_inward_file_normals_inside_out(tmp_path):
    # a sphere as points with inward normals, and a torus as a mesh file whose winding and vertex
    # normals point inward: both must give an outward mesh (positive volume) and a note
    p, n = sphere_points()
    write_ply(tmp_path / "sphere_in.ply", p, -n)
    t = torus(48, 24, R=0.6, r=0.25)
    f_in = t.faces[:, ::-1]
    assert mesh_statistics(type(t)(t.vertices, f_in))["volume"] < 0  # written inside out
    write_ply(tmp_path / "torus_in.ply", t.vertices, vertex_normals(t.vertices, f_in), f_in)
    for name, genus in (("sphere_in", 0), ("torus_in", 1)):
        res = reconstruct(tmp_path / f"{name}.ply", config=FAST)
        info = res.report["normals"]
        assert info["source"] == "file" and info["file_normals_flipped"], name
        assert mesh_statistics(res.mesh)["volume"] > 0, name
        topo = res.report["topology"]
        assert topo["watertight"] and topo["genus"] == genus and topo["volume_sign"] > 0, name
        assert any("normals pointed inward" in s for s in res.report["notes"]), name


def test_outward_file_normals_are_kept_without_a_note(tmp_path):
    s = icosphere(3, radius=0.7)
    write_ply(tmp_path / "ico.ply", s.vertices, vertex_normals(s.vertices, s.faces), s.faces)
    res = reconstruct(tmp_path / "ico.ply", config=FAST)
    info = res.report["normals"]
    assert info["method"] == "keep" and not info["file_normals_flipped"] and info["flips"] == 0
    assert mesh_statistics(res.mesh)["volume"] > 0
    assert not any("normals" in s for s in res.report["notes"])
