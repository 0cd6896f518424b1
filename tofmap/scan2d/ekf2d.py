"""Planar EKF fusing a scan matcher's motion with an IMU's yaw rate and horizontal acceleration.

Public API::

    fuse_scan_matches(times, match_poses, match_sigmas, imu_times=None, yaw_rate=None,
                      accel_xy=None, config=None, reference_index=None) -> Ekf2dResult  # .states: (N, 5)
    sigmas_from_matches(matches, config=None) -> (N, 2)

- ``times`` (N,) s, increasing: scan timestamps.
- ``match_poses`` (N, 3): the matcher's trajectory (x, y, ψ) in the world frame (m, m, rad),
  i.e. its matches chained from the first pose.
- ``reference_index`` (N,) ints, optional: the scan each scan was matched against (a key
  scan, as ``tofmap.scan2d.pipeline`` does; row 0 unused); default k − 1. The measurement of
  scan k is then its pose relative to that scan, ``relative(match_poses[r], match_poses[k])``,
  which is the match itself, so matches against one key scan stay independent measurements.
  A reference other than the latest scan used as one is not kept by the filter: that match is
  counted as missing.
- ``match_sigmas`` (N, 2): standard deviation of the match of scan k (row k; row 0 unused):
  translation per axis (m) and yaw (rad). A non-finite row marks a failed match: it is not
  used (the IMU carries the filter over it). ``sigmas_from_matches`` derives the rows from
  each ``Match``'s residual.
- ``imu_times`` (M,) s, ``yaw_rate`` (M,) rad/s, ``accel_xy`` (M, 2) m/s²: the IMU. Assumption:
  the platform is level (or the caller has levelled the samples by roll and pitch), so the yaw
  rate is dψ/dt (the body z gyro) and ``accel_xy`` is the body-frame horizontal acceleration
  with gravity already removed (specific force minus the gravity reaction). Without an IMU
  (``imu_times`` None or empty) the matcher trajectory is returned unfiltered, with velocities
  from its finite differences.
- Returns ``Ekf2dResult``: ``states`` (N, 5) = (x, y, ψ, vx, vy) per scan, world frame, SI
  (the filtered estimate at each scan's time), plus counts of what was used and skipped
  (IMU samples with a non-finite value are left out and counted).

Model. State (x, y, ψ, v_B, b_ω, b_a): world position, yaw, the velocity in **body** axes, a
gyro bias b_ω (rad/s; without it a consumer gyro's bias would turn every fused increment) and
an accelerometer bias b_a (body x, y; m/s², e.g. a tilt left in the levelled samples).
Keeping the velocity in body axes makes the increment measurement blind to the absolute yaw,
which the increments cannot observe: with world-frame velocity the filter's growing absolute
yaw uncertainty leaked into every update through the velocity (the classic EKF inconsistency)
and the fused yaw followed the matcher's noise. The output velocity is rotated into world
axes. Predicted from one scan to the next at every IMU sample:

    ψ̇ = ω − b_ω,   v̇_W = R(ψ)·(a_B − b_a),   ṗ = v_W,   v_B = R(ψ)ᵀ·v_W

(the IMU sample holds until the next one). The covariance is propagated once per scan
interval with the exact Jacobian of that discrete integration, and white process noise from
the gyro and accelerometer noise densities and the bias walk.

Measurement: the **increment** from the reference scan r to scan k, z_k = (R(ψ_r)ᵀ(p_k − p_r),
ψ_k − ψ_r), with stochastic cloning (the pose at scan r is kept in the state while scans refer
to it). A scan matcher measures exactly this relative motion, and the errors of its matches
are independent; the chained absolute pose would instead carry errors that grow and
correlate from scan to scan, which a filter fed it with a per-scan σ would trust too much.
An increment whose normalised innovation² exceeds ``gate_chi2`` is rejected (counted).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tofmap.errors import TofmapError
from tofmap.scan2d.scan import Match, relative
from tofmap.units import wrap_angle

# state layout: pose (x, y, ψ), body-frame velocity, gyro bias, accelerometer bias (body x, y);
# then the clone of the reference scan's pose
P, PSI, V, B, BA = slice(0, 2), 2, slice(3, 5), 5, slice(6, 8)
POSE, CLONE = slice(0, 3), slice(8, 11)
N_AUG = 11
J2 = np.array([[0.0, -1.0], [1.0, 0.0]])  # d R(ψ)/dψ = J2·R(ψ)


@dataclass
class Ekf2dConfig:
    """Noise settings (SI). Defaults suit a consumer MEMS IMU and a planar lidar matcher."""

    gyro_noise_density: float = 2e-3          # rad/s/√Hz
    accel_noise_density: float = 0.05         # m/s²/√Hz (includes unmodelled tilt and vibration)
    gyro_bias_walk: float = 1e-4              # rad/s/√s
    accel_bias_walk: float = 1e-3             # m/s²/√s
    init_velocity_std: float = 0.5            # m/s
    #: the gyro bias left after the usual start-up trim (≈ 0.1°/s). Relative increments never
    #: observe absolute yaw, so a bias known only roughly costs what the gyro gains: each bias
    #: correction rotates all the yaw integrated so far
    init_gyro_bias_std: float = 0.002         # rad/s
    init_accel_bias_std: float = 0.3          # m/s²
    #: a gap between IMU samples longer than this: the interval is predicted at constant
    #: velocity with ``unaided_accel_std`` as the acceleration noise
    max_imu_gap_s: float = 0.1
    unaided_accel_std: float = 2.0            # m/s² (white, over the gap)
    unaided_yaw_rate_std: float = 1.0         # rad/s (the unknown turn over the gap)
    gate_chi2: float = 25.0                   # per 3-DOF increment
    #: ``sigmas_from_matches``: σ_xy = max(min_sigma_xy, residual_gain·residual), σ_ψ = σ_xy / yaw_lever_m
    residual_gain: float = 1.0
    min_sigma_xy: float = 0.005               # m
    yaw_lever_m: float = 2.0                  # m


@dataclass
class Ekf2dResult:
    """Per scan (x, y, ψ, vx, vy), world frame, SI, and what the filter did."""

    states: np.ndarray
    fused: bool                        # False: no IMU, ``states`` is the matcher trajectory
    increments_used: int = 0
    increments_rejected: int = 0       # failed the χ² gate
    increments_missing: int = 0        # non-finite σ (failed matches) or a reference not kept
    unaided_intervals: int = 0         # scan intervals without IMU samples (constant-velocity prediction)
    imu_samples_dropped: int = 0       # IMU samples with a non-finite value, left out
    info: dict = field(default_factory=dict)


def sigmas_from_matches(matches: list[Match | None], config: Ekf2dConfig | None = None) -> np.ndarray:
    """(N, 2) increment σ (m, rad) from each match's residual; non-converged matches and
    ``None`` (e.g. the first scan's) → inf."""
    cfg = config or Ekf2dConfig()
    res = np.array([np.nan if m is None else m.residual_m for m in matches], dtype=float)
    ok = np.array([m is not None and m.converged for m in matches], dtype=bool) & np.isfinite(res)
    s_xy = np.where(ok, np.maximum(cfg.min_sigma_xy, cfg.residual_gain * np.nan_to_num(res)), np.inf)
    return np.column_stack([s_xy, s_xy / cfg.yaw_lever_m])


def _matcher_states(times: np.ndarray, poses: np.ndarray) -> np.ndarray:
    vel = np.column_stack([np.gradient(poses[:, 0], times), np.gradient(poses[:, 1], times)]) \
        if len(times) > 1 else np.zeros((len(times), 2))
    return np.column_stack([poses, vel])


def _check(times, poses, sigmas, imu_times, yaw_rate, accel_xy):
    if times.ndim != 1 or poses.shape != (len(times), 3) or sigmas.shape != (len(times), 2):
        raise ValueError(f"times {times.shape}, match_poses {poses.shape} (N×3) and match_sigmas "
                         f"{sigmas.shape} (N×2) do not agree")
    if len(times) > 1 and not np.all(np.diff(times) > 0):
        k = int(np.flatnonzero(np.diff(times) <= 0)[0]) + 1
        raise TofmapError(f"scan times must increase (scan {k}: {times[k]:.6f} s after {times[k - 1]:.6f} s)",
                          field="times")
    if imu_times is not None and len(imu_times):
        if yaw_rate is None or accel_xy is None or yaw_rate.shape != imu_times.shape \
                or accel_xy.shape != (len(imu_times), 2):
            raise ValueError("imu_times (M,), yaw_rate (M,) and accel_xy (M, 2) must all be given and agree")
        if np.any(np.diff(imu_times) <= 0):
            k = int(np.flatnonzero(np.diff(imu_times) <= 0)[0]) + 1
            raise TofmapError(f"IMU times must increase (sample {k})", field="imu_times")


def _predict(x, cov, t0, t1, imu_t, omega, acc, cfg: Ekf2dConfig) -> tuple[np.ndarray, np.ndarray, bool]:
    """Propagate the augmented state from t0 to t1 with the IMU samples that hold over it.
    Returns (x, cov, aided)."""
    T = t1 - t0
    # sub-steps: boundaries at t0, the IMU stamps inside (t0, t1), t1; each takes the last sample at or before it
    i0 = np.searchsorted(imu_t, t0, side="right") - 1
    i1 = np.searchsorted(imu_t, t1, side="left")
    inside = imu_t[max(i0 + 1, 0):i1]
    edges = np.concatenate([[t0], inside, [t1]])
    dt = np.diff(edges)
    idx = np.arange(i0, i0 + len(dt))
    aided = i0 >= 0 and i1 < len(imu_t) and np.max(np.diff(np.concatenate([[imu_t[i0]], inside, [imu_t[i1]]]))) \
        <= cfg.max_imu_gap_s
    psi0, v_w0 = x[PSI], _rot(x[PSI]) @ x[V]
    # the integration runs on world velocity (phi_w, q_w); the state keeps body velocity
    phi_w = np.eye(N_AUG)
    q = np.zeros((N_AUG, N_AUG))
    x = x.copy()
    if aided:
        w = omega[idx] - x[B]
        a_b = acc[idx] - x[BA]
        psi = psi0 + np.concatenate([[0.0], np.cumsum(w * dt)[:-1]])   # yaw at each sub-step start
        c, s = np.cos(psi), np.sin(psi)
        a_w = np.column_stack([c * a_b[:, 0] - s * a_b[:, 1], s * a_b[:, 0] + c * a_b[:, 1]])
        dv = a_w * dt[:, None]
        v_start = v_w0 + np.concatenate([[np.zeros(2)], np.cumsum(dv, axis=0)[:-1]])
        x[P] += np.sum(v_start * dt[:, None] + 0.5 * dv * dt[:, None], axis=0)
        v_w1 = v_w0 + dv.sum(axis=0)
        x[PSI] = psi0 + np.sum(w * dt)
        # exact Jacobian of the sub-step integration: δψ_j = δψ0 − τ_j δb, u_j = J·R(ψ_j)·a_j·dt_j
        tau = edges[:-1] - t0
        u = dv @ J2.T
        lever = (T - tau - 0.5 * dt)[:, None]
        phi_w[P, V] = T * np.eye(2)
        phi_w[P, PSI] = np.sum(u * lever, axis=0)
        phi_w[P, B] = -np.sum(u * lever * tau[:, None], axis=0)
        phi_w[V, PSI] = u.sum(axis=0)
        phi_w[V, B] = -np.sum(u * tau[:, None], axis=0)
        phi_w[PSI, B] = -T
        # accelerometer bias: δv = −Σ R(ψ_j)·dt_j·δb_a, δp = −Σ R(ψ_j)·dt_j·(T − τ_j − dt_j/2)·δb_a
        rot_dt = np.stack([np.column_stack([c, -s]), np.column_stack([s, c])], axis=1) * dt[:, None, None]
        phi_w[V, BA] = -rot_dt.sum(axis=0)
        phi_w[P, BA] = -np.sum(rot_dt * lever[:, :, None], axis=0)
        qa, qg, qb = cfg.accel_noise_density ** 2, cfg.gyro_noise_density ** 2, cfg.gyro_bias_walk ** 2
        q[PSI, PSI] = qg * T + qb * T ** 3 / 3
        q[PSI, B] = q[B, PSI] = -qb * T ** 2 / 2
        q[B, B] = qb * T
    else:
        x[P] += v_w0 * T
        v_w1 = v_w0
        phi_w[P, V] = T * np.eye(2)
        qa = cfg.unaided_accel_std ** 2 * T   # a white acceleration of that std, sampled once per interval
        q[PSI, PSI] = (cfg.unaided_yaw_rate_std * T) ** 2
        q[B, B] = cfg.gyro_bias_walk ** 2 * T
    q[P, P] = qa * T ** 3 / 3 * np.eye(2)
    q[P, V] = q[V, P] = qa * T ** 2 / 2 * np.eye(2)
    q[V, V] = qa * T * np.eye(2)
    q[BA, BA] = cfg.accel_bias_walk ** 2 * T * np.eye(2)
    x[V] = _rot(x[PSI]).T @ v_w1
    x[PSI] = wrap_angle(x[PSI])
    # body velocity ↔ world velocity at both ends: v_W = R(ψ)·v_B
    to_w = np.eye(N_AUG)
    to_w[V, V] = _rot(psi0)
    to_w[V, PSI] = J2 @ v_w0
    to_b = np.eye(N_AUG)
    to_b[V, V] = _rot(x[PSI]).T
    to_b[V, PSI] = -J2 @ x[V]
    phi = to_b @ phi_w @ to_w
    return x, phi @ cov @ phi.T + to_b @ q @ to_b.T, bool(aided)


def _rot(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s], [s, c]])


def _update(x, cov, z, sigma, gate) -> tuple[np.ndarray, np.ndarray, bool]:
    """Relative-pose update: z = (R(ψc)ᵀ(p − c), ψ − ψc). Returns (x, cov, accepted)."""
    c, s = np.cos(x[CLONE.stop - 1]), np.sin(x[CLONE.stop - 1])
    rt = np.array([[c, s], [-s, c]])
    d = x[P] - x[CLONE.start:CLONE.start + 2]
    h = np.concatenate([rt @ d, [wrap_angle(x[PSI] - x[CLONE.stop - 1])]])
    H = np.zeros((3, N_AUG))
    H[:2, P] = rt
    H[:2, CLONE.start:CLONE.start + 2] = -rt
    H[:2, CLONE.stop - 1] = -(rt @ J2) @ d
    H[2, PSI], H[2, CLONE.stop - 1] = 1.0, -1.0
    r = z - h
    r[2] = wrap_angle(r[2])
    S = H @ cov @ H.T + np.diag([sigma[0] ** 2, sigma[0] ** 2, sigma[1] ** 2])
    if r @ np.linalg.solve(S, r) > gate:
        return x, cov, False
    K = np.linalg.solve(S, H @ cov).T
    x = x + K @ r
    x[PSI] = wrap_angle(x[PSI])
    ikh = np.eye(N_AUG) - K @ H
    cov = ikh @ cov @ ikh.T + K @ np.diag([sigma[0] ** 2, sigma[0] ** 2, sigma[1] ** 2]) @ K.T  # Joseph form
    return x, cov, True


def _clone(x, cov):
    """Copy the current pose (and its covariance rows) into the clone slots."""
    x = x.copy()
    x[CLONE] = x[POSE]
    cov = cov.copy()
    cov[CLONE, :] = cov[POSE, :]
    cov[:, CLONE] = cov[:, POSE]
    cov[CLONE, CLONE] = cov[POSE, POSE]
    return x, cov


def _world(x) -> np.ndarray:
    """(x, y, ψ, vx, vy) with the velocity in world axes."""
    return np.concatenate([x[POSE], _rot(x[PSI]) @ x[V]])


def fuse_scan_matches(times, match_poses, match_sigmas, imu_times=None, yaw_rate=None, accel_xy=None,
                      config: Ekf2dConfig | None = None, reference_index=None) -> Ekf2dResult:
    """Fuse the matcher's increments with the IMU (see the module docstring for units and frames)."""
    cfg = config or Ekf2dConfig()
    times = np.asarray(times, dtype=float)
    poses = np.asarray(match_poses, dtype=float)
    sigmas = np.asarray(match_sigmas, dtype=float)
    imu_t = None if imu_times is None else np.asarray(imu_times, dtype=float)
    omega = None if yaw_rate is None else np.asarray(yaw_rate, dtype=float)
    acc = None if accel_xy is None else np.asarray(accel_xy, dtype=float)
    _check(times, poses, sigmas, imu_t, omega, acc)
    dropped = 0
    if imu_t is not None and len(imu_t):
        finite = np.isfinite(imu_t) & np.isfinite(omega) & np.all(np.isfinite(acc), axis=1)
        dropped = int(np.sum(~finite))
        imu_t, omega, acc = imu_t[finite], omega[finite], acc[finite]
    ref = np.arange(len(times)) - 1 if reference_index is None else np.asarray(reference_index, dtype=int)
    if ref.shape != times.shape or np.any(ref[1:] < 0) or np.any(ref[1:] >= np.arange(1, len(times))):
        raise ValueError("reference_index must give, for every scan k ≥ 1, an earlier scan (0 ≤ r < k)")
    if imu_t is None or len(imu_t) == 0 or len(times) == 0:
        return Ekf2dResult(states=_matcher_states(times, poses), fused=False, imu_samples_dropped=dropped)

    x = np.zeros(N_AUG)
    x[POSE] = poses[0]
    cov = np.zeros((N_AUG, N_AUG))
    cov[V, V] = cfg.init_velocity_std ** 2 * np.eye(2)
    cov[B, B] = cfg.init_gyro_bias_std ** 2
    cov[BA, BA] = cfg.init_accel_bias_std ** 2 * np.eye(2)
    x, cov = _clone(x, cov)
    cloned = 0                                   # the scan whose pose the clone holds
    is_reference = np.zeros(len(times), dtype=bool)
    is_reference[ref[1:]] = True
    out = np.empty((len(times), 5))
    out[0] = _world(x)
    used = rejected = missing = unaided = 0
    for k in range(1, len(times)):
        x, cov, aided = _predict(x, cov, times[k - 1], times[k], imu_t, omega, acc, cfg)
        unaided += not aided
        r = ref[k]
        if r == cloned and np.all(np.isfinite(sigmas[k])) and np.all(np.isfinite(poses[[r, k]])):
            x, cov, ok = _update(x, cov, relative(poses[r], poses[k]), sigmas[k], cfg.gate_chi2)
            used += ok
            rejected += not ok
        else:
            missing += 1
        out[k] = _world(x)
        if is_reference[k]:
            x, cov = _clone(x, cov)
            cloned = k
    return Ekf2dResult(states=out, fused=True, increments_used=used, increments_rejected=rejected,
                       increments_missing=missing, unaided_intervals=unaided, imu_samples_dropped=dropped,
                       info={"gyro_bias_rad_s": float(x[B]), "accel_bias_m_s2": x[BA].tolist()})
