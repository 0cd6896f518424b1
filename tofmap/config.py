"""The configuration of ``tofmap register``: one root, ``RunConfig``, whose fields are
the stages' own configurations, read from and written to TOML (one table per nested
configuration, units in the key names) and checked once, when it is made:

- a key no configuration has, a value of the wrong type, a string option with no such
  choice, a number out of its range;
- an option that does not apply to the run: a setting that differs from its default
  where the chosen method, backend, map or mesh does not use it (``APPLIES``).

A value that is None in Python is the string "none" in TOML (TOML has no null).
Relative paths in a file (``calibration``, a navdata profile file) are taken from the
file's folder; ``write`` writes absolute ones, so a run's config.toml reads the same
files from anywhere."""
from __future__ import annotations

import copy
import dataclasses
import functools
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import tomli_w

from tofmap.errors import TofmapError
from tofmap.graph.optimise import GraphConfig
from tofmap.nav.config import NavConfig
from tofmap.read.config import ReadConfig
from tofmap.read.recording import FORMATS
from tofmap.read.rosbag import ROLES
from tofmap.text import read_toml
from tofmap.registration.methods import ALIGNERS, BACKENDS, METHODS, RegistrationConfig, RegistrationMethod, methods_where
from tofmap.mapping.build import MapConfig

#: config.toml: the configuration a run used, in its folder
CONFIG_FILE = "config.toml"
NONE = "none"


@dataclass
class RunConfig:
    """Everything ``tofmap register`` runs with: how the recording is read, the
    navigation (with ``calibration``, a calib.toml from ``tofmap calibrate``; None:
    calibrated on the still start), ``estimate_time_offset`` (the camera − navdata clock
    offset estimated first, as ``tofmap sync``), the registration, the pose graph (run
    when ``global_graph``) and the map. Checked when made (module docstring)."""

    global_graph: bool = False
    estimate_time_offset: bool = False
    calibration: str | None = None
    read: ReadConfig = field(default_factory=ReadConfig)
    navigation: NavConfig = field(default_factory=NavConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    map: MapConfig = field(default_factory=MapConfig)

    def __post_init__(self):
        check(self)

    @classmethod
    def load(cls, path: str | Path, overrides: dict[str, Any] | None = None,
             option_names: dict[str, str] | None = None) -> "RunConfig":
        """The configuration in the TOML file ``path``, with ``overrides`` (dotted key →
        value, e.g. "map.voxel_m", as from the command line: ``from_dict``) on top."""
        return cls.from_dict(read_toml(path), overrides, Path(path), option_names)

    @classmethod
    def from_dict(cls, data: dict, overrides: dict[str, Any] | None = None, source: Path | None = None,
                  option_names: dict[str, str] | None = None) -> "RunConfig":
        """The configuration in ``data`` (nested tables, as TOML reads them; read from the
        file ``source``) with ``overrides`` (dotted key → value) on top; errors name the
        file and key, or for an override its ``option_names`` entry (e.g. "--voxel")."""
        data = copy.deepcopy(data)
        if source is not None:
            _paths_from(data, source.parent)
        names = dict(option_names or {})
        in_file = copy.deepcopy(data)
        for key, value in (overrides or {}).items():
            *tables, name = key.split(".")
            table = data
            for t in tables:
                table = table.setdefault(t, {})
                if not isinstance(table, dict):
                    break  # a table given as a value: ``_build`` refuses it
            else:
                table[name] = value
            names.setdefault(key, f"config {key}")

        def where(key: str) -> tuple[str, Path | None]:
            return (names[key], None) if key in names else (_key_name(key), source)

        fields = _build(cls, data, "", where, source, construct=False)
        try:
            return cls(**fields)
        except NotApplicable as exc:
            def by_option(key: str) -> bool:  # set by a command-line option
                return names.get(key, "").startswith("-")

            deciding = [names[k] for k in exc.on if by_option(k)]
            if by_option(exc.field):
                if source is not None and not deciding and any(_has(in_file, k) for k in exc.on):
                    raise TofmapError(f"{names[exc.field]} does not apply to this run, whose file says otherwise: "
                                      f"it needs {exc.needs[0]}", path=source) from None
                raise TofmapError(exc.needs[1].format(option=names[exc.field])) from None
            shown, path = where(exc.field)
            if deciding:  # the file's setting, made inapplicable by an option
                raise TofmapError(f"{shown}: {exc.message}; {' and '.join(deciding)} on the command line changed "
                                  f"that: remove it from the file or give it its default", path=path) from None
            raise TofmapError(f"{shown}: {exc.message}", path=path) from None
        except TofmapError as exc:
            shown, path = where(exc.field)
            raise TofmapError(f"{shown}: {exc.message}", path=path) from None

    def to_dict(self) -> dict:
        """Every field, nested tables per configuration, None as "none" (TOML-ready)."""
        return _to_dict(self)

    def write(self, path: str | Path, command: str | None = None) -> None:
        """The whole configuration as TOML at ``path`` (atomically), tofmap's version and
        ``command`` (the command line) as comments at the top, paths absolute."""
        from tofmap import __version__
        from tofmap.atomic import atomic_write_text

        data = self.to_dict()
        if self.calibration is not None:
            data["calibration"] = str(Path(self.calibration).resolve())
        profile = self.read.navdata_profile
        if profile is not None and Path(profile).is_file():
            data["read"]["navdata_profile"] = str(Path(profile).resolve())
        header = [f"# tofmap {__version__}: the configuration of a `tofmap register` run "
                  "(tofmap register REC --config config.toml)"]
        if command is not None:
            header.append("# command: " + "".join(c if c.isprintable() else repr(c)[1:-1] for c in command))
        atomic_write_text(path, "\n".join(header) + "\n" + tomli_w.dumps(data))


# ------------------------------------------------------------------ checks when made


#: string (and integer) options and their choices
CHOICES: dict[str, tuple] = {
    "read.format": (None, *FORMATS),
    "navigation.method": ("complementary", "ekf"),
    "registration.method": METHODS,
    "registration.backend": BACKENDS,
    "registration.aligner": ALIGNERS,
    "registration.icp.gicp_cost": ("gicp", "point-to-plane"),
    "registration.tilt_prior": ("fuse", "keep", "guess"),
    "map.map": ("tsdf", "voxel"),
    "map.mesh": ("tsdf", "poisson", "none"),
    "map.las": ("laz", "las", "none"),
}
#: settings that may be negative (every other number must be ≥ 0)
SIGNED = frozenset({"registration.time_offset_s"})
#: settings that must be > 0 (an integer ≥ 1): sizes, rates, windows and counts that a
#: stage divides by or iterates over
POSITIVE = frozenset({
    "read.rate_hz", "read.max_frames", "read.stride",
    "navigation.outlier_window", "navigation.gap_s", "navigation.firmware_window",
    "registration.local_map_frames", "registration.local_map_spacing_s", "registration.local_map_voxel_m",
    "registration.stitch_voxel_m", "registration.max_sync_gap_s",
    "registration.frames.max_pixels", "registration.frames.max_range_m", "registration.frames.knn_radius_m",
    "registration.frames.knn_window_px", "registration.frames.voxel_m", "registration.frames.source_points",
    "registration.frames.normal_radius_m", "registration.frames.normal_max_nn",
    "registration.icp.max_correspondence_m", "registration.icp.max_iterations",
    "registration.icp.gicp_neighbours", "registration.icp.gicp_threads", "registration.icp.gicp_map_refresh",
    "registration.icp.gicp_wide_iterations",
    "graph.keyframe_max_gap", "graph.icp_sigma_m", "graph.icp_max_correspondence_m", "graph.loop_chi2",
    "graph.loops.near_m", "graph.loops.far_m", "graph.loops.overlap_points", "graph.loops.segment_voxel_m",
    "graph.loops.icp_distances_m", "graph.loops.icp_iterations", "graph.loops.fpfh_voxel_m",
    "graph.loops.fpfh_radius_m", "graph.loops.ransac_distance_m",
    "graph.walls.block_px", "graph.walls.ransac_distance_m", "graph.walls.plane_distance_m",
    "graph.walls.ransac_iterations", "graph.walls.structure_neighbours",
    "map.voxel_m", "map.min_voxel_count", "map.tsdf_voxel_m", "map.tsdf_trunc_m",
})
#: numbers with bounds of their own: (lowest, highest, whether the lowest is excluded)
RANGES: dict[str, tuple[float | None, float | None, bool]] = {
    "registration.nav_weight": (0.0, 1.0, False),
    "registration.nav_gate_quantile": (0.0, 1.0, True),
    "registration.segment": (2, None, False),
    "registration.frames.min_confidence": (0.0, 1.0, False),
    "registration.icp.min_fitness": (0.0, 1.0, False),
    "graph.loops.min_fitness": (0.0, 1.0, False),
    "graph.loops.min_overlap": (0.0, 1.0, False),
    "graph.walls.min_fraction": (0.0, 1.0, False),
    "map.voxel_m": (0.001, None, False),
}


@dataclass(frozen=True)
class Applies:
    """Settings (dotted keys; a table: each of its keys) that apply only where ``when``
    holds for the configuration: differing from their defaults elsewhere is an error,
    which says ``needs``: the condition in the file's terms, and the command line's message
    ("{option}": the option that set it); ``on``: the settings ``when`` reads."""

    keys: tuple[str, ...]
    when: Callable[[RunConfig], bool]
    needs: tuple[str, str]
    on: tuple[str, ...]


def _for_methods(keys: tuple[str, ...], test: Callable[[type[RegistrationMethod]], bool]) -> Applies:
    """Settings that apply only to the methods (``METHODS``) the method classes' ``test``
    picks."""
    numbers = methods_where(test)
    listed = " or ".join(map(str, numbers))
    return Applies(keys, lambda c: c.registration.method in numbers,
                   (f"registration.method = {listed}", f"{{option}} needs --method {listed}"), ("registration.method",))


APPLIES = (
    _for_methods(("registration.backend",), lambda method: method.kiss_prediction is not None),
    *(_for_methods((f"registration.{option}",), lambda method, option=option: option in method.options)
      for option in sorted({o for method in METHODS.values() for o in method.options})),
    Applies(("registration.aligner",), lambda c: c.registration.backend == "open3d",
            ('registration.backend = "open3d"', "{option} needs --backend open3d"), ("registration.backend",)),
    Applies(tuple(f"registration.icp.{key}" for key in ("gicp_cost", "gicp_neighbours", "gicp_rotation_epsilon_rad",
                                                      "gicp_translation_epsilon_m", "gicp_source_points", "gicp_map_refresh",
                                                      "gicp_wide_iterations",
                                                      "gicp_threads")),
            lambda c: c.registration.aligner == "small-gicp",
            ('registration.aligner = "small-gicp"', "{option} needs --aligner small-gicp"), ("registration.aligner",)),
    Applies(("registration.icp.huber_m", "registration.icp.converged_fitness", "registration.icp.converged_rmse_m"),
            lambda c: c.registration.aligner == "open3d",
            ('registration.aligner = "open3d"', "{option} needs --aligner open3d"), ("registration.aligner",)),
    Applies(("map.voxel_m", "map.min_voxel_count"), lambda c: c.map.map == "voxel",
            ('map.map = "voxel"', "{option} needs --map voxel"), ("map.map",)),
    Applies(("map.tsdf_voxel_m", "map.tsdf_trunc_m"), lambda c: "tsdf" in (c.map.map, c.map.mesh),
            ('map.map or map.mesh = "tsdf"', "{option} needs --map tsdf or --mesh tsdf"), ("map.map", "map.mesh")),
    Applies(("graph",), lambda c: c.global_graph, ("global_graph = true", "{option} needs --global"),
            ("global_graph",)),
    Applies(("registration.time_offset_s",), lambda c: not c.estimate_time_offset,
            ("estimate_time_offset = false: the two exclude each other",
             "--estimate-time-offset and --time-offset exclude each other"), ("estimate_time_offset",)),
)


class NotApplicable(TofmapError):
    """A setting that differs from its default where it does not apply; ``needs`` as
    ``Applies.needs``."""

    def __init__(self, key: str, value, default, needs: tuple[str, str], on: tuple[str, ...] = ()):
        self.needs, self.on = needs, on
        super().__init__(f"{_shown(value)} (default {_shown(default)}) does not apply to this run: it needs "
                         f"{needs[0]}", field=key)


def check(cfg: RunConfig) -> None:
    """TofmapError (its ``field`` the dotted key) where a choice, range or applicability
    rule (``CHOICES``, ``RANGES``, ``APPLIES``) fails, or a setting is not of its type."""
    _check_types(cfg)
    for key, choices in CHOICES.items():
        value = _get(cfg, key)
        if value not in choices:
            known = ", ".join(str(c) for c in choices if c is not None)
            raise TofmapError(f"no such choice {_shown(value)}; known: {known}", field=key)
    for key, value in _numbers(cfg):
        low, high, low_open = RANGES.get(key, (None if key in SIGNED else 0, None, key in POSITIVE))
        for v in value if isinstance(value, tuple) else (value,):
            if not math.isfinite(v) or low is not None and (v <= low if low_open else v < low) \
                    or high is not None and v > high:
                bounds = "finite" if low is None else f"> {low}" if low_open and high is None else \
                    f"≥ {low}" if high is None else f"in ({low}, {high}]" if low_open else f"in [{low}, {high}]"
                raise TofmapError(f"{_shown(value)} is out of range: must be {bounds}", field=key)
    frames = cfg.registration.frames
    if frames.min_range_m >= frames.max_range_m:
        raise TofmapError(f"{_shown(frames.min_range_m)} is out of range: must be below max_range_m "
                          f"({_shown(frames.max_range_m)})", field="registration.frames.min_range_m")
    for key in cfg.read.topics:
        if key not in ROLES:
            raise TofmapError(f"no such role '{key}'; known roles: " + ", ".join(ROLES), field="read.topics")
    default = _defaults()
    for rule in APPLIES:
        if rule.when(cfg):
            continue
        for key in rule.keys:
            for name, value, was in _differences(_get(cfg, key), _get(default, key), key):
                raise NotApplicable(name, value, was, rule.needs, rule.on)


def _numbers(obj, prefix: str = ""):
    """(dotted key, value) of every number (or tuple of numbers) set in the dataclass ``obj``."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _numbers(value, f"{prefix}{f.name}.")
        elif isinstance(value, (int, float)) and not isinstance(value, bool) or \
                isinstance(value, tuple) and value and all(isinstance(v, (int, float)) for v in value):
            yield prefix + f.name, value


@functools.cache
def _defaults() -> RunConfig:
    """The default configuration (made without ``check``, which compares with it)."""
    default = RunConfig.__new__(RunConfig)
    for f in dataclasses.fields(RunConfig):
        setattr(default, f.name, f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default)
    return default


def _differences(value, default, key: str):
    """(dotted key, value, default) of each setting under ``key`` that differs from its default."""
    if dataclasses.is_dataclass(value):
        for f in dataclasses.fields(value):
            yield from _differences(getattr(value, f.name), getattr(default, f.name), f"{key}.{f.name}")
    elif value != default:
        yield key, value, default


def _has(table: dict, key: str) -> bool:
    """Whether the nested ``table`` (as TOML reads a file) sets the dotted ``key``."""
    for name in key.split("."):
        if not isinstance(table, dict) or name not in table:
            return False
        table = table[name]
    return True


def _get(obj, key: str):
    for name in key.split("."):
        obj = getattr(obj, name)
    return obj


def _shown(value) -> str:
    return f'"{NONE}"' if value is None else f'"{value}"' if isinstance(value, str) else \
        str(value).lower() if isinstance(value, bool) else repr(value)


def _key_name(key: str) -> str:
    """A dotted key as the TOML file spells it: [table] key."""
    *tables, name = key.split(".")
    return f"[{'.'.join(tables)}] {name}" if tables else f"{name} (top level)"


# ------------------------------------------------------------------ TOML ↔ dataclasses


def _build(cls, data: dict, prefix: str, where, source: Path | None, construct: bool = True):
    """An instance of the dataclass ``cls`` (or with ``construct`` False its fields) from
    the table ``data`` (read from the file ``source``); unknown keys and wrong types are
    TofmapErrors naming the file and key, or ``where(key)``: (how the key is shown, its file)."""
    hints = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls)]
    if not isinstance(data, dict):
        shown, path = where(prefix.rstrip("."))
        raise TofmapError(f"{shown}: expected a table of settings, got {type(data).__name__}", path=path)
    values = {}
    for name, value in data.items():
        key = prefix + name
        if name not in known:
            table = f"[{prefix.rstrip('.')}]" if prefix else "the top level"
            raise TofmapError(f"unknown key '{name}' in {table}; known keys: " + ", ".join(known), path=source)
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            values[name] = _build(hint, value, key + ".", where, source)
            continue
        try:
            values[name] = _typed(value, hint, key)
        except TofmapError as exc:
            shown, path = where(key)
            raise TofmapError(f"{shown}: {exc.message}", path=path) from None
    return cls(**values) if construct else values


#: whether a value is of a type (a bool is no number, as TOML keeps them apart)
_IS = {bool: lambda v: isinstance(v, bool),
       int: lambda v: isinstance(v, int) and not isinstance(v, bool),
       float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
       str: lambda v: isinstance(v, str)}


def _typed(value, hint, key: str):
    """``value`` (as TOML gives it) as the type ``hint`` asks (int → float where a float
    is asked, a list → a tuple, "none" → None where None is allowed), or a TofmapError
    (its ``field`` ``key``)."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        if value == NONE and type(None) in args:
            return None
        hint = next(a for a in args if a is not type(None))
    origin = typing.get_origin(hint)
    if origin is tuple and isinstance(value, list) and all(_IS[args[0]](v) for v in value):
        return tuple(args[0](v) for v in value)
    if origin is dict and isinstance(value, dict) and all(isinstance(v, str) for v in value.values()):
        return dict(value)
    if hint in _IS and _IS[hint](value):
        return hint(value)
    expected = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        hint, "a list of numbers" if origin is tuple else "a table of strings" if origin is dict else str(hint))
    if type(None) in args:
        expected += f' or "{NONE}"'
    raise TofmapError(f"expected {expected}, got {_shown(value)} ({type(value).__name__})", field=key)


def _check_types(obj, prefix: str = "") -> None:
    """TofmapError where a setting of the dataclass ``obj`` (made in Python) is not of its type."""
    for name, hint in typing.get_type_hints(type(obj)).items():
        value = getattr(obj, name)
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, hint):
                raise TofmapError(f"expected a {hint.__name__}, got {_shown(value)} ({type(value).__name__})",
                                  field=prefix + name)
            _check_types(value, f"{prefix}{name}.")
        else:
            _typed(_to_toml(value), hint, prefix + name)


def _to_dict(obj) -> dict:
    return {f.name: _to_dict(getattr(obj, f.name)) if dataclasses.is_dataclass(getattr(obj, f.name))
            else _to_toml(getattr(obj, f.name)) for f in dataclasses.fields(obj)}


def _to_toml(value):
    """A setting as TOML holds it: None as "none", a tuple as a list, a numpy float as a plain one."""
    if value is None:
        return NONE
    if isinstance(value, tuple):
        return list(value)
    return float(value) if isinstance(value, float) else value


def _paths_from(data: dict, folder: Path) -> None:
    """Take ``data``'s relative ``calibration`` and navdata profile file (a .toml) from ``folder``."""
    calibration = data.get("calibration")
    if isinstance(calibration, str) and calibration != NONE:
        data["calibration"] = str(folder / calibration)
    read = data.get("read")
    profile = read.get("navdata_profile") if isinstance(read, dict) else None
    if isinstance(profile, str) and profile.lower().endswith(".toml"):
        read["navdata_profile"] = str(folder / profile)
