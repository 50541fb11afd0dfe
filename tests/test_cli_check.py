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


def test_regression_check_prints_nothing_after_bad_file(meshes, tmp_path, monkeypatch, capsys):
    """A recon bug on one file: an error entry and exit 70, the other files still checked and printed."""
    import recon.io.mesh as io_mesh

    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\n")
    real = io_mesh.read_mesh
    seen, seen_err = [], []

    def buggy(path, *a, **k):
        cap = capsys.readouterr()  # what was printed before this file was read
        seen.append(cap.out)
        seen_err.append(cap.err)
        if str(path) == str(bad):
            raise RuntimeError("secret-token-from-file")
        return real(path, *a, **k)

    monkeypatch.setattr(io_mesh, "read_mesh", buggy)
    code = main(["check", meshes["torus"], str(bad), meshes["open_cone"]])
    cap = capsys.readouterr()
    assert code == 70
    assert f"{meshes['torus']}: watertight" in seen[1]  # printed as soon as it was done
    assert f"{bad}: error: internal error: RuntimeError" in seen[2]
    assert f"{meshes['open_cone']}: NOT watertight" in cap.out
    err = "".join(seen_err) + cap.err
    assert "secret-token-from-file" not in cap.out + err + "".join(seen)
    assert "bad.ply" in err and "internal error" in err
    code = main(["check", "--json", meshes["torus"], str(bad), meshes["open_cone"]])
    data = json.loads(capsys.readouterr().out)
    assert code == 70 and [("error" in d) for d in data] == [False, True, False]


def test_regression_check_empty_file_is_valid_mesh(meshes, tmp_path, capsys):
    """An empty file, a non-mesh file, a mesh without faces: error entries (exit 3 or 4), never a valid empty mesh."""
    empty_obj = tmp_path / "empty.obj"
    empty_obj.write_text("")
    verts_only = tmp_path / "points.obj"
    verts_only.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    code = main(["check", "--json", str(empty_obj), str(verts_only), meshes["torus"]])
    data = json.loads(capsys.readouterr().out)
    assert code in (3, 4)
    assert "error" in data[0] and "error" in data[1]
    assert data[2]["topology"]["watertight"] is True
    assert main(["check", str(verts_only)]) == 3
    assert "no faces" in capsys.readouterr().err


def test_cross_check_peer_crash_keeps_verdict(meshes, monkeypatch, capsys):
    monkeypatch.setenv("RECON_PEER_FAULT", "open3d:segv")
    assert main(["check", "--cross-check", meshes["open_cone"]]) == 1
    out = capsys.readouterr().out
    assert f"{meshes['open_cone']}: NOT watertight" in out
    assert "open3d: crashed (SIGSEGV)" in out
    assert main(["check", "--json", "--cross-check", "--peer-timeout", "120", meshes["torus"]]) == 0
    cc = json.loads(capsys.readouterr().out)[0]["cross_check"]
    status = {p["peer"]: p["status"] for p in cc["peers"]}
    assert status["open3d"].startswith("crashed (SIGSEGV)") and status["trimesh"] == "ok"
    assert cc["timeout"] == 120.0


def test_cross_check_degenerate_face_obj_via_cli(tmp_path, capsys):
    p = tmp_path / "deg.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 1 2\n")
    assert main(["check", "--cross-check", str(p)]) == 1
    out = capsys.readouterr().out
    assert f"{p}: NOT watertight" in out and "1 degenerate faces" in out
    assert "crashed" not in out


def test_peer_timeout_must_be_positive(meshes, capsys):
    with pytest.raises(SystemExit) as e:
        main(["check", "--cross-check", "--peer-timeout", "-1", meshes["torus"]])
    assert e.value.code == 2


def test_self_intersections_are_checked_by_default(tmp_path, capsys):
    """Two interpenetrating tetrahedra: each closed and manifold, but crossing; the rotated,
    twice-subdivided cube (coplanar neighbours) stays watertight, with no false crossing."""
    import numpy as np

    from recon.mesh.mesh import Mesh
    from tests.mesh.test_intersect import midpoint_subdivide, rotation
    from tests.mesh_fixtures import cube, tetrahedron

    a = tetrahedron()
    crossing = tmp_path / "crossing.ply"
    write_mesh(crossing, Mesh(np.concatenate([a.vertices, a.vertices + 0.2]), np.concatenate([a.faces, a.faces + 4])))
    c = cube()
    flat = tmp_path / "cube.ply"
    write_mesh(flat, midpoint_subdivide(Mesh((c.vertices - 0.5) @ rotation().T * 3.7 + 11.0, c.faces), 2))

    assert main(["check", str(crossing), "--json"]) == 1
    (item,) = json.loads(capsys.readouterr().out)
    assert item["topology"]["self_intersecting_faces"] == 4 and not item["topology"]["watertight"]
    assert main(["check", str(crossing), "--no-self-intersections", "--json"]) == 0
    (item,) = json.loads(capsys.readouterr().out)
    assert item["topology"]["watertight"] and item["topology"].get("self_intersecting_faces") in (None, 0)
    assert main(["check", str(flat)]) == 0
    assert "watertight" in capsys.readouterr().out
