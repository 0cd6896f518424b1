"""Attitude R_WB (body → world) from gyroscope, accelerometer, magnetometer and the
firmware estimate, by complementary filtering on SO(3).

The study's complementary filter θ_k = x·θ_meas,k + (1 − x)·(θ_k−1 + ω·dt) equals
"gyro attitude + single-pole low-pass (α = 1 − x) of the error between measurement
and gyro attitude". tofmap applies it to rotations: the error is the world-frame
rotation vector e_k = Log(R_meas,k · R_gyro,kᵀ), low-passed, and put back as
R_k = Exp(ē_k) · R_gyro,k — so no Euler angle is ever blended, there is no pitch
singularity, and offline processing can run the low-pass zero-phase.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from tofmap.nav.filters import single_pole
from tofmap.units import STANDARD_GRAVITY


def integrate_gyro(t: np.ndarray, gyro: np.ndarray, initial: Rotation) -> Rotation:
    """Integrate body rates (N, 3) rad/s from ``initial``: R_k = R_k−1 · Exp(ω̄·dt) with
    ω̄ the mean rate over the step (second-order accurate). A prefix product, vectorised."""
    dt = np.diff(t)
    w_mid = 0.5 * (gyro[1:] + gyro[:-1])
    steps = Rotation.from_rotvec(w_mid * dt[:, None])
    q = _prefix_product(steps.as_quat())
    return Rotation.concatenate([initial, initial * Rotation.from_quat(q)])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (…, 4) quaternions in scipy's (x, y, z, w) order: a · b."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def _prefix_product(q: np.ndarray) -> np.ndarray:
    """Inclusive prefix product q_0 · q_1 · … · q_k for every k (Hillis–Steele scan,
    log2(N) vectorised steps), renormalised."""
    out = q.copy()
    shift = 1
    while shift < len(out):
        out[shift:] = _quat_mul(out[:-shift].copy(), out[shift:])
        out /= np.linalg.norm(out, axis=1, keepdims=True)
        shift *= 2
    return out


def tilt_from_accel(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(roll, pitch) in rad from specific force (N, 3) in body axes, assuming the
    acceleration is small against gravity: f = g·(−sinθ, sinφ·cosθ, cosφ·cosθ)."""
    roll = np.arctan2(f[:, 1], f[:, 2])
    pitch = np.arctan2(-f[:, 0], np.hypot(f[:, 1], f[:, 2]))
    return roll, pitch


def heading_from_mag(m: np.ndarray, roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Tilt-compensated heading (rad): the body field levelled by roll and pitch,
    m_h = Ry(θ)·Rx(φ)·m_B, gives ψ = atan2(−m_h,y, m_h,x) relative to the horizontal
    field direction (magnetic north along world +x)."""
    tilt = Rotation.from_euler("YX", np.column_stack([pitch, roll]))
    mh = tilt.apply(m)
    return np.arctan2(-mh[:, 1], mh[:, 0])


def attitude_from_accel_mag(f: np.ndarray, m: np.ndarray | None, yaw_offset: float | np.ndarray = 0.0,
                            yaw_fallback: np.ndarray | None = None) -> Rotation:
    """The long-term-stable attitude: roll and pitch from gravity, yaw from the
    tilt-compensated magnetometer + ``yaw_offset`` (rad; one, or one per sample), or
    ``yaw_fallback`` when there is no magnetometer."""
    roll, pitch = tilt_from_accel(f)
    if m is not None:
        yaw = heading_from_mag(m, roll, pitch) + yaw_offset
    elif yaw_fallback is not None:
        yaw = yaw_fallback
    else:
        yaw = np.zeros(len(f))
    return Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll]))


def blend_tilt_yaw(a: Rotation, b: Rotation, weight_tilt: float, weight_yaw: float) -> Rotation:
    """Move ``a`` toward ``b`` by ``weight_tilt`` in the horizontal (tilt) components of
    the world-frame difference rotation and by ``weight_yaw`` in its vertical (heading)
    component: Exp(W·Log(b·aᵀ))·a with W = diag(w_tilt, w_tilt, w_yaw)."""
    delta = (b * a.inv()).as_rotvec()
    return Rotation.from_rotvec(delta * np.array([weight_tilt, weight_tilt, weight_yaw])) * a


def complementary(gyro_att: Rotation, meas_att: Rotation, x: float, zero_phase: bool = True,
                  meas_weight: np.ndarray | None = None) -> Rotation:
    """Fuse the gyro attitude with a measured attitude: weight ``x`` per sample on the
    measurement (the study's x; α = 1 − x). ``meas_weight`` (N,) in [0, 1] scales
    the measurement's trust per sample (e.g. 0 while accelerating hard): where it is 0
    the error is held, not pulled toward the measurement."""
    err = _unwrap_rotvec((meas_att * gyro_att.inv()).as_rotvec())
    if meas_weight is None:
        smooth = single_pole(err, 1.0 - x, zero_phase)
    else:  # normalised weighted low-pass: untrusted samples neither pull nor count
        w = np.asarray(meas_weight, dtype=float)[:, None]
        den = single_pole(np.repeat(w, 1, axis=1), 1.0 - x, zero_phase)
        num = single_pole(err * w, 1.0 - x, zero_phase)
        smooth = np.where(den > 1e-9, num / np.maximum(den, 1e-9), 0.0)
    return Rotation.from_rotvec(smooth) * gyro_att


def _unwrap_rotvec(v: np.ndarray) -> np.ndarray:
    """Make successive rotation vectors continuous where they cross |v| = π (v and
    v − 2π·v/|v| are the same rotation): flip a sample when the flipped form lies
    closer to its predecessor."""
    n = np.linalg.norm(v, axis=1)
    cand = np.flatnonzero(n > np.pi / 2)
    if not len(cand):
        return v
    out = v.copy()
    for k in cand:  # only the samples near half a turn, usually none
        if k == 0:
            continue
        alt = out[k] - 2 * np.pi * out[k] / n[k]
        if np.linalg.norm(alt - out[k - 1]) < np.linalg.norm(out[k] - out[k - 1]):
            out[k] = alt
    return out


def accel_trust(f: np.ndarray, width_g: float = 0.1) -> np.ndarray:
    """Trust in the accelerometer's gravity direction, 1 when |f| = 1 g, falling
    linearly to 0 at |f| = (1 ± width_g) g."""
    dev = np.abs(np.linalg.norm(f, axis=1) / STANDARD_GRAVITY - 1.0)
    return np.clip(1.0 - dev / width_g, 0.0, 1.0)
