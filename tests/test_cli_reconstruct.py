"""``recon reconstruct`` as a user meets it: exit codes, one-line errors, atomic outputs, --json."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from tests.test_pipeline import sphere_cloud

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def sphere_xyz(tmp_path_factory):
    cloud = sphere_cloud(n=4000)
    p = tmp_path_factory.mktemp("in") / "sphere.xyz"
    np.savetxt(p, np.hstack([cloud.points, cloud.normals]), fmt="%.9f")
    return p


def run_cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_reconstruct_json(sphere_xyz, tmp_path, capsys):
    out = tmp_path / "m.obj"
    code, stdout, err = run_cli(capsys, "reconstruct", str(sphere_xyz), "-o", str(out), "--resolution", "32", "--json")
    assert code == 0, err
    rep = json.loads(stdout)
    assert rep["mesh"]["path"] == str(out) and out.is_file()
    assert rep["grid"]["resolution"] == 32 and rep["topology"]["watertight"]
    assert (tmp_path / "m.report.json").is_file()


def test_reconstruct_human_summary(sphere_xyz, tmp_path, capsys):
    out = tmp_path / "m.stl"
    code, stdout, _ = run_cli(capsys, "reconstruct", str(sphere_xyz), "-o", str(out), "--resolution", "24")
    assert code == 0
    assert "watertight" in stdout and str(out) in stdout


@pytest.mark.parametrize(
    "make_input, extra, code, pattern",
    [
        (lambda d: d / "missing.ply", [], 4, r"missing\.ply"),
        (lambda d: _write(d / "garbage.ply", b"this is not a ply\n"), [], None, r"garbage\.ply"),
        (lambda d: _write(d / "empty.xyz", b""), [], 3, r"empty\.xyz"),
        (lambda d: _write(d / "cols.xyz", b"1 2\n3 4\n"), [], 3, r"cols\.xyz"),
        (lambda d: _write(d / "scan.weird", b"1 2 3\n"), [], 4, r"scan\.weird"),
    ],
)
def test_bad_input_is_one_line_and_leaves_no_output(tmp_path, capsys, make_input, extra, code, pattern):
    import re

    src = make_input(tmp_path)
    out = tmp_path / "out" / "mesh.ply"
    got, stdout, err = run_cli(capsys, "reconstruct", str(src), "-o", str(out), *extra)
    assert got in ((3, 4) if code is None else (code,)), err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and re.search(pattern, lines[0]) and "Traceback" not in err
    assert not out.exists() and not (tmp_path / "out" / "mesh.report.json").exists()


def test_bad_output_extension_is_refused_before_work(sphere_xyz, tmp_path, capsys):
    code, _, err = run_cli(capsys, "reconstruct", str(sphere_xyz), "-o", str(tmp_path / "mesh.xyz"))
    assert code == 3 and "mesh.xyz" in err and "expected one of" in err


def test_bad_config_key_is_named(sphere_xyz, tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("grid:\n  resolutoin: 32\n")
    code, _, err = run_cli(capsys, "reconstruct", str(sphere_xyz), "-o", str(tmp_path / "m.ply"), "--config", str(cfg))
    # where and what was expected, not the misspelt key itself (a config's text is never echoed)
    assert code == 3 and "line 2, column 3: unknown key in section 'grid'" in err and "resolutoin" not in err


def _write(p: Path, data: bytes) -> Path:
    p.write_bytes(data)
    return p


def test_console_script_help_and_exit_code(tmp_path):
    exe = Path(sys.executable).parent / "recon"
    for cmd in (["--help"], ["reconstruct", "--help"]):
        r = subprocess.run([str(exe), *cmd], capture_output=True, text=True)
        assert r.returncode == 0 and "usage" in r.stdout
    r = subprocess.run([str(exe), "reconstruct", str(tmp_path / "nope.ply"), "-o", str(tmp_path / "m.ply")],
                       capture_output=True, text=True)
    assert r.returncode == 4 and r.stderr.count("\n") == 1 and "nope.ply" in r.stderr


def test_reconstruct_octree_flags(sphere_xyz, tmp_path, capsys):
    out = tmp_path / "o.ply"
    code, stdout, err = run_cli(capsys, "reconstruct", str(sphere_xyz), "-o", str(out), "--grid", "octree",
                                "--depth", "5", "--json")
    assert code == 0, err
    rep = json.loads(stdout)
    assert rep["grid"]["kind"] == "octree" and rep["grid"]["resolution"] == 32 and rep["topology"]["watertight"]
    code, _, err = run_cli(capsys, "reconstruct", str(sphere_xyz), "-o", str(out), "--grid", "octree",
                           "--depth", "5", "--close-holes")
    assert code == 3 and "close_holes" in err


def test_a_grid_too_big_for_memory_is_refused_before_work(sphere_xyz, tmp_path, capsys):
    out = tmp_path / "big.ply"
    # 2049^3 grid points: tens of GB, far over half of this machine's memory
    code, _, err = run_cli(capsys, "reconstruct", str(sphere_xyz), "-o", str(out), "--resolution", "2048")
    assert code == 6 and "max_memory" in err and err.count("\n") == 1
    assert not out.exists()
    cfg = tmp_path / "limit.yaml"
    cfg.write_text("grid:\n  max_memory_gb: 0.01\n")
    code, _, err = run_cli(capsys, "reconstruct", str(sphere_xyz), "-o", str(out), "--config", str(cfg))
    assert code == 6 and not out.exists()


def test_a_default_run_does_not_import_scipy_spatial(sphere_xyz, tmp_path):
    # scipy.spatial (and the scipy.sparse, linalg and special it pulls in) costs ~0.3 s of every
    # command's start; the default path has its own kNN, distances and fallbacks for the few
    # isolated points, and imports it only where a fallback needs a tree; and scipy.linalg, which
    # numba's BLAS check would import (~0.3 s) but for recon's preload of cython_blas alone
    code = ("import sys, runpy; sys.argv = ['recon', 'reconstruct', sys.argv[1], '-o', sys.argv[2], "
            "'--resolution', '32']\n"
            "try:\n    runpy.run_module('cli.main', run_name='__main__')\nexcept SystemExit as e:\n"
            "    assert not e.code, e.code\n"
            "print(sorted(m for m in sys.modules if m.startswith(('scipy.spatial', 'scipy.sparse', 'scipy.linalg'))\n"
            "             and m != 'scipy.linalg.cython_blas'))\n")
    r = subprocess.run([sys.executable, "-c", code, str(sphere_xyz), str(tmp_path / "m.ply")], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]"
