"""Segment stitching: the frames are cut into segments of ``segment`` frames and each
segment's merged cloud is aligned (``Aligner``) to the previous segment's, automatically —
the study did this by hand every 100 frames. The correction moves the segment and
everything after it rigidly; directions the two clouds cannot constrain keep the
registration's poses."""
from __future__ import annotations

import numpy as np
import open3d as o3d

from tofmap.mapping.clouds import merged_at_poses
from tofmap.registration.aligner import ROTATION_KEPT, Aligner
from tofmap.rigid import blend_se3


def merged_cloud(clouds: list[o3d.geometry.PointCloud], poses: np.ndarray, voxel: float) -> o3d.geometry.PointCloud:
    """Camera-frame clouds placed by their poses (world), merged and voxelised."""
    return merged_at_poses(clouds, poses, voxel)


def stitch_correction(prev_clouds: list[o3d.geometry.PointCloud], prev_poses: np.ndarray,
                      cur_clouds: list[o3d.geometry.PointCloud], cur_poses: np.ndarray, aligner: Aligner,
                      voxel: float, weight: float = 1.0, keep_rotation: bool = False) -> tuple[np.ndarray, dict]:
    """The world-frame correction (4 × 4) that ``aligner`` finds for the current segment's
    merged cloud against the previous one's (``weight`` scales it on SE(3): method 2 uses W_ICP;
    ``keep_rotation``: a translation only, as method 4 keeps the navigation's rotation),
    and a report: accepted, fitness, RMSE, degenerate directions, size of the correction."""
    prev = merged_cloud(prev_clouds, prev_poses, voxel)
    cur = merged_cloud(cur_clouds, cur_poses, voxel)
    if len(prev.points) < 50 or len(cur.points) < 50:
        return np.eye(4), {"accepted": False, "fitness": 0.0, "rmse_m": float("nan"), "degenerate_directions": 6,
                           "correction_m": 0.0, "correction_deg": 0.0}
    res = aligner.align(cur, prev, np.eye(4), keep_prior_where_degenerate=True,
                        prior_information=ROTATION_KEPT if keep_rotation else None)
    corr = blend_se3(res.T, np.eye(4), weight) if res.accepted else np.eye(4)
    angle = float(np.degrees(np.arccos(np.clip((np.trace(corr[:3, :3]) - 1) / 2, -1, 1))))
    return corr, {"accepted": res.accepted, "fitness": res.fitness, "rmse_m": res.rmse,
                  "degenerate_directions": res.degenerate, "correction_m": float(np.linalg.norm(corr[:3, 3])),
                  "correction_deg": angle}
