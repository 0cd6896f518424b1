"""The TUM RGB-D benchmark layout: ``depth.txt`` (``t file`` a line) and ``depth/*.png``
(uint16, metres = value / 5000, 0 = no measurement), ``accelerometer.txt`` and
``groundtruth.txt`` (world ← camera, TUM format).

Depth pixels are back-projected through a pinhole model to organised xyz (H, W, 3)
in the camera optical frame C (x right, y down, z forward, metres); the PNG value is
the z coordinate (Kinect depth), not the range along the ray.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from tofmap.errors import TofmapError
from tofmap.read.frames import Frame, FrameSource
from tofmap.read.frames_npz import read_frame_index
from tofmap.read.navdata_text import Column, NavData, check_time, check_values
from tofmap.read.pinhole import pixel_rays
from tofmap.read.png import read_png
from tofmap.read.report import ReadReport
from tofmap.text import read_text
from tofmap.trajectory import Trajectory, read_tum

DEPTH_INDEX = "depth.txt"

#: TUM freiburg1 calibration (depth is registered to the RGB camera, so the RGB
#: intrinsics apply). Its distortion d = [k1, k2, p1, p2, k3] is NOT applied by
#: default: the OpenNI driver registered depth to the colour image through its
#: factory pinhole model, so the registered depth image is not lens-distorted like
#: the colour image. Measured on fr1_xyz (frames 0 and 30 put into the world with
#: the ground truth, median nearest-neighbour distance): 0.48 cm pinhole, 0.60 cm
#: with this distortion undistorted (0.33 cm with TUM's own 525/525/319.5/239.5).
#: Pass ``"distortion": FR1_DISTORTION`` to apply it.
FR1_INTRINSICS = {"fx": 517.3, "fy": 516.5, "cx": 318.6, "cy": 255.3, "depth_scale": 5000.0}
FR1_DISTORTION = [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]

def check_intrinsics(intrinsics: dict | None, where: str | Path) -> dict:
    """Complete and validate pinhole intrinsics ``fx fy cx cy`` (pixels; all four, or
    none for the TUM fr1 values), ``depth_scale`` (units per metre, default 5000) and
    ``distortion`` (k1 k2 p1 p2 k3, default none); other keys are ignored."""
    intrinsics = dict(intrinsics or {})
    pinhole = ("fx", "fy", "cx", "cy")
    missing = [k for k in pinhole if k not in intrinsics]
    if len(missing) == len(pinhole):
        intrinsics = {**FR1_INTRINSICS, **intrinsics}
    elif missing:
        raise TofmapError(f"camera intrinsics lack {', '.join(missing)} (pixels)", path=where, field=missing[0])
    intrinsics.setdefault("depth_scale", FR1_INTRINSICS["depth_scale"])
    out = {}
    for key in pinhole + ("depth_scale",):
        try:
            value = float(intrinsics[key])
        except (TypeError, ValueError):
            raise TofmapError(f"'{intrinsics[key]}' is not a number", path=where, field=key) from None
        positive = key in ("fx", "fy", "depth_scale")
        if not np.isfinite(value) or (positive and value <= 0):
            raise TofmapError(f"{key} = {value} must be finite{' and positive' if positive else ''}",
                              path=where, field=key)
        out[key] = value
    dist = intrinsics.get("distortion")
    if dist is not None:
        try:
            dist = [float(v) for v in dist]
        except (TypeError, ValueError):
            raise TofmapError("distortion must be numbers [k1, k2, p1, p2, k3]", path=where,
                              field="distortion") from None
        if len(dist) not in (4, 5) or not np.all(np.isfinite(dist)):
            raise TofmapError(f"distortion must be 4 or 5 finite numbers [k1, k2, p1, p2, k3], found {dist}",
                              path=where, field="distortion")
        dist = (dist + [0.0])[:5]
    out["distortion"] = dist
    return out


def resized_intrinsics(intr: dict, native: tuple[int, int], size: tuple[int, int]) -> dict:
    """Intrinsics of an image resampled from ``native`` (H, W) to ``size`` (W', H'):
    the pixel grid is scaled about the image corner (pixel centres at k + 0.5)."""
    sx, sy = size[0] / native[1], size[1] / native[0]
    return {**intr, "fx": intr["fx"] * sx, "fy": intr["fy"] * sy,
            "cx": (intr["cx"] + 0.5) * sx - 0.5, "cy": (intr["cy"] + 0.5) * sy - 0.5}


class TumDepthFrames(FrameSource):
    """TUM RGB-D depth images as organised frames, metres, camera frame C.

    ``intrinsics``: dict as for ``check_intrinsics`` (None: TUM freiburg1 pinhole,
    no distortion, 5000 units/m). ``stride``: keep every stride-th image of ``depth.txt``.
    ``resize_to``: (W, H), e.g. (224, 171) for Pico Flexx resolution: the depth image
    is resampled nearest-neighbour and the intrinsics scaled to match.
    """

    format_name = "tum"

    def __init__(self, folder: str | Path, intrinsics: dict | None = None, stride: int = 1,
                 resize_to: tuple[int, int] | None = None):
        self.path = Path(folder)
        if not isinstance(stride, (int, np.integer)) or stride < 1:
            raise TofmapError(f"stride must be a positive integer, found {stride!r}", path=self.path)
        if resize_to is not None and (len(resize_to) != 2 or min(resize_to) < 1):
            raise TofmapError(f"resize_to must be (width, height) in pixels, found {resize_to!r}", path=self.path)
        self.stride = int(stride)
        self.resize_to = None if resize_to is None else (int(resize_to[0]), int(resize_to[1]))
        self.native_intrinsics = check_intrinsics(intrinsics, self.path)
        times, names = read_frame_index(self.path / DEPTH_INDEX)
        self.timestamps, self.names = times[::stride], names[::stride]
        self._geometry: tuple | None = None  # (native shape, rows, cols, rays, intrinsics)

    def describe(self, i: int) -> str:
        return str(self.path / self.names[i])

    def _setup(self, native: tuple[int, int]) -> tuple:
        if self._geometry is None:
            intr, rows, cols = self.native_intrinsics, None, None
            if self.resize_to is not None:
                w, h = self.resize_to
                rows = np.minimum(((np.arange(h) + 0.5) * native[0] / h).astype(np.intp), native[0] - 1)
                cols = np.minimum(((np.arange(w) + 0.5) * native[1] / w).astype(np.intp), native[1] - 1)
                intr = resized_intrinsics(intr, native, self.resize_to)
            shape = native if rows is None else (len(rows), len(cols))
            self._geometry = (native, rows, cols, pixel_rays(shape, intr, self.path), intr)
            self.expected_shape = shape
        return self._geometry

    def intrinsics(self) -> dict:
        """The intrinsics of the frames as returned (after ``resize_to``); reads the
        size of the first image if no frame has been read yet."""
        if self._geometry is None:
            self._setup(self._depth(0).shape)
        return self._geometry[4]

    def _depth(self, i: int) -> np.ndarray:
        where = self.describe(i)
        depth = read_png(where, i)
        if depth.ndim != 2:
            raise TofmapError("unreadable depth image (expected a single-channel 16-bit PNG)", path=where, frame=i)
        if depth.dtype != np.uint16:
            raise TofmapError(f"depth image is {depth.dtype}, expected uint16", path=where, frame=i)
        return depth

    def _read(self, i: int) -> Frame:
        depth = self._depth(i)
        native, rows, cols, rays, intr = self._setup(depth.shape)
        if depth.shape != native:
            raise TofmapError(f"depth image is {depth.shape[1]}×{depth.shape[0]}, expected "
                              f"{native[1]}×{native[0]} like the first frame", path=self.describe(i), frame=i)
        if rows is not None:
            depth = depth[rows[:, None], cols[None, :]]
        z = depth.astype(np.float32) / np.float32(intr["depth_scale"])
        z[depth == 0] = np.nan
        return Frame(i, float(self.timestamps[i]), rays * z[..., None])


#: Kinect accelerometer axes K → camera optical axes C (x right, y down, z forward):
#: a 180° turn about the optical axis, f_C = (−a_x, −a_y, a_z). The file holds the
#: Kinect's specific force in its device axes (x left, y up, z forward: libfreenect's
#: ``freenect_get_mks_accel``, published by ROS kinect_aux). Checked on fr1_xyz against
#: the ground truth's up direction seen from the camera (R_WCᵀ·z_W), 0.5 Hz low-pass:
#: correlations of the three components +0.46 / +0.95 / +0.94 with this turn; reading
#: the file as camera axes makes "up" point down the image (y) instead.
KINECT_TO_CAMERA = np.diag([-1.0, -1.0, 1.0])


def read_tum_accelerometer(path: str | Path, lenient: bool = False) -> NavData:
    """Read TUM ``accelerometer.txt`` (``timestamp ax ay az``, s and m/s², '#' comments).

    The values are returned in the **camera** frame C (x right, y down, z forward;
    turned from the Kinect's device axes by ``KINECT_TO_CAMERA``), as the specific
    force (at rest: +1 g up); not the body frame of conventions.md (``axes="camera"``).
    Columns ``t ax ay az``. Malformed lines are errors naming the line, or with
    ``lenient`` skipped and counted; a clock going back is an error (``check_time``),
    duplicates and gaps are reported.
    """
    path = Path(path)
    text = read_text(path)
    names = ["t", "ax", "ay", "az"]
    rows, line_numbers = [], []
    report = ReadReport()
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        problem = None
        if len(parts) != 4:
            problem = (f"expected 4 fields 'timestamp ax ay az', found {len(parts)}", None)
        else:
            try:
                values = [float(p) for p in parts]
            except ValueError:
                bad = next(k for k, p in enumerate(parts) if not _is_float(p))
                problem = (f"'{parts[bad][:40]}' is not a number", names[bad])
        if problem is not None:
            if not lenient:
                raise TofmapError(problem[0], path=path, line=lineno, field=problem[1])
            report.add("navdata", "malformed lines skipped", lineno)
            continue
        rows.append(values)
        line_numbers.append(lineno)
    values = np.asarray(rows, dtype=np.float64).reshape(-1, 4)
    values[:, 1:] = values[:, 1:] @ KINECT_TO_CAMERA.T
    table = pd.DataFrame(values, columns=names)
    lines = np.asarray(line_numbers, dtype=np.int64)
    table, lines = check_time(table, lines, path, lenient, report)
    if len(table) == 0:
        raise TofmapError("no accelerometer samples", path=path)
    columns = [Column("t", "s", "s", 1.0)] + [Column(n, "m/s^2", "m/s2", 1.0) for n in names[1:]]
    check_values(table, columns, lines, report)
    return NavData(table=table, units={c.name: c.si_unit for c in columns},
                   file_units={c.name: c.unit for c in columns}, path=path, report=report, lines=lines,
                   axes="camera")


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_tum_groundtruth(path: str | Path) -> Trajectory:
    """TUM ``groundtruth.txt``: world ← camera poses (motion capture, ~100 Hz)."""
    return read_tum(path)
