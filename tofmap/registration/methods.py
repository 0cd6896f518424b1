"""The four registration methods, frame by frame, against a local map.

Poses are T_WC (camera → world, 4 × 4) in the navigation world frame.
- Method 1, navigation only: T_k = N_k (the navigation's camera pose).
- Method 2, weighted: the relative motion is the SE(3) blend of the navigation's
  N_k−1⁻¹·N_k and the ICP's T_k−1⁻¹·T_k^ICP with weight W_n — rotation by slerp,
  translation linearly (not the study's element-wise sum of matrices); the ICP runs
  from the constant-velocity guess, as in method 3.
- Method 3, ICP only: ICP from the constant-velocity guess T_k−1·(T_k−2⁻¹·T_k−1).
- Method 4, navigation then ICP: ICP from T_k−1·(N_k−1⁻¹·N_k); where the geometry
  cannot constrain a direction the navigation's motion is kept there, and a result
  failing the fitness/RMSE checks is replaced by the navigation's (flagged).
ICP registers each frame to a local map of the last frames (world coordinates).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation, Slerp

from tofmap.frames.prepare import FramePrepConfig, PreparedFrame
from tofmap.registration.icp import IcpConfig, IcpResult, icp

METHODS = (1, 2, 3, 4)


@dataclass
class RegistrationConfig:
    """Settings of the registration stage (metres, seconds)."""

    method: int = 4
    nav_weight: float = 0.5            # W_n of method 2 (W_ICP = 1 − W_n)
    segment: int = 100                 # frames per segment; segments are stitched by ICP
    stitch: bool = True
    local_map_frames: int = 10
    local_map_voxel_m: float = 0.05
    time_offset_s: float | None = None  # camera − navdata clock; None: the recording's known offset
    max_sync_gap_s: float = 0.05
    frames: FramePrepConfig = field(default_factory=FramePrepConfig)
    icp: IcpConfig = field(default_factory=IcpConfig)


def blend_se3(a: np.ndarray, b: np.ndarray, weight_a: float) -> np.ndarray:
    """weight_a·a + (1 − weight_a)·b on SE(3): rotation by slerp, translation linearly."""
    rots = Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]]))
    out = np.eye(4)
    out[:3, :3] = Slerp([0.0, 1.0], rots)([1.0 - weight_a]).as_matrix()[0]
    out[:3, 3] = weight_a * a[:3, 3] + (1.0 - weight_a) * b[:3, 3]
    return out


class LocalMap:
    """The last few registered frames in world coordinates, merged and voxelised."""

    def __init__(self, frames: int, voxel: float):
        self.clouds: deque[o3d.geometry.PointCloud] = deque(maxlen=frames)
        self.voxel = voxel
        self._merged: o3d.geometry.PointCloud | None = None

    def add(self, cloud_camera: o3d.geometry.PointCloud, T_WC: np.ndarray) -> None:
        self.clouds.append(o3d.geometry.PointCloud(cloud_camera).transform(T_WC))
        self._merged = None

    def cloud(self) -> o3d.geometry.PointCloud:
        if self._merged is None:
            merged = o3d.geometry.PointCloud()
            for c in self.clouds:
                merged += c
            self._merged = merged.voxel_down_sample(self.voxel)
        return self._merged

    def __len__(self) -> int:
        return len(self.clouds)


def _row(k: int, frame: PreparedFrame, source: str, res: IcpResult | None, covered: bool) -> dict:
    row = {"frame": k, "t": frame.t, "source": source, "nav_covered": bool(covered),
           "points": len(frame.points), "registration_points": len(frame.cloud.points)}
    if res is not None:
        row.update(fitness=res.fitness, rmse_m=res.rmse, icp_accepted=res.accepted,
                   degenerate_directions=res.degenerate, min_eigen=float(res.eigenvalues[0]))
    return row


def register_frames(frames: Iterable[PreparedFrame], nav_T_WC: np.ndarray | None, covered: np.ndarray | None,
                    cfg: RegistrationConfig) -> tuple[np.ndarray, list[dict]]:
    """Poses (N, 4, 4) T_WC and one diagnostics row per frame. ``nav_T_WC`` are the
    navigation's camera poses at the frames (with ``covered``), or None (method 3)."""
    if cfg.method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}")
    uses_nav = cfg.method in (1, 2, 4)
    if uses_nav and nav_T_WC is None:
        raise ValueError(f"method {cfg.method} needs navigation poses")
    local = LocalMap(cfg.local_map_frames, cfg.local_map_voxel_m)
    poses: list[np.ndarray] = []
    rows: list[dict] = []
    for k, frame in enumerate(frames):
        cov = bool(covered[k]) if covered is not None else False
        nav_ok = uses_nav and cov and (k == 0 or covered[k - 1])
        if k == 0:
            T = nav_T_WC[0].copy() if (uses_nav and cov) else np.eye(4)
            poses.append(T)
            local.add(frame.cloud, T)
            rows.append(_row(k, frame, "nav" if uses_nav and cov else "origin", None, cov))
            continue
        prev = poses[-1]
        cv = prev @ (np.linalg.inv(poses[-2]) @ prev) if k >= 2 else prev.copy()
        nav_rel = np.linalg.inv(nav_T_WC[k - 1]) @ nav_T_WC[k] if nav_ok else None
        res = None
        if cfg.method == 1:
            T, source = (nav_T_WC[k].copy(), "nav") if cov else (cv, "constant velocity (no navigation)")
        elif cfg.method == 3 or (cfg.method in (2, 4) and not nav_ok):
            res = icp(frame.cloud, local.cloud(), cv, cfg.icp, keep_prior_where_degenerate=False)
            T = res.T
            source = "icp" if res.accepted else "constant velocity (icp rejected)"
            if cfg.method != 3:
                source += " (no navigation)"
        elif cfg.method == 2:
            res = icp(frame.cloud, local.cloud(), cv, cfg.icp, keep_prior_where_degenerate=False)
            icp_rel = np.linalg.inv(prev) @ res.T
            T = prev @ blend_se3(nav_rel, icp_rel, cfg.nav_weight)
            source = "nav+icp blend" if res.accepted else "nav+constant velocity blend (icp rejected)"
        else:  # method 4
            prior = prev @ nav_rel
            res = icp(frame.cloud, local.cloud(), prior, cfg.icp, keep_prior_where_degenerate=True)
            T = res.T
            if not res.accepted:
                source = "nav (icp rejected)"
            elif res.degenerate:
                source = f"nav+icp ({res.degenerate} directions from nav)"
            else:
                source = "nav+icp"
        poses.append(T)
        local.add(frame.cloud, T)
        rows.append(_row(k, frame, source, res, cov))
    return np.stack(poses), rows
