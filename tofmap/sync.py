"""Navigation states at the ToF frames' timestamps.

Frame timestamps are on the camera clock; navigation on the navdata clock:
t_nav = t_camera − time_offset (camera − navdata, s). Positions are interpolated
linearly and rotations by slerp. A frame whose neighbouring navigation samples are
more than ``max_gap_s`` apart, or that lies outside the navigation's span, is
uncovered.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from tofmap.trajectory import Trajectory


def increasing_stamps(t: np.ndarray) -> np.ndarray:
    """Mask of the samples later than every earlier one: a repeated or backward stamp is not used."""
    t = np.asarray(t, dtype=float)
    return t > np.maximum.accumulate(np.r_[-np.inf, t[:-1]])


def nav_poses_at(states: pd.DataFrame, frame_t: np.ndarray, time_offset_s: float = 0.0,
                 max_gap_s: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Body poses T_WB (N, 4, 4) at the frame times and the covered mask (N,).
    Uncovered frames get the identity pose (never used as a pose: check the mask)."""
    states = states[increasing_stamps(states["t"].to_numpy())]
    t = states["t"].to_numpy()
    tn = np.asarray(frame_t, dtype=float) - time_offset_s
    idx = np.clip(np.searchsorted(t, tn, side="right"), 0, len(t))
    idx[tn == t[-1]] = len(t) - 1  # a frame exactly at the last sample is covered, like one at the first
    inside = (idx > 0) & (idx < len(t))
    covered = inside.copy()
    covered[inside] = (t[idx[inside]] - t[idx[inside] - 1]) <= max_gap_s
    poses = np.tile(np.eye(4), (len(tn), 1, 1))
    if covered.any():
        traj = Trajectory(t, states[["x", "y", "z"]].to_numpy(),
                          Rotation.from_quat(states[["qx", "qy", "qz", "qw"]].to_numpy()))
        poses[covered] = traj.interpolate(tn[covered]).matrices()
    return poses, covered
