"""Navigation estimates against ground truth: attitude per axis and position drift.

Frames: the estimate's world W and the ground truth's G differ by a constant rotation
A (and, for motion capture tracking a marker M, a constant body offset B): see
``tofmap.evaluation.attitude.align``. Positions are compared after rotating the
estimate by A and translating both to start at the first compared sample.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from tofmap.evaluation.attitude import align, attitude_error
from tofmap.trajectory import Trajectory


def overlap(t: np.ndarray, gt: Trajectory) -> np.ndarray:
    """Mask of the times ``t`` inside the ground truth's span."""
    return (t >= gt.t[0]) & (t <= gt.t[-1])


def position_error(t: np.ndarray, est_xyz: np.ndarray, gt: Trajectory, a: Rotation) -> dict:
    """RMSE, final error (m) and drift (final error as % of the true path length) of
    positions (N, 3) at times t, after the world rotation ``a`` and a common start."""
    sel = overlap(t, gt)
    truth = gt.interpolate(t[sel]).positions
    est = a.apply(est_xyz[sel])
    err = np.linalg.norm((est - est[0]) - (truth - truth[0]), axis=1)
    path = float(np.linalg.norm(np.diff(truth, axis=0), axis=1).sum())
    return {"position_rmse_m": float(np.sqrt(np.mean(err ** 2))), "position_final_error_m": float(err[-1]),
            "path_length_m": path,
            "drift_percent": float(100 * err[-1] / path) if path > 0.05 else None}


def evaluate_navigation(t: np.ndarray, sources: dict[str, Rotation], est_xyz: np.ndarray | None, gt: Trajectory,
                        with_body_offset: bool) -> dict:
    """Per-source attitude errors (all sources aligned with the fused estimate's A, B,
    so they share one frame) and, given positions, the position error."""
    sel = overlap(t, gt)
    truth = gt.interpolate(t[sel]).rotations
    a, b = align(sources["fused"][sel], truth, with_body_offset)
    out = {"alignment": {"world_A_zyx_deg": a.as_euler("ZYX", degrees=True).tolist(),
                         "body_B_zyx_deg": b.as_euler("ZYX", degrees=True).tolist()},
           "attitude": {name: attitude_error(r[sel], truth, a, b).as_dict() for name, r in sources.items()}}
    if est_xyz is not None:
        out["position"] = position_error(t, est_xyz, gt, a)
    return out
