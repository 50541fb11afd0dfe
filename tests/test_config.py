"""The presets load, and bad configs are refused with their dotted path."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from recon.config import MAX_CONFIG_BYTES, PipelineConfig, config_from_dict, load_config
from recon.errors import InvalidInputError, ReconIOError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.mark.parametrize("name", ["default", "fast", "quality"])
def test_presets_load(name):
    cfg = load_config(CONFIGS / f"{name}.yaml")
    assert isinstance(cfg, PipelineConfig)
    assert cfg.grid.resolution >= 8


def test_default_yaml_matches_builtin_defaults():
    # configs/default.yaml documents every key; it must not drift from the dataclass defaults
    assert load_config(CONFIGS / "default.yaml") == PipelineConfig()


def test_fast_and_quality_differ_from_default():
    assert load_config(CONFIGS / "fast.yaml").grid.resolution < PipelineConfig().grid.resolution
    assert load_config(CONFIGS / "quality.yaml").grid.resolution > PipelineConfig().grid.resolution


@pytest.mark.parametrize(
    "data, match",
    [
        ({"grid": {"resolutoin": 64}}, r"grid\.resolutoin: unknown key"),
        ({"gird": {}}, r"gird: unknown section \(known: input, clean"),
        ({"grid": {"resolution": "high"}}, r"grid\.resolution: expected an integer"),
        ({"grid": {"resolution": 4}}, r"grid\.resolution: must be at least 8"),
        ({"grid": {"resolution": True}}, r"grid\.resolution: expected an integer"),
        ({"sdf": {"band": -1.0}}, r"sdf\.band: must be positive"),
        ({"trim": {"min_fragment_area": -1}}, r"trim\.min_fragment_area: must be >= 0"),
        ({"sdf": {"adaptive_sigma": "no"}}, r"sdf\.adaptive_sigma: expected true or false"),
        ({"sdf": {"method": "poisson"}}, r"sdf\.method: expected one of"),
        ({"normals": {"reestimate": "yes"}}, r"normals\.reestimate: expected true or false"),
        ({"normals": 3}, r"normals: expected a mapping"),
        ([1, 2], r"top level: expected a mapping"),
    ],
)
def test_bad_config_names_the_key(data, match):
    with pytest.raises(InvalidInputError, match=match):
        config_from_dict(data)


def test_yaml_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("grid: {resolution: [\n")
    with pytest.raises(InvalidInputError, match=r"bad\.yaml: line 2, column 1: not valid YAML"):
        load_config(bad)
    with pytest.raises(ReconIOError, match=r"missing\.yaml: config file not found"):
        load_config(tmp_path / "missing.yaml")
    unknown = tmp_path / "unknown.yaml"
    unknown.write_text("sdf:\n  close_hole: true\n")
    with pytest.raises(InvalidInputError, match=r"unknown\.yaml: line 2, column 3: unknown key in section 'sdf'"):
        load_config(unknown)


def test_partial_yaml_keeps_other_defaults(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text("grid:\n  resolution: 64\n")
    cfg = load_config(p)
    assert cfg.grid.resolution == 64
    assert cfg.sdf == PipelineConfig().sdf


def test_replace_validates():
    cfg = PipelineConfig().replace(grid={"resolution": 64})
    assert cfg.grid.resolution == 64 and cfg.normals.k == 16
    with pytest.raises(InvalidInputError, match="grid.resolution"):
        PipelineConfig().replace(grid={"resolution": 2})


# ------------------------------------------------------------------ hostile and careless config files

SECRET = "SECRET_TOKEN_93b1"
_BOMB = ("a: &a [x,x,x,x,x,x,x,x,x]\nb: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\nc: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]\n"
         "d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]\ne: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]\nf: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]\n"
         "g: &g [*f,*f,*f,*f,*f,*f,*f,*f,*f]\nh: &h [*g,*g,*g,*g,*g,*g,*g,*g,*g]\n")


def _refused(tmp_path, data: bytes | str, err=InvalidInputError) -> str:
    p = tmp_path / "c.yaml"
    p.write_bytes(data.encode() if isinstance(data, str) else data)
    with pytest.raises(err) as info:
        load_config(p)
    msg = str(info.value)
    assert "c.yaml" in msg and "\n" not in msg and len(msg) < 300
    return msg


@pytest.mark.parametrize("data, match", [
    (bytes(range(256)), r"line 2, byte offset 128: not UTF-8 text"),
    (b"grid:\n  kind: \xff\xfe\n", r"line 2, byte offset 14: not UTF-8 text"),
    ("grid:\n  kind: a\x00b\n", r"line 2, column 10: not valid YAML \(a control character"),
    ("grid:\n  kind: \u00e9\u00e9\x00b\n", r"line 2, column 11: not valid YAML \(a control character"),
    ("[" * 60_000, r"not valid YAML \(exceeded maximum nesting depth\)|nested more than 32 deep"),
    ("grid:\n" + "".join(" " * i + "b:\n" for i in range(1, 300)), r"line 2, column 2: unknown key in section 'grid'"),
    ("grid: {resolution: [\n", r"line 2, column 1: not valid YAML"),
    (f"grid: *{SECRET}\n", r"line 1, column 7: not valid YAML \(found undefined alias\)"),
    (f"grid: !!python/object/apply:os.system ['{SECRET}']\n", r"line 1, column 7: not valid YAML \(could not determine"),
    (f"grid:\n  kind: !{SECRET} x\n", r"line 2, column 9: not valid YAML"),
    (f"grid:\n\t{SECRET}: 1\n", r"line 2, column 1: not valid YAML"),
    ("grid:\n  depth: 2001-13-45\n", r"line 2, column 10: not valid YAML \(a value of a form YAML cannot convert\)"),
    ("grid:\n  depth: 0x_\n", r"line 2, column 10: not valid YAML"),
    (f"grid:\n  depth: !!float {SECRET}\n", r"line 2, column 10: not valid YAML"),
    (f"grid:\n  depth: !!timestamp {SECRET}\n", r"line 2, column 10: not valid YAML"),
    (f"grid:\n  depth: !!binary {SECRET}=\n", r"line 2, column 10: grid\.depth: expected an integer or null$"),
    ("grid:\n  depth: !!binary abcde\n", r"line 2, column 10: not valid YAML \(failed to decode base64 data\)$"),
    (f"? [{SECRET}]\n: 1\n", r"not valid YAML"),
    ("grid: {}\n---\ngrid: {}\n", r"line 2, column 1: not valid YAML \(but found another document\)"),
    ("- 1\n- 2\n", r"line 1, column 1: top level: expected a mapping of keys, got a list"),
    ("grid: 3\n", r"line 1, column 7: grid: expected a mapping of keys, got a number"),
    (_BOMB, r"line 1, column 1: unknown section"),
    ("grid:\n  kind: *h\n" + _BOMB.replace("a: &a", "z: &a"), r"not valid YAML"),  # alias before its anchor
    (_BOMB + "grid:\n  kind: *h\n  voxel_size: *h\n", r"line 1, column 1: unknown section"),
    ("clean:\n  voxel_size: [" + ", ".join(ln.split(": ", 1)[1] for ln in _BOMB.splitlines()) + "]\n",
     r"line 2, column 15: clean\.voxel_size: expected a number or null$"),  # 9**8 leaves, as a value
])
def test_regression_config_garbage_exit70(tmp_path, data, match):
    # binary garbage was a UnicodeDecodeError (exit 70), and PyYAML's own ValueError / AttributeError /
    # RecursionError on some scalars and on deep nesting escaped as internal errors too
    msg = _refused(tmp_path, data)
    assert re.search(match, msg), msg
    assert SECRET not in msg


def test_regression_config_garbage_exit70_files_that_are_not_configs(tmp_path):
    # a directory, a device, a pipe: refused from stat, before any open that could block or read forever
    with pytest.raises(ReconIOError, match=r"d: config is a directory"):
        load_config(tmp_path / "d") if (tmp_path / "d").mkdir() is None else None
    with pytest.raises(ReconIOError, match=r"/dev/zero: config is not a regular file"):
        load_config("/dev/zero")
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    box: list = []
    t = threading.Thread(target=lambda: box.append(pytest.raises(ReconIOError, load_config, fifo)), daemon=True)
    t.start()
    t.join(20)
    assert not t.is_alive(), "load_config blocked on a FIFO"
    assert "not a regular file" in str(box[0].value)
    # over the limit (64 KiB): refused from its size (a sparse 4 GiB file would take long to read, and memory)
    big = tmp_path / "big.yaml"
    with open(big, "wb") as fh:
        fh.truncate(4 << 30)
    with pytest.raises(InvalidInputError, match=r"big\.yaml: config file is 4294967296 bytes, over the 65536"):
        load_config(big)
    # just at the limit it is read (and refused for its content, not its size)
    edge = tmp_path / "edge.yaml"
    edge.write_bytes(b"#" * MAX_CONFIG_BYTES)
    assert load_config(edge) == PipelineConfig()
    edge.write_bytes(b"grid: {}\n" + b"#" * (MAX_CONFIG_BYTES - 8))
    with pytest.raises(InvalidInputError, match=r"edge\.yaml: config file is 65537 bytes, over the 65536"):
        load_config(edge)


@pytest.mark.parametrize("text, where", [
    (f"grid:\n  resolution: 64\n  {SECRET}: 1\n", r"line 3, column 3: unknown key in section 'grid' "
                                                  r"\(known: kind, resolution, depth, voxel_size, max_memory_gb\)"),
    (f"grid:\n  kind: {SECRET}\n", r"line 2, column 9: grid\.kind: expected one of regular, octree$"),
    (f"# a comment\n{SECRET}:\n  resolution: 3\n", r"line 2, column 1: unknown section \(known: input, clean"),
    (f"normals: {{k: 8, orientation: {SECRET}}}\n", r"line 1, column 30: normals\.orientation: expected one of auto"),
    (f"sdf:\n  method: hoppe\n  band:\n    {SECRET}: 1\n", r"line 4, column 5: sdf\.band: expected a number or null$"),
    (f"grid:\n  resolution: '{SECRET}'\n", r"line 2, column 15: grid\.resolution: expected an integer$"),
    (f"grid:\n  resolution: [{SECRET}]\n", r"line 2, column 15: grid\.resolution: expected an integer$"),
    (f"trim:\n  enabled: {SECRET}\n", r"line 2, column 12: trim\.enabled: expected true or false$"),
    (f"grid:\n  depth: {SECRET}\n", r"line 2, column 10: grid\.depth: expected an integer or null$"),
    (f"clean:\n  outlier_std_ratio: -{SECRET}\n", r"line 2, column 22: clean\.outlier_std_ratio: expected a number$"),
    (f"grid:\n  max_memory_gb: -93\n", r"line 2, column 18: grid\.max_memory_gb: must be positive$"),
    (f"grid:\n  resolution: 7\n", r"line 2, column 15: grid\.resolution: must be at least 8$"),
    (f"{SECRET}: 1\ngrid: {{}}\n", r"line 1, column 1: unknown section"),
    (f"input: {{}}\ngrid: &g {{kind: regular}}\nsdf: *g\n", r"line 2, column 11: unknown key in section 'sdf'"),
    (f"grid: {{{SECRET}: 1}}\n", r"line 1, column 8: unknown key in section 'grid'"),
    (f"grid:\n  kind: octree\n  kind: {SECRET}\n", r"line 3, column 9: grid\.kind: expected one of"),
])
def test_regression_config_error_echoes_contents(tmp_path, text, where):
    # messages named the file's unknown key and repeated its bad value; now: the line and column, the
    # section that is known, and what was expected there - nothing the file holds
    msg = _refused(tmp_path, text)
    said = msg.replace(str(tmp_path), "")  # the temporary folder (pytest-193...) is not the file's
    assert SECRET not in said and "93" not in said, msg
    assert re.search(where, msg), msg


def test_regression_config_error_echoes_contents_command_line_keeps_the_value():
    # values from the command line (or a caller's dict) are the user's own: named, and shortened
    with pytest.raises(InvalidInputError, match=r"command line: grid\.resolution: must be at least 8, got 4$"):
        PipelineConfig().replace(source="command line", grid={"resolution": 4})
    with pytest.raises(InvalidInputError) as info:
        config_from_dict({"grid": {"kind": "x" * 10_000}})
    assert "grid.kind: expected one of regular, octree, got 'xxx" in str(info.value) and len(str(info.value)) < 200


def test_regression_config_error_echoes_contents_cli(tmp_path):
    (tmp_path / "in.xyz").write_text("0 0 0\n1 0 0\n0 1 0\n0 0 1\n")
    (tmp_path / "c.yaml").write_text(f"grid:\n  resolution: 32\n  kind: {SECRET}\n")
    r = subprocess.run([sys.executable, "-m", "cli.main", "reconstruct", "in.xyz", "-o", "out.ply",
                        "--config", "c.yaml"], cwd=tmp_path, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": str(CONFIGS.parent)})
    assert r.returncode == 3, r.stderr
    assert r.stderr.splitlines() == ["recon: error: c.yaml: line 3, column 9: grid.kind: expected one of regular, octree"]
    assert SECRET not in r.stdout and not (tmp_path / "out.ply").exists()


def test_regression_config_yaml_exponent_without_dot(tmp_path):
    # YAML 1.1 reads 1e-3 as the string '1e-3': a float field takes it as the number it spells
    p = tmp_path / "c.yaml"
    p.write_text("clean:\n  voxel_size: 1e-3\ngrid:\n  max_memory_gb: 2E+0\n  voxel_size: '5e-2'\n"
                 "trim:\n  radius: 3\n  min_fragment_area: 0\n")
    cfg = load_config(p)
    assert cfg.clean.voxel_size == 0.001 and cfg.grid.max_memory_gb == 2.0 and cfg.grid.voxel_size == 0.05
    assert isinstance(cfg.trim.radius, float) and cfg.trim.min_fragment_area == 0.0
    # an integer field does not; nor a float field words, and the finiteness check still holds
    for text, match in [
        ("grid:\n  resolution: 1e3\n", r"line 2, column 15: grid\.resolution: expected an integer$"),
        ("grid:\n  max_memory_gb: .nan\n", r"line 2, column 18: grid\.max_memory_gb: must be a finite number$"),
        ("grid:\n  max_memory_gb: -.inf\n", r"grid\.max_memory_gb: must be a finite number$"),
        ("grid:\n  max_memory_gb: 1e999\n", r"grid\.max_memory_gb: must be a finite number$"),
        ("grid:\n  max_memory_gb: " + "9" * 400 + "\n", r"grid\.max_memory_gb: expected a finite number or null$"),
        ("grid:\n  max_memory_gb: nan\n", r"grid\.max_memory_gb: expected a number or null$"),
        ("grid:\n  max_memory_gb: 1e-3x\n", r"grid\.max_memory_gb: expected a number or null$"),
        ("grid:\n  max_memory_gb: -1e-3\n", r"grid\.max_memory_gb: must be positive$"),
    ]:
        p.write_text(text)
        with pytest.raises(InvalidInputError, match=match):
            load_config(p)
    assert config_from_dict({"sdf": {"band": "2.5e1"}}).sdf.band == 25.0
