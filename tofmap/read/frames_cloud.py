"""Unorganised point-cloud frames: one ``.ply`` or ``.pcd`` a frame, points in metres in
the camera frame C. Read with open3d; NaN and infinite points are dropped on reading,
and only points with z > 0 count as valid (``Frame.valid``).

Before open3d reads a frame, its header is checked against the file's size (binary) or
its lines (ASCII): open3d fills the points of a file cut short with zeros or garbage.

The frames' times (s, camera clock) come from ``frames.txt`` (``t file`` a line) where
the folder has one, else from the file names (``parse_cloud_name``, docs/recording.md):

- ``1700000000.123456.ply``: a number with decimals is seconds (Unix time or any other);
  a plain 10-digit integer ``1700000000.ply`` is Unix seconds too;
- ``1700000000123.pcd``, ``1700000000123456.pcd``, ``1700000000123456789.pcd``: a 13-,
  16- or 19-digit integer is Unix milliseconds, microseconds or nanoseconds;
- ``1700000000_123456789.pcd``: seconds and 9-digit nanoseconds;
- ``000123.ply`` (up to 9 digits, or any integer with a leading zero): a frame index,
  t = index / rate, so ``rate_hz`` must be given;

each with an optional prefix ending in a non-digit (``cloud_1700000000.123.pcd``,
``bun045.ply``). All frames of a folder must share one prefix and one pattern.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from tofmap.errors import TofmapError
from tofmap.read.frames import Frame, FrameSource
from tofmap.read.frames_npz import INDEX_NAME, read_frame_index
from tofmap.read.report import ReadReport
from tofmap.text import check_regular_file

SUFFIXES = (".ply", ".pcd")

#: digits of an integer time stamp (Unix epoch) → (pattern name, seconds per unit)
INTEGER_TIME_UNITS = {10: ("Unix seconds", 1.0), 13: ("Unix milliseconds", 1e-3),
                      16: ("Unix microseconds", 1e-6), 19: ("Unix nanoseconds", 1e-9)}
#: the longest integer read as a frame index
MAX_INDEX_DIGITS = 9

_NAME = re.compile(r"(?P<prefix>.*?)(?P<number>\d+(?:[._]\d+)?)")


@dataclass(frozen=True)
class CloudName:
    """What a cloud file's name says: ``pattern`` (e.g. "seconds", "Unix microseconds",
    "index"), the ``prefix`` before the number, and the time ``t`` (s) or the ``index``."""

    pattern: str
    prefix: str
    t: float | None = None
    index: int | None = None

    @property
    def family(self) -> str:
        """The pattern, with decimal and 10-digit integer seconds as one ("seconds")."""
        return "seconds" if self.pattern == "Unix seconds" else self.pattern

    @property
    def naming(self) -> str:
        """The pattern with its prefix, for messages."""
        return self.pattern + (f" after the prefix '{self.prefix}'" if self.prefix else "")


def parse_cloud_name(name: str) -> CloudName | None:
    """The time or index in a cloud file's name (patterns in the module docstring); None
    when its stem does not end in a number. A number of a length that is neither an index
    nor a Unix time stamp is refused."""
    stem = Path(name).stem
    m = _NAME.fullmatch(stem)
    if m is None:
        return None
    prefix, number = m["prefix"], m["number"]
    if "_" in number:
        sec, nsec = number.split("_")
        if len(sec) != 10 or len(nsec) != 9:  # the underscore ends a prefix ('scan2_000123')
            return _integer_name(prefix + sec + "_", nsec, name)
        return CloudName("Unix seconds and nanoseconds", prefix, t=int(sec) + int(nsec) * 1e-9)
    if "." in number:
        sec, frac = number.split(".")
        return CloudName("seconds", prefix, t=int(sec) + float("0." + frac))
    return _integer_name(prefix, number, name)


def _integer_name(prefix: str, number: str, name: str) -> CloudName:
    if number.startswith("0") or len(number) <= MAX_INDEX_DIGITS:
        return CloudName("index", prefix, index=int(number))
    if len(number) not in INTEGER_TIME_UNITS:
        raise TofmapError(f"'{name}': cannot tell what the {len(number)}-digit number in the name is (a frame "
                          f"index has up to {MAX_INDEX_DIGITS} digits, a Unix time 10 (s), 13 (ms), 16 (µs) or 19 "
                          f"(ns)); list the frames' times in {INDEX_NAME} ('t file' a line)")
    pattern, unit = INTEGER_TIME_UNITS[len(number)]
    value = int(number)
    whole, part = divmod(value, round(1 / unit))  # exact integer seconds, then the fraction
    return CloudName(pattern, prefix, t=whole + part * unit)


#: PLY property types → numpy scalar type (the byte order comes from the format line)
PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
             "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
             "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
#: the most header bytes read looking for its end
MAX_HEADER = 1 << 20


@dataclass(frozen=True)
class CloudElement:
    """One element of a PLY header (``vertex``, ``face`` …) or a PCD file's points:
    ``count`` records, each with ``properties`` as (name, type, list count type or None);
    ``values`` (ASCII) and ``size`` (binary bytes) are each record's, lists counted empty."""

    name: str
    count: int
    properties: tuple[tuple[str, str, str | None], ...]
    values: int
    size: int


@dataclass(frozen=True)
class CloudHeader:
    """A cloud file's header: ``format`` ("ascii", "binary…"), its ``length`` in bytes,
    its elements in file order and which of them holds the points (``points``)."""

    format: str
    length: int
    elements: tuple[CloudElement, ...]
    points: int


def check_cloud_file(path: str | Path, frame: int | None = None) -> None:
    """Refuse a ``.ply``/``.pcd`` whose header is not readable, or that is shorter than
    its header announces; compressed PCD data is left to open3d."""
    suffix = Path(path).suffix.lower()
    try:
        with open(path, "rb") as f:
            head = _read_header(f, b"end_header" if suffix == ".ply" else b"DATA")
            header = _ply_header(head) if suffix == ".ply" else _pcd_header(head)
            if header.format == "ascii":
                f.seek(header.length)
                holds = _ascii_records(f.read(), header)
            elif header.format in ("binary", "binary_little_endian", "binary_big_endian"):
                holds = _binary_records(os.fstat(f.fileno()).st_size - header.length, header)
            else:
                return  # compressed PCD: the sizes are inside the data, open3d checks them
    except OSError as exc:
        raise TofmapError(f"cannot read: {exc.strerror}", path=path, frame=frame) from None
    except ValueError as exc:
        raise TofmapError(str(exc), path=path, frame=frame) from None
    points = header.elements[header.points]
    what = "vertices" if suffix == ".ply" else "points"
    if holds[header.points] < points.count:
        raise TofmapError(f"cut short: the header announces {points.count} {what}, the file holds "
                          f"{holds[header.points]}", path=path, frame=frame)
    short = next((e for e, n in zip(header.elements, holds) if n < e.count), None)
    if short is not None:
        raise TofmapError(f"cut short: the file ends within the {short.count} '{short.name}' elements the header "
                          f"announces after the {what}", path=path, frame=frame)


def _read_header(f, last: bytes) -> bytes:
    """The file's bytes up to and including the line starting with ``last``."""
    data = b""
    while True:
        chunk = f.read(1 << 16)
        data += chunk
        for m in re.finditer(rb"^[ \t]*" + last + rb"\b[^\n]*(\n|$)", data, re.M):
            if m[1] or not chunk:
                return data[:m.end()]
        if not chunk or len(data) > MAX_HEADER:
            raise ValueError(f"cut short or not a {'PLY' if last == b'end_header' else 'PCD'} file: no "
                             f"'{last.decode()}' line ends its header")


def _header_lines(head: bytes) -> list[list[str]]:
    return [line.split() for line in head.decode("latin-1").splitlines() if line.strip()]


def _ply_header(head: bytes) -> CloudHeader:
    """The PLY header ``head`` (up to its ``end_header`` line)."""
    lines = _header_lines(head)
    if lines[0] != ["ply"]:
        raise ValueError("not a PLY file: it does not begin with a 'ply' line")
    fmt, elements = None, []
    for words in lines[1:-1]:
        key = words[0]
        if key in ("comment", "obj_info"):
            continue
        if key == "format" and len(words) == 3 and words[1] in PLY_FORMATS:
            fmt = words[1]
        elif key == "element" and len(words) == 3 and words[2].isdigit():
            elements.append((words[1], int(words[2]), []))
        elif key == "property" and elements and len(words) == 3 and words[1] in PLY_TYPES:
            elements[-1][2].append((words[2], words[1], None))
        elif (key == "property" and elements and len(words) == 5 and words[1] == "list"
              and words[2] in PLY_TYPES and words[3] in PLY_TYPES):
            elements[-1][2].append((words[4], words[3], words[2]))
        else:
            raise ValueError(f"not a readable PLY header: '{' '.join(words)}'")
    if fmt is None:
        raise ValueError(f"not a readable PLY header: no 'format' line ({', '.join(PLY_FORMATS)})")
    order = "<" if fmt == "binary_little_endian" else ">"
    parsed = tuple(CloudElement(name, count, tuple(props), len(props),
                           sum(np.dtype(order + PLY_TYPES[c or t]).itemsize for _, t, c in props))
                   for name, count, props in elements)
    points = next((k for k, e in enumerate(parsed) if e.name == "vertex"), None)
    if points is None:
        raise ValueError("the PLY header has no 'vertex' element")
    floats = {name for name, t, c in parsed[points].properties if c is None and PLY_TYPES[t] in ("f4", "f8")}
    if not floats >= {"x", "y", "z"}:
        have = ", ".join(f"{t} {n}" if c is None else f"list {n}" for n, t, c in parsed[points].properties)
        raise ValueError(f"the PLY vertex element has no float x, y and z properties (it has: {have or 'none'})")
    return CloudHeader(fmt, len(head), parsed, points)


def _pcd_header(head: bytes) -> CloudHeader:
    """The PCD header ``head`` (up to its ``DATA`` line)."""
    fields = {words[0].upper(): words[1:] for words in _header_lines(head) if not words[0].startswith("#")}
    try:
        names, sizes = fields["FIELDS"], [int(v) for v in fields["SIZE"]]
        counts = [int(v) for v in fields.get("COUNT", ["1"] * len(names))]
        width, height = int(fields["WIDTH"][0]), int(fields.get("HEIGHT", ["1"])[0])
        n = int(fields.get("POINTS", [width * height])[0])
        fmt = fields["DATA"][0].lower()
    except (KeyError, IndexError, ValueError):
        raise ValueError("not a readable PCD header (FIELDS, SIZE, WIDTH, DATA …)") from None
    if not len(names) == len(sizes) == len(counts):
        raise ValueError("not a readable PCD header: FIELDS, SIZE and COUNT differ in length")
    props = tuple((name, t, None) for name, t in zip(names, fields.get("TYPE", ["F"] * len(names))))
    element = CloudElement("points", n, props, sum(counts), sum(s * c for s, c in zip(sizes, counts)))
    return CloudHeader(fmt, len(head), (element,), 0)


def _binary_records(size: int, header: CloudHeader) -> list[int]:
    """How many whole records of each element ``size`` bytes of binary data hold (lists
    counted empty, so after an element with lists these are upper bounds)."""
    holds = []
    for e in header.elements:
        n = e.count if e.size == 0 else min(e.count, max(size, 0) // e.size)
        holds.append(n)
        size -= e.count * e.size
    return holds


def _ascii_records(body: bytes, header: CloudHeader) -> list[int]:
    """How many records of each element the ASCII data ``body`` holds, one a line; where
    the lines fall short and the elements so far have no lists, the values are counted
    (several records a line)."""
    lines = body.count(b"\n")
    if not body.endswith(b"\n"):  # the last line counts if it holds a whole record
        last = next((e for e in reversed(header.elements) if e.count), header.elements[-1])
        lines += len(body.rsplit(b"\n", 1)[-1].split()) >= last.values
    holds = []
    for e in header.elements:
        holds.append(min(e.count, max(lines, 0)))
        lines -= e.count
    if holds[header.points] < header.elements[header.points].count and all(
            c is None for e in header.elements[:header.points + 1] for _, _, c in e.properties):
        values = len(body.split())
        for k, e in enumerate(header.elements[:header.points + 1]):
            holds[k] = min(e.count, max(values, 0) // max(e.values, 1))
            values -= e.count * e.values
    return holds


def cloud_files(folder: Path) -> list[Path]:
    """The ``.ply``/``.pcd`` files (any case) directly in ``folder``, by name."""
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in SUFFIXES and not p.is_dir())


def has_named_clouds(folder: Path) -> bool:
    """Whether ``folder`` holds cloud files whose names end in a number (frames without
    ``frames.txt``; a ``scene.ply`` alone is not a recording)."""
    for p in cloud_files(folder):
        try:
            if parse_cloud_name(p.name) is not None:
                return True
        except TofmapError:
            return True  # a frame name the reader will refuse, naming it
    return False


def times_from_names(folder: Path, rate_hz: float | None = None) -> tuple[np.ndarray, list[str], str, list[str]]:
    """The frames of a folder of cloud files without ``frames.txt``: their times (s),
    file names (in time order), where the times come from (the naming they share), and
    the cloud files whose names hold no number (not frames). Index names need ``rate_hz`` (t = index / rate)."""
    frames: list[tuple[str, CloudName]] = []
    other: list[str] = []
    for p in cloud_files(folder):
        try:
            parsed = parse_cloud_name(p.name)
        except TofmapError as exc:
            raise TofmapError(exc.message, path=folder) from None
        if parsed is None:
            other.append(p.name)
        else:
            if not p.resolve().is_relative_to(folder.resolve()):
                raise TofmapError(f"'{p.name}' is a link to a file outside the folder {folder.resolve()}; tofmap "
                                  "only reads files inside it", path=folder)
            frames.append((p.name, parsed))
    if not frames:
        raise TofmapError(f"no .ply or .pcd file named by a time or an index, and no {INDEX_NAME} (see "
                          "docs/recording.md, point clouds)", path=folder)
    namings: dict[tuple[str, str], str] = {}
    for name, parsed in frames:
        namings.setdefault((parsed.family, parsed.prefix), name)
    if len(namings) > 1:
        (a, b) = list(namings.items())[:2]
        raise TofmapError(f"the cloud file names mix patterns: '{a[1]}' ({_kind(*a[0])}) and '{b[1]}' "
                          f"({_kind(*b[0])}); keep one naming in the folder, or list the frames in {INDEX_NAME} "
                          "('t file' a line)", path=folder)
    first = frames[0][1]
    if first.index is not None:
        if rate_hz is None:
            raise TofmapError(f"the cloud files are named by frame index ('{frames[0][0]}' … '{frames[-1][0]}'), "
                              f"not by time: give the frame rate (--rate HZ), or list the frames' times in "
                              f"{INDEX_NAME} ('t file' a line)", path=folder)
        if not (np.isfinite(rate_hz) and rate_hz > 0):
            raise TofmapError(f"frame rate {rate_hz} Hz: it must be a number > 0", path=folder)
        keys = np.array([parsed.index for _, parsed in frames], dtype=np.float64)
    else:
        if rate_hz is not None:
            raise TofmapError(f"the cloud file names hold their times ({first.naming}, e.g. '{frames[0][0]}'): "
                              "a frame rate (--rate) is for files named by index only", path=folder)
        keys = np.array([parsed.t for _, parsed in frames], dtype=np.float64)
    order = np.argsort(keys, kind="stable")
    keys = keys[order]
    names = [frames[k][0] for k in order]
    same = np.flatnonzero(np.diff(keys) == 0)
    if len(same):
        k = int(same[0])
        raise TofmapError(f"'{names[k]}' and '{names[k + 1]}' name the same "
                          f"{'frame index' if first.index is not None else 'time'}", path=folder)
    t = keys / rate_hz if first.index is not None else keys
    naming = "file names: " + first.naming + (f", at {rate_hz:g} Hz" if first.index is not None else "")
    return t, names, naming, other


def _kind(family: str, prefix: str) -> str:
    what = "a frame index" if family == "index" else f"a time in {family.removeprefix('Unix ')}"
    return what + (f" after the prefix '{prefix}'" if prefix else "")


class CloudFrames(FrameSource):
    """Frames listed in ``frames.txt`` as ``t file.ply`` / ``t file.pcd``, or the cloud
    files of a folder without one timed by their names (``rate_hz`` for index names),
    returned as unorganised frames: ``xyz`` (N, 1, 3) float32, ``organised=False``.
    Without ``frames.txt``, ``times_from`` says where the times came from and ``report``
    counts the cloud files that are not frames (no number in the name)."""

    format_name = "cloud"

    def __init__(self, folder: str | Path, rate_hz: float | None = None):
        self.path = Path(folder)
        index = self.path / INDEX_NAME
        self.report = ReadReport()
        if index.exists():
            if rate_hz is not None:
                raise TofmapError(f"{INDEX_NAME} gives the frames' times: a frame rate (--rate) is for cloud "
                                  "files named by index without it", path=index)
            self.timestamps, self.names = read_frame_index(index)
            for k, name in enumerate(self.names):
                if Path(name).suffix.lower() not in SUFFIXES:
                    raise TofmapError(f"'{name}' is not a .ply or .pcd file", path=index, frame=k)
            return
        self.timestamps, self.names, self.times_from, other = times_from_names(self.path, rate_hz)
        if other:
            f = self.report.finding("frames", "cloud files without a number in the name, not read as frames")
            for name in other:
                f.add(name)

    def describe(self, i: int) -> str:
        return str(self.path / self.names[i])

    def _read(self, i: int) -> Frame:
        where = self.describe(i)
        check_regular_file(where, i)
        check_cloud_file(where, i)
        # open3d does not raise on a bad file: it warns and returns an empty cloud
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            cloud = o3d.io.read_point_cloud(where, remove_nan_points=True, remove_infinite_points=True)
        points = np.asarray(cloud.points, dtype=np.float32)
        if len(points) == 0:
            raise TofmapError("empty or unreadable point cloud (no finite points)", path=where, frame=i)
        return Frame(i, float(self.timestamps[i]), points.reshape(-1, 1, 3), organised=False)
