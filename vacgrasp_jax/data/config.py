"""Declarative experiment configs: TOML files loaded into typed, frozen dataclasses.

An experiment file (`experiments/*.toml`) sets only what differs from the defaults::

  seed = 7

  [objects]
  source = "embedded"            # or a mesh folder, e.g. "../shared/meshes/ycb"
  names = ["cube", "can", "bottle"]

  [grasps]
  count = 2000
  cone_angle_deg = 15.0

  [gripper]
  pad_radius = 0.03              # any `vacgrasp_jax.Gripper` field

`load_config(path, overrides)` parses it (plus command-line overrides such as `grasps.count=500`)
into a `SynthesisConfig`; `config_to_dict` gives the resolved config as JSON data to save beside
the output, and `load_config` reads that JSON back (`.json` suffix) into the same config.

Every problem is one `ConfigError` line naming the file (or the override) and the dotted key::

  experiments/x.toml: grasps.count: expected int, got str 'ten'
  experiments/x.toml: grasps.cout: unknown key (did you mean 'count'?); keys of [grasps]: ...

The loader is generic over frozen dataclasses: each field's type hint says how a TOML value is
checked (int, float, bool, str, `Literal[...]`, `tuple[X, ...]`, `tuple[X, Y]`, `X | None`, and
nested dataclasses for tables); value ranges are checked by each class's `__post_init__`. Other
modules add their own sections by declaring a dataclass and passing a schema that holds it, e.g.
a training experiment::

  @dataclasses.dataclass(frozen=True)
  class TrainExperiment(SynthesisConfig):
      train: TrainConfig = dataclasses.field(default_factory=TrainConfig)

  cfg = load_config("experiments/train.toml", overrides, schema=TrainExperiment)

Relative paths in configs (e.g. `objects.source`) are kept as written and resolved against the
working directory by whoever uses them, so the resolved config does not depend on the machine.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import json
import math
import re
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar

from vacgrasp_jax._deprecation import warn
from vacgrasp_jax.errors import VacgraspError
from vacgrasp_jax.types import Q_MIN, Gripper, Settings

__all__ = [
    "CameraConfig",
    "ConfigError",
    "GraspsConfig",
    "ObjectsConfig",
    "PlacementConfig",
    "SplitConfig",
    "SynthesisConfig",
    "config_from_dict",
    "config_to_dict",
    "dataclass_from_dict",
    "load_config",
    "parse_override",
]

T = TypeVar("T")
_MAX_SEED = 2**63


class ConfigError(VacgraspError, ValueError):
    """A config that cannot be used; the one-line message names the file or override and the key."""


class _FieldError(ConfigError):
    """A problem at a dotted key; the loader prefixes the source (file or override)."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


def _require(condition: bool, key: str, message: str) -> None:
    if not condition:
        raise _FieldError(key, message)


def _unique(values: Sequence[str], key: str) -> None:
    seen = set()
    for value in values:
        _require(value not in seen, key, f"{value!r} is listed twice")
        seen.add(value)


def _range(values: tuple[float, float], key: str, low: float = 0.0, unit: str = "") -> None:
    lo, hi = values
    _require(lo > low, key, f"min must be > {low:g}{unit}, got {list(values)}")
    _require(lo <= hi, key, f"min must be <= max, got {list(values)}")


# ---------------------------------------------------------------------------------------------------
# The synthesis schema.


@dataclasses.dataclass(frozen=True)
class ObjectsConfig:
    """[objects]: the meshes grasps are sampled on.

    Attributes:
      source: "embedded" (the default object set, `vacgrasp_jax.OBJECT_NAMES`) or a mesh folder in
        a layout `vacgrasp_jax.load_folder` reads; relative to the working directory.
      names: objects to use (file stems or YCB folder names for a folder); empty for all.
      units: "m" or "mm", the unit of the folder's mesh files.
      on_error: "skip" broken mesh files (listed in the dataset manifest with their error) or
        "raise" on the first one.
    """

    source: str = "embedded"
    names: tuple[str, ...] = ()
    units: Literal["m", "mm"] = "m"
    on_error: Literal["skip", "raise"] = "skip"

    def __post_init__(self):
        _require(bool(self.source.strip()), "source", "must not be empty")
        _unique(self.names, "names")
        if self.embedded:
            from vacgrasp_jax.world.objects import OBJECT_NAMES

            for name in self.names:
                match = difflib.get_close_matches(name, OBJECT_NAMES, n=1)
                hint = f" (did you mean {match[0]!r}?)" if match else ""
                _require(
                    name in OBJECT_NAMES,
                    "names",
                    f"unknown embedded object {name!r}{hint}; known: {', '.join(OBJECT_NAMES)}",
                )

    @property
    def embedded(self) -> bool:
        """The objects are the embedded default set."""
        return self.source == "embedded"


@dataclasses.dataclass(frozen=True)
class PlacementConfig:
    """[scene]: how each object is placed (paper IV-H).

    Attributes:
      scale: [min, max] range of the uniform random rescaling of each object.
      pose: "table": a uniformly random rotation in SO(3), then lowered to rest on the table
        plane z = 0 (random SE(3) pose); "upright": the modelled orientation with a random yaw.
      table: the table plane is part of the rendered scene (the camera sees it; the grasp quality
        is computed on the object alone, as in the paper).
    """

    scale: tuple[float, float] = (0.8, 1.2)
    pose: Literal["table", "upright"] = "table"
    table: bool = True

    def __post_init__(self):
        _range(self.scale, "scale")


@dataclasses.dataclass(frozen=True)
class GraspsConfig:
    """[grasps]: how many grasps, how they are sampled and chunked into work units.

    Attributes:
      count: grasps in the whole dataset, or per object when `per_object`.
      per_object: `count` is per object.
      unit_size: grasps per work unit (one shard, one seed; the unit of resume and parallelism).
      cone_angle_deg: half-angle of the approach cone about the inward normal [deg] (SE(3));
        beyond the friction cone (~17-20° at μ = 0.5, DESIGN.md 3) most grasps are infeasible.
      mode: "se3": approach in the cone around the inward normal; "se2": straight down (-z).
      q_min: grasps with q <= q_min are not used for training (counted; paper IV-H).
      store_discarded: also store the grasps with q <= q_min in the shards (the reader filters).
    """

    count: int = 1000
    per_object: bool = False
    unit_size: int = 256
    cone_angle_deg: float = 15.0
    mode: Literal["se3", "se2"] = "se3"
    q_min: float = Q_MIN
    store_discarded: bool = True

    def __post_init__(self):
        _require(self.count >= 1, "count", f"must be >= 1, got {self.count}")
        _require(self.unit_size >= 1, "unit_size", f"must be >= 1, got {self.unit_size}")
        _require(
            0.0 <= self.cone_angle_deg < 90.0,
            "cone_angle_deg",
            f"must be in [0, 90), got {self.cone_angle_deg}",
        )
        _require(0.0 <= self.q_min < 1.0, "q_min", f"must be in [0, 1), got {self.q_min}")

    @property
    def cone_angle(self) -> float:
        """The cone half-angle [rad]."""
        return math.radians(self.cone_angle_deg)


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """[camera]: the virtual depth camera of each work unit (DESIGN.md 4).

    One camera per unit views the posed object, as the static camera of closed-loop grasping views
    the clutter: it sits at a random distance in `distance` from the object's centre, at an
    elevation above the table in `elevation_deg` and a uniformly random azimuth, and looks at the
    centre with its viewing axis tilted by up to `jitter_deg`. Every grasp of the unit is cut from
    its one depth image.

    Attributes:
      distance: [min, max] camera-to-object-centre distance [m].
      elevation_deg: [min, max] elevation of the camera above the table plane [deg].
      jitter_deg: largest tilt of the viewing axis away from the object's centre [deg].
      noise_sigma: σ_C, std of the Gaussian depth noise of each pixel [m] (paper: 2 mm).
      width, height: image size [pixels].
      fx, fy: focal lengths [pixels] (default: a RealSense D435 at 640×480).
      cx, cy: principal point [pixels]; None for the image centre ((width − 1) / 2, ...).
    """

    distance: tuple[float, float] = (0.5, 0.8)
    elevation_deg: tuple[float, float] = (30.0, 90.0)
    jitter_deg: float = 5.0
    noise_sigma: float = 0.002
    width: int = 640
    height: int = 480
    fx: float = 615.0
    fy: float = 615.0
    cx: float | None = None
    cy: float | None = None

    def __post_init__(self):
        _range(self.distance, "distance", unit=" m")
        lo, hi = self.elevation_deg
        _require(
            0.0 < lo <= hi <= 90.0,
            "elevation_deg",
            f"must satisfy 0 < min <= max <= 90, got {list(self.elevation_deg)}",
        )
        _require(
            0.0 <= self.jitter_deg < 90.0,
            "jitter_deg",
            f"must be in [0, 90), got {self.jitter_deg}",
        )
        _require(self.noise_sigma >= 0.0, "noise_sigma", f"must be >= 0, got {self.noise_sigma}")
        for key in ("width", "height"):
            _require(getattr(self, key) >= 1, key, f"must be >= 1, got {getattr(self, key)}")
        for key in ("fx", "fy"):
            _require(getattr(self, key) > 0.0, key, f"must be > 0, got {getattr(self, key)}")

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) [pixels], with the default principal point filled in."""
        cx = (self.width - 1) / 2 if self.cx is None else self.cx
        cy = (self.height - 1) / 2 if self.cy is None else self.cy
        return (self.fx, self.fy, cx, cy)


@dataclasses.dataclass(frozen=True)
class SplitConfig:
    """[split]: the object-wise train/test split (no object is in both).

    Attributes:
      test_fraction: share of the objects held out for testing (at least one object when > 0),
        drawn with the experiment seed; unused when `test_objects` is given.
      test_objects: the test objects by name; when non-empty it defines the split.
    """

    test_fraction: float = 0.2
    test_objects: tuple[str, ...] = ()

    def __post_init__(self):
        _require(
            0.0 <= self.test_fraction < 1.0,
            "test_fraction",
            f"must be in [0, 1), got {self.test_fraction}",
        )
        _unique(self.test_objects, "test_objects")


@dataclasses.dataclass(frozen=True)
class SynthesisConfig:
    """A dataset-synthesis experiment (DESIGN.md 5): the top level of the TOML file.

    Attributes:
      seed: the experiment seed (int in [0, 2**63)); every unit's seed derives from it.
      objects: [objects], see `ObjectsConfig`.
      scene: [scene], see `PlacementConfig`.
      grasps: [grasps], see `GraspsConfig`.
      camera: [camera], see `CameraConfig`.
      split: [split], see `SplitConfig`.
      gripper: [gripper], any `vacgrasp_jax.Gripper` field (SI units; defaults of the paper).
      settings: [settings], any `vacgrasp_jax.Settings` field (numerical settings of the kernels).
    """

    seed: int = 0
    objects: ObjectsConfig = dataclasses.field(default_factory=ObjectsConfig)
    scene: PlacementConfig = dataclasses.field(default_factory=PlacementConfig)
    grasps: GraspsConfig = dataclasses.field(default_factory=GraspsConfig)
    camera: CameraConfig = dataclasses.field(default_factory=CameraConfig)
    split: SplitConfig = dataclasses.field(default_factory=SplitConfig)
    gripper: Gripper = dataclasses.field(default_factory=Gripper)
    settings: Settings = dataclasses.field(default_factory=Settings)

    def __post_init__(self):
        _require(0 <= self.seed < _MAX_SEED, "seed", f"must be in [0, 2**63), got {self.seed}")
        known = set(self.objects.names)
        if not known and self.objects.embedded:
            from vacgrasp_jax.world.objects import OBJECT_NAMES

            known = set(OBJECT_NAMES)
        if known:  # a folder's names are only known once it is read
            for name in self.split.test_objects:
                _require(
                    name in known,
                    "split.test_objects",
                    f"{name!r} is not one of the experiment's objects",
                )
            _require(
                not known <= set(self.split.test_objects),
                "split.test_objects",
                "every object is a test object; nothing is left for training",
            )


# ---------------------------------------------------------------------------------------------------
# The generic loader.


def _describe(value: Any) -> str:
    """`str 'ten'`, `float 1.5`, `list [1, 2]`: how a wrong value is shown in messages."""
    kind = {dict: "table", list: "list", tuple: "list"}.get(type(value), type(value).__name__)
    text = repr(value)
    if len(text) > 40:
        text = text[:37] + "..."
    return f"{kind} {text}"


def _type_name(tp: Any) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return " or ".join(_type_name(a) for a in inner)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"list of {_type_name(args[0])}"
        return "[" + ", ".join(_type_name(a) for a in args) + "]"
    if dataclasses.is_dataclass(tp):
        return "table"
    return getattr(tp, "__name__", str(tp))


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _init_fields(cls: type) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls) if f.init}


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _section_type(tp: Any) -> type | None:
    """The dataclass inside `tp` (also inside `X | None`), else None."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        tp = inner[0] if len(inner) == 1 else None
    return tp if isinstance(tp, type) and dataclasses.is_dataclass(tp) else None


def _unknown_key(cls: type, prefix: str, key: str) -> _FieldError:
    names = list(_init_fields(cls))
    match = difflib.get_close_matches(key, names, n=1)
    hint = f" (did you mean {match[0]!r}?)" if match else ""
    where = f"[{prefix}]" if prefix else "the top level"
    return _FieldError(
        _join(prefix, key), f"unknown key{hint}; keys of {where}: {', '.join(names)}"
    )


def _convert(value: Any, tp: Any, key: str) -> Any:
    """Check a TOML/JSON value against a type hint and convert it (list -> tuple, int -> float)."""
    expected = f"expected {_type_name(tp)}, got {_describe(value)}"
    section = _section_type(tp)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if section is not None and value is not None:
        return _build(section, value, key)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        errors = []
        for option in inner:
            try:
                return _convert(value, option, key)
            except _FieldError as error:
                errors.append(error)
        raise _FieldError(key, expected) if len(inner) > 1 else errors[0]
    if origin is Literal:
        if value in args and type(value) in {type(a) for a in args}:
            return value
        match = difflib.get_close_matches(str(value), [str(a) for a in args], n=1)
        hint = f" (did you mean {match[0]!r}?)" if match else ""
        raise _FieldError(key, f"{expected}{hint}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            if isinstance(value, str) and value.lstrip().startswith("["):
                expected += ' (quote strings inside TOML lists: ["a", "b"])'
            raise _FieldError(key, expected)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise _FieldError(
                key, f"expected {len(args)} values {_type_name(tp)}, got {len(value)}"
            )
        return tuple(_convert(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise _FieldError(key, expected)
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _FieldError(key, expected)
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise _FieldError(key, f"expected a finite float, got {value}")
            return float(value)
        raise _FieldError(key, expected)
    if tp is str:
        if isinstance(value, str):
            return value
        raise _FieldError(key, expected)
    raise TypeError(f"config schema: unsupported type {tp!r} at {key}")


_INVALID_FIELD = re.compile(r"invalid (\w+)=")


def _build(cls: type[T], raw: Any, prefix: str = "") -> T:
    """Construct the dataclass `cls` from a table, checking keys, types and values."""
    if not isinstance(raw, Mapping):
        raise _FieldError(prefix or "(top level)", f"expected a table, got {_describe(raw)}")
    fields = _init_fields(cls)
    for key in raw:
        if key not in fields:
            raise _unknown_key(cls, prefix, key)
    hints = _hints(cls)
    kwargs = {}
    for name, field in fields.items():
        if name in raw:
            kwargs[name] = _convert(raw[name], hints[name], _join(prefix, name))
        elif field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            raise _FieldError(_join(prefix, name), "missing (required)")
    try:
        return cls(**kwargs)
    except _FieldError as error:
        raise _FieldError(_join(prefix, error.key), error.message) from None
    except (ValueError, TypeError) as error:
        # Classes outside this module (Gripper, Settings) raise "Gripper: invalid friction=-1".
        match = _INVALID_FIELD.search(str(error))
        key = _join(prefix, match.group(1)) if match and match.group(1) in fields else prefix
        raise _FieldError(key or "(top level)", str(error)) from None


def parse_override(text: str) -> tuple[tuple[str, ...], Any]:
    """Split `key.sub=value` into (("key", "sub"), value).

    The value is parsed as a TOML value (`1000`, `0.5`, `true`, `[0.8, 1.2]`, `"text"`); what is
    not valid TOML is taken as a plain string, so `objects.source=../meshes` needs no quotes.

    Raises:
      ConfigError: no `=`, or an empty key part.
    """
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected key=value, e.g. grasps.count=1000")
    key, raw_value = (part.strip() for part in text.split("=", 1))
    parts = tuple(part.strip() for part in key.split("."))
    if not all(parts):
        raise ConfigError(f"override {text!r}: bad key {key!r}")
    try:
        document = tomllib.loads(f"v = {raw_value}")
        value = document["v"] if list(document) == ["v"] else raw_value
    except tomllib.TOMLDecodeError:
        value = raw_value
    return parts, value


def _check_override_key(schema: type, parts: tuple[str, ...], text: str) -> None:
    cls, prefix = schema, ""
    for depth, part in enumerate(parts):
        if cls is None or part not in _init_fields(cls):
            if cls is None:
                error = _FieldError(_join(prefix, part), f"{prefix} is not a table")
            else:
                error = _unknown_key(cls, prefix, part)
            raise ConfigError(f"override {text!r}: {error}")
        tp = _hints(cls)[part]
        prefix = _join(prefix, part)
        cls = _section_type(tp) if depth < len(parts) - 1 else None


def _apply_overrides(schema: type, raw: dict[str, Any], overrides: Sequence[str]) -> dict[str, str]:
    """Merge overrides into `raw` (in order; later wins); returns dotted key -> override text."""
    sources = {}
    for text in overrides:
        parts, value = parse_override(text)
        _check_override_key(schema, parts, text)
        node = raw
        for part in parts[:-1]:
            if not isinstance(node.get(part), dict):
                node[part] = {}
            node = node[part]
        node[parts[-1]] = value
        sources[".".join(parts)] = text
    return sources


def _source_of(key: str, path: str, overrides: Mapping[str, str]) -> str:
    for override_key, text in reversed(list(overrides.items())):
        if (
            key == override_key
            or key.startswith(override_key + ".")
            or key.startswith(override_key + "[")
        ):
            return f"override {text!r}"
    for override_key, text in reversed(list(overrides.items())):
        if override_key.startswith(key + "."):  # a section-level check of an overridden field
            return f"{path} (with override {text!r})"
    return path


def config_from_dict(
    data: Mapping[str, Any],
    schema: type[T] = SynthesisConfig,
    overrides: Sequence[str] = (),
    source: str = "<dict>",
) -> T:
    """Build a config from nested dicts (parsed TOML or saved JSON), with optional overrides.

    Raises:
      ConfigError: `source: key: problem` for unknown keys, wrong types or invalid values.
    """
    raw = copy.deepcopy(dict(data))  # overrides must not touch the caller's dict
    override_sources = _apply_overrides(schema, raw, overrides)
    try:
        return _build(schema, raw)
    except _FieldError as error:
        where = _source_of(error.key, source, override_sources)
        raise ConfigError(f"{where}: {error}") from None


def load_config(
    path: str | Path | None,
    overrides: Sequence[str] = (),
    schema: type[T] = SynthesisConfig,
) -> T:
    """Load an experiment config (TOML, or the JSON `config_to_dict` saved) with overrides.

    Args:
      path: a `.toml` file, a `.json` file of a saved resolved config, or None for the defaults.
      overrides: `key.sub=value` strings, applied in order (see `parse_override`).
      schema: the top-level config dataclass (`SynthesisConfig`, or one that extends it).
    Returns:
      an instance of `schema`.
    Raises:
      ConfigError: one line naming the file (or override) and the key: missing or unreadable file,
        invalid TOML/JSON (with line and column), unknown keys (with a close match if there is
        one), wrong types, invalid values, bad override syntax.
    """
    if path is None:
        return config_from_dict({}, schema, overrides, source="defaults")
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{path}: is a folder, expected a .toml config file")
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(
            f"{path}: unreadable ({getattr(error, 'strerror', None) or error})"
        ) from None
    if path.suffix == ".json":
        try:
            data = json.loads(text)
        except ValueError as error:
            raise ConfigError(f"{path}: invalid JSON: {error}") from None
    else:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as error:
            raise ConfigError(f"{path}: invalid TOML: {' '.join(str(error).split())}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a table at the top level")
    return config_from_dict(data, schema, overrides, source=str(path))


def dataclass_from_dict(cls: type[T], data: Mapping[str, Any]) -> T:
    """`cls(**data)` for a flat config dataclass read back from JSON (`ModelConfig`,
    `TrainConfig`), refusing keys that are not fields of `cls`.

    Raises:
      ValueError: "<cls>: unknown fields [...]" (sorted), or what `cls` raises for bad values.
    """
    unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown fields {sorted(unknown)}")
    return cls(**data)


def config_to_dict(config: Any) -> dict[str, Any]:
    """The resolved config as JSON data: nested dicts in field order, tuples as lists.

    `json.dumps(config_to_dict(cfg), sort_keys=True)` is deterministic, and `config_from_dict`
    (or `load_config` on the saved `.json`) gives back an equal config.
    """
    if not (dataclasses.is_dataclass(config) and not isinstance(config, type)):
        raise TypeError(f"config_to_dict: expected a config dataclass, got {type(config).__name__}")
    return _to_json(config)


def _to_json(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_json(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, list | tuple):
        return [_to_json(v) for v in value]
    return value


def __getattr__(name: str):
    if name == "SceneConfig":  # its name before 0.2; the clutter's `scenes.SceneConfig` stays
        warn("vacgrasp_jax.data.config.SceneConfig is deprecated; use PlacementConfig")
        return PlacementConfig
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
