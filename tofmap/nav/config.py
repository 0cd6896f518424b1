"""The navigation stage's settings, with their defaults (SI units, weights per sample)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class NavConfig:
    """Settings of ``tofmap.nav.estimate.estimate_navigation``.

    Weights are per sample, as in the study: ``complementary_x`` is the weight of the
    accelerometer/magnetometer attitude against the integrated gyro (x in the study's
    eq. 7; α = 1 − x; 0.002 is a 0.064 Hz crossover at 200 Hz); ``w_tilt`` and ``w_yaw``
    weigh that IMU attitude against the firmware estimate (w in eq. 8, split into the
    tilt and the heading part of the difference rotation; 1 ignores the firmware);
    ``velocity_y`` weighs odometry/altitude against integrated acceleration.
    The defaults were chosen on the simulated flight, workspace and yaw-hold
    recordings and the real AR.Drone flight together (docs/navigation.md); the IMU
    tilt beat the firmware's on all of them, hence ``w_tilt = 1``. ``tofmap calibrate``
    fits x and both w from holds of known attitude.
    """

    method: str = "complementary"          # or "ekf"
    outlier_window: int = 100              # samples averaged to replace an outlier
    calibrate_from_still: bool = True      # detect the still period and remove biases
    zero_phase: bool = True                # offline: filters run forward and backward
    gap_s: float = 0.1                     # a step longer than this restarts the filters
    complementary_x: float = 0.002
    velocity_aided_tilt: bool = True       # remove odometry-derived acceleration before taking tilt
    w_tilt: float = 1.0                    # IMU weight against the firmware for roll and pitch
    w_yaw: float = 0.5                     # … and for yaw
    firmware_window: int = 5               # moving-average samples on the firmware attitude
    accel_trust_width_g: float = 0.1       # |f| this far from 1 g: accelerometer tilt untrusted
    velocity_y: float = 0.01
    use_magnetometer: bool = True
    use_altitude: bool = True
