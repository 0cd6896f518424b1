"""The still data's robust white-noise σ and its σ with the bursts, and the navigation
noise model's still term and burst densities."""
import math

import numpy as np
import pytest

from tofmap.nav.calibration import Calibration, SensorCalibration
from tofmap.nav.noise import NavNoise
from tofmap.nav.still_stats import burst_sigma, noise_stats, white_sigma


def _bursty(rng, n=6000, sigma=1.0, burst_sigma=20.0, bursts=4, length=200):
    """White noise σ with ``bursts`` stretches of ``length`` samples of σ·burst_sigma
    added (13 % of the samples by default, like the simulated odometry's still period)."""
    x = rng.standard_normal(n) * sigma
    burst = np.zeros(n, bool)
    for s in rng.choice(np.arange(0, n - length, length), bursts, replace=False):
        burst[s:s + length] = True
    return x + np.where(burst, rng.standard_normal(n) * sigma * burst_sigma, 0.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_white_sigma_recovers_the_white_noise_under_bursts(seed):
    rng = np.random.default_rng(seed)
    x = _bursty(rng)
    plain = np.diff(x).std(ddof=1) / math.sqrt(2)
    assert plain > 4.0                                   # the plain std is the bursts'
    assert white_sigma(x) == pytest.approx(1.0, rel=0.06)
    stats = noise_stats(x, 200.0)
    assert stats.noise_density == pytest.approx(1.0 / math.sqrt(200.0), rel=0.06)
    assert stats.std_with_bursts == pytest.approx(plain) == burst_sigma(x)   # the bursts kept alongside
    assert stats.density_with_bursts == pytest.approx(plain / math.sqrt(200.0))


def test_white_sigma_of_clean_noise_and_slow_drift():
    rng = np.random.default_rng(3)
    t = np.arange(20000) / 200.0
    x = 0.5 * rng.standard_normal(len(t)) + 0.3 * np.sin(2 * math.pi * t / 40.0)  # a slow bias wander
    assert white_sigma(x) == pytest.approx(0.5, rel=0.03)


def test_white_sigma_of_coarsely_quantised_data_falls_back_to_the_std():
    x = np.zeros(1000)
    x[::50] = 1.0                                        # most differences zero: MAD 0
    assert white_sigma(x) == pytest.approx(np.diff(x).std(ddof=1) / math.sqrt(2))
    assert white_sigma(np.zeros(100)) == 0.0
    assert math.isnan(white_sigma(np.zeros(2)))


def test_still_period_makes_the_translation_near_exact():
    noise = NavNoise(velocity_density=1e-3, velocity_bias=1e-3, accel_density=2e-3, still_s=(10.0, 40.0))
    rel, dt = np.eye(4), 0.2
    sigma = lambda t: 1.0 / math.sqrt(noise.information(rel, dt, t)[3, 3])  # noqa: E731
    moving = math.sqrt(1e-6 * dt + (1e-3 * dt) ** 2)
    still = 2e-3 * dt ** 1.5 / math.sqrt(3)
    assert sigma(None) == pytest.approx(moving)
    assert sigma(5.0) == pytest.approx(moving)           # before the still period
    assert sigma(20.0) == pytest.approx(still)           # inside: velocity held at zero
    assert sigma(40.1) == pytest.approx(math.sqrt(1e-6 * 0.1 + (1e-3 * 0.1) ** 2 + 4e-6 * 0.1 ** 3 / 3))
    assert sigma(41.0) == pytest.approx(moving)
    # the rotation does not depend on it
    np.testing.assert_allclose(noise.information(rel, dt, 20.0)[:3, :3], noise.information(rel, dt)[:3, :3])


def test_from_calibration_takes_the_accelerometer_and_the_still_period():
    def sensor(density):
        return SensorCalibration([0.0] * 3, [0.0] * 3, density, [1e-4] * 3, [1.0] * 3, [[0.0, 0.0]] * 3)

    cal = Calibration(0.0, 30.0, 200.0, {"gyro": sensor([1e-5] * 3), "odometry": sensor([1e-3, 2e-3, 0.0]),
                                         "accel": sensor([3e-4, 4e-5, 2.4e-3])})
    noise = NavNoise.from_calibration(cal, still_s=(0.012, 30.012))
    assert noise.source == "calibration"
    assert noise.velocity_density == 2e-3 and noise.accel_density == 2.4e-3
    assert noise.still_s == (0.012, 30.012)
    assert NavNoise.from_calibration(cal).still_s is None
    partial = NavNoise.from_calibration(Calibration(0.0, 30.0, 200.0, {"gyro": sensor([1e-5] * 3)}))
    assert partial.source == "calibration (2/5), defaults" and partial.accel_density == NavNoise().accel_density


def test_burst_densities_widen_only_the_gates_model():
    """The calibration's burst densities reach ``information(bursts=True)`` only; where a
    sensor's density is a default, its burst density is that default (none measured)."""
    def sensor(density, bursts):
        return SensorCalibration([0.0] * 3, [0.0] * 3, density, [1e-4] * 3, [1.0] * 3, [[0.0, 0.0]] * 3,
                                 noise_density_with_bursts=bursts)

    cal = Calibration(0.0, 30.0, 200.0, {"gyro": sensor([1e-5] * 3, [1e-5] * 3),
                                         "odometry": sensor([1e-3, 1e-3, 0.0], [7e-3, 7e-3, 0.0])})
    noise = NavNoise.from_calibration(cal)
    assert noise.velocity_density == 1e-3 and noise.velocity_density_bursts == 7e-3
    assert noise.accel_density_bursts == noise.accel_density == NavNoise().accel_density   # a default
    rel = np.eye(4)
    rel[0, 3] = 0.01
    robust, wide = noise.information(rel, 0.2), noise.information(rel, 0.2, bursts=True)
    np.testing.assert_allclose(wide[:3, :3], robust[:3, :3])
    assert 1.0 / wide[3, 3] > 10 * (1.0 / robust[3, 3])          # the white-noise term 49× over 0.2 s
    old = Calibration(0.0, 30.0, 200.0, {"odometry": sensor([1e-3] * 3, [])})   # a file without them
    assert NavNoise.from_calibration(old).velocity_density_bursts == 1e-3
