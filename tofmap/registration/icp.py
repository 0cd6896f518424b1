"""open3d's point-to-plane ICP as an ``Aligner`` (tofmap.registration.aligner), the default
aligner: open3d fits in stages (robust Huber kernel), then the seam's degeneracy handling and
fusion with the prior (``tofmap.registration.aligner.fuse``)."""
from __future__ import annotations

from collections import deque
from typing import Sequence

import numpy as np
import open3d as o3d

from tofmap.frames.prepare import PreparedFrame
from tofmap.mapping.clouds import merged_at_poses
from tofmap.registration.aligner import (MIN_CORRESPONDENCES, Alignment, Fit, IcpConfig, Stage, fuse, icp_stages,
                                         rejected)

o3d_registration = o3d.pipelines.registration


class MergedLocalMap:
    """The local map as the last ``frames`` keyframes' clouds (camera-frame clouds placed in
    the world at their poses), merged and voxelised at ``voxel`` (m) when asked for after
    they changed."""

    def __init__(self, frames: int, voxel: float):
        self.items: deque[list] = deque(maxlen=frames)   # [frame index, world-frame cloud]
        self.voxel = voxel
        self._merged: o3d.geometry.PointCloud | None = None

    def add(self, frame_index: int, frame: PreparedFrame, T_WC: np.ndarray) -> None:
        self.items.append([frame_index, o3d.geometry.PointCloud(frame.cloud).transform(T_WC)])
        self._merged = None

    def correct(self, correction: np.ndarray, from_frame: int) -> None:
        """Apply a world-frame correction to the entries from ``from_frame`` on."""
        for index, cloud in self.items:
            if index >= from_frame:
                cloud.transform(correction)
        self._merged = None

    def target(self) -> o3d.geometry.PointCloud:
        if self._merged is None:
            self._merged = merged_at_poses([c for _, c in self.items], None, self.voxel)
        return self._merged


class Open3dPointToPlane:
    """open3d's point-to-plane ICP in stages (robust kernel ``cfg.huber_m``), then the
    degeneracy handling and the fusion with the prior (``fuse``)."""

    def __init__(self, cfg: IcpConfig):
        self.cfg = cfg
        kernel = (o3d_registration.HuberLoss(cfg.huber_m),) if cfg.huber_m > 0 else ()
        self.estimation = o3d_registration.TransformationEstimationPointToPlane(*kernel)

    def criteria(self, iterations: int) -> "o3d_registration.ICPConvergenceCriteria":
        """open3d's stopping rule for a stage of at most ``iterations`` iterations."""
        return o3d_registration.ICPConvergenceCriteria(self.cfg.converged_fitness, self.cfg.converged_rmse_m,
                                                       iterations)

    def local_map(self, frames: int, voxel: float) -> MergedLocalMap:
        """An empty local map of ``frames`` keyframes, merged at ``voxel`` (m)."""
        return MergedLocalMap(frames, voxel)

    def fit(self, source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, init: np.ndarray,
            stages: Sequence[Stage]) -> Fit:
        """ICP of ``source`` to ``target`` (which needs normals) from ``init`` (4 × 4,
        source → target), one ``stages`` entry after the other."""
        result = registered = None
        T = init
        for stage in stages:
            cloud = source if stage.every == 1 else source.uniform_down_sample(stage.every)
            got = o3d_registration.registration_icp(cloud, target, stage.distance_m, T, self.estimation,
                                                    self.criteria(stage.iterations))
            if result is None or len(got.correspondence_set) >= stage.min_correspondences:
                result, registered = got, cloud
            T = result.transformation
        return Fit(np.asarray(result.transformation), float(result.fitness), float(result.inlier_rmse),
                   np.asarray(result.correspondence_set), np.asarray(registered.points))

    def align(self, source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, init: np.ndarray, *,
              prior_information: np.ndarray | None = None, systematic: np.ndarray | None = None,
              keep_prior_where_degenerate: bool = True) -> Alignment:
        """Register ``source`` to ``target`` (which needs normals) from the prior ``init``
        (4 × 4, source → target) and fuse the result with it (``fuse``, which says what
        the keywords mean)."""
        if len(source.points) < MIN_CORRESPONDENCES or len(target.points) < MIN_CORRESPONDENCES \
                or not target.has_normals():
            return rejected(init)  # nothing to register against (e.g. a blank or covered frame)
        fit = self.fit(source, target, init, icp_stages(self.cfg, len(source.points), keep_prior_where_degenerate))
        return fuse(init, fit, np.asarray(target.normals), self.cfg, prior_information=prior_information,
                    systematic=systematic, keep_prior_where_degenerate=keep_prior_where_degenerate)
