"""The presets load, and bad configs are refused with their dotted path."""

from __future__ import annotations

from pathlib import Path

import pytest

from recon.config import PipelineConfig, config_from_dict, load_config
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
        ({"gird": {}}, r"gird: unknown key"),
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
    with pytest.raises(InvalidInputError, match=r"bad\.yaml: not valid YAML"):
        load_config(bad)
    with pytest.raises(ReconIOError, match=r"missing\.yaml: config file not found"):
        load_config(tmp_path / "missing.yaml")
    unknown = tmp_path / "unknown.yaml"
    unknown.write_text("sdf:\n  close_hole: true\n")
    with pytest.raises(InvalidInputError, match=r"unknown\.yaml: sdf\.close_hole: unknown key"):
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
