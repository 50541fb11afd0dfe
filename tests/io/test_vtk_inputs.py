"""VTK point sets as inputs (issue 14): legacy ``.vtk`` and XML ``.vtp``/``.vtu``, written here
with meshio and pyvista, read back like the same points in PLY; bad ones refused with one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import meshio
import numpy as np
import pytest
import pyvista as pv

from recon.config import PipelineConfig
from recon.errors import InvalidInputError, ReconIOError
from recon.io.points import read_points
from recon.pipeline import reconstruct
from tests.hostile import formats as F

ROOT = Path(__file__).resolve().parents[2]
CFG = PipelineConfig().replace(grid={"resolution": 32})
P, N = F.sphere_points(2000, seed=6, center=(0.3, -0.2, 0.1))
RGB = (np.abs(N) * 255).astype(np.uint8)


def _meshio(path, binary=True, cells=None):
    cells = cells if cells is not None else [("vertex", np.arange(len(P))[:, None])]
    meshio.write(path, meshio.Mesh(P, cells, point_data={"Normals": N, "RGB": RGB}), binary=binary)


def _pyvista(path, binary=True):
    cloud = pv.PolyData(P)
    cloud.point_data["normals"] = N
    cloud.point_data["Colors"] = RGB
    cloud.save(path, binary=binary)


WRITERS = {
    "legacy_binary.vtk": lambda p: _meshio(p, True),
    "legacy_ascii.vtk": lambda p: _meshio(p, False),
    "grid.vtu": lambda p: _meshio(p, True),
    "cloud.vtp": lambda p: _pyvista(p, True),
    "polydata.vtk": lambda p: _pyvista(p, True),
}


@pytest.mark.parametrize("name", sorted(WRITERS))
def test_vtk_point_sets_read_with_normals_and_colours(tmp_path, name):
    f = tmp_path / name
    WRITERS[name](str(f))
    cloud = read_points(f)
    np.testing.assert_allclose(cloud.points, P, rtol=0, atol=1e-15 if "ascii" not in name else 1e-9)
    np.testing.assert_allclose(cloud.normals, N, atol=1e-9)
    np.testing.assert_allclose(cloud.colors, RGB / 255.0)
    assert cloud.info["format"] == "vtk" and "note" not in cloud.info


def test_vtk_reconstructs_like_the_same_points_in_ply(tmp_path):
    f = tmp_path / "cloud.vtp"
    WRITERS["cloud.vtp"](str(f))
    ply = tmp_path / "same.ply"
    ply.write_bytes(F.ply_points(P, normals=N, dtype="double"))
    a, b = reconstruct(f, config=CFG), reconstruct(ply, config=CFG)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
    assert a.mesh.n_faces > 500


def test_vtk_surface_mesh_read_as_its_points(tmp_path):
    sphere = pv.Sphere(theta_resolution=24, phi_resolution=24)
    for name in ("sphere.vtp", "sphere.vtk"):
        sphere.save(tmp_path / name)
    meshio.write(tmp_path / "sphere.vtu", meshio.Mesh(sphere.points, [("triangle", sphere.regular_faces)]))
    for name in ("sphere.vtp", "sphere.vtk", "sphere.vtu"):
        cloud = read_points(tmp_path / name)
        np.testing.assert_allclose(cloud.points, sphere.points, rtol=0, atol=1e-6)
        assert cloud.info["cells"] == sphere.n_cells
        assert f"{sphere.n_cells} surface or volume cells were not used" in cloud.info["note"]


def _bad(tmp_path) -> dict:
    _meshio(str(tmp_path / "ok.vtk"), True)
    _meshio(str(tmp_path / "ok.vtu"), True)
    _pyvista(str(tmp_path / "ok.vtp"), True)
    legacy, vtu, vtp = ((tmp_path / f"ok.{e}").read_bytes() for e in ("vtk", "vtu", "vtp"))
    _pyvista(str(tmp_path / "poly_ascii.vtk"), False)
    _pyvista(str(tmp_path / "poly_binary.vtk"), True)
    poly_ascii, poly_binary = ((tmp_path / f"poly_{e}.vtk").read_bytes() for e in ("ascii", "binary"))
    rng = np.random.default_rng(3)
    return {
        "random.vtk": (rng.integers(0, 256, 3000, dtype=np.uint8).tobytes(), InvalidInputError, "not a legacy VTK"),
        "random.vtp": (rng.integers(0, 256, 3000, dtype=np.uint8).tobytes(), InvalidInputError, "not a VTK XML"),
        "wrong_magic.vtk": (b"# vtk DataFile Versoin" + legacy[22:], InvalidInputError, "not a legacy VTK"),
        "bad_dataset.vtk": (legacy.replace(b"UNSTRUCTURED_GRID", b"SECRET_GRID", 1), InvalidInputError, "line 4"),
        "truncated.vtk": (legacy[: len(legacy) // 3], ReconIOError, "meshio refused"),
        "truncated.vtu": (vtu[: len(vtu) // 2], ReconIOError, "meshio refused"),
        # VTK's legacy PolyData reader fills a short POINTS section without a word: counted first
        "truncated_polydata_ascii.vtk": (poly_ascii[: len(poly_ascii) // 4], ReconIOError,
                                         r"POINTS 2000 \(line 5\) needs 6000 numbers"),
        "truncated_polydata_binary.vtk": (poly_binary[: len(poly_binary) // 4], ReconIOError,
                                          r"POINTS 2000 \(line 5\) needs 48,000 bytes"),
        "truncated_polydata_later.vtk": (poly_binary[: len(poly_binary) // 2], ReconIOError, "cannot read VTK"),
        "truncated.vtp": (vtp[: len(vtp) // 2], ReconIOError, "cannot read VTK"),
        "no_points.vtp": (b'<?xml version="1.0"?>\n<VTKFile type="PolyData" version="0.1"><PolyData>'
                          b'<Piece NumberOfPoints="0" NumberOfVerts="0"></Piece></PolyData></VTKFile>\n',
                          InvalidInputError, "holds no points"),
    }


@pytest.mark.timeout(120)
def test_regression_vtk_bad_files_refused_with_one_line(tmp_path):
    """Each bad VTK file gives its error (a short POINTS section too:
    ``vtk_legacy_polydata_truncated_read_silently``), one line, nothing of the file quoted."""
    for name, (data, exc, match) in _bad(tmp_path).items():
        f = tmp_path / name
        f.write_bytes(data)
        with pytest.raises(exc, match=match) as info:
            read_points(f)
        msg = str(info.value)
        assert "\n" not in msg and msg.startswith(str(f)) and "SECRET" not in msg, (name, msg)


@pytest.mark.timeout(120)
def test_regression_vtk_bad_files_cli_exit_codes(tmp_path):
    bad = _bad(tmp_path)
    for name, code in (("random.vtk", 3), ("truncated.vtp", 4)):
        (tmp_path / name).write_bytes(bad[name][0])
        proc = subprocess.run([sys.executable, "-m", "cli.main", "reconstruct", name, "-o", "out.ply"], cwd=tmp_path,
                              capture_output=True, text=True, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
                              timeout=120)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == code, (name, proc.returncode, proc.stderr)
        assert len(lines) == 1 and name in lines[0], (name, proc.stderr)


def test_regression_vtk_compressed_points_past_the_memory_limit(tmp_path):
    """2 million zero points in a 100 kB zlib-compressed .vtu: refused by the figure (exit 6), the
    decode bounded by the child's cap, the parent never holding them."""
    from recon.errors import ResourceLimitError

    f = tmp_path / "bomb.vtu"
    meshio.write(f, meshio.Mesh(np.zeros((2_000_000, 3)), [("vertex", np.zeros((1, 1), int))]), compression="zlib")
    assert f.stat().st_size < 1_000_000
    with pytest.raises(ResourceLimitError, match=r"2,000,000 points\), over the memory limit of 16\.0 MiB"):
        read_points(f, max_memory=16 * 2**20)


def test_vtk_surface_meshes_for_recon_check(tmp_path):
    """read_mesh (and `recon check`) read VTK surfaces: polygons, and triangle strips turned with
    recon's strip rule (VTK's own stripper's output comes back closed and consistently oriented)."""
    from recon.io.mesh import read_mesh
    from recon.mesh.topology import analyze_mesh

    sphere = pv.Sphere(theta_resolution=16, phi_resolution=16)
    sphere.save(tmp_path / "sphere.vtp")
    sphere.save(tmp_path / "sphere.vtk")
    sphere.strip().save(tmp_path / "strips.vtp")
    meshio.write(tmp_path / "sphere.vtu", meshio.Mesh(sphere.points, [("triangle", sphere.regular_faces)]))
    expect = {tuple(np.roll(t, -int(np.argmin(t)))) for t in sphere.regular_faces.tolist()}
    for name in ("sphere.vtp", "sphere.vtk", "strips.vtp", "sphere.vtu"):
        mesh = read_mesh(tmp_path / name)
        rep = analyze_mesh(mesh)
        assert rep["watertight"] and rep["oriented"] and rep["volume_sign"] > 0, name
        assert mesh.n_faces == sphere.n_cells
        if name != "strips.vtp":
            assert {tuple(np.roll(t, -int(np.argmin(t)))) for t in mesh.faces.tolist()} == expect, name
    _pyvista(str(tmp_path / "cloud.vtp"))
    with pytest.raises(InvalidInputError, match="no faces"):
        read_mesh(tmp_path / "cloud.vtp")
    proc = subprocess.run([sys.executable, "-m", "cli.main", "check", "strips.vtp"], cwd=tmp_path,
                          capture_output=True, text=True, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
                          timeout=120)
    assert proc.returncode == 0 and "watertight" in proc.stdout, (proc.returncode, proc.stdout, proc.stderr)
