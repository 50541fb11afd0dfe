"""``recon check``: exit codes, JSON shape, cross-check output, bad files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cli.main import main
from recon.io.mesh import write_mesh
from tests.mesh_fixtures import FIXTURES

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def meshes(tmp_path):
    out = {}
    for name in ("torus", "open_cone", "bowtie", "double_torus"):
        out[name] = str(write_mesh(tmp_path / f"{name}.ply", FIXTURES[name]()))
    return out


def test_watertight_exit_0_and_json(meshes, capsys):
    assert main(["check", "--json", meshes["torus"], meshes["double_torus"]]) == 0
    data = json.loads(capsys.readouterr().out)
    assert [d["path"] for d in data] == [meshes["torus"], meshes["double_torus"]]
    assert [d["topology"]["genus"] for d in data] == [1, 2]
    assert data[0]["statistics"]["n_faces"] == 576 and data[0]["topology"]["watertight"] is True
    from recon.mesh.topology import analyze_mesh

    assert set(data[0]["topology"]) == set(analyze_mesh(FIXTURES["torus"]()))


def test_not_watertight_exit_1_and_summary_names_defects(meshes, capsys):
    assert main(["check", meshes["torus"], meshes["open_cone"], meshes["bowtie"]]) == 1
    out = capsys.readouterr().out
    assert f"{meshes['torus']}: watertight" in out
    assert f"{meshes['open_cone']}: NOT watertight" in out
    assert "8 boundary edges in 1 loops [8]" in out
    assert "1 non-manifold vertices, e.g. [0]" in out


def test_bad_file_is_reported_and_the_others_still_checked(meshes, tmp_path, capsys):
    bad = tmp_path / "broken.off"
    bad.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 9\n")
    code = main(["check", "--json", str(tmp_path / "missing.ply"), str(bad), meshes["torus"]])
    cap = capsys.readouterr()
    assert code == 4  # the first failure: an unreadable file
    data = json.loads(cap.out)
    assert "missing.ply" in data[0]["error"] and "vertex index 9" in data[1]["error"]
    assert data[2]["topology"]["watertight"] is True
    err = cap.err.strip().splitlines()
    assert len(err) == 2 and "missing.ply" in err[0] and "broken.off" in err[1]


def test_cross_check_explains_disagreements(tmp_path, capsys):
    p = str(write_mesh(tmp_path / "flip.ply", FIXTURES["flipped_face"]()))
    assert main(["check", "--cross-check", p]) == 1
    out = capsys.readouterr().out
    assert "trimesh disagrees on watertight (recon False, trimesh True)" in out
    assert "ignores orientation" in out
    assert main(["check", "--json", "--cross-check", p]) == 1
    cc = json.loads(capsys.readouterr().out)[0]["cross_check"]
    assert cc["open3d"]["is_edge_manifold"] is True
    assert all("why" in c for c in cc["comparisons"] if not c["agree"])


def test_console_script(meshes):
    exe = Path(sys.executable).parent / "recon"
    r = subprocess.run([str(exe), "check", "--json", meshes["open_cone"]], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 1, r.stderr
    assert json.loads(r.stdout)[0]["topology"]["boundary_loops"] == 1
