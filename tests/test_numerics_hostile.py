"""Hostile and careless numbers (issue 16, parts 5 and 6): the kernel cache, the scale of the
coordinates, extreme options, far outliers, the memory model and a closed stdout."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PYTHON = sys.executable

# every module with cached kernels, imported (their kernels are defined at import) in the cache tests
_KERNEL_MODULES = ("recon._unionfind", "recon.extract._kernels", "recon.extract.octree", "recon.io._pcd",
                   "recon.mesh._kernels", "recon.normals._kernels", "recon.sdf._kernels",
                   "recon.sdf._octree_kernels")


def _read_only_copy(tmp_path: Path) -> Path:
    """A copy of the package whose ``__pycache__`` folders cannot be made (a file stands in each)."""
    dst = tmp_path / "site"
    shutil.copytree(ROOT / "recon", dst / "recon", ignore=shutil.ignore_patterns("__pycache__"))
    for d in [dst / "recon", *[p for p in (dst / "recon").iterdir() if p.is_dir()]]:
        (d / "__pycache__").write_text("")
    return dst


def _env(site: Path, **extra) -> dict:
    env = dict(os.environ)
    env.pop("NUMBA_CACHE_DIR", None)
    # as root no permission bit stops a write: a path under a file can never be made
    env.update(PYTHONPATH=str(site), HOME="/dev/null/home", XDG_CACHE_HOME="/dev/null/cache", **extra)
    return env


_IMPORT_AND_CALL = (
    "import importlib, numpy as np, recon\n"
    f"for m in {_KERNEL_MODULES!r}: importlib.import_module(m)\n"
    "from recon.sdf import _kernels\n"
    "assert _kernels.count_finite(np.array([1.0, np.nan], np.float32)) == 1\n"
    "print(recon.KERNEL_CACHE)\n"
)


def test_regression_unwritable_kernel_cache(tmp_path):
    """No writable __pycache__, HOME nor XDG cache: the kernels cache in the temporary folder."""
    site = _read_only_copy(tmp_path)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    r = subprocess.run([PYTHON, "-c", _IMPORT_AND_CALL], env=_env(site, TMPDIR=str(tmp)), cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    chosen = r.stdout.strip().splitlines()[-1]
    assert Path(chosen).parent == tmp
    assert any(Path(chosen).rglob("*.nbi")), "the kernel was not cached in the fallback folder"


def test_regression_unwritable_kernel_cache_unusable_env_dir(tmp_path):
    """NUMBA_CACHE_DIR naming a path that cannot exist, and nowhere writable at all: uncached, no error."""
    site = _read_only_copy(tmp_path)
    code = "import tempfile\ntempfile.gettempdir = lambda: '/dev/null/tmp'\n" + _IMPORT_AND_CALL
    r = subprocess.run([PYTHON, "-c", code], env=_env(site, NUMBA_CACHE_DIR="/dev/null/numba"), cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "uncached"


def test_kernel_cache_keeps_a_usable_env_dir(tmp_path):
    site = _read_only_copy(tmp_path)
    cache = tmp_path / "numba-cache"
    r = subprocess.run([PYTHON, "-c", "import recon; print(recon.KERNEL_CACHE)"],
                       env=_env(site, NUMBA_CACHE_DIR=str(cache)), cwd=tmp_path, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "env"


# ---------------------------------------------------------------- scale of the coordinates


def _sphere(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def _small():
    from recon.config import PipelineConfig

    return PipelineConfig().replace(grid={"resolution": 48})


def _cli(argv, capsys):
    from cli.main import main

    code = main(argv)
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def sphere_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("sphere") / "sphere.npy"
    np.save(path, _sphere())
    return path


@pytest.mark.parametrize("scale, match", [(1e20, "at most 1e\\+12"), (1e25, "at most 1e\\+12")])
def test_regression_huge_coordinates_exit70(tmp_path, capsys, scale, match):
    np.save(tmp_path / "big.npy", _sphere() * scale)
    code, err = _cli(["reconstruct", str(tmp_path / "big.npy"), "-o", str(tmp_path / "m.ply"), "--resolution", "32"],
                     capsys)
    assert code == 3, err
    assert "big.npy" in err and "bounding box" in err and "internal error" not in err
    import re

    assert re.search(match, err)


@pytest.mark.parametrize("scale", [1e-25, 1e-14])
def test_regression_tiny_coordinates_exit70(tmp_path, capsys, scale):
    np.save(tmp_path / "small.npy", _sphere() * scale)
    code, err = _cli(["reconstruct", str(tmp_path / "small.npy"), "-o", str(tmp_path / "m.ply"), "--resolution",
                      "32"], capsys)
    assert code == 3, err
    assert "small.npy" in err and "at least 1e-12" in err


def test_regression_unresolvable_offset(tmp_path, capsys):
    np.save(tmp_path / "far.npy", _sphere() + 1e12)
    code, err = _cli(["reconstruct", str(tmp_path / "far.npy"), "-o", str(tmp_path / "m.ply"), "--resolution", "32"],
                     capsys)
    assert code == 3, err
    assert "lies 1e+12 from the origin" in err


def test_scale_check_in_the_samplers():
    from recon.errors import InvalidInputError
    from recon.sdf.grid import check_scale, sample_sdf
    from recon.sdf.octree import sample_sdf_octree

    p = _sphere(500)
    assert check_scale(p) == pytest.approx(2.0, rel=0.01)
    assert check_scale(p * 1e9 + 1e15) > 0  # large but resolvable
    for bad in (p * 1e20, p * 1e-25):
        with pytest.raises(InvalidInputError, match="bounding box"):
            sample_sdf(bad, p, resolution=16)
        with pytest.raises(InvalidInputError, match="bounding box"):
            sample_sdf_octree(bad, p, depth=4)


# ---------------------------------------------------------------- extreme options


@pytest.mark.parametrize("value, match", [
    ("0", "must be positive"), ("-1", "must be positive"), ("nan", "finite"), ("inf", "finite"),
    ("-inf", "finite"), ("1e-30", "cells along"), ("1e-300", "cells along"), ("1e30", "larger than"),
    ("1e308", "larger than"), ("5", "larger than"),
])
def test_regression_extreme_voxel_size(sphere_file, tmp_path, capsys, value, match):
    code, err = _cli(["reconstruct", str(sphere_file), "-o", str(tmp_path / "m.ply"), f"--voxel-size={value}"],
                     capsys)
    assert code == 3, err
    assert match in err and "internal error" not in err


@pytest.mark.parametrize("yaml_text, code_expected, match", [
    ("sdf:\n  band: 1.0e+30\n", 3, "band 1e+30"),
    ("sdf:\n  band: 1000.0\n", 3, "narrower band"),
    ("sdf:\n  band: 1.0e-30\n", 3, "at least a cell diagonal"),
    ("sdf:\n  k: 1000000000000\n", 3, "need more than k="),
    ("normals:\n  k: 1000000000\n", 3, "need at least"),
    ("normals:\n  k: 3\n", 0, ""),  # fewer normals neighbours than sdf.k: the spacing searches its own
    ("clean:\n  voxel_size: 1.0e-30\n", 3, "too small for coordinates"),
    ("clean:\n  voxel_size: 1.0e+30\n", 3, "only 8 usable points"),
    ("clean:\n  far_outlier_factor: .nan\n", 3, "finite"),
    ("grid:\n  max_memory_gb: 1.0e-300\n", 6, "over the memory limit"),  # the reader's bound refuses first
    ("grid:\n  resolution: 9\n", 3, "cannot hold"),
])
def test_regression_extreme_config_values(sphere_file, tmp_path, capsys, yaml_text, code_expected, match):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml_text + ("grid:\n  resolution: 24\n" if "grid:" not in yaml_text else ""))
    code, err = _cli(["reconstruct", str(sphere_file), "-o", str(tmp_path / "m.ply"), "--config", str(cfg)], capsys)
    assert code == code_expected, err
    assert match in err


# ---------------------------------------------------------------- far outliers, mixtures of scales


def test_regression_far_outlier_seven_vertex_mesh(tmp_path, capsys):
    from recon.mesh.topology import analyze_mesh
    from recon.pipeline import reconstruct

    np.save(tmp_path / "s.npy", np.vstack([_sphere(), [[1e6, 0, 0]]]))
    res = reconstruct(tmp_path / "s.npy", config=_small())
    topo = analyze_mesh(res.mesh)
    assert topo["watertight"] and topo["genus"] == 0 and topo["components"] == 1
    assert res.mesh.n_vertices > 1000
    assert np.abs(res.mesh.vertices).max() < 1.2
    clean = res.report["input"]["clean"]
    assert clean["far_outliers"] == 1 and res.report["input"]["dropped"] == 1
    assert any("dropped 1 far outlier" in n for n in res.report["notes"])
    assert not any("open" in n for n in res.report["notes"])


def test_far_outliers_kept_when_they_are_many_or_off():
    from recon.io.points import PointCloud, clean_points

    p = _sphere(2000)
    stray = np.vstack([p, 1e5 + np.arange(15.0).reshape(5, 3)])
    out, info = clean_points(PointCloud(stray))
    assert info["far_outliers"] == 5 and out.n_points == 2000
    out, info = clean_points(PointCloud(stray), far_outlier_factor=None)
    assert info["far_outliers"] == 0 and out.n_points == 2005
    # 3 % of the points far away is a part of the data, not stray points: kept
    many = np.vstack([p, p[:60] * 0.01 + 1e5])
    out, info = clean_points(PointCloud(many))
    assert info["far_outliers"] == 0 and out.n_points == 2060
    # stray points on every side, more than 1 % in all: too many to be strays, kept and flagged
    sides = np.vstack([p, *[1e5 * np.eye(3)[a] * s + np.arange(36.0).reshape(12, 3)
                            for a in range(3) for s in (-1, 1)]])
    out, info = clean_points(PointCloud(sides))
    assert info["far_outliers"] == 0 and out.n_points == 2072 and info["far_outlier_info"]["mixture"]
    # a legitimate elongated cloud is not cut
    rod = np.random.default_rng(1).uniform(-1, 1, (3000, 3)) * [100, 1, 1]
    assert clean_points(PointCloud(rod))[1]["far_outliers"] == 0


def test_regression_mixture_of_scales_note(tmp_path):
    from recon.pipeline import reconstruct

    from recon.errors import InvalidInputError, NoSurfaceError

    # a unit sphere and a sphere of radius 100, 1e4 apart: at 48 cells neither leaves a surface
    np.save(tmp_path / "two.npy", np.vstack([_sphere(), _sphere(seed=1) * 100 + [1e4, 0, 0]]))
    with pytest.raises((InvalidInputError, NoSurfaceError), match="mixture of scales: the cloud has 2 separate parts"):
        reconstruct(tmp_path / "two.npy", config=_small())
    # a big sphere beside a small one: the big one's mesh, and a note on the small one
    np.save(tmp_path / "pair.npy", np.vstack([_sphere() * 100, _sphere(seed=1) + [1e3, 0, 0]]))
    res = reconstruct(tmp_path / "pair.npy", config=_small())
    notes = [n for n in res.report["notes"] if n.startswith("mixture of scales")]
    assert notes and "2 separate parts" in notes[0] and "3000 points" in notes[0]
    # one object alone: no such note
    np.save(tmp_path / "one.npy", _sphere())
    assert not any("mixture" in n for n in reconstruct(tmp_path / "one.npy", config=_small()).report["notes"])


# ---------------------------------------------------------------- closed stdout


def test_regression_closed_stdout(sphere_file, tmp_path):
    out = tmp_path / "m.ply"
    cmd = (f"exec 1>&-; PYTHONPATH={ROOT} {PYTHON} -m cli.main reconstruct {sphere_file} -o {out} "
           "--resolution 16 --json")
    r = subprocess.run(["bash", "-c", cmd], capture_output=False, stderr=subprocess.PIPE, text=True, timeout=300)
    assert r.returncode == 4, r.stderr
    assert "standard output is closed" in r.stderr and "internal error" not in r.stderr
    assert out.exists()  # the work was done; only its printing failed
    r = subprocess.run(["bash", "-c", cmd.replace("exec 1>&-;", "exec 1>&- 2>&-;")], timeout=300)
    assert r.returncode == 4


# ---------------------------------------------------------------- the memory model


_MEASURE = (
    "import json, sys\n"
    "from recon.config import PipelineConfig\n"
    "from recon.pipeline import reconstruct\n"
    "cfg = PipelineConfig().replace(grid={'resolution': int(sys.argv[2])}, sdf={'close_holes': sys.argv[3] == '1'})\n"
    "r = reconstruct(sys.argv[1], config=cfg).report\n"
    "print(json.dumps([r['peak_memory_mb'], r['grid']['predicted_memory_mb']]))\n"
)


@pytest.fixture(scope="module")
def torus_file(tmp_path_factory):
    from recon.synthetic import Torus, sample_surface

    p, n = sample_surface(Torus(), 20000, seed=1)
    path = tmp_path_factory.mktemp("torus") / "torus.npy"
    np.save(path, np.hstack([p, n]))
    return path


@pytest.mark.parametrize("resolution, close_holes", [(64, False), (128, False), (192, False), (256, False),
                                                     (128, True)])
def test_regression_memory_prediction_below_peak(torus_file, resolution, close_holes):
    """The whole process's peak RSS (each run in a fresh process) is at most the prediction."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([PYTHON, "-c", _MEASURE, str(torus_file), str(resolution), "1" if close_holes else "0"],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    import json

    peak, predicted = json.loads(r.stdout.strip().splitlines()[-1])
    assert peak <= predicted, (peak, predicted)
    assert predicted <= 3 * peak, (peak, predicted)
