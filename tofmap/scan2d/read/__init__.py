"""Planar scan logs in: CARMEN logs, tofmap's scan text format, and scans cut from ToF
recordings. ``read_scans`` picks the loader (by ``format`` or from the path)."""
from __future__ import annotations

from pathlib import Path

from tofmap.errors import TofmapError
from tofmap.scan2d.read.log import ScanLog, read_log_text

FORMATS = ("carmen", "text", "tof")


def _first_line(path: Path) -> str:
    return next((line for line in read_log_text(path).splitlines() if line.strip() and not line.startswith("#")), "")


def detect_format(path: Path) -> str:
    """``tof`` for a folder (a ToF recording), ``carmen`` for a log whose first message is a
    CARMEN message name, ``text`` otherwise."""
    if path.is_dir():
        return "tof"
    word = _first_line(path).split(maxsplit=1)[:1]
    return "carmen" if word and word[0].isupper() and word[0].isalpha() else "text"


def read_scans(path: str | Path, format: str | None = None, **options) -> ScanLog:
    """Read a scan log: ``format`` one of FORMATS (default: detected); ``options`` go to the
    loader (carmen: ``max_range_m``; tof: see tofmap.scan2d.read.tof.cut_recording)."""
    path = Path(path)
    if not path.exists():
        raise TofmapError("no such scan log", path=path)
    fmt = format or detect_format(path)
    if fmt == "carmen":
        from tofmap.scan2d.read.carmen import read_carmen

        return read_carmen(path, **options)
    if fmt == "text":
        from tofmap.scan2d.read.text import read_scan_text

        return read_scan_text(path, **options)
    if fmt == "tof":
        from tofmap.scan2d.read.tof import read_tof_scans

        return read_tof_scans(path, **options)
    raise TofmapError(f"unknown scan format '{fmt}'; known: {', '.join(FORMATS)}")
