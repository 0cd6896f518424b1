"""The navigation stage's settings, with their defaults (SI units, weights per sample)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class NavConfig:
    """Settings of ``tofmap.nav.estimate.estimate_navigation``.

    Weights are per 200 Hz sample, as in the study: ``complementary_x`` is the weight of
    the accelerometer/magnetometer attitude against the integrated gyro (x in the
    study's eq. 7; α = 1 − x, 0.002 ≈ 0.06 Hz crossover at 200 Hz), ``firmware_w`` the
    weight of that IMU attitude against the firmware estimate (w in eq. 8; 1 ignores
    the firmware), ``velocity_y`` the weight of odometry/altitude against integrated
    acceleration.
    """

    method: str = "complementary"          # or "ekf"
    outlier_window: int = 100              # samples averaged to replace an outlier
    calibrate_from_still: bool = True      # detect the still period and remove biases
    zero_phase: bool = True                # offline: filters run forward and backward
    gap_s: float = 0.1                     # a step longer than this restarts the filters
    complementary_x: float = 0.002
    firmware_w: float = 0.5
    firmware_window: int = 5               # moving-average samples on the firmware attitude
    accel_trust_width_g: float = 0.1       # |f| this far from 1 g: accelerometer tilt untrusted
    velocity_y: float = 0.01
    use_magnetometer: bool = True
    use_altitude: bool = True
