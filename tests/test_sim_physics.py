"""The simulated IMU is consistent with the ground truth: integrating noiseless gyro
and accelerometer readings from the true initial state reproduces the trajectory."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tofmap.read.navdata_text import read_navdata_text, write_navdata_text
from tofmap.sim import SimConfig, scenes, sensors
from tofmap.sim.motion import body_rate, build_motion
from tofmap.units import STANDARD_GRAVITY


def integrate_imu(t, gyro, accel, R0, p0, v0):
    """Strapdown integration: attitude by RK4 on the quaternion (ω at the half step
    from cubic interpolation of the samples), velocity and position by the trapezoid rule."""
    n = len(t)
    q = np.empty((n, 4))
    q[0] = R0.as_quat()[[3, 0, 1, 2]]                      # w, x, y, z

    def qdot(qq, w):
        qw, qx, qy, qz = qq
        wx, wy, wz = w
        return 0.5 * np.array([-qx * wx - qy * wy - qz * wz, qw * wx + qy * wz - qz * wy,
                               qw * wy - qx * wz + qz * wx, qw * wz + qx * wy - qy * wx])

    pad = np.vstack([2 * gyro[0] - gyro[1], gyro, 2 * gyro[-1] - gyro[-2]])
    mid = (-pad[:-3] + 9 * pad[1:-2] + 9 * pad[2:-1] - pad[3:]) / 16.0   # ω at t_i + dt/2
    for i in range(n - 1):
        h = t[i + 1] - t[i]
        k1 = qdot(q[i], gyro[i])
        k2 = qdot(q[i] + h / 2 * k1, mid[i])
        k3 = qdot(q[i] + h / 2 * k2, mid[i])
        k4 = qdot(q[i] + h * k3, gyro[i + 1])
        qn = q[i] + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        q[i + 1] = qn / np.linalg.norm(qn)
    R = Rotation.from_quat(q[:, [1, 2, 3, 0]])
    a = R.apply(accel) + np.array([0.0, 0.0, -STANDARD_GRAVITY])
    dt = np.diff(t)[:, None]
    v = np.vstack([v0, v0 + np.cumsum(dt * (a[1:] + a[:-1]) / 2, axis=0)])
    p = np.vstack([p0, p0 + np.cumsum(dt * (v[1:] + v[:-1]) / 2, axis=0)])
    return R, p


@pytest.mark.parametrize("scenario", ["flight", "hallway"])
def test_integrated_imu_reproduces_ground_truth(scenario, tmp_path):
    """Through navdata.txt (file units and precision included)."""
    cfg = SimConfig.noiseless()
    motion = build_motion(scenario, still_s=2.0)
    scene = scenes.room() if scenario == "flight" else scenes.hallway()
    nav = sensors.synthesize(motion, scene, cfg, np.random.default_rng(0), motion.duration_s)
    write_navdata_text(tmp_path / "navdata.txt", nav.table, sensors.FILE_UNITS)
    tab = read_navdata_text(tmp_path / "navdata.txt").table
    tau = tab["t"].to_numpy() - cfg.clock.t0
    np.testing.assert_allclose(tau, nav.true_t - cfg.clock.t0, atol=1e-6)       # no jitter
    gyro = np.array(tab[["gx", "gy", "gz"]], dtype=float)
    accel = np.array(tab[["ax", "ay", "az"]], dtype=float)
    R, p = integrate_imu(tau, gyro, accel, motion.rotation(tau[:1])[0], motion.position(tau[:1])[0],
                         motion.position(tau[:1], 1)[0])
    truth = motion.trajectory(0.0, tau)
    att_err = np.degrees(np.linalg.norm((truth.rotations.inv() * R).as_rotvec(), axis=1))
    pos_err = np.linalg.norm(p - truth.positions, axis=1)
    assert att_err.max() < 0.05
    assert pos_err.max() < 0.01


def test_body_rate_matches_finite_differences_of_rotations():
    motion = build_motion("flight", still_s=1.0)
    tau = np.linspace(1.0, motion.duration_s - 1.0, 400)
    h = 1e-4
    dR = motion.rotation(tau - h).inv() * motion.rotation(tau + h)
    np.testing.assert_allclose(dR.as_rotvec() / (2 * h), motion.body_rate(tau), atol=1e-7)


def test_flight_attitude_is_quadrotor_consistent():
    """Thrust axis z_B ∥ a_W + g·e_z, so the specific force has no body x, y part."""
    motion = build_motion("flight", still_s=1.0)
    tau = np.linspace(0.0, motion.duration_s, 3000)
    f = motion.specific_force(tau)
    assert np.abs(f[:, :2]).max() < 1e-3 * np.abs(f[:, 2]).min()
    tilt = np.degrees(np.abs(motion.euler(tau)[:, 1:])).max()
    assert 1.0 < tilt < 10.0                                   # really manoeuvres, gently
    p = motion.position(tau)
    assert p[:, 2].max() == pytest.approx(1.2, abs=1e-3) and p[:, 2].min() == pytest.approx(0.1, abs=1e-3)
    assert set(motion.state(tau)) == {2, 3, 6, 8}


def test_euler_rates_formula_on_random_angles():
    rng = np.random.default_rng(1)
    e = rng.uniform([-3, -1.2, -3], [3, 1.2, 3], (50, 3))
    de = rng.normal(size=(50, 3))
    h = 1e-6
    dR = Rotation.from_euler("ZYX", e - h * de).inv() * Rotation.from_euler("ZYX", e + h * de)
    np.testing.assert_allclose(dR.as_rotvec() / (2 * h), body_rate(e, de), atol=1e-6)
