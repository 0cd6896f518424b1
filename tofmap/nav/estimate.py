"""From navdata to fused navigation states: outliers → calibration → filters →
attitude → velocity → position, restarted cleanly across gaps.

World frame of the estimate (docs/conventions.md): z up, origin at the body's
position at the first sample, yaw zero where the first firmware yaw (or, without
firmware, the first magnetometer heading) is zero.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy.integrate import cumulative_trapezoid
from scipy.spatial.transform import Rotation

from tofmap.errors import TofmapError
from tofmap.nav import attitude as att
from tofmap.nav.calibration import Calibration, calibrate_still
from tofmap.nav.config import NavConfig
from tofmap.nav.filters import iir_lowpass, moving_average, run_filter
from tofmap.nav.outliers import replace_outliers
from tofmap.read.navdata_text import NavData
from tofmap.units import STANDARD_GRAVITY

GRAVITY_W = np.array([0.0, 0.0, -STANDARD_GRAVITY])
#: AR.Drone control states in which the firmware attitude is the flying one
FLYING_STATES = {3, 4, 7, 9}


@dataclass
class NavResult:
    """Fused states and what went into them. ``states`` columns: t (s), roll, pitch,
    yaw (rad, ZYX), qx qy qz qw (R_WB), vx vy vz (m/s, world), x y z (m, world),
    segment (gap-free stretch). ``sources`` holds the single-source attitudes
    (gyro, accel_mag, firmware) and the fused one (complementary) at the same times."""

    states: pd.DataFrame
    sources: dict[str, Rotation]
    calibration: Calibration | None
    outliers: dict[str, dict[str, int]]
    gaps: list[tuple[float, float]]
    notes: list[str] = field(default_factory=list)

    def rotations(self) -> Rotation:
        return Rotation.from_quat(self.states[["qx", "qy", "qz", "qw"]].to_numpy())


def _columns(table: pd.DataFrame, cols: list[str]) -> np.ndarray:
    """A writable float copy of the columns (pandas may hand out read-only views)."""
    return np.array(table[cols].to_numpy(dtype=float), dtype=float)


def _has(table: pd.DataFrame, cols) -> bool:
    return all(c in table for c in cols) and all(table[c].notna().any() for c in cols)


def segments_between_gaps(t: np.ndarray, gap_s: float) -> list[slice]:
    """Index ranges with no step longer than ``gap_s`` (non-increasing steps split too)."""
    dt = np.diff(t)
    cuts = np.flatnonzero((dt > gap_s) | (dt <= 0)) + 1
    bounds = np.concatenate([[0], cuts, [len(t)]])
    return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b - a >= 2]


def _circular_mean(a: np.ndarray) -> float:
    return float(np.arctan2(np.nanmean(np.sin(a)), np.nanmean(np.cos(a))))


def firmware_attitude(table: pd.DataFrame, reference: Rotation, window: int) -> Rotation:
    """The firmware's roll/pitch/yaw as rotations, moving-averaged (``window`` samples,
    on sin/cos for yaw so the wrap does not smear), with the AR.Drone's jump at
    landed ↔ flying transitions removed: each control-state stretch is re-aligned so
    its offset to ``reference`` continues that of the stretch before."""
    roll = moving_average(table["roll"].to_numpy(float), window)
    pitch = moving_average(table["pitch"].to_numpy(float), window)
    yaw_raw = table["yaw"].to_numpy(float)
    yaw = np.arctan2(moving_average(np.sin(yaw_raw), window), moving_average(np.cos(yaw_raw), window))
    fw = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll]))
    if "state" not in table:
        return fw
    flying = np.isin(table["state"].to_numpy(), list(FLYING_STATES))
    changes = np.flatnonzero(np.diff(flying.astype(int))) + 1
    if not len(changes):
        return fw
    n = max(window, 20)
    corr = Rotation.identity(len(fw))
    total = Rotation.identity()
    bounds = np.concatenate([changes, [len(fw)]])
    for start, stop in zip(bounds[:-1], bounds[1:]):
        before = slice(max(start - n, 0), start)
        after = slice(start, min(start + n, stop))
        off_before = (reference[before] * fw[before].inv()).mean()
        off_after = (reference[after] * fw[after].inv()).mean()
        total = off_before * off_after.inv() * total  # undo the jump, keep the earlier offset
        corr[start:stop] = Rotation.concatenate([total] * (stop - start)) if stop > start else corr[start:stop]
    return corr * fw


def estimate_navigation(nav: NavData, config: NavConfig | None = None,
                        calibration: Calibration | None = None) -> NavResult:
    """Fuse a recording's navdata into attitude, velocity and position (complementary
    filters; ``config.method = "ekf"`` selects the Kalman filter instead)."""
    cfg = config or NavConfig()
    table = nav.table
    if nav.axes != "body":
        raise TofmapError(f"navigation needs body-axis navdata; {nav.path} is in {nav.axes} axes")
    if not _has(table, ("gx", "gy", "gz")) or not _has(table, ("ax", "ay", "az")):
        raise TofmapError("navigation needs gyroscope (gx gy gz) and accelerometer (ax ay az) columns",
                          path=nav.path)
    notes: list[str] = []
    clean, outliers = replace_outliers(table, window=cfg.outlier_window)
    rate = nav.rate_hz()
    if calibration is None and cfg.calibrate_from_still:
        try:
            calibration = calibrate_still(clean, rate)
        except TofmapError as exc:
            notes.append(f"no still calibration ({exc}); biases not removed")
    t = clean["t"].to_numpy(float)
    gyro = _columns(clean, ["gx", "gy", "gz"])
    acc = _columns(clean, ["ax", "ay", "az"])
    if calibration is not None:
        gyro = gyro - calibration.bias("gyro")
        acc = acc - calibration.bias("accel")
    mag = _columns(clean, ["mx", "my", "mz"]) if _has(clean, ("mx", "my", "mz")) and cfg.use_magnetometer \
        else None
    if mag is not None and calibration is not None and calibration.mag_hard_iron is not None:
        mag = mag - np.asarray(calibration.mag_hard_iron)
    have_fw = _has(clean, ("roll", "pitch", "yaw")) and cfg.firmware_w < 1.0
    segments = segments_between_gaps(t, cfg.gap_s)
    gaps = [(float(t[s.start - 1]), float(t[s.start])) for s in segments[1:]]
    if cfg.method == "ekf":
        from tofmap.nav.ekf import run_ekf

        return run_ekf(clean, t, gyro, acc, mag, segments, gaps, outliers, calibration, cfg, notes)

    # --- attitude, per gap-free segment ---------------------------------------------
    n = len(t)
    q = {k: np.full((n, 4), np.nan) for k in ("gyro", "accel_mag", "firmware", "complementary")}
    yaw0 = None
    fw_all = None
    if have_fw:
        fw_raw = _columns(clean, ["roll", "pitch", "yaw"])
        yaw0 = float(fw_raw[0, 2])
    for seg in segments:
        ts, f, w = t[seg], acc[seg], gyro[seg]
        head = slice(0, max(2, min(len(ts), int(0.5 * rate))))
        m = None if mag is None else mag[seg]
        roll0, pitch0 = att.tilt_from_accel(f[head].mean(axis=0, keepdims=True))
        yaw_offset = 0.0
        if m is not None:
            heading = att.heading_from_mag(m[head], np.full(len(m[head]), roll0[0]), np.full(len(m[head]), pitch0[0]))
            h0 = _circular_mean(heading)
            if yaw0 is None:
                yaw0 = h0
            yaw_offset = yaw0 - h0 if seg is segments[0] else yaw_offset_first
            if seg is segments[0]:
                yaw_offset_first = yaw_offset
        start_yaw = yaw0 if yaw0 is not None else 0.0
        if seg is not segments[0] and not np.isnan(q["complementary"][seg.start - 1]).any():
            start_yaw = Rotation.from_quat(q["complementary"][seg.start - 1]).as_euler("ZYX")[0]
        initial = Rotation.from_euler("ZYX", [start_yaw, pitch0[0], roll0[0]])
        r_gyro = att.integrate_gyro(ts, w, initial)
        fw_seg = None
        if have_fw:
            fw_seg = Rotation.from_euler("ZYX", fw_raw[seg][:, ::-1])
        yaw_fallback = (fw_seg.as_euler("ZYX")[:, 0] if fw_seg is not None
                        else r_gyro.as_euler("ZYX")[:, 0])
        r_meas = att.attitude_from_accel_mag(f, m, yaw_offset, yaw_fallback=yaw_fallback)
        trust = att.accel_trust(f, cfg.accel_trust_width_g)
        r_imu = att.complementary(r_gyro, r_meas, cfg.complementary_x, cfg.zero_phase, trust)
        q["gyro"][seg] = r_gyro.as_quat()
        q["accel_mag"][seg] = r_meas.as_quat()
        fused = r_imu
        if fw_seg is not None:
            r_fw = firmware_attitude(clean.iloc[seg], r_imu, cfg.firmware_window)
            q["firmware"][seg] = r_fw.as_quat()
            fused = att.blend(r_fw, r_imu, cfg.firmware_w)
        q["complementary"][seg] = fused.as_quat()
    valid = ~np.isnan(q["complementary"]).any(axis=1)
    if not valid.all():
        notes.append(f"{int((~valid).sum())} samples in stretches too short to filter; attitude held")
        q["complementary"] = pd.DataFrame(q["complementary"]).ffill().bfill().to_numpy()
    rot = Rotation.from_quat(q["complementary"])

    # --- velocity and position ---------------------------------------------------------
    vel, pos = velocity_position(clean, t, acc, rot, segments, calibration, cfg, rate)
    eul = rot.as_euler("ZYX")
    states = pd.DataFrame({"t": t, "roll": eul[:, 2], "pitch": eul[:, 1], "yaw": eul[:, 0]})
    states[["qx", "qy", "qz", "qw"]] = rot.as_quat()
    states[["vx", "vy", "vz"]] = vel
    states[["x", "y", "z"]] = pos
    seg_id = np.zeros(n, dtype=int)
    for k, seg in enumerate(segments):
        seg_id[seg] = k
    states["segment"] = seg_id
    sources = {k: Rotation.from_quat(pd.DataFrame(v).ffill().bfill().to_numpy())
               for k, v in q.items() if not np.isnan(v).all()}
    return NavResult(states, sources, calibration, outliers, gaps, notes)


def velocity_position(table: pd.DataFrame, t: np.ndarray, acc: np.ndarray, rot: Rotation, segments: list[slice],
                      calibration: Calibration | None, cfg: NavConfig, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """World velocity and position: integrated acceleration (R·f + g) complemented by
    the odometry velocity (horizontal) and the ultrasonic altitude (vertical) with the
    velocity weight ``cfg.velocity_y``; zero velocity over the still period."""
    n = len(t)
    a_w = rot.apply(acc) + GRAVITY_W
    have_odo = _has(table, ("vx", "vy")) and cfg.velocity_y > 0
    odo_w = None
    if have_odo:
        vb = np.column_stack([table["vx"].to_numpy(float), table["vy"].to_numpy(float), np.zeros(n)])
        if calibration is not None:
            vb[:, :2] -= calibration.bias("odometry")[:2]
        odo_w = rot.apply(np.nan_to_num(vb))
    still_end = calibration.still_end_s if calibration is not None else -math.inf
    alt = table["altitude"].to_numpy(float) if _has(table, ("altitude",)) and cfg.use_altitude else None
    vel = np.zeros((n, 3))
    pos = np.zeros((n, 3))
    alpha = 1.0 - cfg.velocity_y
    for seg in segments:
        ts = t[seg]
        a = a_w[seg].copy()
        still = ts <= still_end
        a[still] = 0.0
        v0 = vel[seg.start - 1] if seg.start > 0 else np.zeros(3)
        v_int = v0 + cumulative_trapezoid(a, ts, axis=0, initial=0.0)
        v = v_int.copy()
        if odo_w is not None:
            err = odo_w[seg][:, :2] - v_int[:, :2]
            err[still] = -v_int[still, :2]
            v[:, :2] += run_filter(np.array([1.0 - alpha]), np.array([1.0, -alpha]), err, cfg.zero_phase)
        v[still] = 0.0
        p0 = pos[seg.start - 1] if seg.start > 0 else np.zeros(3)
        p = p0 + cumulative_trapezoid(v, ts, axis=0, initial=0.0)
        if alt is not None:
            a_seg = alt[seg]
            ok = np.isfinite(a_seg)
            if ok.any():
                base = alt[np.isfinite(alt)][0]
                z_meas = np.where(ok, a_seg - base, np.interp(ts, ts[ok], a_seg[ok] - base))
                err = z_meas - p[:, 2]
                p[:, 2] += run_filter(np.array([1.0 - alpha]), np.array([1.0, -alpha]), err, cfg.zero_phase)
        vel[seg], pos[seg] = v, p
    return vel, pos
