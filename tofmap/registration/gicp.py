"""small_gicp's GICP as an ``Aligner`` (tofmap.registration.aligner), chosen by ``--aligner small-gicp``.

small_gicp (Koide, "small_gicp: Efficient and parallel algorithms for point cloud
registration", JOSS 2024; MIT) fits in C++: Generalized-ICP (Segal, Haehnel & Thrun, RSS
2005; each point's covariance from its ``IcpConfig.gicp_neighbours`` nearest neighbours)
or point-to-plane ICP against a KD-tree target, in the coarse-to-fine stages of the open3d
aligner (``icp_stages``). A frame registers at most ``gicp_source_points`` of its source
points. The local map (``TreeLocalMap``) is the last keyframes' clouds, voxel-grid sampled
together; its target (KD-tree, normals, covariances) is made again after
``gicp_map_refresh`` new keyframes rather than for every frame. After the fit, the nearest
target point of each source point within the last stage's gate, and that point's normal,
give the point-to-plane normal equations, the degenerate directions and the information
the seam's fusion uses (``fuse``): the same for both aligners, whatever cost the fit
minimised.

small_gicp's incremental voxel map (``GaussianVoxelMap``, VGICP) is not used: its Python
binding matches a point to the voxel holding it only, and a fit against five still
keyframes (5 cm voxels, 834 source points) fell from 618 matched points at the true pose
to 54 at a pose 9 mm and 0.4° off, from any start within 2 cm. The binding sets no
covariances from outside either, so a target's are always estimated by small_gicp's own
neighbour search (about 1.5 µs a point).
"""
from __future__ import annotations

from collections import deque
from typing import NamedTuple, Sequence

import numpy as np
import open3d as o3d
import small_gicp

from tofmap.frames.prepare import PreparedFrame
from tofmap.registration.aligner import MIN_CORRESPONDENCES, Alignment, Fit, IcpConfig, Stage, fuse, icp_stages, rejected

#: ``IcpConfig.gicp_cost`` -> small_gicp's registration type
COSTS = {"gicp": "GICP", "point-to-plane": "PLANE_ICP"}


class TreeTarget(NamedTuple):
    """A target of points with normals and covariances (``cloud``), their KD-tree and the
    unit normals (N, 3) as an array."""

    cloud: small_gicp.PointCloud
    tree: small_gicp.KdTree
    normals: np.ndarray


class SourceCloud(NamedTuple):
    """A source's points (M, 3; its own frame, m) and small_gicp's cloud of them with
    covariances."""

    points: np.ndarray
    cloud: small_gicp.PointCloud


class TreeLocalMap:
    """The local map as a KD-tree target (world frame): the clouds of the last ``frames``
    keyframes placed at their poses and voxel-grid sampled at ``voxel`` (m). Its normals and
    covariances cost a nearest-neighbour search a point, so the target is made again only
    after ``refresh`` new keyframes (a frame then registers to keyframes up to ``refresh`` −
    1 frames older than its predecessor), and after a correction moved keyframes."""

    def __init__(self, aligner: "SmallGicp", frames: int, voxel: float, refresh: int):
        self.aligner, self.voxel, self.refresh = aligner, voxel, max(1, refresh)
        self.items: deque[list] = deque(maxlen=frames)   # [frame index, cloud points (camera), T_WC]
        self._target: TreeTarget | None = None
        self._added = 0                                   # keyframes added since the target was made

    def add(self, frame_index: int, frame: PreparedFrame, T_WC: np.ndarray) -> None:
        self.items.append([frame_index, np.asarray(frame.cloud.points), T_WC.copy()])
        self._added += 1
        if self._added >= self.refresh:
            self._target = None

    def correct(self, correction: np.ndarray, from_frame: int) -> None:
        """Move the keyframes from ``from_frame`` on by a world-frame correction (4 × 4)."""
        for item in self.items:
            if item[0] >= from_frame:
                item[2] = correction @ item[2]
        self._target = None

    def target(self) -> TreeTarget | None:
        """The KD-tree target of the keyframes (None: none yet)."""
        if self._target is None and self.items:
            self._target = self.aligner.tree_target(
                np.concatenate([points @ T[:3, :3].T + T[:3, 3] for _, points, T in self.items]), self.voxel)
            self._added = 0
        return self._target


class SmallGicp:
    """small_gicp's GICP (or point-to-plane ICP) in stages, then the degeneracy handling and
    the fusion with the prior (``fuse``)."""

    def __init__(self, cfg: IcpConfig):
        if cfg.gicp_cost not in COSTS:
            raise ValueError(f"gicp_cost must be one of {', '.join(COSTS)}, not {cfg.gicp_cost!r}")
        self.cfg = cfg

    def local_map(self, frames: int, voxel: float) -> TreeLocalMap:
        """An empty local map of ``frames`` keyframes, sampled at ``voxel`` (m)."""
        return TreeLocalMap(self, frames, voxel, self.cfg.gicp_map_refresh)

    def source_cloud(self, points: np.ndarray) -> SourceCloud:
        """Every k-th of ``points`` (M, 3), at most ``IcpConfig.gicp_source_points``, with
        covariances (GICP)."""
        n = self.cfg.gicp_source_points
        points = np.ascontiguousarray(points[::-(-len(points) // n)] if 0 < n < len(points) else points,
                                      dtype=np.float64).reshape(-1, 3)
        cloud = small_gicp.PointCloud(points)
        if len(points) >= MIN_CORRESPONDENCES and self.cfg.gicp_cost == "gicp":
            small_gicp.estimate_covariances(cloud, None, self.cfg.gicp_neighbours, self.cfg.gicp_threads)
        return SourceCloud(points, cloud)

    def tree_target(self, points: np.ndarray, voxel: float = 0.0) -> TreeTarget | None:
        """A KD-tree target of ``points`` (N, 3; m), voxel-grid sampled at ``voxel`` (m; 0:
        as they are), with normals and covariances; None with too few points."""
        cloud = small_gicp.PointCloud(np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3))
        if voxel > 0:
            cloud = small_gicp.voxelgrid_sampling(cloud, voxel, 1)  # one thread: the parallel one varies run to run
        if cloud.size() < MIN_CORRESPONDENCES:
            return None
        tree = small_gicp.KdTree(cloud, self.cfg.gicp_threads)
        small_gicp.estimate_normals_covariances(cloud, tree, self.cfg.gicp_neighbours, self.cfg.gicp_threads)
        return TreeTarget(cloud, tree, np.asarray(cloud.normals())[:, :3])

    def fit(self, source: SourceCloud, target: TreeTarget, init: np.ndarray, stages: Sequence[Stage]) -> Fit:
        """small_gicp's fit of ``source`` to ``target`` from ``init`` (4 × 4, source →
        target), one ``stages`` entry after the other (a stage on a subset estimates the
        subset's covariances; of two, the wide one stops after ``gicp_wide_iterations``);
        its correspondences are the nearest target points within the last stage's gate at
        the final pose."""
        cfg = self.cfg
        T, gate, used = init, stages[0].distance_m, source.points
        for k, stage in enumerate(stages):
            sub = source if stage.every == 1 else self.source_cloud(source.points[::stage.every])
            wide = k == 0 and len(stages) > 1  # the wide gate's stage of two: gicp_wide_iterations
            got = small_gicp.align(target.cloud, sub.cloud, target.tree, T, registration_type=COSTS[cfg.gicp_cost],
                                   max_correspondence_distance=stage.distance_m, num_threads=cfg.gicp_threads,
                                   max_iterations=cfg.gicp_wide_iterations if wide else stage.iterations,
                                   rotation_epsilon=cfg.gicp_rotation_epsilon_rad,
                                   translation_epsilon=cfg.gicp_translation_epsilon_m)
            if k == 0 or got.num_inliers >= stage.min_correspondences:
                T, gate, used = np.asarray(got.T_target_source), stage.distance_m, sub.points
        moved = used @ T[:3, :3].T + T[:3, 3]
        nearest, d2 = target.tree.batch_nearest_neighbor_search(moved, cfg.gicp_threads)
        nearest, d2 = np.asarray(nearest, np.int64).reshape(-1), np.asarray(d2, float).reshape(-1)
        inlier = (nearest >= 0) & (d2 <= gate * gate)
        corr = np.column_stack([np.flatnonzero(inlier), nearest[inlier]])
        rmse = float(np.sqrt(d2[inlier].mean())) if inlier.any() else float("inf")
        return Fit(T, float(inlier.mean()) if len(moved) else 0.0, rmse, corr, used)

    def align(self, source: o3d.geometry.PointCloud, target: TreeTarget | o3d.geometry.PointCloud | None,
              init: np.ndarray, *, prior_information: np.ndarray | None = None,
              systematic: np.ndarray | None = None, keep_prior_where_degenerate: bool = True) -> Alignment:
        """Register ``source`` to ``target`` (a ``local_map``'s target, or an open3d cloud)
        from the prior ``init`` (4 × 4, source → target) and fuse the result with it
        (``fuse``, which says what the keywords mean)."""
        if isinstance(target, o3d.geometry.PointCloud):
            target = self.tree_target(np.asarray(target.points))
        src = self.source_cloud(np.asarray(source.points))
        if target is None or len(src.points) < MIN_CORRESPONDENCES:
            return rejected(init)  # nothing to register, or against (e.g. a blank or covered frame)
        fit = self.fit(src, target, init, icp_stages(self.cfg, len(src.points), keep_prior_where_degenerate))
        return fuse(init, fit, target.normals, self.cfg, prior_information=prior_information,
                    systematic=systematic, keep_prior_where_degenerate=keep_prior_where_degenerate)
