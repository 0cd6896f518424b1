"""tofmap's scan text format, for scans from any planar scanner (docs/scan2d.md).

One scan per line, whitespace-separated, '#' starts a comment line:

    timestamp angle_min angle_increment r1 r2 … rn [; x y theta]

timestamp in s, angles in rad (bearing of reading k = angle_min + k·angle_increment,
counter-clockwise from the scanner's +x), ranges in m; ``nan``, ``inf`` or a value ≤ 0
is "no return". An optional ``; x y theta`` gives the scan's pose in the world (m, m,
rad), e.g. a ground truth. Scans must be in time order. Plain or gzip (``.gz``), UTF-8.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tofmap.atomic import atomic_write_text
from tofmap.errors import TofmapError
from tofmap.read.report import ReadReport
from tofmap.scan2d.read.log import ScanLog, is_number, read_log_text
from tofmap.scan2d.scan import Scan

HEADER = "# tofmap scan2d text: timestamp angle_min angle_increment r1 … rn [; x y theta]  (s, rad, rad, m)"


def _numbers(fields: list[str], path: Path, line: int, names) -> np.ndarray:
    try:
        return np.array(fields, dtype=float)
    except ValueError:
        k = next(k for k, v in enumerate(fields) if not is_number(v))
        raise TofmapError(f"'{fields[k]}' is not a number", path=path, line=line, field=names(k)) from None


def read_scan_text(path: str | Path, lenient: bool = False) -> ScanLog:
    """Read a scan text file; a malformed line raises TofmapError naming file, line and field,
    or with ``lenient`` is skipped and counted."""
    path = Path(path)
    report = ReadReport()
    scans: list[Scan] = []
    for lineno, line in enumerate(read_log_text(path).splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        try:
            scan = _parse(s, path, lineno)
            if scans and scan.timestamp <= scans[-1].timestamp:
                raise TofmapError(f"timestamp {scan.timestamp} is not after the previous scan's "
                                  f"{scans[-1].timestamp}", path=path, line=lineno, field="timestamp")
        except TofmapError:
            if not lenient:
                raise
            report.add("scans", "malformed lines skipped", lineno)
            continue
        empty = ~scan.valid
        if empty.any():
            report.add("scans", "readings without a return", lineno, n=int(empty.sum()))
        scans.append(scan)
    if not scans:
        raise TofmapError("no scans in the file", path=path)
    has_pose = [s.pose is not None for s in scans]
    if any(has_pose) and not all(has_pose):
        raise TofmapError("either every scan has a '; x y theta' pose or none has", path=path)
    return ScanLog(path, "text", scans, None, "given in the file" if all(has_pose) else None, report)


def _parse(s: str, path: Path, line: int) -> Scan:
    body, sep, tail = s.partition(";")
    fields = body.split()
    if len(fields) < 5:
        raise TofmapError(f"expected timestamp angle_min angle_increment and at least 2 ranges, found "
                          f"{len(fields)} fields", path=path, line=line)
    names = ("timestamp", "angle_min", "angle_increment")
    v = _numbers(fields, path, line, lambda k: names[k] if k < 3 else f"range {k - 2}")
    t, a0, da = v[:3]
    if not (np.isfinite(t) and np.isfinite(a0) and np.isfinite(da) and da > 0):
        raise TofmapError("timestamp and angle_min must be finite and angle_increment > 0", path=path, line=line)
    ranges = v[3:]
    ranges = np.where(np.isfinite(ranges) & (ranges > 0), ranges, np.nan)
    pose = None
    if sep:
        p = tail.split()
        if len(p) != 3:
            raise TofmapError(f"the pose after ';' needs 3 values (x y theta), found {len(p)}", path=path,
                              line=line, field="pose")
        pose = _numbers(p, path, line, lambda k: ("x", "y", "theta")[k])
        if not np.all(np.isfinite(pose)):
            raise TofmapError("the pose is not finite", path=path, line=line, field="pose")
    return Scan(float(t), a0 + da * np.arange(len(ranges)), ranges, pose=pose)


def write_scan_text(path: str | Path, scans: list[Scan], comment: str = "") -> None:
    """Write scans (evenly spaced bearings) in the text format, atomically."""
    out = [f"# {c}" for c in comment.splitlines() if c] + [HEADER]
    for s in scans:
        a = np.asarray(s.angles)
        da = (a[-1] - a[0]) / (len(a) - 1)
        ranges = " ".join("nan" if not np.isfinite(r) else f"{r:.4f}" for r in s.ranges)
        pose = "" if s.pose is None else f" ; {s.pose[0]:.6f} {s.pose[1]:.6f} {s.pose[2]:.8f}"
        out.append(f"{s.timestamp:.6f} {a[0]:.15g} {da:.15g} {ranges}{pose}")
    atomic_write_text(path, "\n".join(out) + "\n")
