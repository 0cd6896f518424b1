"""Simulator settings: every noise figure, bias and rate the simulator injects.

Units are in the field names (``_m``, ``_g``, ``_deg``, ``_deg_s``, ``_uT``, ``_mm_s``,
``_s``, ``_hz``); the sources of the defaults are in docs/simulation.md.
``SimConfig.noiseless()`` switches every random error off (geometry stays exact).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class CameraConfig:
    """pmd Pico Flexx: pinhole 224 × 171, 62° × 45°, 0.1–4 m, 5 FPS."""

    width: int = 224
    height: int = 171
    fov_deg: tuple[float, float] = (62.0, 45.0)
    range_m: tuple[float, float] = (0.1, 4.0)
    fps: float = 5.0
    #: camera → body, row-major 4 × 4 (default: looking along body +x)
    T_body_camera: tuple[tuple[float, ...], ...] = ((0.0, 0.0, 1.0, 0.0), (-1.0, 0.0, 0.0, 0.0),
                                                    (0.0, -1.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    #: radial depth noise σ = depth_noise_m + depth_noise_rel · range
    depth_noise_m: float = 0.001
    depth_noise_rel: float = 0.005
    #: a pixel whose 3 × 3 neighbourhood spans more than this range is a depth edge …
    flying_pixel_jump_m: float = 0.10
    #: … and with this probability gets a range mixed between foreground and background
    flying_pixel_prob: float = 0.3
    #: probability that a valid pixel drops out at random
    dropout_prob: float = 0.005
    #: amplitude (gray value) of a reflectivity-1 surface at 1 m, normal incidence
    amplitude_at_1m: float = 1000.0
    amplitude_noise: float = 0.3           # additive σ, gray values
    amplitude_noise_rel: float = 0.02      # multiplicative σ
    #: pixels below this amplitude are invalid (dark surfaces drop out)
    amplitude_min: float = 3.0
    #: confidence rises linearly from 0 at amplitude_min to 1 at this amplitude
    amplitude_full_confidence: float = 60.0
    #: write the amplitude image into each frame (a third of a frame's size on disk)
    write_amplitude: bool = True

    @property
    def fx(self) -> float:
        return self.width / 2.0 / math.tan(math.radians(self.fov_deg[0] / 2.0))

    @property
    def fy(self) -> float:
        return self.height / 2.0 / math.tan(math.radians(self.fov_deg[1] / 2.0))

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2.0

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2.0


@dataclass(frozen=True)
class ImuConfig:
    """Accelerometer, gyroscope and magnetometer (body axes). Biases are drawn once a
    run, each axis N(0, σ); noise is white, per sample."""

    accel_noise_g: Vec3 = (0.00046, 0.000055, 0.0035)
    accel_bias_g: Vec3 = (0.02, 0.02, 0.04)
    gyro_noise_deg_s: Vec3 = (0.042, 0.043, 0.050)
    gyro_bias_deg_s: Vec3 = (0.05, 0.05, 0.05)
    #: in-run bias drift: random walk of the gyro / accelerometer bias, σ per √s
    gyro_bias_walk_deg_s_sqrt_s: float = 0.001
    accel_bias_walk_g_sqrt_s: float = 0.0001
    #: scale-factor error of each gyro axis, drawn per run as N(0, σ) (1 % is typical for
    #: consumer MEMS; the real AR.Drone flight's gyro yaw runs ~1.3 % off OptiTrack's)
    gyro_scale_error: float = 0.01
    #: earth field: total intensity, inclination (downward), declination (from +x)
    mag_field_uT: float = 48.0
    mag_inclination_deg: float = 60.0
    mag_declination_deg: float = 0.0
    mag_hard_iron_uT: Vec3 = (5.0, 5.0, 5.0)
    mag_noise_uT: Vec3 = (0.4, 0.4, 0.4)


@dataclass(frozen=True)
class AttitudeConfig:
    """Firmware roll/pitch/yaw: truth + slow error + white noise (+ take-off jump)."""

    noise_deg: Vec3 = (0.0034, 0.0010, 0.0103)          # roll, pitch, yaw
    #: roll and pitch: a sinusoidal error of this amplitude, random period and phase
    slow_error_deg: float = 0.3
    slow_period_s: tuple[float, float] = (40.0, 120.0)
    #: yaw: random walk, σ per √s
    yaw_walk_deg_sqrt_s: float = 0.05
    #: step added at take-off (flight), random sign: yaw, and roll/pitch each
    takeoff_yaw_jump_deg: float = 6.0
    takeoff_tilt_jump_deg: float = 0.5


@dataclass(frozen=True)
class OdometryConfig:
    """Visual-odometry velocity vx, vy (body axes); vz is always 0, and vx = vy = 0
    while landed, as on the AR.Drone."""

    noise_mm_s: float = 15.0
    bias_mm_s: float = 10.0                 # per-run σ, each axis
    #: unstable bursts: Poisson rate, duration range and noise σ during a burst
    burst_rate_hz: float = 1.0 / 45.0
    burst_duration_s: tuple[float, float] = (0.5, 2.0)
    burst_noise_mm_s: float = 300.0


@dataclass(frozen=True)
class AltimeterConfig:
    """Ultrasonic altitude: distance along −z_W from the body to the scene."""

    noise_m: float = 0.003
    resolution_m: float = 0.001


@dataclass(frozen=True)
class ClockConfig:
    """Clocks: navdata stamps = true time + jitter; camera stamps = true time +
    camera_offset_s + jitter. t0 is the true time of the first navdata sample."""

    t0: float = 1_700_000_000.0
    navdata_rate_hz: float = 200.0
    navdata_jitter_s: float = 0.0002
    camera_offset_s: float = 0.012
    camera_jitter_s: float = 0.001


@dataclass(frozen=True)
class OutlierConfig:
    """Rare outliers beyond the study's ranges × 1.25 on roll, pitch, ax…az, gx…gz."""

    prob: float = 2e-4                      # per sample, per column


@dataclass(frozen=True)
class SimConfig:
    camera: CameraConfig = field(default_factory=CameraConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    attitude: AttitudeConfig = field(default_factory=AttitudeConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    altimeter: AltimeterConfig = field(default_factory=AltimeterConfig)
    clock: ClockConfig = field(default_factory=ClockConfig)
    outliers: OutlierConfig = field(default_factory=OutlierConfig)

    @classmethod
    def noiseless(cls) -> "SimConfig":
        """Every noise, bias, jitter, outlier, dropout, flying pixel and firmware error
        off; range limits, amplitude threshold and the camera clock offset stay."""
        d, zero = cls(), (0.0, 0.0, 0.0)
        return cls(
            camera=replace(d.camera, depth_noise_m=0.0, depth_noise_rel=0.0, flying_pixel_prob=0.0,
                           dropout_prob=0.0, amplitude_noise=0.0, amplitude_noise_rel=0.0),
            imu=replace(d.imu, accel_noise_g=zero, accel_bias_g=zero, gyro_noise_deg_s=zero,
                        gyro_bias_deg_s=zero, gyro_bias_walk_deg_s_sqrt_s=0.0, accel_bias_walk_g_sqrt_s=0.0,
                        gyro_scale_error=0.0,
                        mag_hard_iron_uT=zero, mag_noise_uT=zero),
            attitude=replace(d.attitude, noise_deg=zero, slow_error_deg=0.0,
                             yaw_walk_deg_sqrt_s=0.0, takeoff_yaw_jump_deg=0.0, takeoff_tilt_jump_deg=0.0),
            odometry=replace(d.odometry, noise_mm_s=0.0, bias_mm_s=0.0, burst_rate_hz=0.0),
            altimeter=replace(d.altimeter, noise_m=0.0, resolution_m=0.0),
            clock=replace(d.clock, navdata_jitter_s=0.0, camera_jitter_s=0.0),
            outliers=OutlierConfig(prob=0.0),
        )
