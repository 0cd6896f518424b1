"""CARMEN logs (plain or gzip): ``FLASER`` scans and ``ODOM`` odometry.

``FLASER n r1 … rn x y θ odom_x odom_y odom_θ ipc_timestamp hostname logger_timestamp``:
n ranges (m) over 180° from −90° in steps of 180°/n (the old CARMEN front-laser
convention: 180 readings at 1°), the robot pose (x, y, θ) and the odometry pose (m,
rad). In the Radish "corrected" logs the pose is the corrected one (≈ ground truth)
and becomes the scan's ``pose``. ``ODOM x y θ tv rv accel ipc_timestamp hostname
logger_timestamp`` lines fill ``ScanLog.odometry``. Other messages (PARAM, SYNC, NEFF,
…) are counted and ignored.

A reading ≥ ``max_range_m`` (or ≤ 0) is "no return" (NaN) and counted, as is a
non-finite one (``nan``, ``inf``), separately. By default
``max_range_m`` is the log's largest reading when that value occurs at least
``MAX_RANGE_REPEATS`` times (the scanner's out-of-range code: 81.83 m in Intel, 50 m
in ACES); otherwise every positive reading is kept.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tofmap.errors import TofmapError
from tofmap.read.report import ReadReport
from tofmap.scan2d.read.log import ScanLog, is_number, read_log_text
from tofmap.scan2d.scan import Scan

MAX_RANGE_REPEATS = 10
FOV_RAD = np.pi


def carmen_angles(n: int) -> np.ndarray:
    """Bearings (rad) of an n-reading FLASER scan: −90° + k·180°/n."""
    return -FOV_RAD / 2 + np.arange(n) * (FOV_RAD / n)


def _float(value: str, path: Path, line: int, field: str) -> float:
    try:
        return float(value)
    except ValueError:
        raise TofmapError(f"'{value}' is not a number", path=path, line=line, field=field) from None


def read_carmen(path: str | Path, max_range_m: float | None = None, lenient: bool = False) -> ScanLog:
    """Read a CARMEN log; malformed FLASER/ODOM lines raise TofmapError (file, line, field),
    or with ``lenient`` are skipped and counted."""
    path = Path(path)
    report = ReadReport()
    rows: list[tuple[int, float, np.ndarray, np.ndarray]] = []
    odom: list[tuple[float, float, float, float]] = []
    for lineno, line in enumerate(read_log_text(path).splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        kind = parts[0]
        try:
            if kind == "FLASER":
                rows.append((lineno, *_flaser(parts, path, lineno)))
            elif kind == "ODOM":
                odom.append(_odom(parts, path, lineno))
            else:
                report.add("log", f"{kind} messages ignored", lineno)
        except TofmapError:
            if not lenient:
                raise
            report.add("log", f"malformed {kind} lines skipped", lineno)
    if not rows:
        raise TofmapError("no FLASER scans in the log", path=path)

    all_ranges = np.concatenate([r for _, _, r, _ in rows])
    all_ranges = all_ranges[np.isfinite(all_ranges)]
    if max_range_m is None and len(all_ranges):
        top = float(all_ranges.max())
        if np.count_nonzero(all_ranges == top) >= MAX_RANGE_REPEATS:
            max_range_m = top
    notes = [f"no-return code: readings ≥ {max_range_m:g} m" if max_range_m is not None
             else "no no-return code found: every positive reading kept"]
    scans = []
    for lineno, t, ranges, pose in rows:
        finite = np.isfinite(ranges)
        if not finite.all():
            report.add("scans", "non-finite readings (no return)", lineno, n=int((~finite).sum()))
        empty = finite & (~(ranges > 0) | (ranges >= max_range_m if max_range_m is not None else False))
        if empty.any():
            report.add("scans", "max-range readings (no return)", lineno, n=int(empty.sum()))
        empty |= ~finite
        scans.append(Scan(t, carmen_angles(len(ranges)), np.where(empty, np.nan, ranges), pose=pose))
    order = np.argsort([s.timestamp for s in scans], kind="stable")
    if np.any(np.diff(order) != 1):
        report.add("scans", "scans out of time order (sorted)", int(np.flatnonzero(np.diff(order) != 1)[0]) + 1)
        scans = [scans[k] for k in order]
    odometry = np.array(sorted(odom)) if odom else None
    return ScanLog(path, "carmen", scans, odometry, "corrected (CARMEN FLASER pose)", report, notes)


def _flaser(parts: list[str], path: Path, line: int) -> tuple[float, np.ndarray, np.ndarray]:
    if len(parts) < 2:
        raise TofmapError("FLASER without a reading count", path=path, line=line)
    try:
        n = int(parts[1])
    except ValueError:
        raise TofmapError(f"reading count '{parts[1]}' is not an integer", path=path, line=line,
                          field="num_readings") from None
    need = 2 + n + 6 + 1
    if n < 1 or len(parts) < need:
        raise TofmapError(f"FLASER with {n} readings needs at least {need} fields (ranges, pose, odometry "
                          f"pose, timestamp), found {len(parts)}", path=path, line=line)
    try:
        ranges = np.array(parts[2:2 + n], dtype=float)
    except ValueError:
        bad = next(k for k, v in enumerate(parts[2:2 + n]) if not is_number(v))
        raise TofmapError(f"range '{parts[2 + bad]}' is not a number", path=path, line=line,
                          field=f"range {bad + 1}") from None
    names = ("x", "y", "theta")
    pose = np.array([_float(parts[2 + n + k], path, line, names[k]) for k in range(3)])
    t = _float(parts[2 + n + 6], path, line, "ipc_timestamp")
    if not (np.all(np.isfinite(pose)) and np.isfinite(t)):
        raise TofmapError("pose or timestamp is not finite", path=path, line=line)
    return t, ranges, pose


def _odom(parts: list[str], path: Path, line: int) -> tuple[float, float, float, float]:
    if len(parts) < 8:
        raise TofmapError(f"ODOM needs at least 8 fields (x y theta tv rv accel timestamp), found {len(parts)}",
                          path=path, line=line)
    x, y, th = (_float(parts[k], path, line, n) for k, n in ((1, "x"), (2, "y"), (3, "theta")))
    return _float(parts[7], path, line, "ipc_timestamp"), x, y, th
