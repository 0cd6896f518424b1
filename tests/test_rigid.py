"""Rigid-body algebra (tofmap.rigid): exp/log round trips near 0 and near π."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tofmap.rigid import (blend_se3, from_twist_about, perpendicular, so3_exp, so3_log, tilt_angle, twist,
                          twist_about, twist_shift, up_rotation_to)

AXES = [np.array([0.0, 0.0, 1.0]), np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5]),
        np.array([0.6, 0.0, -0.8])]
ANGLES = [0.0, 1e-12, 1e-8, 1e-4, 0.3, 2.0, math.pi - 1e-2, math.pi - 1e-4, math.pi - 1e-7, math.pi - 1e-10,
          math.pi]


def _same_rotation(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (rad) of a·bᵀ."""
    return float(Rotation.from_matrix(a @ b.T).magnitude())


@pytest.mark.parametrize("angle", ANGLES)
@pytest.mark.parametrize("axis", AXES, ids=["z", "oblique", "xz"])
def test_so3_log_and_exp_round_trip_from_zero_to_half_a_turn(axis, angle):
    phi = axis * angle
    R = so3_exp(phi)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
    assert _same_rotation(R, Rotation.from_rotvec(phi).as_matrix()) < 1e-12
    back = so3_log(R)
    assert np.linalg.norm(back) == pytest.approx(angle, abs=1e-9)
    # at half a turn ±axis are the same rotation
    assert min(np.linalg.norm(back - phi), np.linalg.norm(back + phi)) < 1e-9
    assert _same_rotation(so3_exp(back), R) < 1e-9


def test_so3_log_near_half_a_turn_is_finite_where_the_closed_form_divides_by_zero():
    R = Rotation.from_rotvec(np.pi * AXES[1]).as_matrix()
    v = so3_log(R)
    assert np.all(np.isfinite(v)) and np.linalg.norm(v) == pytest.approx(np.pi, abs=1e-12)
    assert abs(abs(v @ AXES[1]) - np.pi) < 1e-9


@pytest.mark.parametrize("angle", ANGLES)
def test_twist_about_round_trips_through_half_a_turn(angle):
    rng = np.random.default_rng(3)
    c, length = rng.normal(size=3), 1.7
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(angle * AXES[1]).as_matrix()
    T[:3, 3] = [0.3, -0.2, 0.5]
    xi = twist_about(T, c, length)
    assert np.linalg.norm(xi[:3]) == pytest.approx(angle * length, abs=1e-9)
    back = from_twist_about(xi, c, length)
    assert _same_rotation(back[:3, :3], T[:3, :3]) < 1e-9
    assert np.allclose(back[:3, 3], T[:3, 3], atol=1e-12)
    # the point c moves by the twist's v
    assert np.allclose(T[:3, :3] @ c + T[:3, 3], c + xi[3:], atol=1e-12)


@pytest.mark.parametrize("angle", ANGLES)
def test_twist_is_rotation_vector_and_translation(angle):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(angle * AXES[2]).as_matrix()
    T[:3, 3] = [1.0, 2.0, 3.0]
    xi = twist(T)
    assert np.linalg.norm(xi[:3]) == pytest.approx(angle, abs=1e-9)
    assert np.array_equal(xi[3:], T[:3, 3])
    back = from_twist_about(xi, np.zeros(3), 1.0)  # about the origin, unscaled: twist's inverse
    assert _same_rotation(back[:3, :3], T[:3, :3]) < 1e-9 and np.allclose(back[:3, 3], T[:3, 3])


def test_twist_shift_moves_a_small_motions_reference_point():
    omega, v_c, d = np.array([1e-6, -2e-6, 3e-6]), np.array([1e-5, 0.0, -1e-5]), np.array([0.5, -1.0, 2.0])
    xi_p = twist_shift(d) @ np.concatenate([omega, v_c])
    assert np.allclose(xi_p, np.concatenate([omega, v_c + np.cross(omega, d)]), rtol=0, atol=1e-18)


def test_blend_tilt_and_up_rotation():
    a, b = np.eye(4), np.eye(4)
    b[:3, :3] = Rotation.from_rotvec([0.0, 0.4, 0.0]).as_matrix()
    half = blend_se3(a, b, 0.5)
    assert tilt_angle(half[:3, :3], a[:3, :3]) == pytest.approx(0.2)
    for u, w in [(AXES[0], AXES[1]), (AXES[1], -AXES[1]), (AXES[2], AXES[2])]:
        R = up_rotation_to(u, w)
        assert np.allclose(R @ u, w, atol=1e-12)
    p = perpendicular(AXES[1])
    assert abs(p @ AXES[1]) < 1e-15 and np.linalg.norm(p) == pytest.approx(1.0)
