"""Sensor calibration from still data: still-period detection, per-sensor bias and
noise, and the ``calib.toml`` file that ``tofmap nav`` and ``tofmap register`` read.

The still period is assumed level (as the study did: "all except yaw should read
zero"): the accelerometer bias is its mean minus (0, 0, 1 g). Gyro and odometry
biases are their means. Biases and noise are in SI units (m/s², rad/s, m/s, T).
"""
from __future__ import annotations

import math
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import pandas as pd
import tomli_w
from scipy.spatial.transform import Rotation

from tofmap.atomic import atomic_write_text
from tofmap.errors import TofmapError
from tofmap.nav.still_stats import noise_stats
from tofmap.nav.outliers import replace_outliers
from tofmap.units import STANDARD_GRAVITY

SENSORS = {"accel": ("ax", "ay", "az"), "gyro": ("gx", "gy", "gz"), "mag": ("mx", "my", "mz"),
           "odometry": ("vx", "vy", "vz"), "firmware": ("roll", "pitch", "yaw")}
#: still detection: a 1 s window moves when its spread exceeds max(5 × the first
#: window's, STILL_STD_FLOOR) or its mean leaves the first window's by more than
#: max(6 standard errors, STILL_MEAN_FLOOR); the still period ends STILL_MARGIN_S
#: before the first moving window
STILL_STD_FLOOR = {"gyro": math.radians(0.5), "accel": 0.02 * STANDARD_GRAVITY}
STILL_MEAN_FLOOR = {"gyro": math.radians(0.02), "accel": 0.005 * STANDARD_GRAVITY}
STILL_MARGIN_S = 0.5
STILL_WINDOW_S = 1.0


@dataclass
class SensorCalibration:
    """One sensor, per axis: bias (subtracted before fusion), noise std, white-noise
    density (unit/√Hz), bias instability, and the range seen (min, max); the noise std
    and density with the bursts of larger noise the robust ones leave out
    (``tofmap.nav.still_stats.burst_sigma``; empty in files written before they were kept)."""

    bias: list[float]
    noise_std: list[float]
    noise_density: list[float]
    bias_instability: list[float]
    allan_tau_min_s: list[float]
    range_seen: list[list[float]]
    noise_std_with_bursts: list[float] = field(default_factory=list)
    noise_density_with_bursts: list[float] = field(default_factory=list)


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
    complementary_x: float | None = None              # weights fitted to holds (tofmap.nav.fit)
    w_tilt: float | None = None
    w_yaw: float | None = None
    fit_rmse_deg: float | None = None
    #: per gyro axis ("x", "y", "z") where the firmware attitude turns about it: the gyro
    #: rate over the firmware's (``fit_gyro_scale``), its sign, and for raw counts the
    #: fitted counts per °/s
    gyro_scale: dict[str, dict] | None = None

    def with_biases_from(self, other: "Calibration") -> "Calibration":
        """This calibration with the still period and per-sensor statistics of ``other``
        (a fresh still calibration of the recording at hand: biases change from run to
        run), keeping this one's hard-iron offset and fitted weights."""
        from dataclasses import replace

        return replace(self, still_start_s=other.still_start_s, still_end_s=other.still_end_s,
                       rate_hz=other.rate_hz, sensors=other.sensors, suggested_cutoffs_hz=other.suggested_cutoffs_hz)

    def apply_to(self, config):
        """``config`` (a NavConfig) with the weights this calibration fitted, if any."""
        from dataclasses import replace

        fitted = {k: getattr(self, k) for k in ("complementary_x", "w_tilt", "w_yaw") if getattr(self, k) is not None}
        return replace(config, **fitted)

    def bias(self, sensor: str) -> np.ndarray:
        s = self.sensors.get(sensor)
        return np.zeros(3) if s is None else np.asarray(s.bias, dtype=float)

    def save(self, path: str | Path) -> None:
        """Write calib.toml; a calibration that ``load`` would refuse (a figure that is
        not finite: the still data did not determine it) is refused instead, naming it."""
        from tofmap.read.schema import check_calibration_toml

        data = {k: v for k, v in asdict(self).items() if v is not None}
        try:
            check_calibration_toml(data, path, tuple(SENSORS))
        except TofmapError as exc:
            raise TofmapError(f"not written: the still data left {exc.field} undetermined ({exc.message}); "
                              "check the still period (--still START:END) and the sensors' columns",
                              path=path) from None
        header = ("# tofmap calibration: SI units (m/s², rad/s, T, m/s, rad), body axes; "
                  "bias is subtracted before fusion\n")
        atomic_write_text(path, header + tomli_w.dumps(data))

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        """Read calib.toml; an unknown key (with the closest known one), a missing
        one, or a value of the wrong type or not finite is a TofmapError naming it."""
        from tofmap.read.schema import check_calibration_toml
        from tofmap.text import read_toml

        path = Path(path)
        data = read_toml(path)
        check_calibration_toml(data, path, tuple(SENSORS))
        required = [f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING]
        missing = [k for k in required if k not in data and k != "sensors"]
        for name, sensor in data.get("sensors", {}).items():
            missing += [f"sensors.{name}.{f.name}" for f in fields(SensorCalibration)
                        if f.default is MISSING and f.default_factory is MISSING and f.name not in sensor]
        if missing:
            raise TofmapError(f"not a tofmap calibration file: {', '.join(missing)} missing (write it with "
                              "`tofmap calibrate`)", path=path)
        sensors = {k: SensorCalibration(**v) for k, v in data.pop("sensors", {}).items()}
        return cls(sensors=sensors, **data)


def _rolling(x: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of consecutive (non-overlapping) windows of n samples, per column."""
    m = len(x) // n
    w = x[: m * n].reshape(m, n, -1)
    return np.nanmean(w, axis=1), np.nanstd(w, axis=1)


def detect_still(table: pd.DataFrame, rate_hz: float) -> tuple[float, float]:
    """The still period at the start, (t_start, t_end) in s: the first run of 1 s
    windows whose gyro and accelerometer mean and spread (outliers replaced) stay near
    the first window's."""
    return _detect_still(replace_outliers(table)[0], rate_hz)


def _detect_still(table: pd.DataFrame, rate_hz: float) -> tuple[float, float]:
    t = table["t"].to_numpy()
    n = max(int(round(STILL_WINDOW_S * rate_hz)), 2)
    if len(t) < 2 * n:
        raise TofmapError(f"too short to find a still period: {len(t)} samples, need at least {2 * n}")
    moving = np.zeros(len(t) // n, dtype=bool)
    used = False
    for sensor, std_floor in STILL_STD_FLOOR.items():
        cols = [c for c in SENSORS[sensor] if c in table]
        if not cols:
            continue
        used = True
        mean, std = _rolling(table[cols].to_numpy(dtype=float), n)
        std_lim = np.maximum(5 * std[0], std_floor)
        mean_lim = np.maximum(6 * std[0] / math.sqrt(n), STILL_MEAN_FLOOR[sensor])
        moving |= (std > std_lim).any(axis=1) | (np.abs(mean - mean[0]) > mean_lim).any(axis=1)
    if not used:
        raise TofmapError("no gyroscope or accelerometer columns to find a still period in")
    first_moving = int(np.argmax(moving)) if moving.any() else len(moving)
    if first_moving == 0:
        raise TofmapError("the recording does not start still (first second already moving)")
    end = min(first_moving * n, len(t)) - 1
    if first_moving < len(moving):
        end = max(int(np.searchsorted(t, t[end] - STILL_MARGIN_S)), min(n, len(t)) - 1)
    return float(t[0]), float(t[end])


def calibrate_still(table: pd.DataFrame, rate_hz: float, still: tuple[float, float] | None = None) -> Calibration:
    """Bias, noise and Allan statistics of every sensor over the still period
    (detected when ``still`` is None), after outlier replacement. Accelerometer bias
    assumes a level still."""
    table, _ = replace_outliers(table)
    t = table["t"].to_numpy()
    t0, t1 = still if still is not None else _detect_still(table, rate_hz)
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
            range_seen=[[float(np.nanmin(whole[:, k])), float(np.nanmax(whole[:, k]))] for k in range(3)],
            noise_std_with_bursts=[s.std_with_bursts for s in stats],
            noise_density_with_bursts=[s.density_with_bursts for s in stats])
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


def fit_hard_iron(mag: np.ndarray | list[np.ndarray], attitude: Rotation | list[Rotation],
                  min_span_deg: float = 60.0) -> np.ndarray | None:
    """The magnetometer's horizontal hard-iron offset (T, body axes; z left 0) from
    stretches where the attitude (e.g. the integrated gyro, good over short times but
    with an unknown yaw offset per stretch) turns through at least ``min_span_deg`` of
    yaw in all.

    Levelled by the attitude's roll and pitch, the field is m_h,k = Rz(ψ_k)ᵀ·u_s + c,
    with u_s the horizontal earth field as stretch s sees it and c the offset: linear
    least squares in (u_1 … u_S, c). None when the heading range is too small."""
    mags = mag if isinstance(mag, list) else [mag]
    atts = attitude if isinstance(attitude, list) else [attitude]
    rows, rhs, span = [], [], 0.0
    for s, (m, r) in enumerate(zip(mags, atts)):
        eul = r.as_euler("ZYX")
        yaw = np.unwrap(eul[:, 0])
        span += float(np.degrees(yaw.max() - yaw.min()))
        mh = Rotation.from_euler("YX", eul[:, 1:3]).apply(m)[:, :2]
        c, sn = np.cos(yaw), np.sin(yaw)
        block = np.zeros((2 * len(yaw), 2 * len(mags) + 2))
        block[: len(yaw), 2 * s], block[: len(yaw), 2 * s + 1] = c, sn
        block[len(yaw):, 2 * s], block[len(yaw):, 2 * s + 1] = -sn, c
        block[: len(yaw), -2], block[len(yaw):, -1] = 1.0, 1.0
        rows.append(block)
        rhs.append(np.concatenate([mh[:, 0], mh[:, 1]]))
    if span < min_span_deg:
        return None
    a, b = np.concatenate(rows), np.concatenate(rhs)
    ok = np.isfinite(b)
    sol, *_ = np.linalg.lstsq(a[ok], b[ok], rcond=None)
    return np.array([sol[-2], sol[-1], 0.0])


#: gyro scale fit: firmware rotation over windows this long, rates above this about an axis
GYRO_FIT_WINDOW_S = 0.25
GYRO_FIT_MIN_RATE_DEG_S = 3.0
#: an axis is observable with at least this many windows (GYRO_FIT_WINDOW_S each) of turning
GYRO_FIT_MIN_WINDOWS = 20


def fit_gyro_scale(nav, cal: Calibration) -> dict[str, dict]:
    """The gyro's scale per body axis against the firmware attitude, where it turns.

    Over consecutive windows of GYRO_FIT_WINDOW_S (none across a gap) the firmware's body
    rate is the rotation vector of R_start⁻¹·R_end over the window's length (R from roll,
    pitch, yaw as docs/conventions.md); the gyro's is its mean, minus the still bias. On
    the windows turning faster than GYRO_FIT_MIN_RATE_DEG_S about an axis, the ratio
    gyro / firmware is the least-squares slope through 0: 1 when the file's scale is
    right, negative when the axis's sign is flipped. For a raw-count column (a profile
    conversion) ``counts_per_deg_s`` = the profile's counts per °/s × the ratio. Axes with
    fewer than GYRO_FIT_MIN_WINDOWS such windows are left out (not observable)."""
    table, _ = replace_outliers(nav.table)
    need = ("gx", "gy", "gz", "roll", "pitch", "yaw")
    if not all(c in table for c in need):
        return {}
    t = table["t"].to_numpy(dtype=float)
    n = max(int(round(GYRO_FIT_WINDOW_S * cal.rate_hz)), 2)
    starts = np.arange(0, len(t) - n, n)
    period = float(np.median(np.diff(t)))
    ok_step = np.diff(t) < 3 * period
    clean = np.concatenate([[True], ok_step])
    whole = np.array([clean[s + 1: s + n + 1].all() for s in starts], dtype=bool)
    starts = starts[whole]
    if not len(starts):
        return {}
    rot = Rotation.from_euler("ZYX", table[["yaw", "pitch", "roll"]].to_numpy(dtype=float))
    span = t[starts + n] - t[starts]
    firmware_rate = (rot[starts].inv() * rot[starts + n]).as_rotvec() / span[:, None]
    gyro = table[["gx", "gy", "gz"]].to_numpy(dtype=float) - cal.bias("gyro")
    cums = np.vstack([np.zeros(3), np.nancumsum(gyro, axis=0)])
    gyro_rate = (cums[starts + n] - cums[starts]) / n
    out: dict[str, dict] = {}
    for k, axis in enumerate("xyz"):
        turning = np.abs(firmware_rate[:, k]) > math.radians(GYRO_FIT_MIN_RATE_DEG_S)
        if turning.sum() < GYRO_FIT_MIN_WINDOWS:
            continue
        w, g = firmware_rate[turning, k], gyro_rate[turning, k]
        ratio = float(np.dot(w, g) / np.dot(w, w))
        fit = {"ratio": ratio, "sign": 1 if ratio > 0 else -1, "windows": int(turning.sum()),
               "max_rate_deg_s": float(np.degrees(np.abs(w).max())),
               "rms_residual_deg_s": float(np.degrees(np.sqrt(np.mean((g - ratio * w) ** 2))))}
        conv = nav.conversions.get(f"g{axis}") if getattr(nav, "conversions", None) else None
        if conv is not None:
            nominal = math.radians(1.0) / abs(conv.si_per_count())     # the profile's counts per °/s
            fit["counts_per_deg_s"] = nominal * ratio * (1 if conv.sign > 0 else -1)
        out[axis] = fit
    return out


def format_calibration(cal: Calibration, t0: float) -> list[str]:
    """The calibration as lines for people (biases and noise in readable units)."""
    units = {"accel": ("mg", 1e3 / STANDARD_GRAVITY), "gyro": ("°/s", 180 / math.pi), "mag": ("µT", 1e6),
             "odometry": ("mm/s", 1e3), "firmware": ("°", 180 / math.pi)}
    lines = [f"still period {cal.still_start_s - t0:.2f}–{cal.still_end_s - t0:.2f} s at {cal.rate_hz:.1f} Hz"]
    for name, s in cal.sensors.items():
        unit, k = units[name]
        fmt = lambda v: ", ".join(f"{x * k:.4g}" for x in v)  # noqa: E731
        lines.append(f"  {name:9s} bias ({fmt(s.bias)}) {unit}   noise σ ({fmt(s.noise_std)}) {unit}   "
                     f"bias instability ({fmt(s.bias_instability)}) {unit}")
    for what, fc in cal.suggested_cutoffs_hz.items():
        lines.append(f"  noise-only {what} crossover {fc:.3f} Hz (an upper bound: motion adds error that still "
                     "data cannot show)")
    if cal.mag_hard_iron is not None:
        lines.append(f"  magnetometer hard-iron offset ({', '.join(f'{v * 1e6:.2f}' for v in cal.mag_hard_iron)}) µT")
    for axis, fit in (cal.gyro_scale or {}).items():
        counts = f", {fit['counts_per_deg_s']:.3f} counts per °/s" if "counts_per_deg_s" in fit else ""
        flipped = "  (sign opposite to the firmware attitude)" if fit["sign"] < 0 else ""
        lines.append(f"  gyro {axis} scale against the firmware attitude {fit['ratio']:.4f}{counts} over "
                     f"{fit['windows']} turning windows (up to {fit['max_rate_deg_s']:.0f} °/s){flipped}")
    if cal.complementary_x is not None:
        lines.append(f"  fitted to the holds: x = {cal.complementary_x:g}, w_tilt = {cal.w_tilt:g}, "
                     f"w_yaw = {cal.w_yaw:g}; hold RMS error {cal.fit_rmse_deg:.3f}°")
    return lines
