"""small_gicp's GICP as an ``Aligner`` (tofmap.registration.aligner), the default aligner.

small_gicp (Koide, "small_gicp: Efficient and parallel algorithms for point cloud
registration", JOSS 2024; MIT) fits in C++. Each source point gets a covariance from its
``IcpConfig.gicp_neighbours`` nearest neighbours (Generalized-ICP: Segal, Haehnel & Thrun,
RSS 2005). A frame registers to the local map as voxelized GICP (VGICP: Koide et al., ICRA
2021): the map is small_gicp's incremental ``GaussianVoxelMap``, each voxel (the local
map's voxel size) a Gaussian of the points inserted into it. A registered keyframe's
source points are inserted once, with the covariances its own fit computed, and voxels
no keyframe of the last ``local_map_frames`` touched are dropped (LRU): nothing is merged
again per frame. A stitch correction moves the map's last frames, so the map is made
again from them then (once a segment). Other targets (a segment's cloud) are registered
by GICP against a KD-tree of their points.

Both fits run in the coarse-to-fine stages of the open3d aligner (``icp_stages``). After
the fit, its correspondences at the final pose give the point-to-plane normal equations,
the degenerate directions and the information the seam's fusion uses (``fuse``), the same
for both aligners: against a KD-tree, the nearest target point within the last stage's
gate and its normal; against the voxel map, the voxel holding the source point (its mean
within the gate) and the source point's own normal (the smallest axis of its covariance).
"""
from __future__ import annotations

from collections import deque
from typing import NamedTuple, Sequence

import numpy as np
import open3d as o3d
import small_gicp

from tofmap.frames.prepare import PreparedFrame
from tofmap.registration.aligner import MIN_CORRESPONDENCES, Alignment, Fit, IcpConfig, Stage, fuse, icp_stages, rejected

#: ``IcpConfig.gicp_cost`` -> small_gicp's registration type against a KD-tree (the voxel map's is VGICP)
COSTS = {"gicp": "GICP", "point-to-plane": "PLANE_ICP"}
#: voxel keys are packed into one integer, 21 bits an axis
_KEY_BITS, _KEY_OFFSET = 21, 1 << 20


class TreeTarget(NamedTuple):
    """A target of points with normals and covariances (``cloud``) and their KD-tree."""

    cloud: small_gicp.PointCloud
    tree: small_gicp.KdTree
    normals: np.ndarray            # (N, 3) unit normals


class SourceCloud(NamedTuple):
    """A source's points (M, 3; its own frame, m) as small_gicp's cloud with covariances,
    and each point's unit normal (M, 3)."""

    points: np.ndarray
    cloud: small_gicp.PointCloud
    normals: np.ndarray


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """The integer key (one int64) of the voxel of size ``voxel`` (m) holding each point."""
    k = np.floor(points / voxel).astype(np.int64) + _KEY_OFFSET
    return (k[:, 0] << (2 * _KEY_BITS)) | (k[:, 1] << _KEY_BITS) | k[:, 2]


def voxel_lookup(means: np.ndarray, voxel: float, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each of ``points`` (M, 3) the index of the voxel (size ``voxel``, m; ``means``
    (N, 3) the voxels' means, each inside its voxel) holding it, −1 where none does, and
    the squared distance to that mean (m², inf where none)."""
    index = np.full(len(points), -1, dtype=np.int64)
    d2 = np.full(len(points), np.inf)
    if not len(means) or not len(points):
        return index, d2
    keys = voxel_keys(means, voxel)
    order = np.argsort(keys)
    wanted = voxel_keys(points, voxel)
    at = np.minimum(np.searchsorted(keys[order], wanted), len(keys) - 1)
    found = keys[order][at] == wanted
    index[found] = order[at[found]]
    d2[found] = ((points[found] - means[index[found]]) ** 2).sum(axis=1)
    return index, d2


class VoxelLocalMap:
    """The local map as small_gicp's ``GaussianVoxelMap`` s (world frame), one a resolution:
    ``voxel`` (m) for the narrow stage and each wider stage's gate for its own (coarse to
    fine, as the KD-tree's gates). Each keyframe's source points are inserted at its pose;
    voxels untouched by the last ``frames`` keyframes are dropped. The keyframes are kept,
    to make the maps again after a correction."""

    def __init__(self, aligner: "SmallGicp", frames: int, voxel: float, coarse: Sequence[float] = ()):
        self.aligner, self.frames = aligner, frames
        self.voxels = sorted({voxel, *(c for c in coarse if c > voxel)})
        self.items: deque[list] = deque(maxlen=frames)   # [frame index, SourceCloud, T_WC]
        self.maps = self._new()

    def _new(self) -> list[small_gicp.GaussianVoxelMap]:
        maps = [small_gicp.GaussianVoxelMap(v) for v in self.voxels]
        for m in maps:
            m.set_lru(self.frames, 1)
        return maps

    def _insert(self, source: SourceCloud, T_WC: np.ndarray) -> None:
        if len(source.points):
            for m in self.maps:
                m.insert(source.cloud, T_WC)

    def add(self, frame_index: int, frame: PreparedFrame, T_WC: np.ndarray) -> None:
        source = self.aligner.source_cloud(frame.source)
        self.items.append([frame_index, source, T_WC.copy()])
        self._insert(source, T_WC)

    def correct(self, correction: np.ndarray, from_frame: int) -> None:
        """Move the keyframes from ``from_frame`` on by a world-frame correction; the maps
        are made again from the keyframes kept."""
        for item in self.items:
            if item[0] >= from_frame:
                item[2] = correction @ item[2]
        self.maps = self._new()
        for _, source, T in self.items:
            self._insert(source, T)

    def level(self, distance: float) -> tuple[small_gicp.GaussianVoxelMap, float]:
        """The map (and its voxel size, m) for a stage's gate of ``distance`` (m): the
        coarsest not coarser than it, else the finest."""
        i = max([0] + [k for k, v in enumerate(self.voxels) if v <= distance + 1e-12])
        return self.maps[i], self.voxels[i]

    def target(self) -> "VoxelLocalMap":
        return self


class SmallGicp:
    """small_gicp's VGICP against the local map and GICP against other targets, in stages,
    then the degeneracy handling and the fusion with the prior (``fuse``)."""

    def __init__(self, cfg: IcpConfig):
        if cfg.gicp_cost not in COSTS:
            raise ValueError(f"gicp_cost must be one of {', '.join(COSTS)}, not {cfg.gicp_cost!r}")
        self.cfg = cfg
        self._last: tuple[o3d.geometry.PointCloud, SourceCloud] | None = None

    def local_map(self, frames: int, voxel: float) -> VoxelLocalMap:
        """An empty local map of ``frames`` keyframes, voxels of ``voxel`` (m) for the
        narrow stage and of the wide gate for the wide one."""
        return VoxelLocalMap(self, frames, voxel, (self.cfg.max_correspondence_m,))

    def source_cloud(self, source: o3d.geometry.PointCloud) -> SourceCloud:
        """``source``'s points (every k-th, at most ``IcpConfig.gicp_source_points``) with
        covariances and normals (the last one's kept: a frame's fit and its insertion into
        the local map share them)."""
        if self._last is not None and self._last[0] is source:
            return self._last[1]
        points = np.asarray(source.points)
        n = self.cfg.gicp_source_points
        made = self._with_covariances(points[::-(-len(points) // n)] if 0 < n < len(points) else points)
        self._last = (source, made)
        return made

    def _with_covariances(self, points: np.ndarray) -> SourceCloud:
        points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        cloud = small_gicp.PointCloud(points)
        if len(points) >= MIN_CORRESPONDENCES:
            small_gicp.estimate_normals_covariances(cloud, None, self.cfg.gicp_neighbours, self.cfg.gicp_threads)
            normals = np.asarray(cloud.normals())[:, :3]
        else:
            normals = np.zeros_like(points)
        return SourceCloud(points, cloud, normals)

    def tree_target(self, points: np.ndarray) -> TreeTarget:
        """A KD-tree target of ``points`` (N, 3; m) with normals and covariances."""
        cloud = small_gicp.PointCloud(np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3))
        tree = small_gicp.KdTree(cloud, self.cfg.gicp_threads)
        small_gicp.estimate_normals_covariances(cloud, tree, self.cfg.gicp_neighbours, self.cfg.gicp_threads)
        return TreeTarget(cloud, tree, np.asarray(cloud.normals())[:, :3])

    def _align_stage(self, target: TreeTarget | VoxelLocalMap, source: small_gicp.PointCloud, T: np.ndarray,
                     stage: Stage) -> small_gicp.RegistrationResult:
        cfg = self.cfg
        common = dict(max_correspondence_distance=stage.distance_m, num_threads=cfg.gicp_threads,
                      max_iterations=stage.iterations, rotation_epsilon=cfg.gicp_rotation_epsilon_rad,
                      translation_epsilon=cfg.gicp_translation_epsilon_m)
        if isinstance(target, VoxelLocalMap):
            return small_gicp.align(target.level(stage.distance_m)[0], source, T, **common)
        return small_gicp.align(target.cloud, source, target.tree, T, registration_type=COSTS[cfg.gicp_cost],
                                **common)

    def fit(self, source: SourceCloud, target: TreeTarget | VoxelLocalMap, init: np.ndarray,
            stages: Sequence[Stage]) -> tuple[Fit, np.ndarray]:
        """small_gicp's fit of ``source`` to ``target`` from ``init`` (4 × 4, source →
        target), one ``stages`` entry after the other; the ``Fit`` (its correspondences at
        the final pose within the last stage's gate) and the normals (target frame) its
        correspondences' second column indexes."""
        T, gate = init, stages[0].distance_m
        for stage in stages:
            cloud = source.cloud if stage.every == 1 else \
                self._with_covariances(source.points[::stage.every]).cloud
            got = self._align_stage(target, cloud, T, stage)
            if stage is stages[0] or got.num_inliers >= stage.min_correspondences:
                T, gate = np.asarray(got.T_target_source), stage.distance_m
        moved = source.points @ T[:3, :3].T + T[:3, 3]
        if isinstance(target, VoxelLocalMap):
            voxel_map, voxel = target.level(gate)
            means = np.asarray(voxel_map.voxel_points())[:, :3]
            nearest, _ = voxel_lookup(means, voxel, moved)
            normals = source.normals @ T[:3, :3].T
            d2 = np.full(len(moved), np.inf)  # point to plane: the voxel's mean on the point's own plane
            found = nearest >= 0
            d2[found] = np.einsum("ij,ij->i", normals[found], moved[found] - means[nearest[found]]) ** 2
            inlier = d2 <= gate * gate
            index = np.flatnonzero(inlier)
            corr = np.column_stack([index, index])
        else:
            nearest, d2 = target.tree.batch_nearest_neighbor_search(moved, self.cfg.gicp_threads)
            nearest, d2 = np.asarray(nearest, np.int64).reshape(-1), np.asarray(d2, float).reshape(-1)
            inlier = (nearest >= 0) & (d2 <= gate * gate)
            corr = np.column_stack([np.flatnonzero(inlier), nearest[inlier]])
            normals = target.normals
        rmse = float(np.sqrt(d2[inlier].mean())) if inlier.any() else float("inf")
        return Fit(T, float(inlier.mean()) if len(moved) else 0.0, rmse, corr, source.points), normals

    def align(self, source: o3d.geometry.PointCloud, target: VoxelLocalMap | o3d.geometry.PointCloud,
              init: np.ndarray, *, prior_information: np.ndarray | None = None,
              systematic: np.ndarray | None = None, keep_prior_where_degenerate: bool = True) -> Alignment:
        """Register ``source`` to ``target`` (a ``local_map``, or an open3d cloud) from the
        prior ``init`` (4 × 4, source → target) and fuse the result with it (``fuse``, which
        says what the keywords mean)."""
        if isinstance(target, o3d.geometry.PointCloud):
            if len(target.points) < MIN_CORRESPONDENCES:
                return rejected(init)
            target = self.tree_target(np.asarray(target.points))
        elif not target.items:
            return rejected(init)
        src = self.source_cloud(source)
        if len(src.points) < MIN_CORRESPONDENCES:
            return rejected(init)  # nothing to register (e.g. a blank or covered frame)
        fit, normals = self.fit(src, target, init, icp_stages(self.cfg, len(src.points), keep_prior_where_degenerate))
        return fuse(init, fit, normals, self.cfg, prior_information=prior_information,
                    systematic=systematic, keep_prior_where_degenerate=keep_prior_where_degenerate)
