"""Hostile and careless input to the PCD, LAS/LAZ, NPY/NPZ, text and .conf readers (issue 16).

Each test builds its bad bytes here, runs the reader under a time bound, and checks the error's
type (the CLI exit code follows from it) and that the message quotes nothing from the file.
"""

from __future__ import annotations

import os
import struct
import zipfile

import laspy
import numpy as np
import pytest

from cli.main import build_parser, exit_code_for
from cli._options import config_from_args
from recon.errors import InvalidInputError, ReconIOError, ResourceLimitError
from recon.io.points import read_points

SECRET = b"api_key=SECRETTOKEN1234 password=hunter2\n"
LEAKS = ("SECRET", "api_key", "hunter2", "password")
P = np.random.default_rng(0).normal(size=(50, 3))


def _refused(path, exc_type, *, leaks=LEAKS, match=None, **kw):
    """read_points(path) raises ``exc_type``; its message quotes none of ``leaks``; return it."""
    with pytest.raises(exc_type, match=match) as info:
        read_points(path, **kw)
    msg = str(info.value)
    for word in leaks:
        assert word not in msg, msg
    assert "\n" not in msg
    assert exit_code_for(info.value) != 70
    return msg


def _pcd(fields="x y z", size="4 4 4", type_="F F F", count="1 1 1", width="2", height="1", points=None,
         data="ascii", extra=b""):
    lines = ["# .PCD v0.7", "VERSION 0.7", f"FIELDS {fields}", f"SIZE {size}", f"TYPE {type_}", f"COUNT {count}",
             f"WIDTH {width}", f"HEIGHT {height}", "VIEWPOINT 0 0 0 1 0 0 0",
             f"POINTS {points if points is not None else width}", f"DATA {data}"]
    return ("\n".join(lines) + "\n").encode() + extra


# --- PCD ----------------------------------------------------------------------------------------


@pytest.mark.timeout(10)
def test_regression_pcd_count_zero_exit70(tmp_path):
    f = tmp_path / "c.pcd"
    f.write_bytes(_pcd(count="1 0 1", extra=b"1 2\n3 4\n"))
    msg = _refused(f, InvalidInputError, match="line 6: PCD COUNT expects integers >= 1")
    assert "c.pcd" in msg


@pytest.mark.timeout(10)
@pytest.mark.parametrize("kw, match", [
    ({"width": "-3", "points": "-3"}, "line 7: PCD WIDTH expects integers >= 1"),
    ({"width": "0", "points": "0"}, "PCD WIDTH expects integers >= 1"),
    ({"height": "-1"}, "line 8: PCD HEIGHT expects integers >= 1"),
    ({"width": "2", "points": "5"}, r"PCD POINTS 5 != WIDTH\*HEIGHT 2\*1"),
    ({"width": "2 3"}, "PCD WIDTH expects one integer"),
    ({"size": "4 4 3"}, "field 3: unsupported TYPE/SIZE"),
    ({"size": "4 -4 4"}, "PCD SIZE expects integers >= 1"),
    ({"type_": "F F Q"}, "field 3: unsupported TYPE/SIZE"),
    ({"fields": "x y z x", "size": "4 4 4 4", "type_": "F F F F", "count": "1 1 1 1"}, "names field 4 twice"),
    ({"count": "1 1 3"}, "field 'z' must have COUNT 1"),
    ({"data": "binary_lzma"}, "PCD DATA expects ascii, binary or binary_compressed"),
])
def test_regression_pcd_negative_or_inconsistent_header_accepted(tmp_path, kw, match):
    f = tmp_path / "h.pcd"
    f.write_bytes(_pcd(**kw, extra=b"1 2 3\n4 5 6\n"))
    _refused(f, InvalidInputError, match=match)


@pytest.mark.timeout(10)
def test_regression_pcd_binary_shorter_than_points(tmp_path):
    f = tmp_path / "b.pcd"
    f.write_bytes(_pcd(width="1000", data="binary", extra=b"\0" * 100))
    _refused(f, ReconIOError, match=r"truncated binary PCD body: 1000 points x 12 bytes = 12000 bytes from byte \d+, file has 100")


def _lzf_zeros(k: int) -> bytes:
    """An LZF stream of 264 * k + 12 zero bytes: one literal, then back references to it."""
    return b"\x00\x00" + b"\xe0\xff\x00" * k + b"\x20\x00" + b"\xc0\x00"


@pytest.mark.timeout(10)
def test_regression_pcd_decompression_bomb_memoryerror(tmp_path):
    k = 40_000
    stream = _lzf_zeros(k)
    usize = 264 * k + 12
    npts = usize // 12
    f = tmp_path / "bomb.pcd"
    f.write_bytes(_pcd(width=str(npts), data="binary_compressed") + struct.pack("<II", len(stream), usize) + stream)
    # 120 kB that expand to 10 MB: refused by the figure, before decompressing
    msg = _refused(f, ResourceLimitError, match="expanding to", max_memory=4 * 2**20)
    assert "MiB" in msg and "memory limit of 4.0 MiB" in msg
    # the same file within the limit decodes (the stream is genuine)
    cloud = read_points(f, max_memory=2**30)
    assert cloud.n_points == npts and not cloud.points.any()


@pytest.mark.timeout(10)
def test_regression_pcd_declared_sizes_beyond_file(tmp_path):
    npts = 10**8  # 1.2 GB declared
    f = tmp_path / "lie.pcd"
    f.write_bytes(_pcd(width=str(npts), data="binary_compressed") + struct.pack("<II", 100, npts * 12) + b"\0" * 100)
    _refused(f, ReconIOError, match=r"100 compressed bytes .* cannot expand to the 1200000000 bytes")
    f.write_bytes(_pcd(width=str(npts), data="binary_compressed") + struct.pack("<II", 10**6, npts * 12) + b"\0" * 100)
    _refused(f, ReconIOError, match="truncated binary_compressed PCD: 1000000 compressed bytes declared")
    f.write_bytes(_pcd(width="10", data="binary_compressed") + struct.pack("<II", 100, 2**32 - 1) + b"\0" * 100)
    _refused(f, InvalidInputError, match="uncompressed size 4294967295 .* != 10 points x 12 bytes")
    f.write_bytes(_pcd(width=str(npts), extra=b"1 2 3\n"))  # ascii: a 1e8-point header, one line
    _refused(f, ReconIOError, match="truncated ASCII PCD: header says 100000000 points, body has 1 lines")


@pytest.mark.timeout(10)
def test_regression_pcd_not_a_pcd_read_whole(tmp_path):
    f = tmp_path / "creds.pcd"
    f.write_bytes(SECRET * 3)
    _refused(f, InvalidInputError, match="line 1: expected a PCD header keyword .*: not a PCD file")
    big = tmp_path / "big.pcd"  # 4 GiB of nothing (sparse): refused from its first 64 KiB
    with open(big, "wb") as fh:
        fh.truncate(4 * 2**30)
    _refused(big, InvalidInputError, match="no DATA line in its first 65536 bytes")
    f.write_bytes(_pcd(extra=b"1 2 3\n" + SECRET))
    _refused(f, InvalidInputError, match="line 13: expected 3 values .*, got 2")
    f.write_bytes(_pcd(extra=b"1 2 3\n4 SECRET 6\n"))
    _refused(f, InvalidInputError, match="line 13, column 2: expected a number")


# --- LAS / LAZ ----------------------------------------------------------------------------------


def _las_header(*, n_vlrs=0, header_size=227, offset=227, fmt=0, record_len=20, count=0, minor=2, magic=b"LASF"):
    h = bytearray(227)
    h[0:4] = magic
    h[24], h[25] = 1, minor
    struct.pack_into("<HII", h, 94, header_size, offset, n_vlrs)
    struct.pack_into("<BHI", h, 104, fmt, record_len, count)
    struct.pack_into("<3d", h, 131, 0.01, 0.01, 0.01)
    return bytes(h)


@pytest.mark.timeout(10)
def test_regression_las_vlr_count_beyond_file_hangs(tmp_path):
    f = tmp_path / "v.las"
    f.write_bytes(_las_header(n_vlrs=2**32 - 1))
    assert f.stat().st_size == 227
    _refused(f, InvalidInputError, match=r"number of VLRs 4294967295 \(byte 100\) does not fit the 0 bytes")
    # one VLR announced in room for one header, whose record runs past the point data
    vlr = b"\0\0" + b"x" * 16 + struct.pack("<HH", 1, 5000) + b"\0" * 32
    f.write_bytes(_las_header(n_vlrs=1, offset=227 + 54) + vlr)
    _refused(f, InvalidInputError, match=r"VLR 1 of 1 \(header at byte 227\) runs past the offset to point data 281")


@pytest.mark.timeout(10)
@pytest.mark.parametrize("kw, exc, match", [
    ({"magic": b"LASX"}, InvalidInputError, "expected the signature LASF at byte 0"),
    ({"header_size": 100}, InvalidInputError, r"header size 100 \(byte 94\)"),
    ({"offset": 100}, InvalidInputError, r"offset to point data 100 \(byte 96\) is inside"),
    ({"offset": 10**6}, ReconIOError, r"offset to point data 1000000 \(byte 96\) > file size"),
    ({"fmt": 42}, InvalidInputError, r"point data format 42 \(byte 104\)"),
    ({"record_len": 3}, InvalidInputError, r"record length 3 \(byte 105\)"),
    ({"count": 10**9}, ReconIOError, r"1000000000 points \(byte 107\) x 20 bytes"),
    ({"minor": 9}, InvalidInputError, r"version \(bytes 24-25\)"),
])
def test_regression_las_header_inconsistent_with_file(tmp_path, kw, exc, match):
    f = tmp_path / "h.las"
    f.write_bytes(_las_header(**kw))
    _refused(f, exc, match=match)


@pytest.mark.timeout(20)
def test_regression_las_valid_files_still_read(tmp_path):
    for ext, kw in ((".las", {}), (".laz", {"laz_backend": laspy.LazBackend.Lazrs})):
        las = laspy.create(point_format=3, file_version="1.2")
        las.x, las.y, las.z = P[:, 0], P[:, 1], P[:, 2]
        f = tmp_path / f"ok{ext}"
        las.write(str(f), **kw)
        cloud = read_points(f)
        assert cloud.n_points == len(P)
        np.testing.assert_allclose(cloud.points, P, atol=0.01)
        with pytest.raises(ResourceLimitError, match="points of 34 bytes"):
            read_points(f, max_memory=1000)
    f = tmp_path / "creds.las"
    f.write_bytes(SECRET * 10)
    _refused(f, InvalidInputError, match="not a LAS/LAZ file")


@pytest.mark.timeout(30)
def test_regression_laz_corrupt_chunk_table_aborts_process(tmp_path):
    las = laspy.create(point_format=1, file_version="1.2")
    las.x, las.y, las.z = P[:, 0], P[:, 1], P[:, 2]
    f = tmp_path / "ok.laz"
    las.write(str(f), laz_backend=laspy.LazBackend.Lazrs)
    good = f.read_bytes()
    offset = struct.unpack_from("<I", good, 96)[0]
    table = struct.unpack_from("<q", good, offset)[0]
    # a chunk count the decoder would allocate for (57 GB): it aborted our process
    bad = bytearray(good)
    struct.pack_into("<I", bad, table + 4, 0x7FFFFFFF)
    f.write_bytes(bytes(bad))
    _refused(f, InvalidInputError, match=rf"LAZ number of chunks 2147483647 \(byte {table + 4}\)")
    bad = bytearray(good)
    struct.pack_into("<q", bad, offset, 10**12)
    f.write_bytes(bytes(bad))
    _refused(f, InvalidInputError, match=rf"LAZ chunk table offset 1000000000000 \(byte {offset}\)")
    # corrupt arithmetic-coded chunk sizes: the decoder panics or aborts, in a child process
    bad = bytearray(good)
    bad[table + 8] ^= 0x02
    f.write_bytes(bytes(bad))
    with pytest.raises((ReconIOError, InvalidInputError)):
        read_points(f)
    f.write_bytes(good)
    assert read_points(f).n_points == len(P)


# --- NPY / NPZ ----------------------------------------------------------------------------------


@pytest.mark.timeout(10)
@pytest.mark.parametrize("array", [
    np.array([["a", "b", "c"]] * 4),
    np.array([[b"SECRET", b"x", b"y"]] * 4),
    np.array([[1, None, 2]] * 4, dtype=object),
    np.zeros(4, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")]),
    np.zeros((4, 3), dtype=complex),
    np.zeros((4, 3), dtype=bool),
], ids=["unicode", "bytes", "object", "structured", "complex", "bool"])
def test_regression_npy_npz_strings_objects_exit70(tmp_path, array):
    f = tmp_path / "s.npy"
    np.save(f, array, allow_pickle=True)
    _refused(f, InvalidInputError, match="NPY array must (hold numbers|be)")
    z = tmp_path / "s.npz"
    np.savez(z, points=array)
    _refused(z, InvalidInputError, match="member points.npy: NPY array must (hold numbers|be)")


@pytest.mark.timeout(10)
def test_regression_npz_zip_bomb(tmp_path):
    z = tmp_path / "bomb.npz"
    np.savez_compressed(z, points=np.zeros((400_000, 3)))  # 9.6 MB in a few kB
    assert z.stat().st_size < 100_000
    _refused(z, ResourceLimitError, match="NPZ members declare 9,600,128 bytes uncompressed", max_memory=2**20)
    assert read_points(z, max_memory=2**30).n_points == 400_000
    # a member whose npy header claims more than the member holds
    raw = np.lib.format
    with zipfile.ZipFile(z, "w") as zf:
        with zf.open("points.npy", "w") as fh:
            raw.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (10**9, 3)})
            fh.write(b"\0" * 240)
    _refused(z, ReconIOError, match=r"member points.npy: truncated NPY: \(1000000000, 3\)")
    f = tmp_path / "t.npy"
    np.save(f, np.zeros((1000, 3)))
    f.write_bytes(f.read_bytes()[:-8])
    _refused(f, ReconIOError, match="truncated NPY")
    for name in ("creds.npy", "creds.npz"):
        (tmp_path / name).write_bytes(SECRET)
        _refused(tmp_path / name, (InvalidInputError, ReconIOError))


# --- text ---------------------------------------------------------------------------------------


@pytest.mark.timeout(20)
def test_regression_text_multi_gb_memoryerror(tmp_path):
    f = tmp_path / "big.xyz"
    np.savetxt(f, np.random.default_rng(1).normal(size=(30_000, 3)))
    # refused from the size estimate, before the table is built, with the figure
    msg = _refused(f, ResourceLimitError, match="estimated from its", max_memory=2**20)
    assert "MiB" in msg
    assert read_points(f).n_points == 30_000
    # a file whose first lines are sparse and the rest dense: caught while reading
    g = tmp_path / "grow.xyz"
    sparse = b" ".join([b"1." + b"0" * 64] * 3) + b"\n"  # 201 bytes a line: fills the first 4 MiB chunk
    g.write_bytes(sparse * (2**22 // len(sparse) + 1) + b"1 2 3\n" * 2_000_000)
    _refused(g, ResourceLimitError, match=r"rows of 3 numbers by line \d+", max_memory=64 * 2**20)
    # 4 GiB without a line break (sparse file, or a device's endless zeros): refused at 1 MiB
    h = tmp_path / "zeros.xyz"
    with open(h, "wb") as fh:
        fh.truncate(4 * 2**30)
    _refused(h, InvalidInputError, match="line 1 is longer than 1.0 MiB")


@pytest.mark.timeout(10)
@pytest.mark.parametrize("ext", [".xyz", ".pts", ".txt", ".csv", ".xyzn"])
def test_regression_text_error_echoes_line(tmp_path, ext):
    f = tmp_path / f"creds{ext}"
    f.write_bytes(SECRET * 2)
    _refused(f, InvalidInputError, match="line 1: expected numbers")
    f.write_bytes(b"# comment\n\nx y z\n1 2 3\n4 SECRET 6\n")
    _refused(f, InvalidInputError, match="line 5, column 2: expected a number")
    f.write_bytes(b"SECRET1 api_key hunter2\n1 2 3\n")  # names, but not x y z
    _refused(f, InvalidInputError, match="header line 1 does not name x, y and z")
    f.write_bytes(b"1 2 3\n" * 5 + b"1 2 3 password\n")
    _refused(f, InvalidInputError, match="line 6: expected 3 columns, got 4")


# --- .conf --------------------------------------------------------------------------------------


def _scan(path):
    np.savetxt(path, P)
    return path


@pytest.mark.timeout(10)
def test_regression_conf_reads_files_outside_its_folder(tmp_path):
    d = tmp_path / "scans"
    d.mkdir()
    _scan(d / "a.xyz")
    secret = tmp_path / "credentials.xyz"
    secret.write_bytes(SECRET)
    _scan(tmp_path / "outside.xyz")
    (d / "link.xyz").symlink_to(secret)
    pose = "0 0 0 0 0 0 1"
    for name in ("sub/../../credentials.xyz", "../credentials.xyz", str(secret), "link.xyz"):
        conf = d / "c.conf"
        conf.write_text(f"camera 0 0 0 0 0 0 1\nbmesh a.xyz {pose}\nbmesh {name} {pose}\n")
        msg = _refused(conf, InvalidInputError, match=r"c\.conf: line 3: the scan lies outside the \.conf's folder",
                       leaks=LEAKS + ("credentials",))
    # allowed explicitly: read, and the credentials still not echoed
    _refused(conf, InvalidInputError, allow_outside_conf=True, match="line 3: .*line 1: expected numbers")
    conf.write_text(f"bmesh a.xyz {pose}\nbmesh ../outside.xyz {pose}\n")
    _refused(conf, InvalidInputError)
    assert read_points(conf, allow_outside_conf=True).info["scan_points"] == [50, 50]
    # a scan inside the folder is fine, through a link that stays inside too
    (d / "b.xyz").symlink_to(d / "a.xyz")
    conf.write_text(f"bmesh b.xyz {pose}\n")
    assert read_points(conf).n_points == 50
    assert "credentials" not in msg


@pytest.mark.timeout(10)
def test_regression_conf_same_scan_thousands_of_times(tmp_path):
    _scan(tmp_path / "a.xyz")
    (tmp_path / "same.xyz").symlink_to(tmp_path / "a.xyz")
    conf = tmp_path / "many.conf"
    conf.write_text("bmesh a.xyz 0 0 0 0 0 0 1\n" + "bmesh ./same.xyz 1 0 0 0 0 0 1\n" * 20_000)
    _refused(conf, InvalidInputError, match="line 2: names the same scan as line 1; each scan may be listed once")


@pytest.mark.timeout(10)
def test_regression_conf_error_quotes_its_lines(tmp_path):
    conf = tmp_path / "c.conf"
    for text, match in [
        (SECRET, "line 1: expected a 'camera' or 'bmesh' line"),
        (b"bmesh a.xyz 0 0 SECRET 0 0 0 1\n", "line 1: expected 7 numbers after the scan name"),
        (b"bmesh a.xyz 0 0 0 0 0 0 0\n", "line 1: the quaternion is zero or not finite"),
        (b"bmesh a.xyz 0 0 inf 0 0 0 1\n", "line 1: the translation is not finite"),
        (b"bmesh " + b"x" * 100_000 + b"\n", "line 1 is longer than 65536 bytes"),
        (b"bmesh a\0b.xyz 0 0 0 0 0 0 1\n", "line 1: the scan's name holds a NUL byte"),
    ]:
        conf.write_bytes(text)
        _refused(conf, InvalidInputError, match=match)
    (tmp_path / "b.conf").write_text("bmesh a.xyz 0 0 0 0 0 0 1\n")
    conf.write_text("bmesh b.conf 0 0 0 0 0 0 1\n")
    _refused(conf, InvalidInputError, match="line 1: the scan is itself a .conf")


def test_regression_conf_flag_on_the_command_line():
    parser = build_parser()
    for argv in (["reconstruct", "in.conf", "-o", "m.ply"], ["batch", "in.conf", "-o", "out"]):
        assert not config_from_args(parser.parse_args(argv)).input.allow_outside_conf
        assert config_from_args(parser.parse_args(argv + ["--allow-outside-conf"])).input.allow_outside_conf
    args = parser.parse_args(["sweep", "in.conf", "-o", "out", "--allow-outside-conf"])
    assert args.allow_outside_conf


# --- what read_points is given --------------------------------------------------------------------


@pytest.mark.timeout(10)
def test_regression_nonregular_input_hangs(tmp_path):
    (tmp_path / "zero.xyz").symlink_to("/dev/zero")
    _refused(tmp_path / "zero.xyz", ReconIOError, match="not a regular file")
    os.mkfifo(tmp_path / "pipe.pcd")
    _refused(tmp_path / "pipe.pcd", ReconIOError, match="not a regular file")
    (tmp_path / "dir.npy").mkdir()
    _refused(tmp_path / "dir.npy", ReconIOError, match="is a directory")
    (tmp_path / "loop.xyz").symlink_to(tmp_path / "loop.xyz")
    _refused(tmp_path / "loop.xyz", ReconIOError)
    conf = tmp_path / "c.conf"
    conf.write_text("bmesh pipe.pcd 0 0 0 0 0 0 1\n")
    _refused(conf, InvalidInputError, match="line 1: the scan is not a regular file")


@pytest.mark.timeout(10)
@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root reads any file")
def test_regression_unreadable_input(tmp_path):
    f = _scan(tmp_path / "a.xyz")
    f.chmod(0)
    _refused(f, ReconIOError, match="cannot read")
