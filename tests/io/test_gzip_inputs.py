"""gzip-compressed inputs (issue 14): ``NAME.EXT.gz`` read on the fly as EXT, a gzip bomb refused
before it is inflated past the memory limit, bad streams refused with one line."""

from __future__ import annotations

import gzip
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from recon.errors import InvalidInputError, ReconIOError, ResourceLimitError
from recon.io.points import read_points
from tests.hostile import formats as F

ROOT = Path(__file__).resolve().parents[2]
P, N = F.sphere_points(300, seed=4)


@pytest.mark.parametrize("name,data", [
    ("scan.ply.gz", F.ply_points(P, "binary_little_endian", N, dtype="double")),
    ("scan.PLY.GZ", F.ply_points(P, "ascii", N)),
    ("scan.xyz.gz", F.xyz_text(P, fmt="{:.17g}")),
    ("scan.pcd.gz", F.pcd_points(P, "binary")),
    ("scan.npy.gz", F.npy_bytes(P)),
])
def test_gzip_reads_like_the_plain_file(tmp_path, name, data):
    plain = tmp_path / name[:-3]
    plain.write_bytes(data)
    packed = tmp_path / name
    packed.write_bytes(gzip.compress(data))
    a, b = read_points(plain), read_points(packed)
    np.testing.assert_array_equal(a.points, b.points)
    assert (a.normals is None) == (b.normals is None)
    assert b.source == str(packed)
    assert b.info["compression"] == "gzip" and b.info["decompressed_bytes"] == len(data)
    assert b.info["format"] == a.info["format"]


def test_gzip_of_several_members(tmp_path):
    data = F.xyz_text(P)
    half = data.index(b"\n", len(data) // 2) + 1
    f = tmp_path / "scan.xyz.gz"
    f.write_bytes(gzip.compress(data[:half]) + gzip.compress(data[half:]))
    assert read_points(f).n_points == len(P)


def _bad(tmp_path) -> dict:
    ok = gzip.compress(F.ply_points(P, "ascii"))
    return {
        # 40 MiB of zeros in 40 kB: refused at 2 x the inflated bytes > the 16 MiB limit
        "bomb.xyz.gz": (gzip.compress(b"0 0 0\n" * (40 * 2**20 // 6)), ResourceLimitError, "inflates past"),
        "truncated.ply.gz": (ok[: len(ok) // 2], ReconIOError, "truncated gzip data"),
        "badcrc.ply.gz": (ok[:-8] + bytes([ok[-8] ^ 1]) + ok[-7:], ReconIOError, "corrupt gzip data"),
        "random.ply.gz": (np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8).tobytes(),
                          InvalidInputError, "not a gzip file"),
        "garbage_deflate.ply.gz": (ok[:10] + b"\xff" * 200, ReconIOError, "corrupt gzip data"),
        "inner_truncated.ply.gz": (gzip.compress(F.ply_points(P)[:-30]), ReconIOError,
                                   r"inner_truncated\.ply\.gz \(decompressed\): truncated binary PLY body"),
        "noext.gz": (gzip.compress(F.xyz_text(P)), ReconIOError, "expected NAME.EXT.gz"),
        "nested.ply.gz.gz": (gzip.compress(ok), ReconIOError, "expected NAME.EXT.gz"),
    }


def test_regression_gzip_bad_streams_refused_with_one_line(tmp_path):
    for name, (data, exc, match) in _bad(tmp_path).items():
        f = tmp_path / name
        f.write_bytes(data)
        with pytest.raises(exc, match=match) as info:
            read_points(f, max_memory=16 * 2**20)
        msg = str(info.value)
        assert "\n" not in msg and msg.startswith(str(f)), msg
        assert "recon-gz-" not in msg, msg  # the temporary file is never named
        assert not list(tmp_path.glob("recon-gz-*"))


def test_regression_gzip_bomb_refused_before_inflating(tmp_path):
    """A 1 GiB bomb (1024 gzip members of 1 MiB of zeros, 1 MB on disk) with a 16 MiB limit:
    refused by the figure of its first 8 MiB, not after inflating it all."""
    import re

    member = gzip.compress(b"0" * (1 << 20), compresslevel=9)
    f = tmp_path / "bomb.ply.gz"
    f.write_bytes(member * 1024)
    assert f.stat().st_size < 2 * 2**20
    with pytest.raises(ResourceLimitError, match=r"over the memory limit of 16\.0 MiB") as info:
        read_points(f, max_memory=16 * 2**20)
    inflated = int(re.search(r"inflates past ([\d,]+) bytes", str(info.value)).group(1).replace(",", ""))
    assert 8 * 2**20 < inflated <= 9 * 2**20


def test_regression_gzip_bad_files_cli_exit_codes(tmp_path):
    bad = _bad(tmp_path)
    (tmp_path / "low.yaml").write_bytes(b"grid:\n  max_memory_gb: 0.015\n")
    for name, code in (("bomb.xyz.gz", 6), ("truncated.ply.gz", 4)):
        (tmp_path / name).write_bytes(bad[name][0])
        proc = subprocess.run([sys.executable, "-m", "cli.main", "reconstruct", name, "-o", "out.ply",
                               "--config", "low.yaml"], cwd=tmp_path, capture_output=True, text=True,
                              env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, timeout=120)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == code, (name, proc.returncode, proc.stderr)
        assert len(lines) == 1 and name in lines[0], (name, proc.stderr)
