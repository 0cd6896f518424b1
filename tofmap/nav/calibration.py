"""Sensor calibration from still data: still-period detection, per-sensor bias and
noise, and the ``calib.toml`` file that ``tofmap nav`` and ``tofmap register`` read.

The still period is assumed level (as the study did: "all except yaw should read
zero"): the accelerometer bias is its mean minus (0, 0, 1 g). Gyro and odometry
biases are their means. Biases and noise are in SI units (m/s², rad/s, m/s, T).
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import tomli_w
from scipy.spatial.transform import Rotation

from tofmap.atomic import atomic_write_text
from tofmap.errors import TofmapError
from tofmap.nav.noise import noise_stats
from tofmap.units import STANDARD_GRAVITY

SENSORS = {"accel": ("ax", "ay", "az"), "gyro": ("gx", "gy", "gz"), "mag": ("mx", "my", "mz"),
           "odometry": ("vx", "vy", "vz"), "firmware": ("roll", "pitch", "yaw")}
#: still-detection floors: a window moves when its std exceeds max(5 × the first
#: window's std, this floor) or its mean leaves the first window's by as much
STILL_FLOOR = {"gyro": math.radians(0.5), "accel": 0.02 * STANDARD_GRAVITY}
STILL_WINDOW_S = 1.0


@dataclass
class SensorCalibration:
    """One sensor, per axis: bias (subtracted before fusion), noise std, white-noise
    density (unit/√Hz), bias instability, and the range seen (min, max)."""

    bias: list[float]
    noise_std: list[float]
    noise_density: list[float]
    bias_instability: list[float]
    allan_tau_min_s: list[float]
    range_seen: list[list[float]]


@dataclass
class Calibration:
    """Everything ``tofmap calibrate`` computes; saved as calib.toml."""

    still_start_s: float
    still_end_s: float
    rate_hz: float
    sensors: dict[str, SensorCalibration] = field(default_factory=dict)
    #: complementary-filter crossovers (Hz): "attitude" (gyro vs accelerometer/magnetometer),
    #: "velocity" (accelerometer vs odometry); see ``crossover_hz``
    suggested_cutoffs_hz: dict[str, float] = field(default_factory=dict)
    mag_hard_iron: list[float] | None = None          # T, body axes (from yaw holds)
    complementary_x: float | None = None              # fitted weights, see tofmap.nav.attitude
    firmware_w: float | None = None
    fit_rmse_deg: float | None = None

    def bias(self, sensor: str) -> np.ndarray:
        s = self.sensors.get(sensor)
        return np.zeros(3) if s is None else np.asarray(s.bias, dtype=float)

    def save(self, path: str | Path) -> None:
        data = {k: v for k, v in asdict(self).items() if v is not None}
        header = ("# tofmap calibration: SI units (m/s², rad/s, T, m/s, rad), body axes; "
                  "bias is subtracted before fusion\n")
        atomic_write_text(path, header + tomli_w.dumps(data))

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except OSError as exc:
            raise TofmapError(f"cannot read calibration: {exc.strerror}", path=path) from None
        except tomllib.TOMLDecodeError as exc:
            raise TofmapError(f"not valid TOML: {exc}", path=path) from None
        try:
            sensors = {k: SensorCalibration(**v) for k, v in data.pop("sensors", {}).items()}
            return cls(sensors=sensors, **data)
        except TypeError as exc:
            raise TofmapError(f"not a tofmap calibration file: {exc}", path=path) from None


def _rolling(x: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of consecutive (non-overlapping) windows of n samples, per column."""
    m = len(x) // n
    w = x[: m * n].reshape(m, n, -1)
    return np.nanmean(w, axis=1), np.nanstd(w, axis=1)


def detect_still(table: pd.DataFrame, rate_hz: float) -> tuple[float, float]:
    """The still period at the start, (t_start, t_end) in s: the first run of 1 s
    windows whose gyro and accelerometer mean and spread stay near the first window's."""
    t = table["t"].to_numpy()
    n = max(int(round(STILL_WINDOW_S * rate_hz)), 2)
    if len(t) < 2 * n:
        raise TofmapError(f"too short to find a still period: {len(t)} samples, need at least {2 * n}")
    moving = np.zeros(len(t) // n, dtype=bool)
    used = False
    for sensor, floor in STILL_FLOOR.items():
        cols = [c for c in SENSORS[sensor] if c in table]
        if not cols:
            continue
        used = True
        mean, std = _rolling(table[cols].to_numpy(dtype=float), n)
        ref_std = std[0]
        lim = np.maximum(5 * ref_std, floor)
        moving |= (std > lim).any(axis=1) | (np.abs(mean - mean[0]) > lim).any(axis=1)
    if not used:
        raise TofmapError("no gyroscope or accelerometer columns to find a still period in")
    first_moving = int(np.argmax(moving)) if moving.any() else len(moving)
    if first_moving == 0:
        raise TofmapError("the recording does not start still (first second already moving)")
    end = min(first_moving * n, len(t)) - 1
    return float(t[0]), float(t[end])


def calibrate_still(table: pd.DataFrame, rate_hz: float, still: tuple[float, float] | None = None) -> Calibration:
    """Bias, noise and Allan statistics of every sensor over the still period
    (detected when ``still`` is None). Accelerometer bias assumes a level still."""
    t = table["t"].to_numpy()
    t0, t1 = still if still is not None else detect_still(table, rate_hz)
    sel = (t >= t0) & (t <= t1)
    if sel.sum() < 10:
        raise TofmapError(f"the still period {t0:.3f}–{t1:.3f} s holds only {int(sel.sum())} samples")
    cal = Calibration(still_start_s=t0, still_end_s=t1, rate_hz=rate_hz)
    for sensor, cols in SENSORS.items():
        if not all(c in table for c in cols):
            continue
        still_data = table.loc[sel, list(cols)].to_numpy(dtype=float)
        stats = [noise_stats(still_data[:, k], rate_hz) for k in range(3)]
        bias = [s.mean for s in stats]
        if sensor == "accel":
            bias[2] -= STANDARD_GRAVITY
        elif sensor in ("mag", "firmware"):
            bias = [0.0, 0.0, 0.0]  # the still mean is the field / the attitude, not a bias
        whole = table[list(cols)].to_numpy(dtype=float)
        cal.sensors[sensor] = SensorCalibration(
            bias=bias, noise_std=[s.std for s in stats], noise_density=[s.noise_density for s in stats],
            bias_instability=[s.bias_instability for s in stats],
            allan_tau_min_s=[s.allan_tau_min_s for s in stats],
            range_seen=[[float(np.nanmin(whole[:, k])), float(np.nanmax(whole[:, k]))] for k in range(3)])
    gyro, accel, odo = (cal.sensors.get(k) for k in ("gyro", "accel", "odometry"))
    if gyro and accel:
        cal.suggested_cutoffs_hz["attitude"] = crossover_hz(
            max(gyro.noise_density), max(gyro.bias_instability), max(accel.noise_density[:2]) / STANDARD_GRAVITY)
    if accel and odo and max(odo.noise_std[:2]) > 0:
        cal.suggested_cutoffs_hz["velocity"] = crossover_hz(
            max(accel.noise_density), max(accel.bias_instability), max(odo.noise_density[:2]))
    return cal


def crossover_hz(fast_density: float, fast_instability: float, slow_density: float) -> float:
    """Complementary-filter crossover (Hz) between a sensor that is integrated (error
    after τ seconds ≈ N_f·√τ + B_f·τ, from its white-noise density N_f and residual bias
    B_f) and an absolute one (error of a τ-second average ≈ N_s/√τ): the τ where the two
    are equal, as f_c = 1/(2π·τ), kept within [0.005, 5] Hz."""
    taus = np.logspace(-3, 4, 701)
    fast = fast_density * np.sqrt(taus) + abs(fast_instability) * taus
    slow = slow_density / np.sqrt(taus)
    k = int(np.argmax(fast >= slow)) if np.any(fast >= slow) else len(taus) - 1
    return float(np.clip(1.0 / (2 * math.pi * taus[k]), 0.005, 5.0))


def fit_hard_iron(mag: np.ndarray, attitude: Rotation, min_span_deg: float = 60.0) -> np.ndarray | None:
    """The magnetometer's horizontal hard-iron offset (T, body axes; z left 0) from a
    stretch where the attitude (e.g. the integrated gyro, good over short times but
    with an unknown yaw offset) turns through at least ``min_span_deg`` of yaw.

    Levelled by the attitude's roll and pitch, the field is m_h,k = Rz(ψ_k)ᵀ·u + c with
    u the (unknown) horizontal earth field and c the offset: linear least squares in
    (u, c). None when the heading range is too small to separate u from c."""
    eul = attitude.as_euler("ZYX")
    yaw = np.unwrap(eul[:, 0])
    if np.degrees(yaw.max() - yaw.min()) < min_span_deg:
        return None
    tilt = Rotation.from_euler("YX", eul[:, 1:3])
    mh = tilt.apply(mag)[:, :2]
    c, s = np.cos(yaw), np.sin(yaw)
    ones, zeros = np.ones_like(c), np.zeros_like(c)
    a = np.concatenate([np.column_stack([c, s, ones, zeros]), np.column_stack([-s, c, zeros, ones])])
    b = np.concatenate([mh[:, 0], mh[:, 1]])
    ok = np.isfinite(b)
    sol, *_ = np.linalg.lstsq(a[ok], b[ok], rcond=None)
    return np.array([sol[2], sol[3], 0.0])
