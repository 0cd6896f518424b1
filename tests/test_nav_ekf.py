"""The error-state Kalman filter against simulated truth and the real AR.Drone flight."""
from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tofmap.evaluation.attitude import align, attitude_error
from tofmap.nav import ekf
from tofmap.nav.config import NavConfig
from tofmap.nav.estimate import estimate_navigation
from tofmap.read.recording import open_recording
from tofmap.rigid import so3_exp, so3_log
from tofmap.sim import SimConfig, simulate

ARDRONE = Path(__file__).resolve().parents[2] / "shared" / "data" / "ardrone2" / "getExpData7_24_8.mat"
EKF = NavConfig(method="ekf")
COLUMNS = ["t", "roll", "pitch", "yaw", "qx", "qy", "qz", "qw", "vx", "vy", "vz", "x", "y", "z", "segment"]


def _navdata_only(cfg: SimConfig) -> SimConfig:
    """Few frames (one every 10 s): these tests need the navdata only."""
    return replace(cfg, camera=replace(cfg.camera, fps=0.1, write_amplitude=False))


@pytest.fixture(scope="session")
def sims(tmp_path_factory):
    root = tmp_path_factory.mktemp("ekf")
    d = SimConfig()
    steady = replace(d, imu=replace(d.imu, gyro_bias_walk_deg_s_sqrt_s=0.0, accel_bias_walk_g_sqrt_s=0.0))
    return {"flight": open_recording(simulate("flight", root / "flight", seed=3, config=_navdata_only(d))),
            "noiseless": open_recording(simulate("flight", root / "noiseless", seed=3,
                                                 config=_navdata_only(SimConfig.noiseless()))),
            # constant gyro bias (no in-run drift), so that "the injected bias" is one number
            "steady": open_recording(simulate("flight", root / "steady", seed=4, config=_navdata_only(steady)))}


def rmse(rec, result, source="fused", body_offset=False) -> np.ndarray:
    """Per-axis (yaw, pitch, roll) RMSE in degrees over the ground truth's span."""
    t = result.states["t"].to_numpy()
    sel = np.flatnonzero((t >= rec.ground_truth.t[0]) & (t <= rec.ground_truth.t[-1]))
    truth = rec.ground_truth.interpolate(t[sel]).rotations
    est = result.sources[source][sel]
    a, b = align(est, truth, with_body_offset=body_offset)
    return attitude_error(est, truth, a, b).rmse


def final_gyro_bias(result) -> np.ndarray:
    """The EKF's final gyro bias (°/s, body axes) from its note."""
    note = next(n for n in result.notes if n.startswith("EKF final biases"))
    return np.array([float(x) for x in re.search(r"gyro \[([^\]]*)\]", note).group(1).split(",")])


def test_yaw_jacobian_of_a_world_frame_rotation_error():
    r = Rotation.from_euler("ZYX", [0.8, -0.5, 0.3]).as_matrix()
    yaw, pitch = ekf._yaw_pitch(r)
    h = np.array([math.cos(yaw) * math.tan(pitch), math.sin(yaw) * math.tan(pitch), 1.0])
    for k in range(3):
        d = np.zeros(3)
        d[k] = 1e-6
        assert (ekf._yaw_pitch(so3_exp(d) @ r)[0] - yaw) / 1e-6 == pytest.approx(h[k], abs=1e-5)
    np.testing.assert_allclose(so3_log(so3_exp(np.array([0.3, -1.2, 0.5]))), [0.3, -1.2, 0.5], atol=1e-12)


def test_flight_attitude_and_states(sims):
    rec = sims["flight"]
    res = estimate_navigation(rec.navdata, EKF)  # its speed: benchmarks/nav_accuracy.py
    assert res.method == "ekf" and list(res.states.columns) == COLUMNS
    assert np.isfinite(res.states.to_numpy()).all()
    assert set(res.sources) == {"gyro", "accel_mag", "firmware", "fused"}
    err = rmse(rec, res)
    assert (err < 0.5).all(), err
    # the world velocity follows the truth (odometry-aided), within 0.1 m/s RMS
    t = res.states["t"].to_numpy()
    sel = np.flatnonzero((t >= rec.ground_truth.t[0]) & (t <= rec.ground_truth.t[-1]))
    truth = rec.ground_truth.interpolate(t[sel])
    a, _ = align(res.sources["fused"][sel], truth.rotations, with_body_offset=False)
    v_true = np.gradient(truth.positions, t[sel], axis=0)
    v_err = a.apply(res.states[["vx", "vy", "vz"]].to_numpy()[sel]) - v_true
    assert np.sqrt((v_err ** 2).mean(axis=0)).max() < 0.1


def test_noiseless_flight_is_tracked_almost_exactly(sims):
    res = estimate_navigation(sims["noiseless"].navdata, EKF)
    err = rmse(sims["noiseless"], res)
    assert (err < 0.05).all(), err
    assert np.abs(final_gyro_bias(res)).max() < 0.005


def test_gyro_bias_estimated_without_still_calibration(sims):
    rec = sims["steady"]
    res = estimate_navigation(rec.navdata, replace(EKF, calibrate_from_still=False))
    injected = np.array(rec.meta["simulation"]["injected"]["gyro_bias_deg_s"])
    est = final_gyro_bias(res)
    # x, y: observed through gravity; z only through the magnetometer heading, whose
    # error (tilt leakage, hard iron, gyro scale error) makes it looser
    assert (np.abs(est - injected)[:2] < np.maximum(0.3 * np.abs(injected[:2]), 0.01)).all(), (est, injected)
    assert abs(est[2] - injected[2]) < 0.03, (est, injected)
    assert (rmse(rec, res) < 1.0).all()


def test_gap_restarts_without_nan(sims):
    rec = sims["flight"]
    table = rec.navdata.table
    t = table["t"].to_numpy()
    keep = (t < t[0] + 45.0) | (t > t[0] + 46.5)  # 1.5 s cut out of the flight
    nav = replace(rec.navdata, table=table[keep].reset_index(drop=True))
    res = estimate_navigation(nav, EKF)
    assert res.states["segment"].nunique() == 2
    assert np.isfinite(res.states.to_numpy()).all()
    assert (rmse(rec, res) < 1.0).all()
    # the state carries across the gap: no jump in yaw beyond the motion over 1.5 s
    after = np.flatnonzero(res.states["segment"].to_numpy() == 1)[0]
    r = res.rotations()
    truth = rec.ground_truth.interpolate(res.states["t"].to_numpy()[[after - 1, after]]).rotations
    jump = (r[after - 1].inv() * r[after]).magnitude()
    assert abs(jump - (truth[0].inv() * truth[1]).magnitude()) < math.radians(2.0)


@pytest.mark.skipif(not ARDRONE.exists(), reason="real AR.Drone flight not available")
def test_real_flight_tilt_beats_gyro_only():
    rec = open_recording(ARDRONE)
    res = estimate_navigation(rec.navdata, EKF)
    fused = rmse(rec, res, body_offset=True)
    gyro = rmse(rec, res, "gyro", body_offset=True)
    # the tilt (pitch and roll together, body axes): per axis the gyro alone is within 0.03° in roll
    assert np.hypot(*fused[1:]) < np.hypot(*gyro[1:]), (fused, gyro)
    assert fused[0] < 6.0
