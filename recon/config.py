"""Parameters per stage, as frozen dataclasses, and their loading from ``configs/*.yaml``.

Each stage has its own dataclass (as PoissonRecon keeps one parameter struct per
stage); :class:`PipelineConfig` combines them.  Library functions take keyword
arguments; only the CLI reads YAML (through :func:`load_config`).  A YAML file
may give any subset of the keys: the rest keep their defaults.  An unknown key
or a value of the wrong type is refused with where it is and what was expected,
never with the file's own text: ``c.yaml: line 3, column 3: unknown key in section
'grid' (known: kind, resolution, ...)``, ``c.yaml: line 2, column 9: grid.kind:
expected one of regular, octree``.  Dicts and command-line values are refused with
their dotted path and the value given (shortened): ``command line: grid.resolution:
must be at least 8, got 4``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import re
import reprlib
import stat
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
    """Close the holes in the data by diffusing the distance through the space no scanner saw
    (recon.sdf.fill): a watertight mesh; every vertex says whether it was observed or filled."""
    min_part_share: float = 0.005
    """With close_holes, drop the connected pieces below this share of the mesh's area (the closed
    blobs around stray samples)."""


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
    """What the written mesh carries (``recon.mesh.attributes``) and how its positions are stored."""

    write_report: bool = True
    """Write ``<mesh stem>.report.json`` beside the mesh."""
    colors: bool = True
    """Vertex colours from the input's colours (when it has them), averaged with the field's weights."""
    normals: bool = True
    """Vertex normals: the field's gradient (the octree: the samples' normals averaged), outward, unit."""
    quality: bool = True
    """Per-vertex sample_distance (to the nearest sample) and sample_density (samples per unit area)."""
    precision: Literal["float32", "float64"] = "float32"
    """Type of the written positions (PLY float / double; 9 / 17 digits in OBJ and OFF)."""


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


MAX_CONFIG_BYTES = 64 << 10
"""A config file larger than this is refused before it is read: the fullest preset (default.yaml,
every key documented) is under 3 KiB, and safe_load runs at some 100 KiB/s (libyaml with PyYAML's
Python constructor, on a busy 2-core machine): 1 MiB of keys took 10 s, 64 KiB under 1 s."""

_FLOAT_TEXT = re.compile(r"[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?")
"""A string a float field accepts as a number: YAML 1.1 reads ``1e-3`` (no dot) as a string."""


class _Refused(Exception):
    """A value that does not fit its field; the text says what would fit, never what was given."""


@dataclass(frozen=True)
class _Source:
    """Where the data being checked comes from, for the error messages.

    ``marks`` maps a key path (a tuple of keys; ``()`` for the document) to the YAML marks of that
    key and of its value.  With marks (a file) the messages give the line and column and never a
    key or value the file holds; without (a dict, the command line) they name the dotted path and
    show the value given, shortened.
    """

    name: str
    marks: Mapping[tuple, tuple[Any, Any]] | None = None

    def at(self, keys: tuple, *, key: bool = False) -> str:
        """``'NAME: line L, column C: '`` (the key's or the value's place), or ``'NAME: '``."""
        if self.marks is None:
            return f"{self.name}: "
        key_mark, value_mark = self.marks.get(keys, (None, None))
        mark = key_mark if key and key_mark is not None else value_mark
        return f"{self.name}: {_place(mark.line, mark.column)}: " if mark is not None else f"{self.name}: "

    def refuse(self, keys: tuple, problem: str, value: Any) -> InvalidInputError:
        """The error for a known key whose value is ``problem`` (e.g. 'expected an integer')."""
        shown = "" if self.marks is not None else f", got {reprlib.repr(value)}"
        return InvalidInputError(f"{self.at(keys)}{_dotted(keys) or 'top level'}: {problem}{shown}")


def _place(line: int, column: int) -> str:
    """'line L, column C' from 0-based YAML mark coordinates."""
    return f"line {line + 1}, column {column + 1}"


def _dotted(keys: tuple) -> str:
    return ".".join(str(k)[:60] for k in keys)


def _kind(value: Any) -> str:
    """What sort of YAML value ``value`` is, in words (never the value itself)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true/false"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (list, tuple)):
        return "a list"
    if isinstance(value, Mapping):
        return "a mapping"
    return f"a {type(value).__name__}"


def _check_value(value: Any, annotation: Any) -> Any:
    """Validate ``value`` against a dataclass field annotation; return it converted (int -> float).

    A float field also takes a string that spells a decimal number (``"1e-3"``, which YAML 1.1
    reads as a string because its exponent has no dot).  Raises :class:`_Refused`.
    """
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        wanted = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _check_value(value, arg)
            except _Refused as exc:
                wanted.append(str(exc))
        if type(None) in args:
            wanted.append("null")
        raise _Refused(" or ".join(wanted))
    if origin is Literal:
        if isinstance(value, str) and value in args:
            return value
        raise _Refused(f"one of {', '.join(map(str, args))}")
    if annotation is bool:
        if not isinstance(value, bool):
            raise _Refused("true or false")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _Refused("an integer")
        return value
    if annotation is float:
        if isinstance(value, str) and _FLOAT_TEXT.fullmatch(value):
            value = float(value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _Refused("a number")
        try:
            return float(value)
        except OverflowError:  # an integer beyond the float range
            raise _Refused("a finite number") from None
    if annotation is str:
        if not isinstance(value, str):
            raise _Refused("a string")
        return value
    raise TypeError(f"unsupported annotation {annotation!r} at a config field")  # a bug in this module


_POSITIVE = {
    "clean.voxel_size", "clean.outlier_k", "clean.outlier_std_ratio", "clean.far_outlier_factor", "normals.k",
    "grid.voxel_size", "grid.max_memory_gb", "grid.depth", "sdf.k", "sdf.band", "trim.radius",
}


_NON_NEGATIVE = {"trim.min_fragment_area", "sdf.min_part_share"}


_AT_LEAST = {"grid.resolution": 8}


def _build(cls, data: Any, keys: tuple, src: _Source):
    if not isinstance(data, Mapping):
        raise InvalidInputError(f"{src.at(keys)}{_dotted(keys) or 'top level'}: expected a mapping of keys, "
                                f"got {_kind(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        path = (*keys, key)
        if key not in fields:
            what = f"unknown key in section '{_dotted(keys)}'" if keys else "unknown section"
            known = f"(known: {', '.join(fields)})"
            if src.marks is None:  # the caller's own dict: name the key it gave
                raise InvalidInputError(f"{src.name}: {_dotted(path)}: {what} {known}")
            raise InvalidInputError(f"{src.at(path, key=True)}{what} {known}")
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            kwargs[key] = _build(hint, value, path, src)
            continue
        try:
            checked = _check_value(value, hint)
        except _Refused as exc:
            raise src.refuse(path, f"expected {exc}", value) from None
        dotted = _dotted(path)
        if isinstance(checked, float) and not math.isfinite(checked):
            raise src.refuse(path, "must be a finite number", value)
        if dotted in _POSITIVE and checked is not None and checked <= 0:
            raise src.refuse(path, "must be positive", value)
        if dotted in _NON_NEGATIVE and checked is not None and checked < 0:
            raise src.refuse(path, "must be >= 0", value)
        if dotted in _AT_LEAST and checked is not None and checked < _AT_LEAST[dotted]:
            raise src.refuse(path, f"must be at least {_AT_LEAST[dotted]}", value)
        kwargs[key] = checked
    return cls(**kwargs)


def config_from_dict(data: Mapping[str, Any] | None, *, source: str = "<dict>") -> PipelineConfig:
    """Build a :class:`PipelineConfig` from nested mappings, refusing unknown keys by dotted path.

    A float field also takes a string spelling a number (``"1e-3"``); see :func:`load_config`.
    """
    return _build(PipelineConfig, data or {}, (), _Source(source))


def load_config(path: str | Path | None = None) -> PipelineConfig:
    """Read a YAML preset.  ``None`` reads ``configs/default.yaml`` from the project, or the built-in defaults.

    The file is YAML read with the safe schema (no language tags).  A float field also accepts a
    string that spells a number: YAML 1.1 reads ``1e-3`` (an exponent without a dot) as a string,
    and it is taken as 0.001.  Errors (:class:`InvalidInputError` for what the file says,
    :class:`ReconIOError` when it cannot be read) name the file, the line and column, the section
    and what was expected there - never the file's own text.  A file over :data:`MAX_CONFIG_BYTES`,
    or one that is not a regular file (a pipe, a device), is refused before it is read.
    """
    if path is None:
        path = default_config_path()
        if path is None:
            return PipelineConfig()
    path = Path(path)
    data, marks = _parse_yaml(_read_config_text(path), str(path))
    return _build(PipelineConfig, {} if data is None else data, (), _Source(str(path), marks))


def _read_config_text(path: Path) -> str:
    """The file's text: stat first (no pipe or device is opened, no huge file read), then at most the limit."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ReconIOError(f"{path}: config file not found") from None
    except OSError as exc:
        raise ReconIOError(f"{path}: cannot read config: {exc.strerror or type(exc).__name__}") from None
    _check_config_stat(path, st)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
        with os.fdopen(fd, "rb") as fh:
            _check_config_stat(path, os.fstat(fh.fileno()))  # the same kind of file as stat saw
            raw = fh.read(MAX_CONFIG_BYTES + 1)
    except FileNotFoundError:
        raise ReconIOError(f"{path}: config file not found") from None
    except OSError as exc:
        raise ReconIOError(f"{path}: cannot read config: {exc.strerror or type(exc).__name__}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise InvalidInputError(f"{path}: config file is over {MAX_CONFIG_BYTES} bytes, the most a config may have")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise InvalidInputError(f"{path}: line {line}, byte offset {exc.start}: not UTF-8 text "
                                f"(a config is a YAML text file)") from None


def _check_config_stat(path: Path, st: os.stat_result) -> None:
    if stat.S_ISDIR(st.st_mode):
        raise ReconIOError(f"{path}: config is a directory, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise ReconIOError(f"{path}: config is not a regular file (a pipe, device or socket)")
    if st.st_size > MAX_CONFIG_BYTES:
        raise InvalidInputError(f"{path}: config file is {st.st_size} bytes, over the {MAX_CONFIG_BYTES} "
                                f"a config may have")


_YAML_QUOTED = re.compile(r"'[^']*'|\"(?:[^\"\\]|\\.)*\"")
_YAML_OWN_WORDS = re.compile(r"'(?:<[a-z ]+>|[,:\]\[{}?-])'")  # the parser's token names: not the file's text


def _yaml_problem(exc: Exception) -> str:
    """PyYAML's description of an error without what it quotes from the file (a character, an alias, a tag)."""
    problem = getattr(exc, "problem", None) or "not valid YAML"
    problem = problem.split(": ", 1)[0]  # 'failed to decode base64 data: <detail>'
    problem = _YAML_QUOTED.sub(lambda m: m.group(0) if _YAML_OWN_WORDS.fullmatch(m.group(0)) else "", problem)
    return re.sub(r"\s+", " ", problem).strip(" ,")


def _parse_yaml(text: str, source: str) -> tuple[Any, dict]:
    """``yaml.safe_load(text)`` and the key-path -> (key mark, value mark) map of the config's sections.

    Every failure is an :class:`InvalidInputError` naming ``source`` and the line and column.
    """
    import yaml

    loader = None
    try:
        loader = _safe_loader()(text)  # the reader checks the characters of its first chunk here
        node = loader.get_single_node()
        data = loader.construct_document(node) if node is not None else None
        marks = {} if node is None else _marks(loader, node)
    except _TooDeep as exc:
        raise InvalidInputError(f"{source}: {_place(exc.mark.line, exc.mark.column)}: not a config (lists or "
                                f"mappings nested more than {_MAX_NESTING} deep)") from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"{_place(mark.line, mark.column)}: " if mark is not None else ""
        raise InvalidInputError(f"{source}: {where}not valid YAML ({_yaml_problem(exc)})") from None
    except yaml.reader.ReaderError as exc:  # a character offset (Python reader) or a UTF-8 byte offset (libyaml)
        before = text[:exc.position] if loader is None or not _is_libyaml(loader) else \
            text.encode("utf-8")[:exc.position].decode("utf-8", "ignore")
        line = before.count("\n")
        column = len(before) - (before.rfind("\n") + 1)
        raise InvalidInputError(f"{source}: {_place(line, column)}: not valid YAML (a control character "
                                f"YAML does not allow)") from None
    except yaml.YAMLError:
        raise InvalidInputError(f"{source}: not valid YAML") from None
    except RecursionError:  # not expected after the nesting limit: a last guard
        raise InvalidInputError(f"{source}: not a config (lists or mappings nested too deeply)") from None
    finally:
        if loader is not None:
            loader.dispose()
    return data, marks


def _is_libyaml(loader) -> bool:
    try:
        from yaml.cyaml import CParser
    except ImportError:  # PyYAML built without libyaml
        return False
    return isinstance(loader, CParser)


def _marks(loader, node) -> dict:
    """Key path -> (key mark, value mark), for the document, its sections and their keys.

    Only the mappings the schema has are walked (each once, the last of a duplicated key as the
    loader keeps it), so aliases that repeat a big node cost nothing here.
    """
    import yaml

    marks: dict = {(): (None, node.start_mark)}

    def walk(mapping, cls, keys):
        fields = {f.name for f in dataclasses.fields(cls)}
        hints = typing.get_type_hints(cls)
        last = {}
        for key_node, value_node in mapping.value:
            if not isinstance(key_node, yaml.ScalarNode):
                continue
            key = loader.construct_object(key_node, deep=True)
            marks[(*keys, key)] = (key_node.start_mark, value_node.start_mark)
            last[key] = value_node
        for key, value_node in last.items():
            if key in fields and dataclasses.is_dataclass(hints[key]) and isinstance(value_node, yaml.MappingNode):
                walk(value_node, hints[key], (*keys, key))

    if isinstance(node, yaml.MappingNode):
        walk(node, PipelineConfig, ())
    return marks


_MAX_NESTING = 32
"""Lists and mappings nested deeper than this are refused (a config nests two deep)."""


class _TooDeep(Exception):
    def __init__(self, mark):
        super().__init__("nested too deeply")
        self.mark = mark


@functools.cache
def _safe_loader():
    """yaml.SafeLoader (libyaml's when PyYAML has it: some 10 times faster than pure Python)
    whose value conversions fail as YAML errors at the value's place.

    PyYAML's own constructors raise ValueError / AttributeError on some resolved scalars
    (``2001-13-45``, ``0x_``, ``!!float x``): here those are ConstructorErrors with the node's mark.
    """
    import yaml

    class Loader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
        _depth = 0

        def compose_node(self, parent, index):  # the pure-Python parser only (libyaml limits nesting itself)
            if self._depth >= _MAX_NESTING:  # before Python's recursion limit, and before PyYAML's
                raise _TooDeep(self.peek_event().start_mark)  # scanner slows down on deep flow nesting
            self._depth += 1
            try:
                return super().compose_node(parent, index)
            finally:
                self._depth -= 1

        def construct_object(self, node, deep=False):
            try:
                return super().construct_object(node, deep=deep)
            except (yaml.YAMLError, RecursionError):
                raise
            except Exception:
                raise yaml.constructor.ConstructorError(
                    None, None, "a value of a form YAML cannot convert", node.start_mark) from None

    return Loader


def default_config_path() -> Path | None:
    p = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"
    return p if p.is_file() else None
