"""The navigation's noise model (``NavNoise``): how fast the integrated navigation's
relative motion drifts, used by the pose graph's navigation edges and method 4's
navigation/ICP fusion; from the still calibration's noise statistics
(``tofmap.nav.still_stats``) where there is one."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from tofmap.nav.calibration import Calibration


@dataclass
class NavNoise:
    """Error growth of the navigation's relative motion over Δt seconds (SI units).

    rotation σ_θ² = N_g²·Δt + (B_g·Δt)² + (s_g·|θ|)²                        (rad²)
    translation σ_t² = N_v²·Δt_m + (B_v·Δt_m)² + N_a²·Δt_s³/3 + (s_v·d)² + (σ_θ·d)²  (m²)
    with N_g (rad/s/√Hz) and B_g (rad/s) the gyro's white-noise density and bias
    instability, s_g its scale-factor uncertainty (fraction) over the turned angle θ;
    N_v (m/s/√Hz), B_v (m/s) the velocity source's, s_v its scale uncertainty over the
    distance d (m) moved, and the attitude error σ_θ tilting that distance. Δt_s is the
    part of Δt inside ``still_s``, where the navigation holds the velocity at zero
    (``tofmap.nav.complementary.velocity_position``): there its translation is zero and its
    error the rig's own motion, bounded by what the accelerometer cannot tell from its
    white noise N_a (m/s²/√Hz), doubly integrated (N_a²·Δt_s³/3); Δt_m = Δt − Δt_s.
    The ``*_bursts`` densities are the same sensors' with their bursts of larger noise
    (``tofmap.nav.still_stats.burst_sigma``; None: as the robust ones): the worst noise the still data showed,
    for method 4's innovation gate, while the robust densities weigh the fusion.
    The defaults stand where a recording has no still calibration."""

    gyro_density: float = float(np.radians(0.005))      # rad/s/√Hz
    gyro_bias: float = float(np.radians(0.01))          # rad/s
    #: scale-factor uncertainty: still data cannot show it; 1 % is typical of consumer MEMS gyros
    gyro_scale: float = 0.01
    velocity_density: float = 0.02                       # m/s/√Hz
    velocity_bias: float = 0.01                          # m/s
    velocity_scale: float = 0.05                         # optical-flow velocity scale uncertainty
    accel_density: float = 2e-3                          # m/s²/√Hz
    #: (start, end) s, camera clock: where the navigation holds the velocity at zero; None: nowhere
    still_s: tuple[float, float] | None = None
    source: str = "defaults"
    gyro_density_bursts: float | None = None             # rad/s/√Hz
    velocity_density_bursts: float | None = None         # m/s/√Hz
    accel_density_bursts: float | None = None            # m/s²/√Hz

    def information(self, relative: np.ndarray, dt_s: float, t_s: float | None = None,
                    bursts: bool = False) -> np.ndarray:
        """Diagonal Λ (6 × 6; 1/rad², 1/m²) of a navigation relative motion ``relative``
        (4 × 4) over the ``dt_s`` seconds ending at ``t_s`` (camera clock, as
        ``still_s``; None: not in a still period): rotation ω, then translation v,
        isotropic in each. ``bursts``: from the densities with the bursts (``with_bursts``;
        callers doing this per frame should hold ``with_bursts()`` instead)."""
        if bursts:
            return self.with_bursts().information(relative, dt_s, t_s)
        dt = max(float(dt_s), 1e-3)
        dt_still = 0.0
        if self.still_s is not None and t_s is not None:
            dt_still = max(0.0, min(float(t_s), self.still_s[1]) - max(float(t_s) - dt, self.still_s[0]))
        dt_move = dt - dt_still
        angle = float(np.linalg.norm(Rotation.from_matrix(relative[:3, :3], assume_valid=True).as_rotvec()))
        d = float(np.linalg.norm(relative[:3, 3]))
        var_rot = self.gyro_density ** 2 * dt + (self.gyro_bias * dt) ** 2 + (self.gyro_scale * angle) ** 2
        var_rot = max(var_rot, 1e-12)
        var_t = (self.velocity_density ** 2 * dt_move + (self.velocity_bias * dt_move) ** 2
                 + self.accel_density ** 2 * dt_still ** 3 / 3 + (self.velocity_scale * d) ** 2 + var_rot * d ** 2)
        var_t = max(var_t, 1e-12)
        return np.diag([1.0 / var_rot] * 3 + [1.0 / var_t] * 3)

    def with_bursts(self) -> "NavNoise":
        """The model with each white-noise density raised to its ``*_bursts`` value."""
        from dataclasses import replace

        return replace(self, **{k: max(getattr(self, k), getattr(self, k + "_bursts") or 0.0)
                                for k in ("gyro_density", "velocity_density", "accel_density")})

    @classmethod
    def from_calibration(cls, cal: Calibration | None, defaults: "NavNoise | None" = None,
                         still_s: tuple[float, float] | None = None) -> "NavNoise":
        """The model from a still calibration (gyro and odometry white-noise densities and
        bias instabilities, the accelerometer's density, worst axis), ``defaults``' values
        where it has none; the scale factors always come from ``defaults`` (still data
        cannot show them). ``still_s``: the interval (camera clock) over which the
        navigation held the velocity at zero (its own still period, not a calibration
        file's). The ``*_bursts`` densities: the calibration's with the bursts (at least
        the robust ones), the robust ones where it has none."""
        d = defaults or cls()

        def worst(sensor: str, what: str, default: float) -> tuple[float, bool]:
            s = cal.sensors.get(sensor) if cal is not None else None
            vals = np.abs(np.asarray(getattr(s, what), float)) if s is not None else np.array([np.nan])
            vals = vals[np.isfinite(vals)]
            return (float(vals.max()), True) if len(vals) and vals.max() > 0 else (default, False)

        got = [worst("gyro", "noise_density", d.gyro_density), worst("gyro", "bias_instability", d.gyro_bias),
               worst("odometry", "noise_density", d.velocity_density),
               worst("odometry", "bias_instability", d.velocity_bias), worst("accel", "noise_density", d.accel_density)]
        n_cal = sum(ok for _, ok in got)
        source = ("calibration" if n_cal == len(got) else "defaults" if n_cal == 0
                  else f"calibration ({n_cal}/{len(got)}), defaults")

        def with_bursts(sensor: str, robust: tuple[float, bool]) -> float:
            # only where the robust density is the calibration's: a default has no bursts measured
            return max(worst(sensor, "noise_density_with_bursts", robust[0])[0], robust[0]) if robust[1] else robust[0]

        return cls(got[0][0], got[1][0], d.gyro_scale, got[2][0], got[3][0], d.velocity_scale, got[4][0],
                   None if still_s is None else (float(still_s[0]), float(still_s[1])), source,
                   with_bursts("gyro", got[0]), with_bursts("odometry", got[2]), with_bursts("accel", got[4]))
