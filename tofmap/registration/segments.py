"""Segment stitching: the frames are cut into segments of ``segment`` frames and each
segment's merged cloud is aligned by ICP to the previous segment's, automatically —
the study did this by hand every 100 frames. The correction moves the segment and
everything after it rigidly; directions the two clouds cannot constrain keep the
registration's poses."""
from __future__ import annotations

import numpy as np
import open3d as o3d

from tofmap.registration.icp import IcpConfig, IcpResult, icp
from tofmap.registration.methods import blend_se3


def merged_cloud(clouds: list[o3d.geometry.PointCloud], poses: np.ndarray, voxel: float) -> o3d.geometry.PointCloud:
    """Camera-frame clouds placed by their poses (world), merged and voxelised."""
    merged = o3d.geometry.PointCloud()
    for c, T in zip(clouds, poses):
        merged += o3d.geometry.PointCloud(c).transform(T)
    return merged.voxel_down_sample(voxel)


def stitch_segments(clouds: list[o3d.geometry.PointCloud], poses: np.ndarray, segment: int, icp_cfg: IcpConfig,
                    voxel: float, weight: float = 1.0) -> tuple[np.ndarray, list[dict]]:
    """Poses after aligning each segment to the previous one (``weight`` scales each
    correction on SE(3): method 2 uses W_ICP); one report row per segment boundary."""
    poses = poses.copy()
    reports = []
    for start in range(segment, len(poses), segment):
        prev = merged_cloud(clouds[start - segment:start], poses[start - segment:start], voxel)
        stop = min(start + segment, len(poses))
        cur = merged_cloud(clouds[start:stop], poses[start:stop], voxel)
        if len(prev.points) < 50 or len(cur.points) < 50:
            continue
        res: IcpResult = icp(cur, prev, np.eye(4), icp_cfg, keep_prior_where_degenerate=True)
        corr = blend_se3(res.T, np.eye(4), weight) if weight != 1.0 else res.T
        if res.accepted:
            poses[start:] = corr @ poses[start:]
        shift = float(np.linalg.norm(corr[:3, 3])) if res.accepted else 0.0
        angle = float(np.degrees(np.arccos(np.clip((np.trace(corr[:3, :3]) - 1) / 2, -1, 1)))) if res.accepted else 0.0
        reports.append({"segment_start_frame": start, "accepted": res.accepted, "fitness": res.fitness,
                        "rmse_m": res.rmse, "degenerate_directions": res.degenerate,
                        "correction_m": shift, "correction_deg": angle})
    return poses, reports
