"""Error-state extended Kalman filter (ESKF) with Rauch–Tung–Striebel smoothing: the
alternative to the complementary filters of ``tofmap.nav.complementary``.

Nominal state: attitude R_WB (3 × 3), world velocity v_W (m/s), world position p_W (m),
gyro bias b_g (rad/s, body) and accelerometer bias b_a (m/s², body). Error state
δx = (δθ, δv, δp, δb_g, δb_a), 15 × 15 covariance, with δθ a **world-frame** rotation
vector: R = Exp(δθ)·R̂. The model (ω_m, f_m the gyro and accelerometer samples):

    Ṙ = R·[ω_m − b_g]×,  v̇ = R·(f_m − b_a) + g_W,  ṗ = v,  ḃ_g = n_bg,  ḃ_a = n_ba
    δθ̇ = −R̂·(δb_g + n_g),  δv̇ = −[R̂ f̂]×·δθ − R̂·(δb_a + n_a),  δṗ = δv

The nominal state is propagated at every IMU sample (mid-point gyro, trapezoidal
velocity and position); the covariance and the measurements run at ``update_hz``
(the transition over one update interval is I + AΔt + (AΔt)²/2 with A at the interval's
midpoint). Measurements, each averaged over the interval:

- gravity: f̄ = R̂ᵀ(a_odo − g_W) + b_a, where a_odo is the world acceleration from
  differentiated odometry (``NavConfig.velocity_aided_tilt``); noise σ² = white/m +
  ``accel_model_std``² / trust², trust = ``accel_trust`` (skipped at trust 0);
- heading: tilt-compensated magnetometer heading (levelled by the current R̂; hard
  iron from ``hard_iron_from_turns``, offset to the world yaw fixed at the start; the
  steps the complementary pipeline found in it removed) and the firmware yaw (the
  complementary pipeline's step- and jump-free ``firmware_attitude``; generous noise),
  each where present;
- odometry: (R̂ᵀ v)_xy = body vx, vy; altitude: p_z = altitude − first altitude;
- zero velocity over the still period.

Odometry, altitude and heading updates are gated (χ² test). Offline (``smooth``), an
RTS pass over the update epochs smooths the states; samples between epochs take the
linearly interpolated correction. Each gap-free segment restarts as the complementary
path does: tilt carried over a gap shorter than ``CARRY_ATTITUDE_GAP_S``, else from
gravity; yaw from the magnetometer or firmware, else carried; velocity, position and
biases carried with their covariance inflated by the gap.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from tofmap.nav import attitude as att
from tofmap.nav.config import NavConfig
from tofmap.nav.complementary import complementary_estimate
from tofmap.nav.inputs import (CARRY_ATTITUDE_GAP_S, GRAVITY_W, NavInputs, NavResult, hard_iron_from_turns,
                               odometry_accel_world)
from tofmap.nav.yaw_steps import MAGNETOMETER, step_correction, step_notes
from tofmap.rigid import skew, so3_exp, so3_log
from tofmap.units import STANDARD_GRAVITY

DEG = math.pi / 180.0
N_ERR = 15
TH, VEL, POS, BG, BA = (slice(k, k + 3) for k in range(0, 15, 3))
G_UP = -GRAVITY_W  # (0, 0, +g): the specific force at rest, world axes


@dataclass
class EkfConfig:
    """ESKF settings (SI). Noise densities and bias walks come from the still
    calibration where it resolves them (see ``_noise``); the ``default_*`` values apply
    otherwise."""

    update_hz: float = 40.0
    #: without calibration: white-noise densities (rad/s/√Hz, m/s²/√Hz) …
    default_gyro_noise_density: float = 2e-4
    default_accel_noise_density: float = 2e-3
    #: … and bias random walks (rad/s/√s, m/s²/√s; sim: 1.7e-5, 1e-3)
    default_gyro_bias_walk: float = 5e-5
    default_accel_bias_walk: float = 1e-3
    #: gyro scale-factor error (fraction), modelled as extra rate noise σ = s·|ω| with a
    #: 1 s correlation time (consumer MEMS: ~1 %)
    gyro_scale_std: float = 0.01
    #: unmodelled acceleration in the gravity update (m/s²)
    accel_model_std: float = 0.2
    mag_heading_std_deg: float = 2.0
    firmware_yaw_std_deg: float = 3.0
    odometry_std: float = 0.05             # m/s
    altitude_std: float = 0.05             # m
    zupt_std: float = 0.01                 # m/s
    #: gate: a measurement whose normalised innovation² per component exceeds this is dropped
    gate_chi2: float = 16.0
    #: initial standard deviations (also the restart after a gap)
    init_tilt_std_deg: float = 2.0
    init_yaw_std_deg: float = 0.5
    init_velocity_std: float = 0.1         # m/s (0.5 after a gap)
    init_position_std: float = 0.01        # m
    #: initial bias std with / without a still calibration (rad/s, m/s²)
    init_gyro_bias_std: tuple[float, float] = (0.05 * DEG, 1.0 * DEG)
    init_accel_bias_std: tuple[float, float] = (0.05, 0.3)
    #: RTS smoothing; None follows ``NavConfig.zero_phase``
    smooth: bool | None = None


@dataclass
class _Noise:
    """Continuous noise densities per body axis: gyro, accel (white), bias walks."""

    gyro: np.ndarray
    accel: np.ndarray
    gyro_walk: np.ndarray
    accel_walk: np.ndarray


def _noise(inp: NavInputs, ek: EkfConfig) -> _Noise:
    """White-noise densities from the calibration. Bias walks: K = 0.664·B·√(3/τ_min),
    the rate random walk whose Allan deviation K·√(τ/3) reaches the measured bias floor
    0.664·B at its averaging time τ_min, but only where that minimum is resolved:
    above two samples and below half the longest averaging time (a ninth of the still
    period); otherwise the default applies."""
    cal = inp.calibration

    def pick(sensor: str, default_nd: float, default_walk: float) -> tuple[np.ndarray, np.ndarray]:
        s = cal.sensors.get(sensor) if cal is not None else None
        nd, walk = np.full(3, default_nd), np.full(3, default_walk)
        if s is not None:
            d, b, tau = (np.asarray(x, dtype=float) for x in (s.noise_density, s.bias_instability, s.allan_tau_min_s))
            ok = np.isfinite(d) & (d > 0)
            nd[ok] = d[ok]
            tau_max = (cal.still_end_s - cal.still_start_s) / 9.0
            ok = np.isfinite(b) & (b > 0) & np.isfinite(tau) & (tau > 2.0 / cal.rate_hz) & (tau < 0.5 * tau_max)
            walk[ok] = 0.664 * b[ok] * np.sqrt(3.0 / tau[ok])
        return nd, walk

    g, gw = pick("gyro", ek.default_gyro_noise_density, ek.default_gyro_bias_walk)
    a, aw = pick("accel", ek.default_accel_noise_density, ek.default_accel_bias_walk)
    return _Noise(g, a, gw, aw)


def _orthonormal(r: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(r)
    return u @ vt


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _yaw_pitch(r: np.ndarray) -> tuple[float, float]:
    return math.atan2(r[1, 0], r[0, 0]), math.asin(max(-1.0, min(1.0, -r[2, 0])))


@dataclass
class _Segment:
    """Forward-pass output of one segment: per-sample nominal (propagated; pre-update at
    epochs), and per epoch the sample index, post-update state and covariance, the
    transition to the next epoch and the predicted covariance there."""

    rot: np.ndarray            # (n, 3, 3)
    vel: np.ndarray            # (n, 3)
    pos: np.ndarray            # (n, 3)
    epochs: np.ndarray         # (J,) indices into the segment
    post: list                 # (R, v, p, b_g, b_a) per epoch
    p_post: np.ndarray         # (J, 15, 15)
    phi: np.ndarray            # (J, 15, 15), epoch j → j + 1
    p_prior: np.ndarray        # (J, 15, 15), at epoch j (prior of j; [0] unused)


class _Filter:
    """The ESKF over the whole recording, one segment at a time."""

    def __init__(self, inp: NavInputs, cfg: NavConfig, ek: EkfConfig, firmware_yaw: np.ndarray | None,
                 mag_steps: np.ndarray | None = None, mag_cuts=()):
        self.inp, self.cfg, self.ek = inp, cfg, ek
        self.fw_yaw = firmware_yaw
        self.mag_steps = mag_steps  # (N,) rad to subtract from the magnetometer heading, or None
        self.noise = _noise(inp, ek)
        calibrated = inp.calibration is not None
        self.bg0_std = ek.init_gyro_bias_std[0 if calibrated else 1]
        self.ba0_std = ek.init_accel_bias_std[0 if calibrated else 1]
        self.still_end = inp.still[1] if inp.still is not None else -math.inf
        alt = inp.altitude
        self.alt_base = alt[np.isfinite(alt)][0] if alt is not None and np.isfinite(alt).any() else None
        # carried across segments
        self.bg, self.ba = np.zeros(3), np.zeros(3)
        self.p_bias = np.diag(np.r_[np.full(3, self.bg0_std ** 2), np.full(3, self.ba0_std ** 2)])
        self.yaw = float(inp.firmware[0, 2]) if inp.firmware is not None else 0.0
        self.yaw_var = (ek.init_yaw_std_deg * DEG) ** 2
        self.v, self.p = np.zeros(3), np.zeros(3)
        self.t_end: float | None = None
        self.mag_offset: float | None = None   # world yaw − magnetic heading (rad), whole recording
        self.hard_iron = np.zeros(3)
        if inp.mag is not None and (inp.calibration is None or inp.calibration.mag_hard_iron is None):
            fit = hard_iron_from_turns(inp, cuts=mag_cuts)
            if fit is not None:
                self.hard_iron = fit

    # -- one segment ----------------------------------------------------------------------
    def run(self, seg: slice) -> _Segment:
        inp, ek, nz = self.inp, self.ek, self.noise
        ts, w_all, f_all = inp.t[seg], inp.gyro[seg], inp.accel[seg]
        n = len(ts)
        head = slice(0, max(2, min(n, int(0.5 * inp.rate_hz))))
        gap = ts[0] - self.t_end if self.t_end is not None else math.inf
        mag = inp.mag[seg] - self.hard_iron if inp.mag is not None else None
        mag_steps = self.mag_steps[seg] if self.mag_steps is not None else np.zeros(n)
        fw_yaw = self.fw_yaw[seg] if self.fw_yaw is not None else None
        # tilt: carried over a short gap, else from gravity; yaw: from the absolute
        # references (which saw any turning in the gap), else carried
        if gap < CARRY_ATTITUDE_GAP_S:
            pitch0, roll0 = self.tilt
        else:
            roll0, pitch0 = (float(a[0]) for a in att.tilt_from_accel(f_all[head].mean(axis=0, keepdims=True)))
        yaw_var = self.yaw_var
        if mag is not None:
            heading = att.heading_from_mag(mag[head], np.full(len(mag[head]), roll0), np.full(len(mag[head]), pitch0))
            heading = heading - mag_steps[head]
            if self.mag_offset is None:  # world yaw zero: the first firmware yaw, else magnetic north
                self.mag_offset = self.yaw if self.fw_yaw is not None else 0.0
                self.mag_offset -= float(np.angle(np.mean(np.exp(1j * heading))))
            self.yaw = float(np.angle(np.mean(np.exp(1j * (heading + self.mag_offset)))))
            yaw_var = min(yaw_var, (ek.mag_heading_std_deg * DEG) ** 2)
        elif fw_yaw is not None:
            self.yaw = float(fw_yaw[0])
            yaw_var = min(yaw_var, (ek.firmware_yaw_std_deg * DEG) ** 2)
        r0 = Rotation.from_euler("ZYX", [self.yaw, pitch0, roll0])
        r_gyro = att.integrate_gyro(ts, w_all - self.bg, r0)
        a_odo = (odometry_accel_world(inp, r_gyro, seg) if inp.odometry is not None and self.cfg.velocity_aided_tilt
                 else np.zeros((n, 3)))
        odo = inp.odometry[seg] if inp.odometry is not None else None
        alt = inp.altitude[seg] - self.alt_base if self.alt_base is not None else None
        gap = 0.0 if self.t_end is None else gap

        # initial state and covariance (a restart carries yaw, velocity, position, biases)
        R = r0.as_matrix()
        v, p, bg, ba = self.v.copy(), self.p.copy(), self.bg.copy(), self.ba.copy()
        P = np.zeros((N_ERR, N_ERR))
        tilt_var = (ek.init_tilt_std_deg * DEG) ** 2
        P[TH, TH] = np.diag([tilt_var, tilt_var, yaw_var])
        v_std = ek.init_velocity_std if self.t_end is None else 0.5
        P[VEL, VEL] = np.eye(3) * v_std ** 2
        P[POS, POS] = np.eye(3) * (ek.init_position_std ** 2 + (gap * v_std) ** 2)
        P[9:, 9:] = self.p_bias + np.diag(np.r_[nz.gyro_walk ** 2, nz.accel_walk ** 2]) * gap

        step = max(1, int(round(inp.rate_hz / ek.update_hz)))
        epochs = np.unique(np.r_[np.arange(0, n, step), n - 1])
        J = len(epochs)
        rot, vel, pos = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 3))
        rot[0], vel[0], pos[0] = R, v, p
        post, p_post = [], np.empty((J, N_ERR, N_ERR))
        phi, p_prior = np.tile(np.eye(N_ERR), (J, 1, 1)), np.empty((J, N_ERR, N_ERR))
        q_walk = np.r_[nz.gyro_walk ** 2, nz.accel_walk ** 2]
        rate = inp.rate_hz
        for j, b in enumerate(epochs):
            a = epochs[j - 1] if j else 0
            if j:  # propagate the nominal a → b per sample, the covariance over the interval
                dts = np.diff(ts[a:b + 1])
                w = 0.5 * (w_all[a:b] + w_all[a + 1:b + 1]) - bg
                steps = Rotation.from_rotvec(w * dts[:, None]).as_matrix()
                for k in range(b - a):
                    R = R @ steps[k]
                    rot[a + k + 1] = R
                fw = np.einsum("kij,kj->ki", rot[a:b + 1], f_all[a:b + 1] - ba)
                aw = fw + GRAVITY_W
                vk = v + np.concatenate([[np.zeros(3)], np.cumsum(0.5 * (aw[:-1] + aw[1:]) * dts[:, None], axis=0)])
                pk = p + np.concatenate([[np.zeros(3)], np.cumsum(0.5 * (vk[:-1] + vk[1:]) * dts[:, None], axis=0)])
                vel[a + 1:b + 1], pos[a + 1:b + 1] = vk[1:], pk[1:]
                v, p = vk[-1].copy(), pk[-1].copy()
                dt = ts[b] - ts[a]
                r_mid = rot[(a + b) // 2]
                A = np.zeros((N_ERR, N_ERR))
                A[TH, BG] = -r_mid
                A[VEL, TH] = -skew(fw.mean(axis=0))
                A[VEL, BA] = -r_mid
                A[POS, VEL] = np.eye(3)
                Ad = A * dt
                F = np.eye(N_ERR) + Ad + 0.5 * Ad @ Ad
                q_gyro = nz.gyro ** 2 + (ek.gyro_scale_std * np.abs(w).mean(axis=0)) ** 2
                Q = np.zeros((N_ERR, N_ERR))
                Q[TH, TH] = (r_mid * q_gyro) @ r_mid.T * dt
                Q[VEL, VEL] = (r_mid * nz.accel ** 2) @ r_mid.T * dt
                Q[9:, 9:] = np.diag(q_walk * dt)
                P = F @ P @ F.T + Q
                phi[j - 1], p_prior[j] = F, P
            else:
                p_prior[0] = P
            # measurements over the interval (a, b]
            win = slice(a + 1, b + 1) if j else slice(0, 1)
            dx = np.zeros(N_ERR)
            yaw, pitch = _yaw_pitch(R)

            def update(H: np.ndarray, r: np.ndarray, var: np.ndarray, gate: bool) -> None:
                nonlocal P, dx
                r = r - H @ dx
                PHt = P @ H.T
                S_inv = np.linalg.inv(H @ PHt + np.diag(var))
                if gate and r @ S_inv @ r > ek.gate_chi2 * len(r):
                    return
                K = PHt @ S_inv
                dx = dx + K @ r
                P = P - K @ PHt.T

            if ts[b] <= self.still_end:
                H = np.zeros((3, N_ERR))
                H[:, VEL] = np.eye(3)
                update(H, -v, np.full(3, ek.zupt_std ** 2), False)
            f_mean = f_all[win].mean(axis=0)
            trust = float(att.accel_trust(f_mean[None], self.cfg.accel_trust_width_g)[0])
            if trust > 0:
                u = a_odo[win].mean(axis=0) + G_UP
                H = np.zeros((3, N_ERR))
                H[:, TH] = R.T @ skew(u)
                H[:, BA] = np.eye(3)
                var = nz.accel ** 2 * rate / (b - win.start + 1) + (ek.accel_model_std / trust) ** 2
                update(H, f_mean - R.T @ u - ba, var, False)
            h_yaw = np.zeros((1, N_ERR))
            h_yaw[0, TH] = [math.cos(yaw) * math.tan(pitch), math.sin(yaw) * math.tan(pitch), 1.0]
            if mag is not None:
                m = mag[win].mean(axis=0)
                if np.isfinite(m).all():  # tilt-compensated: R̂·m_B is the field turned by ψ̂ − ψ
                    mw = R @ m
                    z = yaw - math.atan2(mw[1], mw[0]) + self.mag_offset - float(mag_steps[win].mean())
                    update(h_yaw, np.array([_wrap(z - yaw)]), np.array([(ek.mag_heading_std_deg * DEG) ** 2]), True)
            if fw_yaw is not None:
                zy = fw_yaw[win]
                if np.isfinite(zy).all():
                    z = float(np.angle(np.mean(np.exp(1j * zy))))
                    update(h_yaw, np.array([_wrap(z - yaw)]), np.array([(ek.firmware_yaw_std_deg * DEG) ** 2]), True)
            if odo is not None:
                vb = odo[win].mean(axis=0)
                if np.isfinite(vb).all():
                    H = np.zeros((2, N_ERR))
                    H[:, TH] = (R.T @ skew(v))[:2]
                    H[:, VEL] = R.T[:2]
                    update(H, vb - (R.T @ v)[:2], np.full(2, ek.odometry_std ** 2), True)
            if alt is not None:
                z = alt[win]
                z = z[np.isfinite(z)]
                if len(z):
                    H = np.zeros((1, N_ERR))
                    H[0, 8] = 1.0
                    update(H, np.array([z.mean() - p[2]]), np.array([ek.altitude_std ** 2]), True)
            # inject the error into the nominal state
            R = _orthonormal(so3_exp(dx[TH]) @ R)
            v, p, bg, ba = v + dx[VEL], p + dx[POS], bg + dx[BG], ba + dx[BA]
            P = 0.5 * (P + P.T)
            post.append((R, v, p, bg, ba))
            p_post[j] = P
        self.yaw, self.yaw_var = _yaw_pitch(R)[0], P[2, 2]
        self.tilt = (_yaw_pitch(R)[1], math.atan2(R[2, 1], R[2, 2]))
        self.v, self.p, self.bg, self.ba, self.p_bias = v, p, bg, ba, P[9:, 9:]
        self.t_end = float(ts[-1])
        return _Segment(rot, vel, pos, epochs, post, p_post, phi, p_prior)


def _difference(a: tuple, b: tuple) -> np.ndarray:
    """a ⊖ b: the 15-vector error that takes nominal state b to a."""
    th = so3_log(a[0] @ b[0].T)
    return np.concatenate([th] + [x - y for x, y in zip(a[1:], b[1:])])


def _outputs(s: _Segment, smooth: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-sample (rotation (n, 3, 3), velocity, position): the filtered states, or the
    RTS-smoothed ones with the correction interpolated between epochs."""
    J, n = len(s.epochs), len(s.vel)
    corr = np.zeros((J, N_ERR))        # smoothed ⊖ post-update, at each epoch
    end = np.zeros((J, N_ERR))         # smoothed ⊖ propagated (prior), at each epoch
    if smooth:
        xs = s.post[-1]
        for j in range(J - 2, -1, -1):
            b = s.epochs[j + 1]
            prior = (s.rot[b], s.vel[b], s.pos[b], s.post[j][3], s.post[j][4])
            end[j + 1] = _difference(xs, prior)
            C = np.linalg.solve(s.p_prior[j + 1], s.phi[j] @ s.p_post[j]).T
            corr[j] = C @ end[j + 1]
            R0, v0, p0, bg0, ba0 = s.post[j]
            xs = (so3_exp(corr[j][TH]) @ R0, v0 + corr[j][VEL], p0 + corr[j][POS], bg0 + corr[j][BG], ba0 + corr[j][BA])
    # per sample: the propagated state plus the correction, (1 − λ)·corr[j] + λ·end[j + 1]
    delta = np.zeros((n, N_ERR))
    rot, vel, pos = s.rot.copy(), s.vel.copy(), s.pos.copy()
    for j in range(J - 1):
        a, b = s.epochs[j], s.epochs[j + 1]
        lam = np.linspace(0.0, 1.0, b - a + 1)[1:, None]
        delta[a + 1:b + 1] = (1 - lam) * corr[j] + lam * end[j + 1]
    for j, e in enumerate(s.epochs):  # epochs: from the post-update state
        rot[e], vel[e], pos[e] = s.post[j][:3]
        delta[e] = corr[j]
    rot = (Rotation.from_rotvec(delta[:, TH]) * Rotation.from_matrix(rot)).as_matrix()
    return rot, vel + delta[:, VEL], pos + delta[:, POS]


def ekf_estimate(inp: NavInputs, cfg: NavConfig, ekf: EkfConfig | None = None) -> NavResult:
    """Attitude, velocity and position by the error-state Kalman filter (RTS-smoothed
    when offline). ``sources`` holds the complementary pipeline's single-source
    attitudes (gyro, accel_mag, firmware) and the EKF's as "fused"; the final bias
    estimates go into the notes."""
    ek = ekf or EkfConfig()
    smooth = cfg.zero_phase if ek.smooth is None else ek.smooth
    n = len(inp.t)
    quat, vel, pos = np.full((n, 4), np.nan), np.zeros((n, 3)), np.zeros((n, 3))
    inner = replace(inp, notes=[], yaw_steps=[])
    single = complementary_estimate(inner, cfg).sources
    inp.yaw_steps = inner.yaw_steps
    inp.notes += step_notes(inp.yaw_steps)
    fw_yaw = single["firmware"].as_euler("ZYX")[:, 0] if "firmware" in single else None
    mag_steps = [s for s in inp.yaw_steps if s.source == MAGNETOMETER]
    filt = _Filter(inp, cfg, ek, fw_yaw, step_correction(n, mag_steps) if mag_steps else None,
                   [s.index for s in mag_steps])
    for seg in inp.segments:
        r, vel[seg], pos[seg] = _outputs(filt.run(seg), smooth)
        quat[seg] = Rotation.from_matrix(r).as_quat()
    quat = pd.DataFrame(quat).ffill().bfill().to_numpy()
    held = np.ones(n, bool)
    for seg in inp.segments:
        held[seg] = False
    for arr in (vel, pos):  # samples outside any segment hold the previous state
        arr[held] = np.nan
        arr[:] = pd.DataFrame(arr).ffill().bfill().to_numpy()
    inp.notes.append(f"EKF final biases: gyro {np.round(filt.bg / DEG, 4).tolist()} °/s, "
                     f"accelerometer {np.round(filt.ba / STANDARD_GRAVITY * 1e3, 2).tolist()} mg (body x, y, z)")
    rot = Rotation.from_quat(quat)
    eul = rot.as_euler("ZYX")
    states = pd.DataFrame({"t": inp.t, "roll": eul[:, 2], "pitch": eul[:, 1], "yaw": eul[:, 0]})
    states[["qx", "qy", "qz", "qw"]] = quat
    states[["vx", "vy", "vz"]] = vel
    states[["x", "y", "z"]] = pos
    seg_id = np.zeros(n, dtype=int)
    for k, seg in enumerate(inp.segments):
        seg_id[seg] = k
    states["segment"] = seg_id
    sources = {k: v for k, v in single.items() if k != "fused"} | {"fused": rot}
    return NavResult(states, sources, inp, "ekf")
