"""Navdata column profiles: how a logger's text file maps onto tofmap's standard columns.

A profile names the file's delimiter, its time field and, per header field, the
standard column it becomes and its conversion to SI:
``si = sign · (value − offset) · scale · unit`` (``unit`` a spelling of tofmap.units,
e.g. raw accelerometer counts: offset 2048, scale 1/512, unit g). It also names the
logger's quirks, each repaired and counted in the read report: rows whose raw fields
are all 0 (before the raw packet arrived), rows repeating the previous one exactly in
every header field but the time (the logger re-writing its last packet), and the
control state derived from an altitude that is 0 while not flying. A standard column
(STANDARD_COLUMNS) takes a unit of its own dimension, stated unless dimensionless.

Built in: ``tofmap`` (the ``name[unit]`` header of docs/recording.md, read by
tofmap.read.navdata_text) and ``psdrone`` (the study's ps_drone logger). Shipped as
TOML in ``tofmap/read/profiles/``: ``ardrone-rostopic`` (``rostopic echo -p`` of
ardrone_autonomy's /ardrone/navdata). A user's TOML profile has the same form
(docs/recording.md, "Navdata profiles"). Detection: a profile whose every mapped field
is in the header; else the ``name[unit]`` layout; else an error listing the profiles.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from tofmap.errors import TofmapError
from tofmap.read.navdata_text import (STREAM, TEXT_UNIT, Column, NavData, check_time, check_values, header_line,
                                      parse_body, parse_header, read_navdata_text)
from tofmap.read.report import ReadReport
from tofmap.read.schema import FINITE, TEXT, Rule, check_table
from tofmap.text import check_regular_file, read_bytes, read_toml, text_bytes
from tofmap.units import UNITS, si_scale, wrap_angle

TOFMAP = "tofmap"
PROFILE_FOLDER = Path(__file__).with_name("profiles")
#: the suffixes of navdata logs found in a folder, or read when given as the recording
LOG_SUFFIXES = (".txt", ".csv", ".log")
#: the other layouts' text files, never taken for a navdata log
NOT_LOGS = {"frames.txt", "depth.txt", "rgb.txt", "accelerometer.txt", "groundtruth.txt", "associations.txt"}
#: a header is looked for in the first this many bytes of a file
HEAD_BYTES = 65536
#: AR.Drone control states written into a derived ``state`` column (docs/recording.md)
LANDED_STATE, FLYING_STATE = 2, 3


@dataclass(frozen=True)
class FieldMap:
    """One header field read as standard column ``column``:
    si = sign · (value − offset) · scale · (SI per ``unit``)."""

    field: str
    column: str
    unit: str = ""
    offset: float = 0.0
    scale: float = 1.0
    sign: float = 1.0

    @property
    def si_unit(self) -> str:
        return si_scale(self.unit)[0]

    def si_per_count(self) -> float:
        """SI units per unit of the file's value (sign included)."""
        return self.sign * self.scale * si_scale(self.unit)[1]

    def to_si(self, values: np.ndarray) -> np.ndarray:
        return (np.asarray(values, dtype=float) - self.offset) * self.si_per_count()

    def describe(self) -> str:
        """The conversion for people, e.g. '(Ax − 2048) / 512 g'."""
        text = self.field if self.offset == 0 else f"({self.field} − {self.offset:g})"
        if self.scale != 1:
            text += f" / {1 / self.scale:g}" if abs(1 / self.scale - round(1 / self.scale, 3)) < 1e-9 \
                else f" · {self.scale:g}"
        text = ("−" if self.sign < 0 else "") + text
        return f"{text} {self.unit}".strip()


@dataclass(frozen=True)
class Profile:
    """A logger's layout (see the module docstring). ``zero_rows``: raw fields whose
    all-zero rows are dropped; ``repeats``: drop rows equal to the previous one in
    every field but the time; ``state_from``: field whose value 0 means not flying
    (a ``state`` column is derived: 2 landed, 3 flying)."""

    name: str
    description: str
    delimiter: str
    time: FieldMap
    fields: tuple[FieldMap, ...]
    zero_rows: tuple[str, ...] = ()
    repeats: bool = False
    state_from: str | None = None
    source: str = "built-in"

    def mapped(self) -> list[str]:
        return [self.time.field] + [f.field for f in self.fields]

    def matches(self, header: str) -> bool:
        names = {n.strip() for n in header.rstrip("\r\n").split(self.delimiter)}
        return set(self.mapped()) <= names


def _psdrone() -> dict:
    """The study's ps_drone log (docs/recording.md, "ps_drone"): firmware attitude in the
    SDK's sense (pitch nose-up and yaw clockwise positive, as ardrone_autonomy negates
    them), velocities mm/s in the SDK's axes (y right, z down), raw IMU counts in body
    axes (x forward, y left, z up)."""
    raw_accel = {"offset": 2048.0, "scale": 1 / 512, "unit": "g"}
    raw_gyro = {"scale": 1 / 16.4, "unit": "deg/s"}
    return {
        "profile": {"name": "psdrone", "delimiter": ":",
                    "description": "the study's ps_drone navdata logger (time(python):pitch:roll:yaw:…, raw counts)"},
        "time": {"field": "time(python)", "unit": "s"},
        "fields": {
            "pitch": {"column": "pitch", "unit": "deg", "sign": -1.0},
            "roll": {"column": "roll", "unit": "deg"},
            "yaw": {"column": "yaw", "unit": "deg", "sign": -1.0},
            "demo_alt": {"column": "altitude_demo", "unit": "cm"},
            "Vx": {"column": "vx", "unit": "mm/s"},
            "Vy": {"column": "vy", "unit": "mm/s", "sign": -1.0},
            "Vz": {"column": "vz", "unit": "mm/s", "sign": -1.0},
            "Mx": {"column": "mag_x_counts"}, "My": {"column": "mag_y_counts"}, "Mz": {"column": "mag_z_counts"},
            "alt_vision": {"column": "altitude_vision", "unit": "mm"},
            "alt_raw": {"column": "altitude", "unit": "mm"},
            "Ax": {"column": "ax", **raw_accel}, "Ay": {"column": "ay", **raw_accel},
            "Az": {"column": "az", **raw_accel},
            "Wx": {"column": "gx", **raw_gyro}, "Wy": {"column": "gy", **raw_gyro}, "Wz": {"column": "gz", **raw_gyro},
        },
        "quirks": {"zero_rows": ["Mx", "My", "Mz", "alt_vision", "alt_raw", "Ax", "Ay", "Az", "Wx", "Wy", "Wz"],
                   "repeats": True, "state_from": "demo_alt"},
    }


#: the exact header ps_drone writes
PSDRONE_HEADER = "time(python):pitch:roll:yaw:demo_alt:Vx:Vy:Vz:Mx:My:Mz:alt_vision:alt_raw:Ax:Ay:Az:Wx:Wy:Wz"
NAME = Rule("a non-empty string", lambda v: isinstance(v, str) and v.strip() != "")
#: the TOML form's sections and their keys' rules ([fields] holds one table a header field)
_SCHEMA: dict[str, dict[str, Rule] | None] = {
    "profile": {"name": NAME, "description": TEXT,
                "delimiter": Rule("one character", lambda v: isinstance(v, str) and len(v) == 1)},
    "time": {"field": NAME, "unit": TEXT},
    "fields": None,
    "quirks": {"zero_rows": Rule("a list of field names", lambda v: isinstance(v, list) and all(map(NAME.valid, v))),
               "repeats": Rule("true or false", lambda v: isinstance(v, bool)), "state_from": NAME},
}
_FIELD_RULES = {"column": NAME, "unit": TEXT, "offset": FINITE,
                "scale": Rule("a finite number other than 0", lambda v: FINITE.valid(v) and v != 0),
                "sign": Rule("1 or -1", lambda v: FINITE.valid(v) and v in (1, -1))}
#: tofmap's standard navdata columns (docs/recording.md: navdata.txt's and the psdrone
#: profile's) -> SI unit; a profile's unit for one must be of that dimension
STANDARD_COLUMNS: dict[str, str] = {
    "state": "1", **dict.fromkeys(("roll", "pitch", "yaw"), "rad"), **dict.fromkeys(("ax", "ay", "az"), "m/s2"),
    **dict.fromkeys(("gx", "gy", "gz"), "rad/s"), **dict.fromkeys(("mx", "my", "mz"), "T"),
    **dict.fromkeys(("vx", "vy", "vz"), "m/s"), **dict.fromkeys(("altitude", "altitude_demo", "altitude_vision"), "m"),
    **dict.fromkeys(("mag_x_counts", "mag_y_counts", "mag_z_counts"), "1")}
#: SI unit -> what it measures, for messages
DIMENSIONS = {"s": "a time", "m": "a length", "m/s": "a velocity", "m/s2": "an acceleration", "rad": "an angle",
              "rad/s": "an angular rate", "T": "a magnetic flux density", "1": "dimensionless"}
#: unit spellings (tofmap.units keys, lower-case) as a user writes them; None: an alias not listed
_SHOWN = {"": "''", "t": "T", "mt": "mT", "ut": "uT", "nt": "nT", "g_mag": None}


def units_text(si: str | None = None) -> str:
    """The unit spellings of SI unit ``si`` (every one when None) as a user writes them."""
    shown = (_SHOWN.get(u, u) for u, (s, _) in UNITS.items() if si is None or s == si)
    return ", ".join(u for u in shown if u is not None)


def profile_from_dict(data: dict, source: str) -> Profile:
    """A Profile from the TOML form (docs/recording.md); a wrong key or value is a
    TofmapError naming ``source`` and the key."""
    path = None if source == "built-in" else source

    def fail(msg: str, key: str | None = None) -> TofmapError:
        return TofmapError(msg, path=path, field=key)

    for section, value in data.items():
        if section not in _SCHEMA:
            raise fail(f"unknown section [{section}]; a profile has [{'], ['.join(_SCHEMA)}]")
        if not isinstance(value, dict):
            raise fail(f"'{section}' must be a table [{section}]")
        if _SCHEMA[section] is not None:
            check_table(value, _SCHEMA[section], path, section)
    head, time, quirks = data.get("profile", {}), data.get("time", {}), data.get("quirks", {})
    if "name" not in head or "field" not in time or not data.get("fields"):
        raise fail("a profile needs [profile] name, [time] field and at least one [fields.NAME] table")
    time_map = FieldMap(time["field"], "t", _unit(time.get("unit"), "t", "time.unit", fail))
    fields = tuple(_field_map(n, s, f"fields.{n}", path, fail) for n, s in data["fields"].items())
    writers: dict[str, list[str]] = {}
    for f in fields:
        writers.setdefault(f.column, []).append(f"fields.{f.field}")
    if "state_from" in quirks:
        writers.setdefault("state", []).append("quirks.state_from")
    for column, keys in writers.items():
        if len(keys) > 1:
            why = " (state_from derives column 'state')" if keys[-1] == "quirks.state_from" else ""
            raise fail(f"column '{column}' is written by more than one field: {' and '.join(keys)}{why}", keys[-1])
    known = {f.field for f in fields}
    named = [("zero_rows", n) for n in quirks.get("zero_rows", [])] + [("state_from", quirks.get("state_from"))]
    for key, name in named:
        if name is not None and name not in known:
            raise fail(f"quirk field '{name}' is not one of the profile's [fields]", f"quirks.{key}")
    return Profile(name=head["name"], description=head.get("description", ""), delimiter=head.get("delimiter", ":"),
                   time=time_map, fields=fields, zero_rows=tuple(quirks.get("zero_rows", ())),
                   repeats=quirks.get("repeats", False), state_from=quirks.get("state_from"), source=source)


def _field_map(name: str, spec, key: str, path: str | None, fail) -> FieldMap:
    """Header field ``name`` read as its [fields] table ``spec`` says."""
    if not isinstance(spec, dict):
        raise fail("must be a table with 'column' (and 'unit', 'offset', 'scale', 'sign')", key)
    check_table(spec, _FIELD_RULES, path, key)
    column = spec.get("column", name)
    if column == "t":
        raise fail("column 't' is the timestamp, written by [time] field", f"{key}.column")
    standard = {c.lower(): c for c in STANDARD_COLUMNS}.get(column.lower(), column)
    if standard != column:
        raise fail(f"column '{column}' differs from a standard column only in case (did you mean '{standard}'?)",
                   f"{key}.column")
    unit = _unit(spec.get("unit"), column, f"{key}.unit", fail)
    return FieldMap(name, column, unit, **{k: float(spec[k]) for k in ("offset", "scale", "sign") if k in spec})


def _unit(unit: str | None, column: str, key: str, fail) -> str:
    """``unit`` (None: not given) checked for ``column`` ('t': the timestamp): a known unit,
    of the column's dimension for a standard column, stated for one that has a dimension."""
    si = "s" if column == "t" else STANDARD_COLUMNS.get(column)
    what = "the timestamp" if column == "t" else f"column '{column}'"
    takes = f"{what} is {DIMENSIONS[si]} ({units_text(si)})" if si else ""
    if unit is None:
        if si not in (None, "1"):
            raise fail(f"{takes}: state its unit", key)
        return ""
    try:
        found = si_scale(unit)[0]
    except KeyError:
        raise fail(f"unknown unit {unit!r}; {takes or 'known units: ' + units_text()}", key) from None
    if si is not None and found != si:
        raise fail(f"{takes}, found unit {unit!r}", key)
    return unit


def load_profile(path: str | Path) -> Profile:
    """A profile from a TOML file (docs/recording.md, "Navdata profiles"); one outside
    PROFILE_FOLDER must not take a built-in profile's name."""
    path = Path(path)
    profile = profile_from_dict(read_toml(path), str(path))
    if path.resolve().parent != PROFILE_FOLDER.resolve() and profile.name in known_profiles():
        raise TofmapError(f"name '{profile.name}' is a built-in profile's; choose another", path=path,
                          field="profile.name")
    return profile


def known_profiles() -> dict[str, Profile | None]:
    """Every profile by name: ``tofmap`` (None: the name[unit] reader), the built-in
    ``psdrone`` and the TOML profiles shipped in PROFILE_FOLDER."""
    profiles: dict[str, Profile | None] = {"psdrone": profile_from_dict(_psdrone(), "built-in")}
    for toml in sorted(PROFILE_FOLDER.glob("*.toml")):
        p = load_profile(toml)
        profiles[p.name] = p
    profiles[TOFMAP] = None
    return profiles


def profile_hint() -> str:
    """The known profiles and how to add one, for error messages."""
    return (f"known navdata profiles: {', '.join(known_profiles())}; for another logger write a TOML profile "
            "(docs/recording.md, 'Navdata profiles') and pass it with --navdata-profile FILE")


def resolve_profile(profile: str | Path | Profile | None) -> Profile | str | None:
    """A profile given by name, TOML file or object; None (detect) stays None and
    'tofmap' stays the name."""
    if profile is None or isinstance(profile, Profile):
        return profile
    known = known_profiles()
    name = str(profile)
    if name in known:
        return known[name] or TOFMAP
    if Path(name).suffix.lower() == ".toml" or Path(name).exists():
        if not Path(name).is_file():
            raise TofmapError("no such navdata profile file", path=name)
        return load_profile(name)
    raise TofmapError(f"unknown navdata profile '{name}'; {profile_hint()}")


def _header(path: Path) -> tuple[list[bytes], int, str]:
    lines = text_bytes(read_bytes(path), path).split(b"\n")
    idx = header_line(lines, path)
    return lines, idx, lines[idx].decode("utf-8").rstrip("\r")


def _first_line(path: Path) -> str | None:
    """The header of a text file read from its first HEAD_BYTES only; None when it is not
    a regular UTF-8 text file with a header there."""
    try:
        check_regular_file(path)
        with open(path, "rb") as fh:
            head = fh.read(HEAD_BYTES)
        head = head if len(head) < HEAD_BYTES else head[: head.rfind(b"\n") + 1]
        lines = text_bytes(head, path).split(b"\n")
        return lines[header_line(lines, path)].decode("utf-8").rstrip("\r")
    except (TofmapError, OSError):
        return None


def navdata_logs(folder: str | Path, profile: Profile | None = None) -> list[Path]:
    """The ``.txt``/``.csv``/``.log`` files in ``folder`` (not the other layouts' indexes)
    whose header a navdata profile (``profile`` too, when given) or the name[unit] layout
    reads."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    files = sorted(p for p in folder.iterdir()
                   if p.suffix.lower() in LOG_SUFFIXES and p.name not in NOT_LOGS)
    return [p for p in files if is_navdata_log(p, profile)]


def detect_profile(path: str | Path) -> Profile | None:
    """The profile whose fields the file's header holds; None for tofmap's name[unit]
    layout (or a header no profile matches)."""
    return _matching(_header(Path(path))[2])


def _matching(header: str, profile: Profile | None = None) -> Profile | None:
    """The first of ``profile`` and the known profiles whose fields ``header`` holds."""
    return next((p for p in [profile, *known_profiles().values()] if p is not None and p.matches(header)), None)


def is_navdata_log(path: str | Path, profile: Profile | None = None) -> bool:
    """Whether ``path`` is a text file whose header a navdata profile (``profile`` too, when
    given; or the name[unit] layout, with a time field first) reads."""
    header = _first_line(Path(path))
    if header is None:
        return False
    if _matching(header, profile) is not None:
        return True
    try:
        parse_header(header, Path(path))
    except TofmapError:
        return False
    return True


def read_navdata(path: str | Path, lenient: bool = False, profile: str | Path | Profile | None = None) -> NavData:
    """Read a navdata text file with ``profile`` (a name, a TOML file, a Profile, or
    None: detected from the header) into SI units; tofmap's own layout goes to
    ``read_navdata_text``. A header that neither a profile nor the name[unit] layout
    reads is an error listing the profiles."""
    path = Path(path)
    chosen = resolve_profile(profile)
    if chosen is None:
        _, idx, header = _header(path)
        chosen = _matching(header)
        if chosen is None:
            try:
                parse_header(header, path)
            except TofmapError as exc:
                why = exc.message if "[" in header else "no field has a [unit]"
                raise TofmapError(f"no navdata profile reads this header, nor tofmap's name[unit] layout ({why}); "
                                  f"{profile_hint()}", path=path, line=idx + 1) from None
            chosen = TOFMAP
    if chosen == TOFMAP:
        return read_navdata_text(path, lenient=lenient)
    return read_with_profile(path, chosen, lenient)


def read_with_profile(path: Path, profile: Profile, lenient: bool = False) -> NavData:
    """Read ``path`` with ``profile`` (see the module docstring): quirks repaired and
    counted, values converted to SI, time order checked as for every navdata file."""
    lines, idx, header = _header(path)
    names = [n.strip() for n in header.split(profile.delimiter)]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise TofmapError(f"field '{twice[0]}' appears twice in the header", path=path, line=idx + 1)
    missing = [f for f in profile.mapped() if f not in names]
    if missing:
        raise TofmapError(f"the header lacks field(s) {', '.join(repr(m) for m in missing)} of navdata profile "
                          f"'{profile.name}' ({profile.source})", path=path, line=idx + 1)
    maps = {f.field: f for f in [profile.time, *profile.fields]}
    columns = [Column(n, "", "1" if n in maps else TEXT_UNIT, 1.0) for n in names]
    report = ReadReport()
    raw, line_numbers = parse_body(lines, idx, columns, path, lenient, report, profile.delimiter)
    unmapped = [n for n in names if n not in maps]
    if unmapped:
        report.finding(STREAM, f"header fields that profile '{profile.name}' does not map, not read",
                       detail=", ".join(unmapped[:12]) + (" …" if len(unmapped) > 12 else "")).count = len(unmapped)
    raw, line_numbers = _repair(raw, line_numbers, profile, report)

    table = pd.DataFrame({"t": profile.time.to_si(raw[profile.time.field])})
    for f in profile.fields:
        table[f.column] = f.to_si(raw[f.field])
        if f.column == "yaw":
            table["yaw"] = wrap_angle(table["yaw"].to_numpy())
    units = {"t": "s", **{f.column: f.si_unit for f in profile.fields}}
    file_units = {"t": profile.time.unit, **{f.column: f.describe() for f in profile.fields}}
    if profile.state_from is not None:
        flying = raw[profile.state_from].to_numpy(dtype=float) != 0
        table["state"] = np.where(flying, FLYING_STATE, LANDED_STATE)
        units["state"], file_units["state"] = "1", f"from {profile.state_from} (0: landed)"
        _count_idle_velocity(table, ~flying, line_numbers, profile, report)
    table, line_numbers = check_time(table, line_numbers, path, lenient, report)
    if len(table) == 0:
        raise TofmapError("no valid navdata samples", path=path)
    check_values(table, [Column(c, "", units[c], 1.0) for c in table.columns], line_numbers, report)
    return NavData(table=table.reset_index(drop=True), units=units, file_units=file_units, path=path, report=report,
                   lines=line_numbers, profile=profile.name, conversions={f.column: f for f in profile.fields})


def _repair(raw: pd.DataFrame, line_numbers: np.ndarray, profile: Profile,
            report: ReadReport) -> tuple[pd.DataFrame, np.ndarray]:
    """Drop (and count) the quirk rows: all raw fields 0, exact repeats of the previous row
    (every header field but the time; with the time too, counted apart)."""
    drop = np.zeros(len(raw), dtype=bool)
    if profile.zero_rows:
        zero = (raw[list(profile.zero_rows)].to_numpy(dtype=float) == 0).all(axis=1)
        for k in np.flatnonzero(zero):
            report.add(STREAM, f"samples whose raw fields ({', '.join(profile.zero_rows[:3])} …) are all 0 "
                       "(before the raw packet arrived), dropped", int(line_numbers[k]))
        drop |= zero
    if profile.repeats and len(raw) > 1:
        same = _same_as_previous(raw.drop(columns=profile.time.field))
        t = raw[profile.time.field].to_numpy(dtype=float)
        for k in np.flatnonzero(same & ~drop):
            kind = ("lines repeating the previous line exactly, timestamp too, dropped" if t[k] == t[k - 1] else
                    "samples repeating the previous one exactly with a new timestamp "
                    "(the logger re-wrote its last packet), dropped")
            report.add(STREAM, kind, int(line_numbers[k]))
        drop |= same
    keep = ~drop
    return raw[keep].reset_index(drop=True), line_numbers[keep]


def _same_as_previous(raw: pd.DataFrame) -> np.ndarray:
    """Per row, whether every field equals the previous row's (NaN equal to NaN; the first row: False)."""
    same = np.ones(len(raw) - 1, dtype=bool)
    for name in raw.columns:
        v = raw[name].to_numpy()
        same &= (v[1:] == v[:-1]) | (pd.isna(v[1:]) & pd.isna(v[:-1]))
    return np.concatenate([[False], same])


def _count_idle_velocity(table: pd.DataFrame, idle: np.ndarray, line_numbers: np.ndarray, profile: Profile,
                         report: ReadReport) -> None:
    """Count the samples whose velocities are exactly 0 while not flying (kept as 0 m/s)."""
    cols = [c for c in ("vx", "vy", "vz") if c in table]
    if not cols:
        return
    zero = idle & (table[cols].to_numpy() == 0).all(axis=1)
    if zero.any():
        f = report.finding(STREAM, f"samples not flying ({profile.state_from} 0) with velocity exactly 0 "
                           "(no visual odometry; kept as 0 m/s, state 2)")
        for k in np.flatnonzero(zero):
            f.add(int(line_numbers[k]))
