"""Rigid-body algebra shared by the stages (the rotations themselves are scipy's).

Rotations R are 3 × 3 matrices and poses T 4 × 4 homogeneous matrices, with the frames
the caller's (T_WC: camera → world). Angles are in radians, lengths in metres. A
twist is a 6-vector ordered (rotation, translation): (ω, v), ω a rotation vector (the
rotation's axis times its angle, SO(3)'s log), v a translation.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

#: ``so3_log`` takes scipy's rotation vector where the angle is this close to π (rad):
#: there the closed form's 1/sin θ breaks down
NEAR_PI_RAD = 1e-3


def skew(v: np.ndarray) -> np.ndarray:
    """[v]× (3 × 3): the matrix with [v]× · x = v × x."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation matrix (3 × 3) of rotation vector ``phi`` (rad); to first
    order (I + [φ]×) below 1e-9 rad."""
    a = math.sqrt(phi @ phi)
    k = skew(phi)
    if a < 1e-9:
        return np.eye(3) + k
    return np.eye(3) + (math.sin(a) / a) * k + ((1.0 - math.cos(a)) / (a * a)) * (k @ k)


def so3_log(r: np.ndarray) -> np.ndarray:
    """The rotation vector (rad, angle in [0, π]) of rotation matrix ``r`` (3 × 3): the
    closed form from the trace and the antisymmetric part, or, within ``NEAR_PI_RAD``
    of half a turn (where that part vanishes), scipy's ``Rotation.as_rotvec``."""
    c = max(-1.0, min(1.0, 0.5 * (r[0, 0] + r[1, 1] + r[2, 2] - 1.0)))
    a = math.acos(c)
    if math.pi - a < NEAR_PI_RAD:
        return Rotation.from_matrix(r).as_rotvec()
    v = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return v if a < 1e-9 else v * (a / math.sin(a))


def twist(T: np.ndarray) -> np.ndarray:
    """(ω, t) of a pose T (4 × 4): its rotation vector (rad, scipy's, through π) and its
    translation (m), as open3d's residuals are — SE(3)'s log for a pose near the
    identity, to first order."""
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def twist_about(T_delta: np.ndarray, c: np.ndarray, length: float) -> np.ndarray:
    """(ω·L, v) of the motion T_delta (4 × 4) written as x ↦ R(x − c) + c + v: the
    rotation vector (rad, scipy's, through π; ``T_delta``'s rotation taken as
    orthonormal) scaled by the length L (m), and the translation v (m) of the point ``c``
    (m, 3)."""
    R, t = T_delta[:3, :3], T_delta[:3, 3]
    omega = Rotation.from_matrix(R, assume_valid=True).as_rotvec()
    return np.concatenate([omega * length, R @ c + t - c])


def from_twist_about(xi: np.ndarray, c: np.ndarray, length: float) -> np.ndarray:
    """The motion (4 × 4) whose ``twist_about(·, c, length)`` is ``xi`` (ω·L, v)."""
    R = Rotation.from_rotvec(xi[:3] / length).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c + xi[3:] - R @ c
    return T


def twist_shift(d: np.ndarray) -> np.ndarray:
    """M (6 × 6) with ξ_p = M · ξ_c: a small motion as a twist (ω, v_c) about a point c,
    and as one (ω, v_p) about the point p = c + ``d`` (m): v_p = v_c + ω × d."""
    m = np.eye(6)
    m[3:, :3] = -skew(d)  # ω × d = −[d]× ω
    return m


def blend_se3(a: np.ndarray, b: np.ndarray, weight_a: float) -> np.ndarray:
    """weight_a·a + (1 − weight_a)·b on SE(3) (4 × 4 each): rotation by slerp,
    translation linearly."""
    rots = Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]]))
    out = np.eye(4)
    out[:3, :3] = Slerp([0.0, 1.0], rots)([1.0 - weight_a]).as_matrix()[0]
    out[:3, 3] = weight_a * a[:3, 3] + (1.0 - weight_a) * b[:3, 3]
    return out


def tilt_angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """The angle (rad) between the world's up seen from two camera rotations R_WC
    (3 × 3): their tilt difference, blind to yaw."""
    return float(np.arccos(np.clip(R_a[2] @ R_b[2], -1.0, 1.0)))  # Rᵀ·z is R's third row


def up_rotation_to(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3 × 3) taking unit vector ``a`` to unit vector ``b`` (half
    a turn about a ``perpendicular`` axis where they are opposite)."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        return np.eye(3) if c > 0 else Rotation.from_rotvec(np.pi * perpendicular(a)).as_matrix()
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()


def perpendicular(a: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to ``a`` (3,): its cross product with the axis it is
    least along."""
    e = np.eye(3)[int(np.argmin(np.abs(a)))]
    v = np.cross(a, e)
    return v / np.linalg.norm(v)
