"""Parameters per stage, as frozen dataclasses, and their loading from ``configs/*.yaml``.

Each stage has its own dataclass (as PoissonRecon keeps one parameter struct per
stage); :class:`PipelineConfig` combines them.  Library functions take keyword
arguments; only the CLI reads YAML (through :func:`load_config`).  A YAML file
may give any subset of the keys: the rest keep their defaults.  An unknown key
or a value of the wrong type is refused with its dotted path, e.g.
``grid.resolutoin: unknown key (known: kind, resolution, ...)``.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping

from recon.errors import InvalidInputError, ReconIOError


@dataclass(frozen=True)
class InputConfig:
    """How the input is read."""

    allow_outside_conf: bool = False
    """Let a scanalyze ``.conf`` name scans outside its own folder (after links and ``..``)."""


@dataclass(frozen=True)
class CleanConfig:
    """Cleaning of the loaded points (non-finite points are always dropped)."""

    merge_duplicates: bool = True
    """Merge points with exactly equal coordinates (keeping the first)."""
    voxel_size: float | None = None
    """Voxel downsampling cell size in world units; null = off."""
    outlier_k: int | None = None
    """Neighbours for statistical outlier removal; null = off."""
    outlier_std_ratio: float = 2.0
    """A point is an outlier when its mean neighbour distance exceeds mean + ratio * std."""
    far_outlier_factor: float | None = 20.0
    """Drop stray points farther from the cloud's core (1-99 % box) than this many core diagonals,
    when they are at most 1 % of it (else: a mixture of scales, kept with a note); null = off."""


@dataclass(frozen=True)
class NormalsConfig:
    """Normal estimation (PCA over k nearest neighbours) and orientation."""

    k: int = 16
    """Neighbours for PCA and for the orientation graph."""
    reestimate: bool = False
    """Re-estimate normals even when the file carries them (zero/NaN ones are always re-estimated)."""
    orientation: Literal["auto", "viewpoint", "mst", "keep"] = "auto"
    """auto: towards the scan viewpoint when the input has one, else propagation over the
    neighbour graph (Hoppe's spanning tree); keep: trust the file's normals as oriented."""


@dataclass(frozen=True)
class GridConfig:
    """The sampling grid of the signed distance."""

    kind: Literal["regular", "octree"] = "regular"
    """regular: dense values, evaluated only near the data; octree: refined only where the surface
    passes, the same mesh as the regular grid at resolution 2**depth, at a cost that follows the area."""
    resolution: int = 256
    """Cells along the longest side of the padded bounding box."""
    depth: int | None = None
    """Octree depth (2**depth cells along the longest side); null = the smallest with 2**depth >= resolution."""
    voxel_size: float | None = None
    """Cell size in world units; overrides resolution when given."""
    max_memory_gb: float | None = None
    """Refuse a run whose predicted grid memory exceeds this; null = a fraction of available memory."""


@dataclass(frozen=True)
class SDFConfig:
    """The signed distance: Hoppe's tangent-plane distance, limited to a band around the data."""

    method: Literal["simls", "imls", "hoppe"] = "simls"
    """hoppe: plane of the nearest sample (Hoppe 1992); imls: Gaussian-weighted average of the samples'
    plane distances (Kolluri); simls: imls with the curvature bias cancelled (the most accurate)."""
    k: int = 8
    """Neighbours used to estimate the sampling spacing (which sets the band and the imls width)."""
    band: float | None = None
    """Data-proximity band in world units; null = set from the sampling density."""
    adaptive_sigma: bool = True
    """Widen the imls/simls Gaussian where the samples are sparser than the global spacing (never narrower)."""
    close_holes: bool = False
    """Seal holes in the data wider than the band so the mesh is watertight (less faithful there)."""


@dataclass(frozen=True)
class TrimConfig:
    """Trimming of the flaps that extend an open mesh beyond its data (closed meshes are untouched)."""

    enabled: bool = True
    """Remove faces reached from the mesh boundary through faces no sample supports."""
    radius: float = 1.0
    """A vertex is supported when a sample lies within this many sampling spacings of it."""
    min_fragment_area: float = 50.0
    """Drop open pieces smaller than this many squared sampling spacings (rim debris); 0 keeps them."""


@dataclass(frozen=True)
class ValidationConfig:
    """The checks each run does of its own result."""

    compare_skimage: bool = True
    """Extract the same grid with scikit-image and report the Hausdorff distance and area difference."""
    topology: bool = True
    """Run the manifold / watertightness checks."""


@dataclass(frozen=True)
class OutputConfig:
    write_report: bool = True
    """Write ``<mesh stem>.report.json`` beside the mesh."""


@dataclass(frozen=True)
class PipelineConfig:
    input: InputConfig = field(default_factory=InputConfig)
    clean: CleanConfig = field(default_factory=CleanConfig)
    normals: NormalsConfig = field(default_factory=NormalsConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    sdf: SDFConfig = field(default_factory=SDFConfig)
    trim: TrimConfig = field(default_factory=TrimConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, *, source: str = "<replace>", **sections: Mapping[str, Any]) -> "PipelineConfig":
        """A copy with some keys of some sections changed: ``cfg.replace(grid={"resolution": 64})``.

        ``source`` names where the changes come from in error messages.
        """
        return config_from_dict(_merge(self.to_dict(), sections), source=source)


def _merge(base: dict, over: Mapping) -> dict:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _check_value(value: Any, annotation: Any, path: str, source: str) -> Any:
    """Validate ``value`` against a dataclass field annotation; return it converted (int -> float)."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _check_value(value, arg, path, source)
            except InvalidInputError as exc:
                errors.append(str(exc))
        raise InvalidInputError(errors[0] if errors else f"{source}: {path}: invalid value {value!r}")
    if origin is Literal:
        if value not in args:
            raise InvalidInputError(f"{source}: {path}: expected one of {list(args)}, got {value!r}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise InvalidInputError(f"{source}: {path}: expected true or false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InvalidInputError(f"{source}: {path}: expected an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InvalidInputError(f"{source}: {path}: expected a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise InvalidInputError(f"{source}: {path}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported annotation {annotation!r} at {path}")  # a bug in this module


_POSITIVE = {
    "clean.voxel_size", "clean.outlier_k", "clean.outlier_std_ratio", "clean.far_outlier_factor", "normals.k", "grid.resolution",
    "grid.voxel_size", "grid.max_memory_gb", "grid.depth", "sdf.k", "sdf.band", "trim.radius",
}


_NON_NEGATIVE = {"trim.min_fragment_area"}


def _build(cls, data: Any, prefix: str, source: str):
    if not isinstance(data, Mapping):
        where = prefix.rstrip(".") or "top level"
        raise InvalidInputError(f"{source}: {where}: expected a mapping of keys, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        path = f"{prefix}{key}"
        if key not in fields:
            raise InvalidInputError(f"{source}: {path}: unknown key (known: {', '.join(fields)})")
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            kwargs[key] = _build(hint, value, f"{path}.", source)
            continue
        value = _check_value(value, hint, path, source)
        if isinstance(value, float) and not math.isfinite(value):
            raise InvalidInputError(f"{source}: {path}: must be a finite number, got {value!r}")
        if path in _POSITIVE and value is not None and value <= 0:
            raise InvalidInputError(f"{source}: {path}: must be positive, got {value!r}")
        if path in _NON_NEGATIVE and value is not None and value < 0:
            raise InvalidInputError(f"{source}: {path}: must be >= 0, got {value!r}")
        kwargs[key] = value
    return cls(**kwargs)


def config_from_dict(data: Mapping[str, Any] | None, *, source: str = "<dict>") -> PipelineConfig:
    """Build a :class:`PipelineConfig` from nested mappings, refusing unknown keys by dotted path."""
    cfg = _build(PipelineConfig, data or {}, "", source)
    if cfg.grid.resolution < 8:
        raise InvalidInputError(f"{source}: grid.resolution: must be at least 8, got {cfg.grid.resolution}")
    return cfg


def load_config(path: str | Path | None = None) -> PipelineConfig:
    """Read a YAML preset.  ``None`` reads ``configs/default.yaml`` from the project, or the built-in defaults."""
    import yaml

    if path is None:
        path = default_config_path()
        if path is None:
            return PipelineConfig()
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ReconIOError(f"{path}: config file not found") from None
    except OSError as exc:
        raise ReconIOError(f"{path}: cannot read config: {exc.strerror or exc}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise InvalidInputError(f"{path}: not valid YAML{where}: {getattr(exc, 'problem', exc)}") from None
    return config_from_dict(data, source=str(path))


def default_config_path() -> Path | None:
    p = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"
    return p if p.is_file() else None
