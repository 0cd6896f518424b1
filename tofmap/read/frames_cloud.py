"""Unorganised point-cloud frames: one ``.ply`` or ``.pcd`` a frame, points in metres in
the camera frame C. Read with open3d; NaN and infinite points are dropped on reading,
and only points with z > 0 count as valid (``Frame.valid``).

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

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from tofmap.errors import TofmapError
from tofmap.read.frames import Frame, FrameSource
from tofmap.read.frames_npz import INDEX_NAME, read_frame_index
from tofmap.read.report import ReadReport
from tofmap.read.text import check_regular_file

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
        # open3d does not raise on a bad file: it warns and returns an empty cloud
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            cloud = o3d.io.read_point_cloud(where, remove_nan_points=True, remove_infinite_points=True)
        points = np.asarray(cloud.points, dtype=np.float32)
        if len(points) == 0:
            raise TofmapError("empty or unreadable point cloud (no finite points)", path=where, frame=i)
        return Frame(i, float(self.timestamps[i]), points.reshape(-1, 1, 3), organised=False)
