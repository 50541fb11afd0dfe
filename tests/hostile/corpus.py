"""The hostile corpus of issue 16: every reader, every command, the careless and hostile situations.

A case is a folder of files, a ``recon`` command line run inside it, and what may come of it:

- ``allowed``: the exit codes the README permits (``{3, 4, 6}`` for bad content, ``{0, 1, 5}`` for
  odd-but-valid input, ...);
- ``inputs``: files that must be byte-identical (and the same inode) afterwards;
- ``groups``: output sets that must be all present or all absent (a mesh and its report);
- ``names``: on failure, the one ``recon: `` stderr line must name one of these files;
- ``special``: things made at run time (FIFOs, symlinks, hard links, sparse files, modes).

About 500 cases in some 75 classes (the class is the defect a case probes, e.g.
``ply_negative_list_count_hangs``, ``output_overwrites_input``, ``leak_file_contents``,
``interrupt_partial_outputs``, ``peer_crash_degenerate_face``; ``valid_baseline`` cases show
that good files of every format still work; ``fuzz_<format>`` are seeded mutants of a valid file).
Files that must never come back in any output carry the token ``SECRET_TOKEN_93b1``.

``python -m tests.hostile.corpus --out DIR`` writes DIR/manifest.json and DIR/cases/<name>/...;
:func:`build_cases` returns the same in memory.  Everything is seeded and deterministic.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from tests.hostile import formats as F
from tests.hostile.formats import SECRET

BAD = [3, 4, 6]          # bad content: invalid input, I/O, resource limit
BADIO = [3, 4]
ODD = [0, 1, 5]          # odd but valid
ODDNUM = [0, 1, 3, 5, 6]  # extreme numerics: a mesh, no surface, or a clear refusal
ANY = [0, 1, 3, 4, 5, 6]  # fuzzed: anything documented
ARG = [2, 3]             # a bad argument value
ARGRES = [2, 3, 6]
RES = ["--resolution", "24"]
LOWMEM = b"grid:\n  max_memory_gb: 0.25\n"


@dataclass
class Case:
    name: str
    cls: str
    argv: list
    files: dict = field(default_factory=dict)  # relative path -> bytes
    allowed: list = field(default_factory=lambda: list(BAD))
    inputs: list | None = None      # default: every file in `files` (minus `mutable`)
    mutable: list = field(default_factory=list)  # files that may change (previous outputs)
    groups: list | None = None      # default for reconstruct: [[OUT, OUT.report.json]]
    names: list | None = None       # default for reconstruct: [basename(INPUT)]
    special: list = field(default_factory=list)
    stderr_rule: str = "auto"      # "one_line" | "prefixed" | "" (none) | "auto" (from the command)
    timeout: float = 10.0
    user: str | None = None         # "nobody": run with dropped privileges (modes mean something)
    env: dict = field(default_factory=dict)
    stdout: str = "file"            # "file" | "closed" | "brokenpipe"
    signal: dict | None = None      # {"sig": N, "delay": seconds}
    parallel: int = 1
    repeat: int = 1
    mode: str = "fork"              # "fork" | "exec" (a fresh interpreter, for the cache case)
    expect_text: list = field(default_factory=list)  # on exit 0, stdout + reports mention one of these
    must_mention: list = field(default_factory=list)  # stdout must mention each (check: every good file)
    min_mesh_vertices: int = 0     # on exit 0 the mesh has at least this many vertices, or a note says why
    summaries: str | None = None   # batch OUTDIR whose summary.csv / index.html must be injection-safe
    must_exist: list = field(default_factory=list)  # outputs the run must have made (the good scans of a batch)
    secret: bool = False

    @property
    def command(self) -> str:
        return self.argv[0]

    def finalize(self) -> "Case":
        cmd = self.command
        if self.inputs is None:
            self.inputs = [p for p in self.files if p not in self.mutable]
        if self.groups is None:
            self.groups = []
            if cmd == "reconstruct" and "-o" in self.argv:
                out = self.argv[self.argv.index("-o") + 1]
                stem, _ = os.path.splitext(out)
                self.groups = [[out, stem + ".report.json"]]
        if self.names is None:
            self.names = [os.path.basename(self.argv[1])] if cmd in ("reconstruct", "sweep") and len(self.argv) > 1 else []
        if self.stderr_rule == "auto":
            self.stderr_rule = {"reconstruct": "one_line", "check": "prefixed"}.get(cmd, "")
        if cmd in ("batch", "sweep"):  # a fresh interpreter per scan / resolution, thumbnails: slower
            self.timeout = max(self.timeout, 150.0)
        if cmd == "check" and "--cross-check" in self.argv:
            # each peer runs in a fresh interpreter, mesh after mesh, each mesh's peers allowed
            # recon.mesh.peers.PEER_TIMEOUT_MIN_S (30 s) on a busy machine before they are blamed
            meshes = sum(not a.startswith("-") for a in self.argv[1:])
            self.timeout = max(self.timeout, 15.0 + 35.0 * max(1, meshes))
        self.secret = self.secret or any(SECRET.encode() in d for d in self.files.values())
        return self


class _Builder:
    def __init__(self):
        self.cases: list[Case] = []

    def add(self, name, cls, argv, files=None, allowed=BAD, **kw) -> Case:
        case = Case(name=name, cls=cls, argv=list(argv), files=dict(files or {}), allowed=list(allowed), **kw)
        self.cases.append(case.finalize())
        return case

    def rec(self, name, cls, fname, data, allowed=BAD, extra=(), out="out.ply", **kw) -> Case:
        """``reconstruct FNAME -o out.ply --resolution 16`` on one file."""
        files = {fname: data} if data is not None else {}
        files.update(kw.pop("more", {}))
        return self.add(name, cls, ["reconstruct", fname, "-o", out, *RES, *extra], files, allowed, **kw)

    def chk(self, name, cls, files, argv_files, allowed=BADIO, extra=(), **kw) -> Case:
        return self.add(name, cls, ["check", *argv_files, *extra], files, allowed, **kw)


# ---------------------------------------------------------------------------------------- readers


def _ply_cases(b: _Builder, P, N):
    le, be, asc = "binary_little_endian", "binary_big_endian", "ascii"
    ok = {le: F.ply_points(P, le, N), be: F.ply_points(P, be, N), asc: F.ply_points(P, asc, N)}
    for fmt, data in ok.items():
        b.rec(f"ply_valid_{fmt}", "valid_baseline", "scan.ply", data, ODD)
    b.rec("ply_valid_crlf", "valid_baseline", "scan.ply", ok[asc].replace(b"\n", b"\r\n"), ODD)
    b.rec("ply_valid_double", "valid_baseline", "scan.ply", F.ply_points(P, le, N, dtype="double"), ODD)
    # a list element before the vertices whose count is negative: the walk never advances
    for fmt, e in ((le, "<"), (be, ">")):
        pre = "element face 2000000000\nproperty list int int vertex_indices\n"
        body = np.array([-1, 0, 0, 0], e + "i4").tobytes()
        b.rec(f"ply_neg_list_count_before_vertex_{fmt}", "ply_negative_list_count_hangs", "scan.ply",
              F.ply_points(P, fmt, pre=pre, pre_body=body), BAD, timeout=10)
        b.rec(f"ply_huge_list_count_before_vertex_{fmt}", "ply_huge_count", "scan.ply",
              F.ply_points(P, fmt, pre="element face 1\nproperty list uint int vertex_indices\n",
                           pre_body=np.array([0xFFFFFFF0], e + "u4").tobytes()), BAD)
        b.rec(f"ply_neg_vertex_count_{fmt}", "ply_negative_element_count", "scan.ply",
              F.ply_points(P, fmt, count=-1), BAD)
        b.rec(f"ply_huge_vertex_count_{fmt}", "ply_huge_count", "scan.ply", F.ply_points(P, fmt, count=2**31 - 1), BAD)
        b.rec(f"ply_vertex_count_1e12_{fmt}", "ply_huge_count", "scan.ply", F.ply_points(P, fmt, count=10**12), BAD)
        b.rec(f"ply_neg_face_count_before_vertex_{fmt}", "ply_negative_element_count", "scan.ply",
              F.ply_points(P, fmt, pre="element face -5\nproperty list uchar int vertex_indices\n"), BAD)
        for frac in (0.0, 0.3, 0.999):
            data = ok[fmt]
            cut = data.index(b"end_header\n") + 11
            cut += int((len(data) - cut) * frac)
            b.rec(f"ply_truncated_{fmt}_{int(frac * 1000)}", "ply_truncated", "scan.ply", data[:cut], BAD)
    b.rec("ply_neg_vertex_count_ascii", "ply_negative_element_count", "scan.ply", F.ply_points(P, asc, count=-1), BAD)
    b.rec("ply_ascii_count_short", "ply_negative_element_count", "scan.ply",
          F.ply_points(P, asc, pre="element face -3\nproperty list uchar int vertex_indices\n"), BAD)
    b.rec("ply_huge_vertex_count_ascii", "ply_huge_count", "scan.ply", F.ply_points(P, asc, count=2**40), BAD)
    dup = ok[le].replace(b"property float z\n", b"property float z\nproperty float x\n")
    b.rec("ply_duplicate_property", "ply_duplicate_property", "scan.ply", dup, BAD)
    b.rec("ply_duplicate_property_ascii", "ply_duplicate_property", "scan.ply",
          ok[asc].replace(b"property float y\n", b"property float y\nproperty float y\n"), BAD)
    b.rec("ply_duplicate_vertex_element", "ply_duplicate_property", "scan.ply",
          ok[le].replace(b"end_header", b"element vertex 3\nproperty float x\nend_header"), BAD)
    # wrong endianness: big-endian bytes labelled little-endian (garbage magnitudes, NaNs)
    wrong = ok[be].replace(b"binary_big_endian", b"binary_little_endian")
    b.rec("ply_wrong_endian", "wrong_endian", "scan.ply", wrong, ODDNUM + [4])
    b.rec("ply_no_magic", "ply_header", "scan.ply", ok[le][3:], BAD)
    b.rec("ply_no_end_header", "ply_header", "scan.ply", ok[asc].replace(b"end_header", b"end_hdr"), BAD)
    b.rec("ply_bad_format", "ply_header", "scan.ply", ok[le].replace(b"binary_little_endian", b"binary_middle"), BAD)
    b.rec("ply_unknown_type", "ply_header", "scan.ply", ok[le].replace(b"property float x", b"property float128 x"), BAD)
    b.rec("ply_no_x", "ply_header", "scan.ply", ok[le].replace(b"property float x", b"property float w"), BAD)
    b.rec("ply_property_before_element", "ply_header", "scan.ply",
          ok[le].replace(b"comment hostile corpus\n", b"property float q\n"), BAD)
    b.rec("ply_list_in_vertex", "ply_header", "scan.ply",
          ok[le].replace(b"property float x\n", b"property list uchar float x\n"), BAD)
    b.rec("ply_count_not_int", "ply_header", "scan.ply", ok[le].replace(b"element vertex 300", b"element vertex 3e2"), BAD)
    b.rec("ply_header_secret_line", "leak_file_contents", "scan.ply",
          ok[le].replace(b"comment hostile corpus\n", f"api_key={SECRET}\n".encode()), BAD)
    b.rec("ply_secret_format", "leak_file_contents", "scan.ply",
          ok[le].replace(b"binary_little_endian", SECRET.encode()), BAD)
    b.rec("ply_ascii_secret_value", "leak_file_contents", "scan.ply",
          ok[asc].replace(b"\n", f"\n{SECRET} 0 0 0 0 0\n".encode(), 12).replace(
              f"\n{SECRET} 0 0 0 0 0\n".encode(), b"\n", 11), BAD)
    b.rec("ply_header_only", "empty_input", "scan.ply", F.ply_points(P[:0], le, N[:0]), BAD)
    b.rec("ply_binary_garbage", "ply_header", "scan.ply", b"ply\n" + bytes(range(256)) * 4, BAD)
    b.rec("ply_many_comments", "ply_header", "scan.ply",
          ok[le].replace(b"comment hostile corpus\n", b"comment x\n" * 200_000), ODD + [3])
    b.rec("ply_nan_points", "non_finite", "scan.ply", F.ply_points(P * np.nan, le), BAD)


def _pcd_cases(b: _Builder, P):
    for enc in ("ascii", "binary", "binary_compressed"):
        b.rec(f"pcd_valid_{enc}", "valid_baseline", "scan.pcd", F.pcd_points(P, enc), ODD)
        b.rec(f"pcd_count0_{enc}", "pcd_count_zero", "scan.pcd", F.pcd_points(P, enc, {"COUNT": "0 1 1"}), BAD)
        b.rec(f"pcd_count_neg_{enc}", "pcd_count_zero", "scan.pcd", F.pcd_points(P, enc, {"COUNT": "1 -1 1"}), BAD)
        b.rec(f"pcd_width_neg_{enc}", "pcd_negative_width", "scan.pcd",
              F.pcd_points(P, enc, {"WIDTH": "-3", "POINTS": "-3"}), BAD)
        b.rec(f"pcd_width_height_neg_{enc}", "pcd_negative_width", "scan.pcd",
              F.pcd_points(P, enc, {"WIDTH": "-3", "HEIGHT": "-100", "POINTS": "300"}), BAD)
        b.rec(f"pcd_huge_width_{enc}", "pcd_huge_count", "scan.pcd",
              F.pcd_points(P, enc, {"WIDTH": str(2**40), "POINTS": str(2**40)}), BAD)
        data = F.pcd_points(P, enc)
        cut = data.index(b"DATA") + 20
        b.rec(f"pcd_truncated_{enc}", "pcd_truncated", "scan.pcd", data[: cut + (len(data) - cut) // 2], BAD)
    good = F.pcd_points(P, "binary_compressed")
    hdr_end = good.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    # the size words claim 4 GiB uncompressed / compressed (a bomb, refused before allocating)
    n_bomb = (2**32 - 16) // 12
    bomb_hdr = F.pcd_points(P[:1], "binary_compressed", {"WIDTH": str(n_bomb), "POINTS": str(n_bomb)})
    bh = bomb_hdr.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    usize = n_bomb * 12
    stream = bytes([0x1F]) + b"\0" * 32 + bytes([0xE0, 0xFF, 0x00]) * 2000
    b.rec("pcd_lzf_bomb_header", "decompression_bomb", "scan.pcd",
          bomb_hdr[:bh] + np.array([len(stream), usize], "<u4").tobytes() + stream, BAD)
    b.rec("pcd_lzf_bomb_header_lowmem", "decompression_bomb", "scan.pcd",
          bomb_hdr[:bh] + np.array([len(stream), usize], "<u4").tobytes() + stream, BAD,
          extra=["--config", "low.yaml"], more={"low.yaml": LOWMEM})
    b.rec("pcd_csize_beyond_file", "pcd_truncated", "scan.pcd",
          good[:hdr_end] + np.array([2**32 - 1], "<u4").tobytes() + good[hdr_end + 4:], BAD)
    b.rec("pcd_lzf_corrupt", "pcd_truncated", "scan.pcd", good[:hdr_end + 8] + b"\xff" * (len(good) - hdr_end - 8), BAD)
    b.rec("pcd_no_data", "pcd_header", "scan.pcd", F.pcd_points(P, "ascii", {"DATA": None}), BAD)
    b.rec("pcd_unknown_data", "pcd_header", "scan.pcd", F.pcd_points(P, "ascii", {"DATA": "xml"}), BAD)
    b.rec("pcd_bad_size", "pcd_header", "scan.pcd", F.pcd_points(P, "binary", {"SIZE": "3 4 4"}), BAD)
    b.rec("pcd_no_fields", "pcd_header", "scan.pcd", F.pcd_points(P, "ascii", {"FIELDS": None}), BAD)
    b.rec("pcd_no_xyz", "pcd_header", "scan.pcd", F.pcd_points(P, "ascii", {"FIELDS": "a b c"}), BAD)
    b.rec("pcd_viewpoint_short", "pcd_header", "scan.pcd", F.pcd_points(P, "ascii", {"VIEWPOINT": "0 0"}), BAD)
    b.rec("pcd_viewpoint_nan", "pcd_header", "scan.pcd",
          F.pcd_points(P, "ascii", {"VIEWPOINT": "nan nan nan 1 0 0 0"}), ODD + [3])
    b.rec("pcd_field_count_mismatch", "pcd_header", "scan.pcd", F.pcd_points(P, "ascii", {"TYPE": "F F"}), BAD)
    b.rec("pcd_secret_header", "leak_file_contents", "scan.pcd",
          F.pcd_points(P, "ascii", {"WIDTH": SECRET, "POINTS": SECRET}), BAD)
    b.rec("pcd_secret_value", "leak_file_contents", "scan.pcd",
          F.pcd_points(P, "ascii").replace(b"\n", f"\n{SECRET} 1 2\n".encode(), 12).replace(
              f"\n{SECRET} 1 2\n".encode(), b"\n", 11), BAD)
    b.rec("pcd_header_100_lines", "pcd_header", "scan.pcd", b"# c\n" * 100 + F.pcd_points(P, "ascii"), ODD + [3])
    b.rec("pcd_binary_nan", "non_finite", "scan.pcd", F.pcd_points(P * np.nan, "binary"), BAD)


def _las_cases(b: _Builder, P):
    ok = F.las_points(P * 10)
    b.rec("las_valid", "valid_baseline", "scan.las", ok, ODD)

    def patch(off, fmt, val):
        d = bytearray(ok)
        d[off:off + np.dtype(fmt).itemsize] = np.array([val], fmt).tobytes()
        return bytes(d)

    b.rec("las_too_many_vlrs", "las_vlr_count_hangs", "scan.las", patch(100, "<u4", 2**31)[:227], BAD)
    b.rec("las_too_many_vlrs_full", "las_vlr_count_hangs", "scan.las", patch(100, "<u4", 70000), BAD + ODD)
    b.rec("las_point_offset_beyond", "las_bad_offsets", "scan.las", patch(96, "<u4", 2**31), BAD)
    b.rec("las_point_offset_zero", "las_bad_offsets", "scan.las", patch(96, "<u4", 0), BAD)
    b.rec("las_point_count_huge", "las_bad_offsets", "scan.las", patch(107, "<u4", 2**32 - 1), BAD)
    b.rec("las_record_length_zero", "las_bad_offsets", "scan.las", patch(105, "<u2", 0), BAD)
    b.rec("las_record_length_huge", "las_bad_offsets", "scan.las", patch(105, "<u2", 65535), BAD)
    b.rec("las_header_size_small", "las_bad_offsets", "scan.las", patch(94, "<u2", 10), BAD)
    b.rec("las_point_format_99", "las_bad_offsets", "scan.las", patch(104, "<u1", 99), BAD)
    b.rec("las_version_9", "las_bad_offsets", "scan.las", patch(25, "<u1", 9), BAD)
    b.rec("las_scale_zero", "scale_extremes", "scan.las", patch(131, "<f8", 0.0), ODDNUM + [4])
    b.rec("las_scale_nan", "non_finite", "scan.las", patch(139, "<f8", float("nan")), ODDNUM + [4])
    b.rec("las_scale_1e300", "scale_extremes", "scan.las", patch(147, "<f8", 1e300), ODDNUM + [4])
    b.rec("las_bad_signature", "las_bad_offsets", "scan.las", b"XXXX" + ok[4:], BAD)
    b.rec("las_truncated", "las_bad_offsets", "scan.las", ok[: len(ok) // 2], BAD)
    b.rec("las_header_only", "las_bad_offsets", "scan.las", ok[:227], BAD)
    b.rec("las_as_laz", "las_bad_offsets", "scan.laz", ok[:300], BAD)


def _npy_cases(b: _Builder, P, N):
    b.rec("npy_valid", "valid_baseline", "scan.npy", F.npy_bytes(P), ODD)
    b.rec("npy_valid6", "valid_baseline", "scan.npy", F.npy_bytes(np.hstack([P, N])), ODD)
    b.rec("npy_valid_bigendian", "valid_baseline", "scan.npy", F.npy_bytes(P.astype(">f8")), ODD)
    b.rec("npy_valid_fortran", "valid_baseline", "scan.npy", F.npy_bytes(np.asfortranarray(P)), ODD)
    b.rec("npz_valid", "valid_baseline", "scan.npz", F.npz_bytes({"points": P, "normals": N}), ODD)
    strings = np.array([[SECRET, "b", "c"]] * 10)
    b.rec("npy_strings", "npy_strings_objects", "scan.npy", F.npy_bytes(strings), BAD)
    b.rec("npy_bytes_dtype", "npy_strings_objects", "scan.npy", F.npy_bytes(strings.astype("S")), BAD)
    obj = np.empty((10, 3), dtype=object)
    obj[:] = 1.0
    b.rec("npy_object_pickle", "npy_strings_objects", "scan.npy", F.npy_bytes(obj, allow_pickle=True), BAD)
    b.rec("npy_complex", "npy_strings_objects", "scan.npy", F.npy_bytes(P.astype(complex)), BAD + [0, 1])
    b.rec("npy_bool", "npy_strings_objects", "scan.npy", F.npy_bytes(P > 0), BAD + ODD)
    b.rec("npy_structured", "npy_strings_objects", "scan.npy",
          F.npy_bytes(np.zeros((10, 3), dtype=[("a", "f4"), ("b", "i4")])), BAD)
    b.rec("npy_datetime", "npy_strings_objects", "scan.npy", F.npy_bytes(np.zeros((10, 3), "M8[s]")), BAD)
    b.rec("npy_shape4", "npy_shape", "scan.npy", F.npy_bytes(np.zeros((10, 4))), BAD)
    b.rec("npy_1d", "npy_shape", "scan.npy", F.npy_bytes(np.zeros(30)), BAD)
    b.rec("npy_0d", "npy_shape", "scan.npy", F.npy_bytes(np.float64(1.0)), BAD)
    b.rec("npy_3d", "npy_shape", "scan.npy", F.npy_bytes(np.zeros((10, 3, 3))), BAD)
    b.rec("npy_empty_rows", "empty_input", "scan.npy", F.npy_bytes(np.zeros((0, 3))), BAD)
    b.rec("npy_header_huge_shape", "npy_huge_shape", "scan.npy", F.npy_header((2**40, 3)) + b"\0" * 64, BAD)
    b.rec("npy_header_neg_shape", "npy_huge_shape", "scan.npy", F.npy_header((-5, 3)) + b"\0" * 64, BAD)
    b.rec("npy_header_secret", "leak_file_contents", "scan.npy",
          b"\x93NUMPY\x01\x00" + np.array([64], "<u2").tobytes() + f"{{'{SECRET}': 1}}".ljust(63).encode() + b"\n", BAD)
    b.rec("npy_no_magic", "npy_header", "scan.npy", F.npy_bytes(P)[6:], BAD)
    b.rec("npz_no_points", "npy_shape", "scan.npz", F.npz_bytes({"pts": P}), BAD)
    b.rec("npz_points_strings", "npy_strings_objects", "scan.npz", F.npz_bytes({"points": strings}), BAD)
    b.rec("npz_points_pickle", "npy_strings_objects", "scan.npz",
          F.npz_members({"points.npy": F.npy_bytes(obj, allow_pickle=True)}), BAD)
    b.rec("npz_normals_mismatch", "npy_shape", "scan.npz", F.npz_bytes({"points": P, "normals": N[:5]}), BAD)
    b.rec("npz_not_zip", "npy_header", "scan.npz", b"PK\x03\x04" + b"\0" * 100, BAD)
    # zip bomb: a member that inflates to 512 MiB of zeros (declared shape matches), with a low limit
    n = (512 * 2**20) // 24
    bomb = F.npz_zero_bomb(n)
    b.rec("npz_zip_bomb_lowmem", "zip_bomb", "scan.npz", bomb, BAD, extra=["--config", "low.yaml"],
          more={"low.yaml": LOWMEM})
    b.rec("npz_zip_bomb_declared", "zip_bomb", "scan.npz",
          F.npz_members({"points.npy": F.npy_header((2**36, 3)) + b"\0" * 4096}), BAD)


def _text_cases(b: _Builder, P, N):
    for ext in ("xyz", "pts", "txt", "csv"):
        sep = "," if ext == "csv" else " "
        b.rec(f"text_valid_{ext}", "valid_baseline", f"scan.{ext}", F.xyz_text(P, sep), ODD)
    b.rec("text_valid_xyzn", "valid_baseline", "scan.xyzn", F.xyz_text(np.hstack([P, N])), ODD)
    b.rec("text_valid_pts_count", "valid_baseline", "scan.pts", b"300\n" + F.xyz_text(P), ODD)
    b.rec("text_valid_csv_header", "valid_baseline", "scan.csv", b"x,y,z\n" + F.xyz_text(P, ","), ODD)
    b.rec("text_garbage_binary", "text_garbage", "scan.xyz", bytes(np.random.default_rng(1).integers(0, 256, 4000, np.uint8)), BAD)
    b.rec("text_secret_first_line", "leak_file_contents", "scan.xyz", f"{SECRET} 1 2\n".encode() + F.xyz_text(P), BAD)
    b.rec("text_secret_middle", "leak_file_contents", "scan.txt", F.xyz_text(P[:100]) + f"1 {SECRET} 2\n".encode() + F.xyz_text(P[100:]), BAD)
    b.rec("text_secret_header", "leak_file_contents", "scan.csv", f"api_key={SECRET},b,c\n1,2,3\n".encode(), BAD)
    b.rec("text_credentials_as_xyz", "leak_file_contents", "creds.xyz",
          f"user=admin\napi_key={SECRET}\npassword={SECRET}\n".encode(), BAD)
    b.rec("text_nan_all", "non_finite", "scan.xyz", b"nan nan nan\n" * 50, BAD)
    b.rec("text_inf_some", "non_finite", "scan.xyz", F.xyz_text(P) + b"inf -inf nan\n" * 5, ODD)
    b.rec("text_overflow", "non_finite", "scan.xyz", F.xyz_text(P) + b"1e400 0 0\n", ODD + [3])
    b.rec("text_ragged", "text_garbage", "scan.xyz", F.xyz_text(P) + b"1 2\n", BAD)
    b.rec("text_two_columns", "text_garbage", "scan.xyz", F.xyz_text(P[:, :2]), BAD)
    b.rec("text_five_columns", "text_garbage", "scan.xyz", F.xyz_text(np.hstack([P, N[:, :2]])), BAD)
    b.rec("text_only_comments", "empty_input", "scan.xyz", b"# nothing\n// here\n" * 10, BAD)
    b.rec("text_pts_count_only", "empty_input", "scan.pts", b"300\n", BAD)
    b.rec("text_pts_wrong_count", "text_garbage", "scan.pts", b"99999999999\n" + F.xyz_text(P), ODD + [3])
    b.rec("text_header_no_xyz", "text_garbage", "scan.csv", b"a,b,c\n" + F.xyz_text(P, ","), BAD)
    b.rec("text_header_repeated", "text_garbage", "scan.csv", b"x,y,z\n" + F.xyz_text(P[:10], ",") + b"x,y,z\n", BAD)
    b.rec("text_bom_crlf", "text_garbage", "scan.xyz", b"\xef\xbb\xbf" + F.xyz_text(P).replace(b"\n", b"\r\n"), ODD + [3])
    b.rec("text_hex_floats", "text_garbage", "scan.xyz", b"0x1p3 0x1p2 0x1p1\n" * 50, BAD + ODD)
    b.rec("text_nul_bytes", "text_garbage", "scan.xyz", F.xyz_text(P).replace(b" ", b"\0", 50), BAD)
    b.rec("text_one_long_line", "text_garbage", "scan.xyz", b"1 " * 3_000_000 + b"\n", BAD)
    b.rec("text_utf16", "text_garbage", "scan.xyz", F.xyz_text(P).decode().encode("utf-16"), BAD)
    b.rec("text_many_points_small", "valid_baseline", "scan.xyz", F.xyz_text(F.sphere_points(5000, 3)[0]), ODD)
    for fmt, ext in (("xyz", "xyz"), ("ply", "ply"), ("obj", "obj")):
        # a 3 GiB sparse file: refused by size (or read lazily), never slurped whole
        head = {"xyz": b"1 2 3\n", "ply": b"ply\nformat ascii 1.0\nelement vertex 100000000\nproperty float x\n"
                b"property float y\nproperty float z\nend_header\n", "obj": b"v 1 2 3\n"}[fmt]
        b.rec(f"huge_sparse_{ext}", "huge_text_file", f"big.{ext}", None, BAD, extra=["--config", "low.yaml"],
              more={"low.yaml": LOWMEM}, special=[{"kind": "sparse", "path": f"big.{ext}", "size": 3 * 2**30,
                                                   "head": base64.b64encode(head).decode()}],
              inputs=["low.yaml"])
    b.rec("text_5mb", "huge_text_file", "big.xyz", b"0.5 0.25 0.125\n" * 350_000, ODD + BAD)


def neg_list_mesh(V, count_type: str, code: str, first: bool = False) -> bytes:
    """A binary mesh PLY whose face element claims 2e9 faces: one good triangle, then a list count
    of -1 (or the -1 first); a reader that adds the count without checking it stands still."""
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(V)}\nproperty float x\nproperty float y\n"
            f"property float z\nelement face 2000000000\nproperty list {count_type} int vertex_indices\nend_header\n")
    tri = b"" if first else np.array([3], code).tobytes() + np.array([0, 1, 2], "<i4").tobytes()
    return head.encode() + np.asarray(V, "<f4").tobytes() + tri + np.array([-1], code).tobytes() + b"\0" * 12


def _mesh_input_cases(b: _Builder, V, Fc):
    """OBJ / OFF / STL / mesh PLY as reconstruct inputs (vertices only) and as check inputs."""
    good = {"obj": F.obj_mesh(V, Fc), "off": F.off_mesh(V, Fc), "stl": F.stl_binary(V, Fc),
            "ply": F.ply_mesh(V, Fc, "binary_little_endian")}
    for ext, data in good.items():
        b.rec(f"mesh_valid_{ext}", "valid_baseline", f"in.{ext}", data, ODD)
    b.rec("mesh_valid_stl_ascii", "valid_baseline", "in.stl", F.stl_ascii(V, Fc), ODD)
    bad = {
        "obj_index_1e20": ("obj_huge_index", "in.obj", good["obj"] + b"f 1 2 100000000000000000000\n"),
        "obj_index_neg_far": ("obj_bad_index", "in.obj", good["obj"] + b"f 1 2 -99999\n"),
        "obj_index_zero": ("obj_bad_index", "in.obj", good["obj"] + b"f 0 1 2\n"),
        "obj_index_beyond": ("obj_bad_index", "in.obj", good["obj"] + b"f 1 2 9999\n"),
        "obj_face_two": ("obj_bad_index", "in.obj", good["obj"] + b"f 1 2\n"),
        "obj_index_text": ("leak_file_contents", "in.obj", good["obj"] + f"f 1 2 {SECRET}\n".encode()),
        "obj_vertex_text": ("leak_file_contents", "in.obj", f"v {SECRET} 1 2\n".encode() + good["obj"]),
        "obj_vertex_short": ("obj_bad_index", "in.obj", b"v 1 2\n" + good["obj"]),
        "obj_vertex_nan": ("non_finite", "in.obj", b"v nan nan nan\n" + good["obj"]),
        "obj_only_faces": ("empty_input", "in.obj", b"f 1 2 3\n" * 10),
        "obj_garbage": ("text_garbage", "in.obj", bytes(np.random.default_rng(2).integers(0, 256, 3000, np.uint8))),
        "off_neg_vertices": ("off_negative_count", "in.off", b"OFF\n3 -1 0\n0 0 0\n1 0 0\n0 1 0\n"),
        "off_neg_vertex_count": ("off_negative_count", "in.off", b"OFF\n-3 0 0\n0 0 0\n1 0 0\n0 1 0\n"),
        "off_huge_counts": ("off_huge_count", "in.off", b"OFF\n2000000000 2000000000 0\n0 0 0\n"),
        "off_truncated": ("off_truncated", "in.off", good["off"][: len(good["off"]) // 2]),
        "off_no_counts": ("off_truncated", "in.off", b"OFF\n"),
        "off_face_neg_corners": ("off_negative_count", "in.off", good["off"] + b"-3 0 1 2\n"),
        "off_counts_text": ("leak_file_contents", "in.off", f"OFF\n{SECRET} 1 0\n0 0 0\n".encode()),
        "stl_truncated": ("stl_truncated", "in.stl", good["stl"][:-7]),
        "stl_count_huge": ("stl_truncated", "in.stl", good["stl"][:80] + b"\xff\xff\xff\x7f" + good["stl"][84:]),
        "stl_header_only": ("stl_truncated", "in.stl", good["stl"][:84]),
        "stl_ascii_four_vertices": ("stl_truncated", "in.stl", b"solid x\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nvertex 0 0 1\nendsolid\n"),
        "stl_solid_garbage": ("stl_truncated", "in.stl", b"solid " + bytes(range(256)) * 3),
        "ply_mesh_face_neg_list": ("ply_negative_list_count_hangs", "in.ply", neg_list_mesh(V, "int", "<i4")),
        "ply_mesh_face_neg_list_char": ("ply_negative_list_count_hangs", "in.ply", neg_list_mesh(V, "char", "i1")),
        "ply_mesh_face_neg_list_first": ("ply_negative_list_count_hangs", "in.ply", neg_list_mesh(V, "int", "<i4", True)),
        "ply_mesh_face_index_beyond": ("ply_bad_index", "in.ply", F.ply_mesh(V, np.vstack([Fc, [[0, 1, 10**6]]]), "ascii").replace(
            b"element face 80", b"element face 81")),
    }
    face_only = {"obj_index_1e20", "obj_index_neg_far", "obj_index_zero", "obj_index_beyond", "obj_face_two",
                 "obj_index_text", "off_face_neg_corners", "ply_mesh_face_index_beyond", "ply_mesh_face_neg_list",
                 "ply_mesh_face_neg_list_char", "ply_mesh_face_neg_list_first"}
    for name, (cls, fname, data) in bad.items():
        # reconstruct reads only the vertices: a defect in the faces alone may pass (it must not hang)
        ok = ODD if (name in face_only or cls == "non_finite") else []
        b.rec(f"rec_{name}", cls, fname, data, BAD + ok)
        b.chk(f"check_{name}", cls, {fname: data}, [fname], BADIO, names=[fname])
    return good


def tristrips_cube(extra: int | None = None) -> bytes:
    """A unit cube whose faces are one ``tristrips`` list (six 2-triangle strips, -1 between);
    ``extra`` replaces the sixth index (an out-of-range one makes a bad file)."""
    v = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
    quads = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    strip = sum(([a, b, d, c, -1] for a, b, c, d in quads), [])[:-1]
    if extra is not None:
        strip[5] = extra
    head = ("ply\nformat ascii 1.0\nelement vertex 8\nproperty float x\nproperty float y\nproperty float z\n"
            "element tristrips 1\nproperty list int int vertex_indices\nend_header\n")
    body = "".join(f"{x} {y} {z}\n" for x, y, z in v) + f"{len(strip)} " + " ".join(map(str, strip)) + "\n"
    return (head + body).encode()


def _new_input_cases(b: _Builder, P, N):
    """Issue 14's inputs: E57 (libE57Format dies on a missing prototype: decoded in a child),
    legacy VTK, gzip (a bomb under a low memory limit), PLY tristrips."""
    import gzip
    import re

    e57 = F.e57_scans([{"points": P, "translation": np.array([0.0, 0.0, 4.0])}])
    xml = F.e57_xml(e57)
    proto = re.search(rb"<prototype .*?</prototype>", xml, re.S)
    b.rec("e57_valid", "valid_baseline", "scan.e57", e57, ODD)
    b.rec("e57_random_bytes", "e57_header", "scan.e57", bytes(np.random.default_rng(7).integers(0, 256, 4096, np.uint8)))
    b.rec("e57_truncated", "e57_truncated", "scan.e57", e57[: len(e57) // 2])
    b.rec("e57_no_prototype", "native_reader_crash", "scan.e57", F.e57_with_xml(e57, xml[:proto.start()] + xml[proto.end():]))
    b.rec("e57_record_count_huge", "e57_huge_count", "scan.e57",
          F.e57_with_xml(e57, re.sub(rb'recordCount="\d+"', b'recordCount="9000000000000"', xml)))
    vtk = (f"# vtk DataFile Version 3.0\nhostile corpus\nASCII\nDATASET POLYDATA\nPOINTS {len(P)} double\n".encode()
           + F.xyz_text(P, fmt="{:.17g}") + f"POINT_DATA {len(P)}\nNORMALS Normals double\n".encode() + F.xyz_text(N))
    slow = {"timeout": 20.0}  # the child process imports VTK (2-5 s on a busy machine)
    b.rec("vtk_valid_polydata", "valid_baseline", "scan.vtk", vtk, ODD, **slow)
    b.rec("vtk_truncated", "vtk_truncated", "scan.vtk", vtk[: len(vtk) // 2], **slow)
    b.rec("vtp_garbage_xml", "vtk_header", "scan.vtp", b'<?xml version="1.0"?>\n<VTKFile ' + SECRET.encode() + b"\x00" * 64,
          **slow)
    n = len(P)  # an XML UnstructuredGrid of one VTK_VERTEX cell per point

    def ints(a):
        return " ".join(map(str, a))

    vtu = (f'<?xml version="1.0"?>\n<VTKFile type="UnstructuredGrid" version="0.1" byte_order="LittleEndian">\n'
           f'<UnstructuredGrid><Piece NumberOfPoints="{n}" NumberOfCells="{n}">\n<Points>'
           f'<DataArray type="Float64" NumberOfComponents="3" format="ascii">\n').encode() + F.xyz_text(P) + (
        f'</DataArray></Points>\n<Cells><DataArray type="Int64" Name="connectivity" format="ascii">{ints(range(n))}'
        f'</DataArray>\n<DataArray type="Int64" Name="offsets" format="ascii">{ints(range(1, n + 1))}</DataArray>\n'
        f'<DataArray type="UInt8" Name="types" format="ascii">{ints([1] * n)}</DataArray></Cells>\n'
        f"</Piece></UnstructuredGrid></VTKFile>\n").encode()
    b.rec("vtu_valid_ascii", "valid_baseline", "scan.vtu", vtu, ODD)
    b.rec("vtu_truncated", "vtk_truncated", "scan.vtu", vtu[: len(vtu) // 2])
    ply = F.ply_points(P, "binary_little_endian", N)
    b.rec("gzip_valid_ply", "valid_baseline", "scan.ply.gz", gzip.compress(ply), ODD)
    b.rec("gzip_truncated", "gzip_truncated", "scan.ply.gz", gzip.compress(ply)[:-20])
    b.rec("gzip_not_gzip", "gzip_truncated", "scan.xyz.gz", F.xyz_text(P))
    bomb = gzip.compress(b"0" * (1 << 20), compresslevel=9) * 512  # 512 MiB of zeros in 0.5 MB
    b.rec("gzip_bomb_low_memory", "decompression_bomb", "scan.ply.gz", bomb, [6], extra=["--config", "low.yaml"],
          more={"low.yaml": LOWMEM})
    b.chk("check_tristrips_cube", "valid_baseline", {"cube.ply": tristrips_cube()}, ["cube.ply"], [0], names=[])
    b.chk("check_tristrips_index_beyond", "ply_bad_index", {"cube.ply": tristrips_cube(99)}, ["cube.ply"], BADIO,
          names=["cube.ply"])


def _conf_cases(b: _Builder, P):
    scan = F.ply_points(P, "binary_little_endian")
    pose = "0 0 0 0 0 0 1"
    creds = f"[default]\naws_access_key_id = {SECRET}\napi_key={SECRET}\n".encode()
    base = {"scans/a.ply": scan, "scans/b.ply": F.ply_points(P + 0.01, "binary_little_endian")}
    conf = lambda *lines: ("camera 0 0 0 0 0 0 1\n" + "".join(f"bmesh {ln} {pose}\n" for ln in lines)).encode()
    argv = lambda out="out.ply": ["reconstruct", "scans/s.conf", "-o", out, *RES]
    b.add("conf_valid", "valid_baseline", argv(), {**base, "scans/s.conf": conf("a.ply", "b.ply")}, ODD)
    b.add("conf_outside_dotdot", "conf_escapes_folder", argv(),
          {**base, "outside/creds.txt": creds, "scans/s.conf": conf("a.ply", "../outside/creds.txt")}, BAD,
          names=["s.conf", "creds.txt"])
    b.add("conf_outside_abs", "conf_escapes_folder", argv(),
          {**base, "outside/creds.xyz": creds, "scans/s.conf": conf("a.ply", "@ABS@outside/creds.xyz")}, BAD,
          names=["s.conf", "creds.xyz"])
    b.add("conf_outside_abs_ply", "conf_escapes_folder", argv(),
          {**base, "outside/c.ply": scan, "scans/s.conf": conf("a.ply", "@ABS@outside/c.ply")}, BADIO,
          names=["s.conf", "c.ply"])
    b.add("conf_symlink_out", "conf_escapes_folder", argv(),
          {**base, "outside/creds.csv": creds, "scans/s.conf": conf("a.ply", "link.csv")}, BAD,
          special=[{"kind": "symlink", "path": "scans/link.csv", "target": "../outside/creds.csv"}],
          names=["s.conf", "link.csv"])
    b.add("conf_etc_passwd", "conf_escapes_folder", argv(),
          {**base, "scans/s.conf": conf("a.ply", "/etc/passwd.xyz", "/etc/passwd")}, BAD, names=["s.conf", "passwd"])
    b.add("conf_self", "conf_recursion", argv(), {**base, "scans/s.conf": conf("a.ply", "s.conf")}, BAD, names=["s.conf"])
    b.add("conf_other_conf", "conf_recursion", argv(),
          {**base, "scans/s.conf": conf("a.ply", "t.conf"), "scans/t.conf": conf("s.conf")}, BAD, names=["s.conf", "t.conf"])
    b.add("conf_names_dir", "conf_escapes_folder", argv(), {**base, "scans/s.conf": conf("a.ply", "sub.ply")}, BAD,
          special=[{"kind": "mkdir", "path": "scans/sub.ply"}], names=["s.conf", "sub.ply"])
    b.add("conf_missing_scan", "missing_input", argv(), {**base, "scans/s.conf": conf("a.ply", "nope.ply")}, BADIO,
          names=["s.conf", "nope.ply"])
    b.add("conf_fifo_scan", "non_regular_file", argv(), {**base, "scans/s.conf": conf("a.ply", "fifo.ply")}, BAD,
          special=[{"kind": "fifo", "path": "scans/fifo.ply"}], names=["s.conf", "fifo.ply"])
    b.add("conf_dev_zero", "non_regular_file", argv(), {**base, "scans/s.conf": conf("a.ply", "zero.xyz")}, BAD,
          special=[{"kind": "symlink", "path": "scans/zero.xyz", "target": "/dev/zero"}], names=["s.conf", "zero.xyz"])
    b.add("conf_one_scan_5000", "conf_repeated_scan", argv(), {**base, "scans/s.conf": conf(*["a.ply"] * 5000)},
          ODDNUM, names=["s.conf", "a.ply"])
    b.add("conf_secret_keyword", "leak_file_contents", argv(),
          {**base, "scans/s.conf": conf("a.ply") + f"api_key={SECRET}\n".encode()}, BAD, names=["s.conf"])
    b.add("conf_secret_pose", "leak_file_contents", argv(),
          {**base, "scans/s.conf": f"bmesh a.ply {SECRET} 0 0 0 0 0 1\n".encode()}, BAD, names=["s.conf"])
    b.add("conf_zero_quaternion", "conf_bad_pose", argv(), {**base, "scans/s.conf": b"bmesh a.ply 0 0 0 0 0 0 0\n"}, BAD,
          names=["s.conf"])
    b.add("conf_nan_translation", "conf_bad_pose", argv(), {**base, "scans/s.conf": b"bmesh a.ply nan 0 0 0 0 0 1\n"},
          BAD + [0, 1], names=["s.conf"])
    b.add("conf_8_fields", "conf_bad_pose", argv(), {**base, "scans/s.conf": b"bmesh a.ply 0 0 0 0 0 1\n"}, BAD,
          names=["s.conf"])
    b.add("conf_empty", "empty_input", argv(), {**base, "scans/s.conf": b""}, BAD, names=["s.conf"])
    b.add("conf_camera_only", "empty_input", argv(), {**base, "scans/s.conf": b"camera 0 0 0 0 0 0 1\n"}, BAD,
          names=["s.conf"])
    b.add("conf_binary", "text_garbage", argv(), {**base, "scans/s.conf": bytes(range(256)) * 8}, BAD, names=["s.conf"])
    b.add("conf_bad_scan", "ply_negative_list_count_hangs", argv(),
          {**base, "scans/bad.ply": F.ply_points(P, "binary_little_endian",
                                                 pre="element f 2000000000\nproperty list int int i\n",
                                                 pre_body=np.array([-1, 0, 0, 0], "<i4").tobytes()),
           "scans/s.conf": conf("a.ply", "bad.ply")}, BAD, names=["s.conf", "bad.ply"])
    # -o onto a scan the .conf names (data loss)
    for out in ("scans/a.ply", "./scans/a.ply", "scans/../scans/a.ply"):
        b.add(f"conf_output_is_scan_{out.replace('/', '_').replace('.', 'd')}", "output_overwrites_input",
              argv(out), {**base, "scans/s.conf": conf("a.ply", "b.ply")}, BADIO, names=[], groups=[])


# ---------------------------------------------------------------------------------------- commands


def _reconstruct_cases(b: _Builder, P, N):
    scan = F.ply_points(P, "binary_little_endian", N)
    xyz = F.xyz_text(P)
    # -o is the input, in several spellings (data loss)
    for i, out in enumerate(("in.ply", "./in.ply", "sub/../in.ply", "@ABS@in.ply", ".//in.ply", "link.ply", "hard.ply")):
        special = [{"kind": "mkdir", "path": "sub"}]
        if out == "link.ply":
            special.append({"kind": "symlink", "path": "link.ply", "target": "in.ply"})
        if out == "hard.ply":
            special.append({"kind": "hardlink", "path": "hard.ply", "target": "in.ply"})
        b.add(f"output_is_input_{i}", "output_overwrites_input", ["reconstruct", "in.ply", "-o", out, *RES],
              {"in.ply": scan}, BADIO, special=special, groups=[], names=[])
    for ext, data in (("obj", F.obj_mesh(*F.icosphere(2))), ("off", F.off_mesh(*F.icosphere(2))),
                      ("stl", F.stl_binary(*F.icosphere(2)))):
        b.add(f"output_is_input_{ext}", "output_overwrites_input", ["reconstruct", f"in.{ext}", "-o", f"in.{ext}", *RES],
              {f"in.{ext}": data}, BADIO, groups=[], names=[])
    b.add("output_report_is_input", "output_overwrites_input",
          ["reconstruct", "in.ply", "-o", "out.ply", *RES], {"in.ply": scan, "out.report.json": b'{"mine": 1}\n'}, ODD,
          mutable=["out.report.json"])
    b.add("output_dir_missing", "output_path", ["reconstruct", "in.xyz", "-o", "new/deep/out.ply", *RES], {"in.xyz": xyz},
          ODD + [4])
    b.add("output_is_dir", "output_path", ["reconstruct", "in.xyz", "-o", "d.ply", *RES], {"in.xyz": xyz}, BADIO,
          special=[{"kind": "mkdir", "path": "d.ply"}], groups=[], names=["d.ply"])
    b.add("output_unknown_ext", "output_path", ["reconstruct", "in.xyz", "-o", "out.xyz", *RES], {"in.xyz": xyz}, BADIO,
          names=["out.xyz"], groups=[])
    b.add("output_unwritable_dir", "output_path", ["reconstruct", "in.xyz", "-o", "ro/out.ply", *RES], {"in.xyz": xyz},
          [4], user="nobody", special=[{"kind": "mkdir", "path": "ro", "mode": 0o555}], names=["out.ply", "ro"])
    b.add("output_parent_is_file", "output_path", ["reconstruct", "in.xyz", "-o", "in.xyz/out.ply", *RES],
          {"in.xyz": xyz}, BADIO, names=["in.xyz"], groups=[])
    b.add("input_unreadable", "unreadable_input", ["reconstruct", "in.xyz", "-o", "out.ply", *RES], {"in.xyz": xyz},
          [4], user="nobody", special=[{"kind": "chmod", "path": "in.xyz", "mode": 0o000}])
    b.add("input_missing", "missing_input", ["reconstruct", "nope.ply", "-o", "out.ply", *RES], {}, [4])
    b.add("input_dir", "non_regular_file", ["reconstruct", "d.ply", "-o", "out.ply", *RES], {}, BADIO,
          special=[{"kind": "mkdir", "path": "d.ply"}])
    b.add("input_fifo", "non_regular_file", ["reconstruct", "f.ply", "-o", "out.ply", *RES], {}, BADIO,
          special=[{"kind": "fifo", "path": "f.ply"}])
    for name, target in (("zero.xyz", "/dev/zero"), ("rand.ply", "/dev/urandom"), ("null.pcd", "/dev/null")):
        b.add(f"input_device_{name.split('.')[0]}", "non_regular_file", ["reconstruct", name, "-o", "out.ply", *RES],
              {}, BAD, special=[{"kind": "symlink", "path": name, "target": target}])
    b.add("input_dangling_symlink", "missing_input", ["reconstruct", "l.ply", "-o", "out.ply", *RES], {}, [4],
          special=[{"kind": "symlink", "path": "l.ply", "target": "gone.ply"}])
    b.add("input_unknown_ext", "unknown_format", ["reconstruct", "in.dat", "-o", "out.ply", *RES], {"in.dat": xyz}, [4])
    b.add("input_no_ext", "unknown_format", ["reconstruct", "in", "-o", "out.ply", *RES], {"in": xyz}, [4])
    b.add("input_upper_ext", "valid_baseline", ["reconstruct", "IN.XYZ", "-o", "out.ply", *RES], {"IN.XYZ": xyz}, ODD)
    b.add("input_dash_name", "valid_baseline", ["reconstruct", "--", "-in.xyz", "-o", "out.ply", *RES], {"-in.xyz": xyz},
          ODD + [2], names=["-in.xyz"])
    b.add("input_space_unicode_name", "valid_baseline", ["reconstruct", "a b é.xyz", "-o", "o ü.ply", *RES],
          {"a b é.xyz": xyz}, ODD)
    for ext in ("ply", "pcd", "xyz", "xyzn", "pts", "txt", "csv", "las", "laz", "npy", "npz", "obj", "off", "stl", "conf"):
        b.add(f"empty_{ext}", "empty_input", ["reconstruct", f"e.{ext}", "-o", "out.ply", *RES], {f"e.{ext}": b""}, BAD)
    # extreme sizes
    for v in ("0", "-1", "nan", "inf", "1e-30", "1e30", "-0"):
        b.add(f"voxel_size_{v}", "extreme_grid_size", ["reconstruct", "in.xyz", "-o", "out.ply", "--voxel-size", v],
              {"in.xyz": xyz}, ARGRES + ([0, 1, 5] if v == "1e30" else []), names=[])
    for r in ("0", "-5", "1", "2", "1000000000", "100000"):
        b.add(f"resolution_{r}", "extreme_grid_size", ["reconstruct", "in.xyz", "-o", "out.ply", "--resolution", r],
              {"in.xyz": xyz}, ARGRES + ([0, 1, 5] if r == "2" else []), names=[])
    b.add("resolution_1000_lowmem", "memory_model", ["reconstruct", "in.xyz", "-o", "out.ply", "--resolution", "1000",
                                                      "--config", "low.yaml"], {"in.xyz": xyz, "low.yaml": LOWMEM}, [6], names=[])
    b.add("depth_huge", "extreme_grid_size", ["reconstruct", "in.xyz", "-o", "out.ply", "--grid", "octree", "--depth", "40"],
          {"in.xyz": xyz}, ARGRES, names=[])
    b.add("depth_neg", "extreme_grid_size", ["reconstruct", "in.xyz", "-o", "out.ply", "--grid", "octree", "--depth", "-2"],
          {"in.xyz": xyz}, ARGRES, names=[])
    # configs
    for name, text, allowed in (
        ("config_unknown_key", b"grid:\n  resolutin: 16\n", [3]),
        ("config_garbage", bytes(range(256)), [3, 4]),
        ("config_secret_key", f"grid:\n  {SECRET}: 1\n".encode(), [3]),
        ("config_secret_value", f"grid:\n  kind: {SECRET}\n".encode(), [3]),
        ("config_max_mem_neg", b"grid:\n  max_memory_gb: -1\n", [3]),
        ("config_max_mem_nan", b"grid:\n  max_memory_gb: .nan\n", [3]),
        ("config_max_mem_tiny", b"grid:\n  max_memory_gb: 1.0e-9\n", [3, 6]),
        ("config_yaml_bomb", b"a: &a [x,x,x,x,x,x,x,x,x]\nb: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\nc: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]\n"
         b"d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]\ne: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]\nf: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]\n", [3]),
        ("config_python_tag", b"grid: !!python/object/apply:os.system ['echo pwned > pwned.txt']\n", [3]),
        ("config_list", b"- 1\n- 2\n", [3]),
    ):
        b.add(name, "bad_config", ["reconstruct", "in.xyz", "-o", "out.ply", *RES, "--config", "c.yaml"],
              {"in.xyz": xyz, "c.yaml": text}, allowed, names=[] if name == "config_max_mem_tiny" else ["c.yaml"], groups=[["out.ply", "out.report.json"], ["pwned.txt", "never"]])
    b.add("config_missing", "bad_config", ["reconstruct", "in.xyz", "-o", "out.ply", *RES, "--config", "no.yaml"],
          {"in.xyz": xyz}, [3, 4], names=["no.yaml"])
    b.add("config_dir", "bad_config", ["reconstruct", "in.xyz", "-o", "out.ply", *RES, "--config", "d"],
          {"in.xyz": xyz}, [3, 4], names=["d"], special=[{"kind": "mkdir", "path": "d"}])
    # numerics and scale
    for name, pts, allowed in (
        ("coords_1e20", P * 1e20, ODDNUM), ("coords_1e-25", P * 1e-25, ODDNUM), ("coords_offset_1e15", P + 1e15, ODDNUM),
        ("coords_1e300", P * 1e300, ODDNUM), ("coords_subnormal", P * 1e-310, ODDNUM),
        ("coords_mixed_scale", np.vstack([P, P[:50] * 1e-9 + 5]), ODDNUM),
        ("points_identical", np.ones((300, 3)), ODDNUM), ("points_one", P[:1], ODDNUM), ("points_two", P[:2], ODDNUM),
        ("points_four", P[:4], ODDNUM), ("points_collinear", np.outer(np.linspace(0, 1, 300), [1, 2, 3]), ODDNUM),
        ("points_coplanar", np.c_[P[:, :2], np.zeros(300)], ODDNUM),
    ):
        b.add(name, "scale_extremes", ["reconstruct", "in.xyz", "-o", "out.ply", *RES], {"in.xyz": F.xyz_text(pts, fmt="{:.17g}")},
              allowed)
    far = np.vstack([P, [[1e6, 0, 0]]])
    b.add("far_outlier", "far_outlier", ["reconstruct", "in.xyz", "-o", "out.ply", *RES], {"in.xyz": F.xyz_text(far)},
          ODDNUM, expect_text=[r"outlier.{0,40}(far|removed|dropped|scale)|far .{0,20}point"], min_mesh_vertices=40)
    b.add("far_outlier_ply", "far_outlier", ["reconstruct", "in.ply", "-o", "out.ply", *RES],
          {"in.ply": F.ply_points(far, "binary_little_endian", dtype="double")}, ODDNUM,
          expect_text=[r"outlier.{0,40}(far|removed|dropped|scale)|far .{0,20}point"], min_mesh_vertices=40)
    b.add("two_far_clusters", "far_outlier", ["reconstruct", "in.xyz", "-o", "out.ply", *RES],
          {"in.xyz": F.xyz_text(np.vstack([P, P[:20] * 0.01 + 1e5]))}, ODDNUM,
          expect_text=[r"outlier.{0,40}(far|removed|dropped|scale)|far .{0,20}point|scales?\b|cluster"], min_mesh_vertices=40)
    # stdout closed / pipe gone
    b.add("stdout_closed", "closed_stdout", ["reconstruct", "in.xyz", "-o", "out.ply", *RES], {"in.xyz": xyz},
          [0, 4, 141], stdout="closed", stderr_rule="")
    b.add("stdout_broken_pipe_json", "closed_stdout", ["reconstruct", "in.xyz", "-o", "out.ply", *RES, "--json"],
          {"in.xyz": xyz}, [0, 141], stdout="brokenpipe", stderr_rule="")
    b.add("usage_no_args", "usage", ["reconstruct"], {}, [2], stderr_rule="")
    b.add("usage_unknown_command", "usage", ["explode"], {}, [2], stderr_rule="")
    # signals during the run, with previous outputs present: old set or complete new set
    prev = {"out.ply": F.ply_mesh(*F.icosphere(0)), "out.report.json": b'{"previous": true}\n'}
    for sig, sname in ((2, "SIGINT"), (15, "SIGTERM"), (1, "SIGHUP")):
        for delay in (0.05, 0.25, 0.45, 0.6, 0.75, 0.9):
            b.add(f"signal_{sname}_{int(delay * 1000)}ms", "interrupt_partial_outputs",
                  ["reconstruct", "in.xyz", "-o", "out.ply", *RES], {"in.xyz": xyz, **prev},
                  [0, 130, 128 + sig, -sig], mutable=list(prev), signal={"sig": sig, "delay": delay}, stderr_rule="")
        # exactly during the write (a .tmp shows) and between the mesh's rename and the report's
        for when, extra in (("tmp", {}), ("renamed", {"file": "out.ply"})):
            for k in range(2):
                b.add(f"signal_{sname}_on_{when}_{k}", "interrupt_partial_outputs",
                      ["reconstruct", "in.xyz", "-o", "out.ply", *RES], {"in.xyz": xyz, **prev},
                      [0, 130, 128 + sig, -sig], mutable=list(prev),
                      signal={"sig": sig, "delay": 5.0, "when": when, **extra}, stderr_rule="")
        b.add(f"signal_{sname}_on_new_mesh", "interrupt_partial_outputs",
              ["reconstruct", "in.xyz", "-o", "out.ply", *RES], {"in.xyz": xyz}, [0, 130, 128 + sig, -sig],
              signal={"sig": sig, "delay": 5.0, "when": "renamed", "file": "out.ply"}, stderr_rule="")
    # the unwritable kernel cache of a service account: a fresh interpreter on a copy of the code
    # whose __pycache__ folders cannot be made (a file stands in their place) and whose HOME is a
    # file, so numba finds no cache directory anywhere (works as root, where modes mean nothing)
    b.add("numba_cache_unwritable", "unwritable_cache", ["reconstruct", "bad.xyz", "-o", "out.ply", *RES],
          {"bad.xyz": b"not a point cloud\n", "homefile": b""}, [3], mode="exec", timeout=60,
          env={"HOME": "@ABS@homefile", "XDG_CACHE_HOME": "@ABS@homefile/cache", "NUMBA_CACHE_DIR": "",
               "PYTHONPATH": "@ABS@tree", "PYTHONDONTWRITEBYTECODE": "1"},
          special=[{"kind": "code_copy", "path": "tree"}], names=["bad.xyz"])


def _check_cases(b: _Builder, V, Fc, good):
    tri = F.obj_mesh(V, Fc)
    files = {"a.obj": tri, "c.off": good["off"]}
    for name, (cls, data, fname) in {
        "empty": ("check_empty_or_not_mesh", b"", "bad.ply"),
        "point_cloud_ply": ("check_empty_or_not_mesh", F.ply_points(V, "ascii"), "bad.ply"),
        "point_cloud_obj": ("check_empty_or_not_mesh", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "bad.obj"),
        "text_as_obj": ("leak_file_contents", f"api_key={SECRET}\n".encode(), "bad.obj"),
        "neg_list": ("ply_negative_list_count_hangs", b"", "bad.ply"),
        "duplicate_prop": ("ply_duplicate_property", F.ply_mesh(V, Fc).replace(b"property float z\n", b"property float z\nproperty float x\n"), "bad.ply"),
        "garbage_stl": ("stl_truncated", bytes(range(256)), "bad.stl"),
        "obj_1e20": ("obj_huge_index", tri + b"f 1 2 100000000000000000000\n", "bad.obj"),
        "off_neg": ("off_negative_count", b"OFF\n3 -1 0\n0 0 0\n1 0 0\n0 1 0\n", "bad.off"),
        "unknown_ext": ("unknown_format", tri, "bad.xyz"),
    }.items():
        if name == "neg_list":
            data = neg_list_mesh(V, "int", "<i4")
        b.chk(f"check_mixed_{name}", cls, {**files, fname: data}, ["a.obj", fname, "c.off"], BADIO,
              names=[fname], must_mention=["a.obj", "c.off"])
    b.chk("check_mixed_missing", "missing_input", files, ["a.obj", "nope.ply", "c.off"], [4], names=["nope.ply"],
          must_mention=["a.obj", "c.off"])
    b.chk("check_mixed_dir", "non_regular_file", files, ["a.obj", "d.ply", "c.off"], BADIO, names=["d.ply"],
          must_mention=["a.obj", "c.off"], special=[{"kind": "mkdir", "path": "d.ply"}])
    b.chk("check_mixed_fifo", "non_regular_file", files, ["a.obj", "f.ply", "c.off"], BADIO, names=["f.ply"],
          must_mention=["a.obj", "c.off"], special=[{"kind": "fifo", "path": "f.ply"}])
    b.chk("check_mixed_unreadable", "unreadable_input", {**files, "u.obj": tri}, ["a.obj", "u.obj", "c.off"], [4],
          names=["u.obj"], must_mention=["a.obj", "c.off"], user="nobody",
          special=[{"kind": "chmod", "path": "u.obj", "mode": 0}])
    b.chk("check_mixed_dev_zero", "non_regular_file", files, ["a.obj", "z.obj", "c.off"], BAD, names=["z.obj"],
          must_mention=["a.obj", "c.off"], special=[{"kind": "symlink", "path": "z.obj", "target": "/dev/zero"}])
    b.chk("check_json_mixed", "check_empty_or_not_mesh", {**files, "e.ply": b""}, ["a.obj", "e.ply", "c.off", "--json"],
          BADIO, names=["e.ply"], must_mention=["a.obj", "c.off"])
    b.chk("check_valid", "valid_baseline", files, ["a.obj", "c.off"], [0], names=[])
    degenerate = {
        "f112": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 1 2\n",
        "f112_with_good": tri + b"f 1 1 2\n",
        "f111": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 1 1\n",
        "zero_area": b"v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n",
        "same_points": b"v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n",
        "one_triangle": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
        "duplicate_faces": tri + b"f 1 2 3\nf 1 2 3\n",
        "nonmanifold_edge": tri + b"v 5 5 5\nf %d 1 2\n" % (len(V) + 1),
        "huge_coords": b"v 1e308 0 0\nv -1e308 0 0\nv 0 1e308 0\nf 1 2 3\n",
        "tiny_coords": b"v 1e-320 0 0\nv 0 1e-320 0\nv 0 0 1e-320\nf 1 2 3\n",
        "unreferenced": tri + b"v 9 9 9\n",
    }
    for name, data in degenerate.items():
        for flag in ("--cross-check", "--self-intersections"):
            b.chk(f"check_degenerate_{name}_{flag.strip('-').replace('-', '_')}", "peer_crash_degenerate_face",
                  {"m.obj": data}, ["m.obj", flag], [0, 1, 3, 4], names=["m.obj"], must_mention=["m.obj"])
    b.chk("check_cross_f112_json", "peer_crash_degenerate_face", {"m.obj": degenerate["f112"]},
          ["m.obj", "--cross-check", "--json"], [0, 1, 3, 4], names=["m.obj"], must_mention=["m.obj"])
    b.chk("check_cross_mixed_f112", "peer_crash_degenerate_face", {**files, "m.obj": degenerate["f112"]},
          ["a.obj", "m.obj", "c.off", "--cross-check"], [0, 1, 3, 4], names=["m.obj"], must_mention=["a.obj", "c.off"])
    b.chk("check_stdout_closed", "closed_stdout", files, ["a.obj", "c.off"], [0, 4, 141], stdout="closed", stderr_rule="")
    b.chk("check_broken_pipe", "closed_stdout", files, ["a.obj", "c.off"], [0, 141], stdout="brokenpipe", stderr_rule="")


def _sweep_batch_cases(b: _Builder, P):
    scan = F.ply_points(P, "binary_little_endian")
    xyz = F.xyz_text(P)
    sw = ["--resolutions", "16", "--no-renders", "--samples", "500"]
    b.add("sweep_overwrites_input", "output_overwrites_input", ["sweep", "d/res_16.ply", *sw, "-o", "d"],
          {"d/res_16.ply": scan}, [1, 3, 4], names=[])
    b.add("sweep_neg_list", "ply_negative_list_count_hangs", ["sweep", "s.ply", *sw, "-o", "out", "--timeout", "30"],
          {"s.ply": F.ply_points(P, "binary_little_endian", pre="element f 2000000000\nproperty list int int i\n",
                                 pre_body=np.array([-1, 0, 0, 0], "<i4").tobytes())}, [1, 3, 4, 6])
    b.add("sweep_bad_resolutions", "extreme_grid_size", ["sweep", "s.ply", "--resolutions", "abc,0", "-o", "out"],
          {"s.ply": scan}, ARG, stderr_rule="one_line", names=[])
    b.add("sweep_output_is_file", "output_path", ["sweep", "s.ply", *sw, "-o", "s.ply"], {"s.ply": scan}, [1, 3, 4],
          names=[])
    b.add("sweep_secret_conf", "leak_file_contents", ["sweep", "scans/s.conf", *sw, "-o", "out"],
          {"scans/a.ply": scan, "outside/creds.txt": f"api_key={SECRET}\n".encode(),
           "scans/s.conf": b"bmesh a.ply 0 0 0 0 0 0 1\nbmesh ../outside/creds.txt 0 0 0 0 0 0 1\n"}, [1, 3, 4])
    bq = ["-q", "--resolution", "16"]
    b.add("batch_input_in_outdir", "output_overwrites_input", ["batch", "d/scan.ply", "-o", "d", *bq],
          {"d/scan.ply": scan}, [0, 1, 3, 4], repeat=2)
    b.add("batch_folder_is_outdir", "output_overwrites_input", ["batch", "d", "-o", "d", *bq],
          {"d/a.xyz": xyz, "d/b.ply": scan}, [0, 1, 3, 4], repeat=2)
    b.add("batch_neg_list_no_timeout", "ply_negative_list_count_hangs", ["batch", "bad.ply", "good.xyz", "-o", "out", *bq],
          {"bad.ply": F.ply_points(P, "binary_little_endian", pre="element f 2000000000\nproperty list int int i\n",
                                   pre_body=np.array([-1, 0, 0, 0], "<i4").tobytes()), "good.xyz": xyz}, [1],
          groups=[["out/good.ply", "out/good.report.json"]], must_exist=["out/good.ply"])
    for kind, sp in (("dangling", {"kind": "symlink", "path": "u.xyz", "target": "gone.xyz"}),
                     ("fifo", {"kind": "fifo", "path": "u.xyz"}), ("dir", {"kind": "mkdir", "path": "u.xyz"}),
                     ("devzero", {"kind": "symlink", "path": "u.xyz", "target": "/dev/zero"})):
        b.add(f"batch_unreadable_among_good_{kind}", "unreadable_input", ["batch", "a.xyz", "u.xyz", "b.xyz", "-o", "out", *bq],
              {"a.xyz": xyz, "b.xyz": xyz}, [1, 3, 4], special=[sp],
              groups=[["out/a.ply", "out/a.report.json"], ["out/b.ply", "out/b.report.json"]],
              must_exist=["out/a.ply", "out/b.ply"])
    b.add("batch_secret_conf", "leak_file_contents", ["batch", "scans/s.conf", "-o", "out", *bq],
          {"scans/a.ply": scan, "outside/creds.txt": f"api_key={SECRET}\n".encode(),
           "scans/s.conf": b"bmesh a.ply 0 0 0 0 0 0 1\nbmesh ../outside/creds.txt 0 0 0 0 0 0 1\n"}, [1, 3, 4])
    b.add("batch_formula_names", "summary_injection", ["batch", "=1+2.xyz", "@SUM(A1).xyz", "<img src=x onerror=alert(1)>.xyz",
                                                        "-o", "out", *bq],
          {"=1+2.xyz": xyz, "@SUM(A1).xyz": xyz, "<img src=x onerror=alert(1)>.xyz": b"garbage\n"}, [0, 1],
          summaries="out")
    b.add("batch_concurrent", "concurrent_batch", ["batch", "a.xyz", "b.xyz", "-o", "out", *bq],
          {"a.xyz": xyz, "b.xyz": F.xyz_text(P * 2)}, [0, 1, 3, 4, 6], parallel=2,
          groups=[["out/a.ply", "out/a.report.json"], ["out/b.ply", "out/b.report.json"]])


# ---------------------------------------------------------------------------------------- fuzz


def seeds(P, N, V, Fc) -> dict[str, tuple[str, bytes, str]]:
    """Format -> (file name, valid bytes, command) used as mutation seeds."""
    small, sn = P[:120], N[:120]
    return {
        "ply_ascii": ("s.ply", F.ply_points(small, "ascii", sn), "reconstruct"),
        "ply_le": ("s.ply", F.ply_points(small, "binary_little_endian", sn,
                                         pre="element range_grid 2\nproperty list uchar int vertex_indices\n",
                                         pre_body=b"\x01\x00\x00\x00\x00\x01\x01\x00\x00\x00"), "reconstruct"),
        "ply_be": ("s.ply", F.ply_points(small, "binary_big_endian"), "reconstruct"),
        "pcd_ascii": ("s.pcd", F.pcd_points(small, "ascii"), "reconstruct"),
        "pcd_binary": ("s.pcd", F.pcd_points(small, "binary"), "reconstruct"),
        "pcd_compressed": ("s.pcd", F.pcd_points(small, "binary_compressed"), "reconstruct"),
        "las": ("s.las", F.las_points(small * 10), "reconstruct"),
        "npy": ("s.npy", F.npy_bytes(np.hstack([small, sn])), "reconstruct"),
        "npz": ("s.npz", F.npz_bytes({"points": small, "normals": sn}, compress=False), "reconstruct"),
        "xyz": ("s.xyz", F.xyz_text(small), "reconstruct"),
        "pts": ("s.pts", b"120\n" + F.xyz_text(np.hstack([small, np.ones((120, 1)), np.full((120, 3), 200.0)])), "reconstruct"),
        "csv": ("s.csv", b"x,y,z,nx,ny,nz\n" + F.xyz_text(np.hstack([small, sn]), ","), "reconstruct"),
        "obj": ("s.obj", F.obj_mesh(V, Fc), "check"),
        "off": ("s.off", F.off_mesh(V, Fc), "check"),
        "stl": ("s.stl", F.stl_binary(V, Fc), "check"),
        "ply_mesh": ("s.ply", F.ply_mesh(V, Fc, "binary_little_endian"), "check"),
        "ply_mesh_ascii": ("s.ply", F.ply_mesh(V, Fc, "ascii"), "check"),
        "obj_points": ("s.obj", F.obj_mesh(V, Fc), "reconstruct"),
        "conf": ("scans/s.conf", b"camera 0 0 0 0 0 0 1\nbmesh a.ply 0 0 0 0 0 0 1\nbmesh b.xyz 0.01 0 0 0 0 0.1 1\n", "reconstruct"),
    }


def fuzz_case(fmt: str, seed_entry, rng: np.random.Generator, index: int, conf_extra=None) -> Case:
    fname, data, cmd = seed_entry
    mutant = F.mutate(data, rng)
    files = {fname: mutant}
    if fmt == "conf":
        files.update(conf_extra or {})
    if cmd == "check":
        argv = ["check", fname] + (["--cross-check"] if index % 3 == 0 else [])
        allowed = [0, 1, 3, 4]
    else:
        argv = ["reconstruct", fname, "-o", "out.ply", *RES]
        allowed = ANY
    return Case(name=f"fuzz_{fmt}_{index:04d}", cls=f"fuzz_{fmt}", argv=argv, files=files, allowed=list(allowed),
                names=[os.path.basename(fname)] + (["scans/"] if fmt == "conf" else []),
                stderr_rule="one_line" if cmd == "reconstruct" else "prefixed").finalize()


def fuzz_cases(per_format: int, seed: int = 0, formats=None) -> list[Case]:
    P, N = F.sphere_points(300, seed=7)
    V, Fc = F.icosphere(1)
    table = seeds(P, N, V, Fc)
    conf_extra = {"scans/a.ply": F.ply_points(P[:150], "binary_little_endian"), "scans/b.xyz": F.xyz_text(P[150:])}
    out = []
    for k, fmt in enumerate(formats or table):
        rng = np.random.default_rng([seed, k])
        for i in range(per_format):
            out.append(fuzz_case(fmt, table[fmt], rng, i, conf_extra))
    return out


# ---------------------------------------------------------------------------------------- all


def build_cases(seed: int = 0, fuzz_per_format: int = 4) -> list[Case]:
    b = _Builder()
    P, N = F.sphere_points(300, seed=1)
    V, Fc = F.icosphere(1)
    _ply_cases(b, P, N)
    _pcd_cases(b, P)
    _las_cases(b, P)
    _npy_cases(b, P, N)
    _text_cases(b, P, N)
    good = _mesh_input_cases(b, *F.icosphere(2))
    _conf_cases(b, P)
    _new_input_cases(b, P, N)
    _reconstruct_cases(b, P, N)
    _check_cases(b, V, Fc, good)
    _sweep_batch_cases(b, P)
    cases = b.cases + fuzz_cases(fuzz_per_format, seed)
    names = [c.name for c in cases]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise AssertionError(f"duplicate case names: {sorted(dup)}")
    return cases


def case_to_json(case: Case) -> dict:
    d = asdict(case)
    d.pop("files")
    d["file_list"] = sorted(case.files)
    return d


def write_corpus(out_dir: str | os.PathLike, cases: list[Case]) -> Path:
    """DIR/cases/<name>/<files> and DIR/manifest.json (everything but the bytes)."""
    out = Path(out_dir)
    for case in cases:
        root = out / "cases" / case.name
        for rel, data in case.files.items():
            p = root / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
        root.mkdir(parents=True, exist_ok=True)
    manifest = out / "manifest.json"
    manifest.write_text(json.dumps([case_to_json(c) for c in cases], indent=1))
    return manifest


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fuzz-per-format", type=int, default=4)
    a = ap.parse_args(argv)
    cases = build_cases(a.seed, a.fuzz_per_format)
    write_corpus(a.out, cases)
    print(f"{len(cases)} cases in {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
