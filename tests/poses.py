"""Test helper: 4 × 4 rigid transforms from a rotation vector (rad) and a translation (m)."""
import numpy as np
from scipy.spatial.transform import Rotation


def pose(rotvec=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def yaw_pose(yaw_deg: float, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A turn of ``yaw_deg`` degrees about z, then ``t``."""
    return pose((0.0, 0.0, np.radians(yaw_deg)), t)
