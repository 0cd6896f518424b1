"""Planar scan logs in: CARMEN logs, tofmap's scan text format, and scans cut from ToF
recordings. ``read_scans`` picks the loader (by ``format`` or from the path), from the
table ``SCAN_LAYOUTS`` (tofmap.read.registry)."""
from __future__ import annotations

from pathlib import Path

from tofmap.errors import TofmapError
from tofmap.read.registry import Clue, Layout, Registry
from tofmap.scan2d.read.log import ScanLog, read_log_text


def _read_carmen(path: Path, **options) -> ScanLog:
    from tofmap.scan2d.read.carmen import read_carmen

    return read_carmen(path, **options)


def _read_text(path: Path, **options) -> ScanLog:
    from tofmap.scan2d.read.text import read_scan_text

    return read_scan_text(path, **options)


def _read_tof(path: Path, **options) -> ScanLog:
    from tofmap.scan2d.read.tof import read_tof_scans

    return read_tof_scans(path, **options)


def _first_line(path: Path) -> str:
    return next((line for line in read_log_text(path).splitlines() if line.strip() and not line.startswith("#")), "")


def _is_folder(path: Path, _options) -> bool:
    return path.is_dir()


def _starts_with_message_name(path: Path, _options) -> bool:
    word = _first_line(path).split(maxsplit=1)[:1]
    return bool(word) and word[0].isupper() and word[0].isalpha()


def _any(_path: Path, _options) -> bool:
    return True


SCAN_LAYOUTS = Registry("scan format", [
    Layout("carmen", "CARMEN logs", _read_carmen, frozenset({"max_range_m"})),
    Layout("text", "scan text files", _read_text),
    Layout("tof", "ToF recordings", _read_tof, frozenset({"band_m", "angle_step_rad", "progress"})),
], [
    Clue(_is_folder, "tof"),
    Clue(_starts_with_message_name, "carmen"),
    Clue(_any, "text"),
])

FORMATS = SCAN_LAYOUTS.names


def detect_format(path: Path) -> str:
    """``tof`` for a folder (a ToF recording), ``carmen`` for a log whose first message is a
    CARMEN message name, ``text`` otherwise."""
    return SCAN_LAYOUTS.detect(path).name


def read_scans(path: str | Path, format: str | None = None, **options) -> ScanLog:
    """Read a scan log: ``format`` one of FORMATS (default: detected); ``options`` go to the
    loader (the options its layout accepts, and ``lenient``; tof: see tofmap.scan2d.read.tof.read_tof_scans)."""
    path = Path(path)
    if not path.exists():
        raise TofmapError("no such scan log", path=path)
    layout = SCAN_LAYOUTS.layout(format) if format else SCAN_LAYOUTS.detect(path)
    return layout.open(path, **options)
