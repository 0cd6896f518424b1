"""What a scan loader returns: the scans in time order, odometry if any, what was repaired."""
from __future__ import annotations

import gzip
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tofmap.errors import TofmapError
from tofmap.read.report import ReadReport
from tofmap.text import decode_text, read_bytes
from tofmap.scan2d.scan import Scan


@dataclass
class ImuSamples:
    """Planar IMU samples on the scans' clock: ``t`` (M,) s, ``yaw_rate`` (M,) rad/s (dψ/dt),
    ``accel_xy`` (M, 2) m/s², horizontal acceleration in the level frame that turns with
    the heading (gravity removed), as tofmap.scan2d.ekf2d expects."""

    t: np.ndarray
    yaw_rate: np.ndarray
    accel_xy: np.ndarray


@dataclass
class ScanLog:
    """Scans (time order) read from ``path``. ``odometry`` is (N, 4) t, x, y, θ (s, m, m, rad)
    when the log has odometry messages; ``pose_source`` says what the scans' poses are
    (e.g. "corrected (CARMEN FLASER pose)" or "ground truth"), None when they have none;
    ``imu`` holds IMU samples when the source has them (ToF recordings' navdata)."""

    path: Path
    format: str
    scans: list[Scan]
    odometry: np.ndarray | None = None
    pose_source: str | None = None
    report: ReadReport = field(default_factory=ReadReport)
    notes: list[str] = field(default_factory=list)
    imu: ImuSamples | None = None

    def __len__(self) -> int:
        return len(self.scans)

    @property
    def has_poses(self) -> bool:
        return bool(self.scans) and all(s.pose is not None for s in self.scans)


def read_log_text(path: Path) -> str:
    """A scan log's text, plain or gzip (``.gz``): UTF-8, byte-order mark dropped
    (tofmap.text)."""
    data = read_bytes(path)
    if path.suffix == ".gz":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error) as exc:
            raise TofmapError(f"not a readable gzip file ({exc})", path=path) from None
    return decode_text(data, path)


def is_number(v: str) -> bool:
    """Whether a log field parses as a float (to name the first bad field of a line)."""
    try:
        float(v)
        return True
    except ValueError:
        return False
