"""E57 input (issue 14): every scan of a file, each moved by its pose into the world frame, the
scan's position as each point's viewpoint; bad files refused with one line and a documented exit.

The files are written here with pye57 (scans in their own frame plus a pose); the expected world
points are computed by hand from the quaternion.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from recon.config import PipelineConfig
from recon.errors import InvalidInputError, ReconIOError, ResourceLimitError
from recon.io.points import read_points
from recon.pipeline import reconstruct
from tests.hostile import formats as F

ROOT = Path(__file__).resolve().parents[2]
CFG = PipelineConfig().replace(grid={"resolution": 32})


def _rot(q):
    """Rotation matrix of a unit quaternion (w, x, y, z), written out independently of recon's."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z]])


def _quat(axis, angle):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def _two_scans():
    """A sphere seen by two scanners on opposite sides: each scan holds the half facing it, in its
    own frame (world = R @ local + t), and the scanner stands at t."""
    pts, nrm = F.sphere_points(3000, seed=3, radius=1.0, center=(0.1, 0.2, -0.1))
    scans = []
    for k, (pos, q) in enumerate((((3.0, 0.5, 0.0), _quat((0, 0, 1), 0.7)),
                                  ((-3.0, -0.2, 0.4), _quat((1, 1, 0), -1.1)))):
        pos = np.asarray(pos)
        seen = ((pos - pts) * nrm).sum(axis=1) > 0.05
        local = (pts[seen] - pos) @ _rot(q)  # R^T (world - t), row-wise
        scans.append({"points": local, "rotation": q, "translation": pos})
    return scans


def _world(scans):
    """The points as the file stores them (float32) moved by hand, their viewpoints, scan index."""
    world, vp, idx = [], [], []
    for i, s in enumerate(scans):
        p32 = np.asarray(s["points"], np.float32).astype(np.float64)
        world.append(p32 @ _rot(s["rotation"]).T + s["translation"])
        vp.append(np.broadcast_to(s["translation"], p32.shape))
        idx.append(np.full(len(p32), i))
    return np.concatenate(world), np.concatenate(vp), np.concatenate(idx)


def _cli(*argv, cwd):
    proc = subprocess.run([sys.executable, "-m", "cli.main", *argv], cwd=cwd, capture_output=True, text=True,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, timeout=120)
    return proc.returncode, proc.stderr


def test_e57_scans_with_poses_in_world_frame(tmp_path):
    scans = _two_scans()
    scans[0]["intensity"] = np.linspace(0.0, 1.0, len(scans[0]["points"]))
    scans[1]["intensity"] = np.full(len(scans[1]["points"]), 0.25)
    f = tmp_path / "two.e57"
    f.write_bytes(F.e57_scans(scans))
    cloud = read_points(f)
    world, vp, idx = _world(scans)
    assert cloud.n_points == len(world)
    np.testing.assert_allclose(cloud.points, world, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(cloud.viewpoints, vp)
    np.testing.assert_array_equal(cloud.scan_index, idx)
    assert cloud.info["format"] == "e57" and cloud.info["scans"] == 2
    assert cloud.info["scan_points"] == [len(s["points"]) for s in scans]
    intensity = np.concatenate([np.float32(s["intensity"]) for s in scans])
    np.testing.assert_allclose(cloud.info["intensity"], intensity, rtol=1e-6)
    assert cloud.colors is None


def test_e57_reconstructs_like_the_same_points_in_ply(tmp_path):
    """The E57 and a PLY of the same world points with the same viewpoints give the same mesh."""
    scans = _two_scans()
    f = tmp_path / "two.e57"
    f.write_bytes(F.e57_scans(scans))
    from_e57 = reconstruct(f, config=CFG)
    cloud = read_points(f)
    ply = tmp_path / "same.ply"
    ply.write_bytes(F.ply_points(cloud.points, dtype="double"))
    same = read_points(ply)
    _, vp, idx = _world(scans)
    same.viewpoints, same.scan_index = vp, idx
    from_ply = reconstruct(same, config=CFG)
    assert from_e57.report["normals"]["method"] == "viewpoint"
    np.testing.assert_array_equal(from_e57.mesh.vertices, from_ply.mesh.vertices)
    np.testing.assert_array_equal(from_e57.mesh.faces, from_ply.mesh.faces)
    assert from_e57.mesh.n_faces > 500


def test_e57_one_scan_colours_and_invalid_points(tmp_path):
    p, _ = F.sphere_points(400, seed=1)
    rng = np.random.default_rng(0)
    colors = rng.integers(0, 256, (400, 3)).astype(np.uint8)
    invalid = np.zeros(400, np.int8)
    invalid[::7] = 2  # no position
    f = tmp_path / "one.e57"
    f.write_bytes(F.e57_scans([{"points": p, "colors": colors, "invalid": invalid}]))
    cloud = read_points(f)
    keep = invalid == 0
    assert cloud.n_points == keep.sum()
    assert cloud.info["invalid_state"] == (~keep).sum() == cloud.info["non_finite_dropped"]
    assert cloud.info["points_read"] == 400
    np.testing.assert_allclose(cloud.points, p.astype(np.float32)[keep], rtol=0, atol=0)
    np.testing.assert_allclose(cloud.colors, colors[keep] / 255.0)  # pye57 writes colour limits 0..255
    np.testing.assert_array_equal(cloud.viewpoints, 0.0)  # no translation: the scanner at the origin


def test_e57_spherical_scan(tmp_path):
    rng = np.random.default_rng(2)
    rae = np.stack([rng.uniform(1, 5, 500), rng.uniform(-np.pi, np.pi, 500), rng.uniform(-1.2, 1.2, 500)], axis=1)
    q, t = _quat((0, 1, 0), 0.4), np.array([10.0, -2.0, 1.5])
    f = tmp_path / "sph.e57"
    f.write_bytes(F.e57_scans([{"points": rae, "rotation": q, "translation": t}], spherical=True))
    cloud = read_points(f)
    r, az, el = rae.astype(np.float32).astype(np.float64).T
    local = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=1)
    np.testing.assert_allclose(cloud.points, local @ _rot(q).T + t, rtol=0, atol=1e-12)
    assert cloud.info["coordinates"] == ["spherical"]
    # the scanner is where the ranges are measured from
    np.testing.assert_allclose(np.linalg.norm(cloud.points - cloud.viewpoints, axis=1), r, rtol=1e-12)


# ------------------------------------------------------------------------------------ bad files


def _good(tmp_path) -> bytes:
    p, _ = F.sphere_points(300, seed=1)
    return F.e57_scans([{"points": p, "translation": np.array([0.0, 0.0, 3.0])}])


def _bad_cases(good: bytes) -> dict:
    xml = F.e57_xml(good)
    proto = re.search(rb"<prototype .*?</prototype>", xml, re.S)
    return {
        "random_bytes": (np.random.default_rng(5).integers(0, 256, 5000, dtype=np.uint8).tobytes(),
                         InvalidInputError, "not an E57 file"),
        "wrong_magic": (b"ASTM-E58" + good[8:], InvalidInputError, "not an E57 file"),
        "truncated": (good[: len(good) // 2], ReconIOError, "truncated"),
        "header_only": (good[:40], ReconIOError, "truncated header"),
        "checksum": (good[:100] + bytes([good[100] ^ 0xFF]) + good[101:], ReconIOError, "E57 library refused it"),
        # libE57Format dereferences the missing prototype: SIGSEGV, in the child process
        "no_prototype": (F.e57_with_xml(good, xml[:proto.start()] + xml[proto.end():]), ReconIOError, "died"),
        "record_count_past_data": (F.e57_with_xml(good, xml.replace(b'recordCount="300"', b'recordCount="5000"')),
                                   ReconIOError, "declares 5000 points"),
        "record_count_huge": (F.e57_with_xml(good, xml.replace(b'recordCount="300"', b'recordCount="9000000000000"')),
                              ResourceLimitError, "9,000,000,000,000 points"),
        "no_scans": (F.e57_with_xml(good, re.sub(rb"<data3D .*?</data3D>", b'<data3D type="Vector"/>', xml,
                                                 flags=re.S)), InvalidInputError, "holds no scans"),
        "zero_quaternion": (F.e57_with_xml(good, re.sub(rb"<w type=\"Float\">[^<]*</w>", b'<w type="Float"/>', xml)),
                            InvalidInputError, "not a usable quaternion"),
    }


@pytest.mark.timeout(120)
def test_regression_e57_bad_files_refused_with_one_line(tmp_path):
    """Each bad E57 gives its documented error through read_points (no traceback, nothing of the
    file quoted); a missing prototype, which kills libE57Format's process, is survived."""
    good = _good(tmp_path)
    assert 'recordCount="300"'.encode() in F.e57_xml(good)
    for name, (data, exc, match) in _bad_cases(good).items():
        f = tmp_path / f"{name}.e57"
        f.write_bytes(data)
        with pytest.raises(exc, match=match) as info:
            read_points(f)
        msg = str(info.value)
        assert "\n" not in msg and str(f) in msg, (name, msg)
        assert "Got an e57 exception" not in msg and "context" not in msg, (name, msg)


@pytest.mark.timeout(120)
def test_regression_e57_bad_file_cli_exit_codes(tmp_path):
    good = _good(tmp_path)
    cases = _bad_cases(good)
    codes = {InvalidInputError: 3, ReconIOError: 4, ResourceLimitError: 6}
    for name in ("random_bytes", "no_prototype", "record_count_huge"):
        data, exc, _ = cases[name]
        (tmp_path / f"{name}.e57").write_bytes(data)
        rc, err = _cli("reconstruct", f"{name}.e57", "-o", "out.ply", "--resolution", "16", cwd=tmp_path)
        lines = err.strip().splitlines()
        assert rc == codes[exc], (name, rc, err)
        assert len(lines) == 1 and lines[0].startswith("recon: ") and f"{name}.e57" in lines[0], (name, err)
        assert not (tmp_path / "out.ply").exists()
