"""The planar EKF against a simulated path: a noisy matcher's increments fused with a noisy, biased IMU."""
from __future__ import annotations

import numpy as np
import pytest

from tofmap.errors import TofmapError
from tofmap.scan2d.ekf2d import Ekf2dConfig, fuse_scan_matches, sigmas_from_matches
from tofmap.scan2d.scan import Match, compose, relative
from tofmap.units import wrap_angle

SCAN_HZ, IMU_HZ, DURATION = 40.0, 200.0, 30.0
SIGMA_XY, SIGMA_PSI = 0.01, np.deg2rad(0.3)     # the simulated matcher's increment noise


def _truth(t):
    """A wandering path with turns: pose (x, y, ψ), world acceleration and yaw rate."""
    pose = np.column_stack([1.5 * np.sin(0.3 * t) + 0.3 * np.sin(1.1 * t), np.sin(0.2 * t),
                            0.8 * np.sin(0.25 * t) + 0.2 * t])
    acc = np.column_stack([-0.135 * np.sin(0.3 * t) - 0.363 * np.sin(1.1 * t), -0.04 * np.sin(0.2 * t)])
    return pose, acc, 0.2 * np.cos(0.25 * t) + 0.2


def _simulate(seed: int):
    rng = np.random.default_rng(seed)
    ts = np.arange(0.0, DURATION, 1.0 / SCAN_HZ)
    ti = np.arange(-0.05, DURATION + 0.05, 1.0 / IMU_HZ)
    truth = _truth(ts)[0]
    pose_i, acc_w, rate = _truth(ti)
    c, s = np.cos(pose_i[:, 2]), np.sin(pose_i[:, 2])
    acc_b = np.column_stack([c * acc_w[:, 0] + s * acc_w[:, 1], -s * acc_w[:, 0] + c * acc_w[:, 1]])
    # IMU: white noise at the filter's default densities, a trimmed gyro's bias, a tilt-like accel bias
    cfg = Ekf2dConfig()
    yaw_rate = rate + 0.001 + rng.normal(0, cfg.gyro_noise_density * np.sqrt(IMU_HZ), len(ti))
    accel = acc_b + np.array([0.1, -0.05]) + rng.normal(0, cfg.accel_noise_density * np.sqrt(IMU_HZ), acc_b.shape)
    matcher = [truth[0]]
    for k in range(1, len(ts)):
        noise = rng.normal(0, [SIGMA_XY, SIGMA_XY, SIGMA_PSI])
        matcher.append(compose(matcher[-1], relative(truth[k - 1], truth[k]) + noise))
    sigmas = np.tile([SIGMA_XY, SIGMA_PSI], (len(ts), 1))
    return ts, truth, np.array(matcher), sigmas, ti, yaw_rate, accel


def _rms_position(est, truth):
    return float(np.sqrt(np.mean(np.sum((est[:, :2] - truth[:, :2]) ** 2, axis=1))))


def _rms_yaw(est, truth):
    return float(np.sqrt(np.mean(wrap_angle(est[:, 2] - truth[:, 2]) ** 2)))


@pytest.fixture(scope="module")
def runs():
    """Eight simulated paths: (truth, matcher, fused result)."""
    out = []
    for seed in range(8):
        ts, truth, matcher, sigmas, ti, yaw_rate, accel = _simulate(seed)
        out.append((ts, truth, matcher, fuse_scan_matches(ts, matcher, sigmas, ti, yaw_rate, accel)))
    return out


def test_fused_yaw_and_velocity_follow_the_truth(runs):
    for ts, truth, matcher, res in runs:
        assert res.fused and res.increments_used == len(ts) - 1 and res.unaided_intervals == 0
        # the gyro holds the yaw far better than the chained matcher increments
        assert _rms_yaw(res.states, truth) < 0.5 * _rms_yaw(matcher, truth)
        v_true = np.gradient(truth[:, :2], ts, axis=0)
        assert np.sqrt(np.mean(np.sum((res.states[10:, 3:] - v_true[10:]) ** 2, axis=1))) < 0.2


def test_fused_position_is_closer_to_truth_than_the_matcher_on_average(runs):
    """Position drift at low frequencies is the matcher's own (the accelerometer only helps at
    high ones); the gain comes through the better yaw, so it shows on average, not on every path."""
    matcher = np.mean([_rms_position(m, t) for _, t, m, _ in runs])
    fused = np.mean([_rms_position(r.states, t) for _, t, _, r in runs])
    assert fused < 0.9 * matcher


def test_without_imu_the_matcher_path_is_returned():
    ts, truth, matcher, sigmas, *_ = _simulate(4)
    res = fuse_scan_matches(ts, matcher, sigmas)
    assert not res.fused
    np.testing.assert_array_equal(res.states[:, :3], matcher)
    np.testing.assert_allclose(res.states[:, 3:], np.gradient(matcher[:, :2], ts, axis=0))
    same = fuse_scan_matches(ts, matcher, sigmas, np.array([]), np.array([]), np.zeros((0, 2)))
    np.testing.assert_array_equal(same.states, res.states)


def test_a_blunder_is_gated_and_a_failed_match_is_bridged_by_the_imu():
    ts, truth, matcher, sigmas, ti, yaw_rate, accel = _simulate(5)
    clean = fuse_scan_matches(ts, matcher, sigmas, ti, yaw_rate, accel)
    # one increment off by 67 cm (the PSM study's worst y estimate), chained into every later pose
    k = 400
    bad = matcher.copy()
    for j in range(k, len(ts)):
        bad[j] = compose(compose(matcher[k - 1], np.array([0.0, 0.67, 0.0])), relative(matcher[k - 1], matcher[j]))
    res = fuse_scan_matches(ts, bad, sigmas, ti, yaw_rate, accel)
    assert res.increments_rejected == 1
    assert np.max(np.abs(res.states[:, :2] - clean.states[:, :2])) < 0.05
    # a failed match (σ = inf): not used, counted, and the IMU carries the filter over it
    failed = sigmas.copy()
    failed[k] = np.inf
    res = fuse_scan_matches(ts, bad, failed, ti, yaw_rate, accel)
    assert res.increments_missing == 1 and res.increments_rejected == 0
    assert np.max(np.abs(res.states[:, :2] - clean.states[:, :2])) < 0.05


def test_non_finite_imu_samples_are_left_out_and_counted():
    ts, truth, matcher, sigmas, ti, yaw_rate, accel = _simulate(9)
    clean = fuse_scan_matches(ts, matcher, sigmas, ti, yaw_rate, accel)
    yaw_rate, accel = yaw_rate.copy(), accel.copy()
    yaw_rate[100] = np.nan
    accel[2000, 1] = np.inf
    res = fuse_scan_matches(ts, matcher, sigmas, ti, yaw_rate, accel)
    assert res.imu_samples_dropped == 2 and np.all(np.isfinite(res.states))
    assert np.max(np.abs(res.states[:, :2] - clean.states[:, :2])) < 0.01


def test_scans_beyond_the_imu_are_predicted_at_constant_velocity_and_counted():
    ts, truth, matcher, sigmas, ti, yaw_rate, accel = _simulate(6)
    keep = ti < DURATION / 2
    res = fuse_scan_matches(ts, matcher, sigmas, ti[keep], yaw_rate[keep], accel[keep])
    n_after = int(np.sum(ts > ti[keep][-1]))
    assert res.unaided_intervals == n_after
    assert _rms_position(res.states, truth) < 2 * _rms_position(matcher, truth)


def test_sigmas_from_matches():
    cfg = Ekf2dConfig()
    ms = [Match(np.zeros(3), 3, 0.001, 0.02, True), Match(np.zeros(3), 3, 0.001, 0.0001, True),
          Match(np.zeros(3), 30, 0.001, 0.01, False), None]
    s = sigmas_from_matches(ms, cfg)
    assert s.shape == (4, 2) and np.all(np.isinf(s[3]))
    np.testing.assert_allclose(s[0], [0.02, 0.02 / cfg.yaw_lever_m])
    np.testing.assert_allclose(s[1], [cfg.min_sigma_xy, cfg.min_sigma_xy / cfg.yaw_lever_m])
    assert np.all(np.isinf(s[2]))


def test_bad_times_are_reported():
    ts, truth, matcher, sigmas, ti, yaw_rate, accel = _simulate(7)
    ts = ts.copy()
    ts[10] = ts[9]
    with pytest.raises(TofmapError, match="scan 10"):
        fuse_scan_matches(ts, matcher, sigmas, ti, yaw_rate, accel)


def test_matches_against_key_scans_are_fused_as_they_were_made():
    """A key-scan matcher: scan k matched against the latest key (every 10th scan), with
    independent noise per match; chained, then fused with the reference indices."""
    ts, truth, _, sigmas, ti, yaw_rate, accel = _simulate(8)
    rng = np.random.default_rng(80)
    keys = np.arange(len(ts)) // 10 * 10
    reference = np.concatenate([[0], np.where(keys[1:] == np.arange(1, len(ts)), keys[1:] - 10, keys[1:])])
    matcher = [truth[0]]
    for k in range(1, len(ts)):
        r = reference[k]
        noise = rng.normal(0, [SIGMA_XY, SIGMA_XY, SIGMA_PSI])
        matcher.append(compose(matcher[r], relative(truth[r], truth[k]) + noise))
    matcher = np.array(matcher)
    res = fuse_scan_matches(ts, matcher, sigmas, ti, yaw_rate, accel, reference_index=reference)
    assert res.increments_used == len(ts) - 1 and res.increments_missing == 0
    assert _rms_yaw(res.states, truth) < 0.5 * _rms_yaw(matcher, truth)
    # a reference the filter did not keep (not the latest key) is counted, not guessed
    stale = reference.copy()
    stale[25] = 0
    res = fuse_scan_matches(ts, matcher, sigmas, ti, yaw_rate, accel, reference_index=stale)
    assert res.increments_missing == 1
    with pytest.raises(ValueError, match="earlier scan"):
        fuse_scan_matches(ts, matcher, sigmas, ti, yaw_rate, accel, reference_index=np.arange(len(ts)))
