"""Mutation fuzz of the PCD, LAS/LAZ, NPY/NPZ, text and .conf readers (bounded budget).

Small valid files are written here, then mutated with a seeded generator (byte flips,
truncation, insertion, header numbers replaced by hostile ones); every mutant must give a
`PointCloud` or a `recon.errors` exception (whose message never quotes the marker planted in the
file), never another exception, a hang or a crash.  ``RECON_FUZZ_CASES`` raises the number of
mutants per file (default 25, ~300 in all; LAZ a quarter, at least 6, as each is decoded in a
child process) for a longer run, e.g. ``RECON_FUZZ_CASES=2000 pytest tests/io/test_fuzz_points.py``.
"""

from __future__ import annotations

import os
import re
import zlib

import laspy
import numpy as np
import open3d as o3d
import pytest

from recon.errors import ReconError
from recon.io.points import PointCloud, read_points

CASES = int(os.environ.get("RECON_FUZZ_CASES", "25"))
MARK = "SECRETMARK"
LIMIT = 256 * 2**20
RNG0 = np.random.default_rng(7)
P = RNG0.normal(size=(20, 3))
N = P / np.linalg.norm(P, axis=1, keepdims=True)
HOSTILE = [b"-1", b"0", b"-3", b"4294967295", b"2147483648", b"99999999999999999999", b"1e9", b"nan", b"3"]


# --- the mutations: our own, small -----------------------------------------------------------------


def _flip(data: bytes, rng) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 9))):
        i = int(rng.integers(len(b)))
        b[i] ^= 1 << int(rng.integers(8))
    return bytes(b)


def _truncate(data: bytes, rng) -> bytes:
    return data[: int(rng.integers(len(data)))]


def _insert(data: bytes, rng) -> bytes:
    i = int(rng.integers(len(data) + 1))
    return data[:i] + rng.integers(0, 256, int(rng.integers(1, 64))).astype(np.uint8).tobytes() + data[i:]


def _number(data: bytes, rng) -> bytes:
    """Replace one run of digits in the first 600 bytes by a hostile number (text headers)."""
    runs = [m.span() for m in re.finditer(rb"-?\d+", data[:600])]
    if not runs:
        return _flip(data, rng)
    a, b = runs[int(rng.integers(len(runs)))]
    return data[:a] + HOSTILE[int(rng.integers(len(HOSTILE)))] + data[b:]


def _word(data: bytes, rng) -> bytes:
    """Overwrite an aligned 2-, 4- or 8-byte field in the first 400 bytes (binary headers)."""
    size = int(rng.choice([2, 4, 8]))
    top = min(len(data), 400) - size
    if top <= 0:
        return _flip(data, rng)
    i = int(rng.integers(top // size + 1)) * size if rng.random() < 0.5 else int(rng.integers(top + 1))
    choices = [0, 1, 2**(8 * size) - 1, 2**(8 * size - 1), int.from_bytes(rng.bytes(size), "little")]
    value = choices[int(rng.integers(len(choices)))]
    return data[:i] + value.to_bytes(size, "little") + data[i + size:]


MUTATIONS = [_flip, _truncate, _insert, _number, _word]


# --- the valid files ---------------------------------------------------------------------------


def _pcd_ascii(d):
    head = (f"# .PCD v0.7 {MARK}\nVERSION 0.7\nFIELDS x y z normal_x normal_y normal_z\nSIZE 4 4 4 4 4 4\n"
            f"TYPE F F F F F F\nCOUNT 1 1 1 1 1 1\nWIDTH {len(P)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {len(P)}\nDATA ascii\n")
    body = "".join(" ".join(f"{v:.6f}" for v in (*p, *n)) + "\n" for p, n in zip(P, N))
    (d / "a.pcd").write_text(head + body)
    return d / "a.pcd"


def _pcd_o3d(compressed):
    def make(d):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
        pc.normals = o3d.utility.Vector3dVector(N)
        f = d / ("c.pcd" if compressed else "b.pcd")
        o3d.io.write_point_cloud(str(f), pc, write_ascii=False, compressed=compressed)
        return f
    make.__name__ = "pcd_binary_compressed" if compressed else "pcd_binary"
    return make


def _las(version, fmt, ext, **kw):
    def make(d):
        las = laspy.create(point_format=fmt, file_version=version)
        las.header.system_identifier = MARK
        las.x, las.y, las.z = P[:, 0], P[:, 1], P[:, 2]
        f = d / f"l{ext}"
        las.write(str(f), **kw)
        return f
    make.__name__ = f"las_{version}_{fmt}{ext}"
    return make


def _npy(d):
    np.save(d / "p.npy", np.c_[P, N])
    return d / "p.npy"


def _npz(compressed):
    def make(d):
        (np.savez_compressed if compressed else np.savez)(d / "p.npz", points=P, normals=N)
        return d / "p.npz"
    make.__name__ = "npz_compressed" if compressed else "npz"
    return make


def _xyz(d):
    (d / "p.xyz").write_text(f"# {MARK}\n" + "".join(" ".join(f"{v:.5f}" for v in (*p, *n)) + "\n" for p, n in zip(P, N)))
    return d / "p.xyz"


def _csv(d):
    (d / "p.csv").write_text(f"// {MARK}\nx,y,z,nx,ny,nz\n" + "".join(",".join(f"{v:.5f}" for v in (*p, *n)) + "\n"
                                                                 for p, n in zip(P, N)))
    return d / "p.csv"


def _pts(d):
    (d / "p.pts").write_text(f"{len(P)}\n" + "".join(" ".join(f"{v:.4f}" for v in p) + " 10 200 100 50\n" for p in P))
    return d / "p.pts"


def _conf(d):
    np.savetxt(d / "s0.xyz", P)
    np.savetxt(d / "s1.xyz", P + 1)
    (d / "m.conf").write_text("camera 0 0 0 0 0 0 1\nbmesh s0.xyz 0 0 0 0 0 0 1\n"
                              "bmesh s1.xyz 0.1 0.2 0.3 0 0.3826834 0 0.9238795\n")
    return d / "m.conf"


BASES = [_pcd_ascii, _pcd_o3d(False), _pcd_o3d(True), _las("1.2", 3, ".las"), _las("1.4", 6, ".las"),
         _las("1.2", 1, ".laz", laz_backend=laspy.LazBackend.Lazrs), _npy, _npz(False), _npz(True), _xyz, _csv,
         _pts, _conf]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("make", BASES, ids=[b.__name__.strip("_") for b in BASES])
def test_fuzz_reader_gives_cloud_or_recon_error(tmp_path, make):
    src = make(tmp_path)
    base = read_points(src, max_memory=LIMIT)  # the valid file reads
    assert isinstance(base, PointCloud) and base.n_points > 0
    data = src.read_bytes()
    rng = np.random.default_rng(zlib.crc32(make.__name__.encode()))
    outcomes = {"ok": 0}
    # LAZ is decoded in a child process (~0.5 s each): fewer mutants
    cases = max(6, CASES // 4) if src.suffix == ".laz" else CASES
    for case in range(cases):
        mut = MUTATIONS[case % len(MUTATIONS)]
        bad = mut(data, rng)
        f = tmp_path / f"m{case}{src.suffix}"
        f.write_bytes(bad)
        try:
            cloud = read_points(f, max_memory=LIMIT)
        except ReconError as exc:
            name = type(exc).__name__
            outcomes[name] = outcomes.get(name, 0) + 1
            assert MARK not in str(exc), (case, mut.__name__, str(exc))
        except BaseException as exc:  # noqa: BLE001 - the point of the test
            pytest.fail(f"{make.__name__} case {case} ({mut.__name__}): {type(exc).__name__}: {exc}")
        else:
            assert isinstance(cloud, PointCloud) and cloud.n_points > 0
            assert cloud.points.shape == (cloud.n_points, 3)
            outcomes["ok"] += 1
        f.unlink()
    assert sum(outcomes.values()) == cases
