"""ardrone_autonomy flights exported to MATLAB v5 (tud-cor/ardrone2_dem_filter): a
struct ``topicsOut`` with ``ardroneNav``, ``ardroneImu``, ``optitrack`` (and
``ardroneOdom``, which the driver integrates from the navdata velocity: not read).

Navdata columns (SI, body frame B; t = ``ardroneNav.stampTime``, Unix s):

=================  ====================================  ===============
column             source                                file unit
=================  ====================================  ===============
roll pitch yaw     ``ardroneNav.rot`` rows 1-3           deg
ax ay az           ``ardroneNav.aLin``                   g
gx gy gz           ``ardroneImu.vAng``, matched in time  rad/s
vx vy vz           ``ardroneNav.vLin``                   mm/s
altitude           ``ardroneNav.altd``                   mm
motor1..motor4     ``ardroneNav.motor`` (PWM 0-255)      (none)
=================  ====================================  ===============

The gyro stream has its own timestamps: it is interpolated linearly to the navdata
times (held at the end values outside its span), and left NaN (counted in the
report) where no gyro sample lies within ``GYRO_TOLERANCE_PERIODS`` median gyro
periods. In the tud-cor files both streams carry the
same stamps, so the match is exact.

``optitrack`` gives the ground truth: ``pos`` (m) and ``orient``, a quaternion in ROS
order (x, y, z, w). Checked on getExpData7_24_8.mat: norms are 1 ± 1e-7; read as
(x, y, z, w) the drone stays upright (tilt < 16°) and the OptiTrack yaw follows the
firmware yaw through a full turn with a constant offset of 55° (spread 5°); read as
(w, x, y, z) it would fly upside down. OptiTrack z is up (z follows ``altd``,
correlation 0.996). The poses are world ← OptiTrack rigid body as streamed: on that
file the tilt agrees best with the firmware's when the rigid body's x axis is turned
about 90-95° about z from the drone's x axis, so the marker frame is not the body
frame B; an alignment stage has to estimate that offset.

Report positions are "sample k", k the 0-based index in the stream named.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from scipy import io as sio
from scipy.spatial.transform import Rotation

from tofmap.errors import TofmapError
from tofmap.read.frames_mat import V73_ADVICE
from tofmap.read.navdata_text import STREAM, NavData, report_time_order
from tofmap.read.report import ReadReport
from tofmap.trajectory import Trajectory
from tofmap.units import si_scale, wrap_angle

GYRO_TOLERANCE_PERIODS = 2.0
#: (column, file unit) for each navdata column built from ardroneNav / ardroneImu
COLUMNS = ([("roll", "deg"), ("pitch", "deg"), ("yaw", "deg"), ("ax", "g"), ("ay", "g"), ("az", "g"),
            ("gx", "rad/s"), ("gy", "rad/s"), ("gz", "rad/s"), ("vx", "mm/s"), ("vy", "mm/s"), ("vz", "mm/s"),
            ("altitude", "mm")] + [(f"motor{k}", "") for k in range(1, 5)])


def _load(path: Path):
    try:
        return sio.loadmat(str(path), squeeze_me=True, struct_as_record=False)
    except NotImplementedError:
        raise TofmapError(V73_ADVICE, path=path) from None
    except FileNotFoundError:
        raise TofmapError("file not found", path=path) from None
    except (OSError, ValueError, TypeError, sio.matlab.MatReadError) as exc:
        raise TofmapError(f"not a readable MATLAB v5 .mat file: {exc}", path=path) from exc


class _Struct:
    """A MATLAB struct read by scipy, with errors naming the file and the field path."""

    def __init__(self, value, name: str, path: Path):
        self.value, self.name, self.path = value, name, path

    def has(self, field: str) -> bool:
        return field in getattr(self.value, "_fieldnames", [])

    def sub(self, field: str) -> "_Struct":
        if not self.has(field):
            name = f"{self.name}.{field}"
            raise TofmapError(f"missing struct field {name}", path=self.path, field=name)
        return _Struct(getattr(self.value, field), f"{self.name}.{field}", self.path)

    def array(self, field: str, rows: int | None, n: int | None = None) -> np.ndarray:
        """Field as float64, shape (n,) when ``rows`` is None else (rows, n)."""
        name = f"{self.name}.{field}"
        a = self.sub(field).value
        try:
            a = np.asarray(a, dtype=np.float64)
        except (TypeError, ValueError):
            raise TofmapError("is not a numeric array", path=self.path, field=name) from None
        expected = (n,) if rows is None else (rows, n)
        if a.ndim != len(expected) or any(e is not None and s != e for s, e in zip(a.shape, expected)):
            shown = tuple("N" if e is None else e for e in expected)
            raise TofmapError(f"has shape {a.shape}, expected {shown}", path=self.path, field=name)
        return a


def _stamps(s: _Struct) -> np.ndarray:
    t = s.array("stampTime", None)
    if len(t) == 0:
        raise TofmapError("no samples", path=s.path, field=f"{s.name}.stampTime")
    if not np.isfinite(t).all():
        raise TofmapError(f"timestamp of sample {int(np.argmin(np.isfinite(t)))} is not finite",
                          path=s.path, field=f"{s.name}.stampTime")
    return t


def increasing_samples(t: np.ndarray, stream: str, report: ReadReport) -> np.ndarray:
    """Indices of a strictly increasing subsequence (later samples that go backwards or
    repeat are dropped and reported as "sample k" of ``stream``)."""
    keep = np.flatnonzero(t > np.maximum.accumulate(np.concatenate([[-np.inf], t[:-1]])))
    dropped = np.setdiff1d(np.arange(len(t)), keep)
    for k in dropped:
        report.add(stream, "samples with a timestamp going backwards or repeating, dropped", f"sample {k}")
    return keep


def _match_gyro(t_nav: np.ndarray, imu: _Struct, report: ReadReport) -> np.ndarray:
    """(3, N) rad/s gyro at the navdata times; NaN where no gyro sample is close."""
    t = _stamps(imu)
    gyro = imu.array("vAng", 3, len(t))
    keep = increasing_samples(t, "ardroneImu", report)
    t, gyro = t[keep], gyro[:, keep]
    if len(t) < 2:
        raise TofmapError("fewer than 2 usable gyro samples", path=imu.path, field=f"{imu.name}.stampTime")
    return gyro_at(t_nav, t, gyro, report)


def gyro_at(t_nav: np.ndarray, t: np.ndarray, gyro: np.ndarray, report: ReadReport) -> np.ndarray:
    """(3, N) gyro (its unit) at the navdata times ``t_nav`` from a gyro stream at
    increasing times ``t`` (3, M): interpolated linearly, held at the end values, NaN
    (counted in ``report``) where no gyro sample lies within ``GYRO_TOLERANCE_PERIODS``."""
    tol = GYRO_TOLERANCE_PERIODS * float(np.median(np.diff(t)))
    k = np.clip(np.searchsorted(t, t_nav), 1, len(t) - 1)
    nearest = np.minimum(np.abs(t_nav - t[k - 1]), np.abs(t[k] - t_nav))
    out = np.vstack([np.interp(t_nav, t, g) for g in gyro])
    far = nearest > tol
    out[:, far] = np.nan
    for j in np.flatnonzero(far):
        report.add(STREAM, f"samples without a gyro sample within {tol * 1e3:.1f} ms (gx gy gz NaN)", f"sample {j}")
    return out


def _trajectory(ot: _Struct, report: ReadReport) -> Trajectory:
    t = _stamps(ot)
    pos = ot.array("pos", 3, len(t))
    quat = ot.array("orient", 4, len(t)).T  # ROS order x, y, z, w
    norm = np.linalg.norm(quat, axis=1)
    good = np.isfinite(pos).all(axis=0) & np.isfinite(quat).all(axis=1) & (np.abs(norm - 1) < 0.1)
    for k in np.flatnonzero(~good):
        report.add("optitrack", "poses without a finite position and unit quaternion, dropped", f"sample {k}")
    # the exporter holds the last pose while the markers are lost: an exact repeat is no measurement
    held = np.zeros(len(t), dtype=bool)
    held[1:] = np.all(pos[:, 1:] == pos[:, :-1], axis=0) & np.all(quat[1:] == quat[:-1], axis=1)
    for k in np.flatnonzero(held & good):
        report.add("optitrack", "poses repeating the previous one exactly (marker dropout held), dropped",
                   f"sample {k}")
    idx = np.flatnonzero(good & ~held)
    idx = idx[increasing_samples(t[idx], "optitrack", report)]
    if len(idx) == 0:
        raise TofmapError("no valid OptiTrack poses", path=ot.path, field=f"{ot.name}.orient")
    rot = Rotation.from_quat(quat[idx])
    up = np.median(rot.apply([0.0, 0.0, 1.0])[:, 2])
    if up < 0.5:
        raise TofmapError(f"read as ROS (x, y, z, w) quaternions the rigid body is mostly tilted or upside down "
                          f"(median body-z·world-z {up:.2f}); check the quaternion order",
                          path=ot.path, field=f"{ot.name}.orient")
    return Trajectory(t[idx], pos[:, idx].T.copy(), rot)


def _check_navdata(table: pd.DataFrame, report: ReadReport) -> None:
    """Report time order problems, gaps and non-finite values (as navdata_text does)."""
    t = table["t"].to_numpy()
    report_time_order(t, [f"sample {k}" for k in range(len(t))], report, STREAM)
    for name in table.columns[1:]:
        bad = np.flatnonzero(~np.isfinite(table[name].to_numpy()))
        for k in bad:
            report.add(STREAM, f"non-finite values in '{name}' (kept as NaN)", f"sample {k}")


def read_ardrone_mat(path: str | Path) -> tuple[NavData, Trajectory | None]:
    """Read an ardrone_autonomy MATLAB export: navdata in SI (see the module docstring)
    and the OptiTrack trajectory (None when the file has no ``optitrack``)."""
    path = Path(path)
    data = _load(path)
    if "topicsOut" not in data:
        found = ", ".join(k for k in data if not k.startswith("__")) or "none"
        raise TofmapError(f"no variable 'topicsOut' (found {found})", path=path, field="topicsOut")
    top = _Struct(data["topicsOut"], "topicsOut", path)
    nav = top.sub("ardroneNav")
    report = ReadReport()
    t = _stamps(nav)
    n = len(t)
    rot = nav.array("rot", 3, n)
    raw = {"roll": rot[0], "pitch": rot[1], "yaw": rot[2]}
    raw.update(zip(("ax", "ay", "az"), nav.array("aLin", 3, n)))
    raw.update(zip(("gx", "gy", "gz"), _match_gyro(t, top.sub("ardroneImu"), report)))
    raw.update(zip(("vx", "vy", "vz"), nav.array("vLin", 3, n)))
    raw["altitude"] = nav.array("altd", None, n)
    raw.update(zip((f"motor{k}" for k in range(1, 5)), nav.array("motor", 4, n)))
    table, units, file_units = {"t": t}, {"t": "s"}, {"t": "s"}
    for name, unit in COLUMNS:
        units[name], scale = si_scale(unit)
        file_units[name] = unit
        table[name] = raw[name] * scale
    table["yaw"] = wrap_angle(table["yaw"])
    frame = pd.DataFrame(table)
    _check_navdata(frame, report)
    navdata = NavData(table=frame, units=units, file_units=file_units, path=path, report=report)
    trajectory = _trajectory(top.sub("optitrack"), report) if top.has("optitrack") else None
    return navdata, trajectory
