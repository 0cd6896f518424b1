"""Navdata synthesis (AR.Drone 2.0 style, 200 Hz) from the true motion, by physics:
accelerometer f_B = R_WBᵀ (a_W − g_W), gyroscope ω_B, magnetometer R_WBᵀ m_W, firmware
attitude, visual-odometry velocity (body axes), ultrasonic altitude (ray cast along
−z_W), each with the errors of ``SimConfig``. All values SI (see docs/conventions.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import pandas as pd

from tofmap.sim.config import SimConfig
from tofmap.sim.motion import LANDED, Motion
from tofmap.sim.scenes import Scene
from tofmap.units import STANDARD_GRAVITY, wrap_angle

G = STANDARD_GRAVITY
DEG = np.pi / 180.0

#: navdata.txt columns and their file units
FILE_UNITS = {"t": "s", "state": "", "roll": "deg", "pitch": "deg", "yaw": "deg",
              "ax": "g", "ay": "g", "az": "g", "gx": "deg/s", "gy": "deg/s", "gz": "deg/s",
              "mx": "uT", "my": "uT", "mz": "uT", "vx": "mm/s", "vy": "mm/s", "vz": "mm/s",
              "altitude": "mm"}

#: outliers go beyond the study's plausible ranges × 1.25 (SI): |roll|, |pitch| > 37.5°,
#: |ax|, |ay| > 0.3125 g, az outside 0.6875–1.3125 g, |gx|, |gy|, |gz| > 125 °/s
OUTLIER_LIMITS = {"roll": 37.5 * DEG, "pitch": 37.5 * DEG, "ax": 0.3125 * G, "ay": 0.3125 * G,
                  "az": (0.6875 * G, 1.3125 * G), "gx": 125 * DEG, "gy": 125 * DEG, "gz": 125 * DEG}


def earth_field(cfg: SimConfig) -> np.ndarray:
    """m_W (T): total intensity, inclination below the horizon, declination from +x."""
    c = cfg.imu
    inc, dec = np.radians(c.mag_inclination_deg), np.radians(c.mag_declination_deg)
    return c.mag_field_uT * 1e-6 * np.array([np.cos(inc) * np.cos(dec), np.cos(inc) * np.sin(dec), -np.sin(inc)])


def altitude(raycaster: o3d.t.geometry.RaycastingScene, positions: np.ndarray) -> np.ndarray:
    """Distance (m) along −z_W from each position (N, 3) to the first surface (inf: none)."""
    rays = np.zeros((len(positions), 6), np.float32)
    rays[:, :3] = positions
    rays[:, 5] = -1.0
    return raycaster.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)


@dataclass
class Navdata:
    """Synthetic navdata: ``table`` in SI with column ``t`` (navdata clock, s) first;
    ``true_t`` the true sample times (s); ``injected`` what was added (for [simulation])."""

    table: pd.DataFrame
    true_t: np.ndarray
    injected: dict


def _outlier_values(rng: np.random.Generator, col: str, n: int) -> np.ndarray:
    """n values beyond OUTLIER_LIMITS[col] (SI)."""
    lim = OUTLIER_LIMITS[col]
    if col == "az":
        low = rng.uniform(0.0, lim[0] - 0.05 * G, n)
        high = rng.uniform(lim[1] + 0.05 * G, 2.5 * G, n)
        return np.where(rng.random(n) < 0.5, low, high)
    return rng.choice([-1.0, 1.0], n) * rng.uniform(1.1 * lim, 3.0 * lim, n)


def synthesize(motion: Motion, scene: Scene, cfg: SimConfig, rng: np.random.Generator,
               duration_s: float) -> Navdata:
    """Navdata over true time t0 + [0, duration_s] at cfg.clock.navdata_rate_hz."""
    clk, imu, att, vo = cfg.clock, cfg.imu, cfg.attitude, cfg.odometry
    dt = 1.0 / clk.navdata_rate_hz
    tau = np.arange(int(np.floor(duration_s * clk.navdata_rate_hz + 1e-9)) + 1) * dt
    n = len(tau)
    R = motion.rotation(tau)
    Rinv = R.inv()
    euler = motion.euler(tau)
    state = motion.state(tau)
    inj: dict = {}

    def noise(sigma) -> np.ndarray:
        return rng.standard_normal((n, 3)) * np.asarray(sigma, float)

    accel_bias = rng.standard_normal(3) * np.asarray(imu.accel_bias_g) * G
    gyro_bias = rng.standard_normal(3) * np.asarray(imu.gyro_bias_deg_s) * DEG
    hard_iron = rng.standard_normal(3) * np.asarray(imu.mag_hard_iron_uT) * 1e-6
    def walk(sigma_per_sqrt_s: float) -> np.ndarray:
        return np.cumsum(rng.standard_normal((n, 3)), axis=0) * sigma_per_sqrt_s * np.sqrt(dt)

    acc = motion.specific_force(tau) + accel_bias + walk(imu.accel_bias_walk_g_sqrt_s) * G \
        + noise(imu.accel_noise_g) * G
    gyro_scale = 1.0 + rng.standard_normal(3) * imu.gyro_scale_error
    gyro = motion.body_rate(tau) * gyro_scale + gyro_bias + walk(imu.gyro_bias_walk_deg_s_sqrt_s) * DEG \
        + noise(imu.gyro_noise_deg_s) * DEG
    mag = Rinv.apply(earth_field(cfg)) + hard_iron + noise(imu.mag_noise_uT) * 1e-6
    inj.update(accel_bias_g=(accel_bias / G).tolist(), gyro_bias_deg_s=(gyro_bias / DEG).tolist(),
               gyro_scale=gyro_scale.tolist(),
               mag_hard_iron_uT=(hard_iron * 1e6).tolist(), earth_field_uT=(earth_field(cfg) * 1e6).tolist())

    # firmware attitude: slow sinusoidal roll/pitch error, yaw random walk, take-off jump
    periods = rng.uniform(*att.slow_period_s, 2)
    phases = rng.uniform(0, 2 * np.pi, 2)
    slow = att.slow_error_deg * DEG * np.sin(2 * np.pi * tau[:, None] / periods + phases)
    walk = np.cumsum(rng.standard_normal(n)) * att.yaw_walk_deg_sqrt_s * DEG * np.sqrt(dt)
    jump = rng.choice([-1.0, 1.0], 3) * np.array([att.takeoff_yaw_jump_deg, att.takeoff_tilt_jump_deg,
                                                  att.takeoff_tilt_jump_deg]) * DEG
    takeoff = motion.events.get("takeoff")
    after = (tau >= takeoff) if takeoff is not None else np.zeros(n, bool)
    fw = noise(att.noise_deg) * DEG                                        # roll, pitch, yaw
    roll = euler[:, 2] + slow[:, 0] + fw[:, 0] + after * jump[2]
    pitch = euler[:, 1] + slow[:, 1] + fw[:, 1] + after * jump[1]
    yaw = wrap_angle(euler[:, 0] + walk + fw[:, 2] + after * jump[0])
    inj.update(attitude_slow_period_s=periods.tolist(), attitude_slow_phase_rad=phases.tolist(),
               yaw_walk_end_deg=float(walk[-1] / DEG))
    if takeoff is not None:
        inj.update(takeoff_jump_yaw_pitch_roll_deg=(jump / DEG).tolist())

    # visual odometry (body x, y), zero while landed
    v_b = Rinv.apply(motion.position(tau, 1))[:, :2]
    vo_bias = rng.standard_normal(2) * vo.bias_mm_s * 1e-3
    bursts = rng.poisson(vo.burst_rate_hz * duration_s)
    starts = np.sort(rng.uniform(0, duration_s, bursts))
    lengths = rng.uniform(*vo.burst_duration_s, bursts)
    in_burst = np.zeros(n, bool)
    for s, d in zip(starts, lengths):
        in_burst |= (tau >= s) & (tau < s + d)
    sigma = np.where(in_burst, vo.burst_noise_mm_s, vo.noise_mm_s)[:, None] * 1e-3
    v_b = np.where((state == LANDED)[:, None], 0.0, v_b + vo_bias + rng.standard_normal((n, 2)) * sigma)
    inj.update(vo_bias_mm_s=(vo_bias * 1e3).tolist(), vo_bursts=int(bursts),
               vo_burst_start_t=(clk.t0 + starts).tolist(), vo_burst_duration_s=lengths.tolist())

    alt = altitude(scene.raycaster, motion.position(tau)) + rng.standard_normal(n) * cfg.altimeter.noise_m
    if cfg.altimeter.resolution_m > 0:
        alt = np.round(alt / cfg.altimeter.resolution_m) * cfg.altimeter.resolution_m

    table = pd.DataFrame({
        "t": clk.t0 + tau + np.clip(rng.standard_normal(n) * clk.navdata_jitter_s, -0.4 * dt, 0.4 * dt),
        "state": state, "roll": roll, "pitch": pitch, "yaw": yaw,
        "ax": acc[:, 0], "ay": acc[:, 1], "az": acc[:, 2],
        "gx": gyro[:, 0], "gy": gyro[:, 1], "gz": gyro[:, 2],
        "mx": mag[:, 0], "my": mag[:, 1], "mz": mag[:, 2],
        "vx": v_b[:, 0], "vy": v_b[:, 1], "vz": np.zeros(n), "altitude": alt})
    counts = {}
    for col in OUTLIER_LIMITS:
        hit = np.flatnonzero(rng.random(n) < cfg.outliers.prob)
        table.loc[hit, col] = _outlier_values(rng, col, len(hit))
        counts[col] = int(len(hit))
    inj["outliers"] = counts
    return Navdata(table, clk.t0 + tau, inj)
