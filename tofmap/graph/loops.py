"""Loop-closure candidates from the current trajectory estimate and their
verification by registration (keyframe poses T_WC, camera frame C, metres).

A candidate pairs a keyframe j with an earlier keyframe i that is not among its
``min_gap`` predecessors: near it (camera centres within ``near_m``; the nearest
``max_near_tested`` are tested) with overlapping view frustums (a fraction of j's cloud,
placed by the estimate, lies in i's field of view and range) — verified by ICP from
the estimate —, or, for larger drift, merely within ``far_m`` — verified by global
registration (FPFH features + RANSAC, open3d), then the same ICP. The registration
aligns the clouds of j and i (with ``segment`` keyframes either side merged by the
estimate, 0 by default); a loop is accepted when ICP's fitness and inlier RMSE pass
and the overlap constrains enough directions.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from tofmap.graph.information import point_to_plane_information
from tofmap.mapping.clouds import merged_at_poses
from tofmap.registration.aligner import Fit, IcpConfig, Stage
from tofmap.registration.icp import Open3dPointToPlane

o3d_registration = o3d.pipelines.registration
#: the verification's ICP: least squares (no robust kernel), open3d's own stopping rule
VERIFICATION_ICP = IcpConfig(huber_m=0.0, converged_fitness=1e-6, converged_rmse_m=1e-6)


@dataclass
class LoopConfig:
    """Loop search and verification (metres, radians)."""

    min_gap: int = 8                    # keyframes between i and j at least
    near_m: float = 2.0
    min_overlap: float = 0.3            # fraction of j's points inside i's frustum
    overlap_points: int = 500           # j's cloud is thinned to about this many for the overlap test
    max_near_tested: int = 30           # nearest earlier keyframes tested for overlap, per keyframe j
    per_keyframe: int = 2               # best candidates kept for each keyframe j
    #: FPFH + RANSAC for keyframes without a near candidate (slow, and aliased in corridors)
    global_registration: bool = False
    far_m: float = 4.0
    max_global: int = 20                # global-registration attempts at most
    segment: int = 0                    # keyframes either side merged into a segment cloud
    segment_voxel_m: float = 0.05
    icp_distances_m: tuple[float, ...] = (0.3, 0.15, 0.08)   # coarse to fine
    icp_iterations: int = 30
    min_fitness: float = 0.5
    #: a loop must constrain this many of the six pose directions (5: all but a corridor's axis)
    min_constrained_directions: int = 5
    max_rmse_m: float = 0.04
    fpfh_voxel_m: float = 0.1
    fpfh_radius_m: float = 0.5
    ransac_distance_m: float = 0.15


@dataclass
class LoopCandidate:
    """Keyframes i < j (indices into the keyframe list), how it was found and the
    estimate's relative pose T_ij = T_i⁻¹·T_j (j's camera → i's camera)."""

    i: int
    j: int
    kind: str                           # "near", "global" or "given" (from outside)
    overlap: float
    T_ij_estimate: np.ndarray


@dataclass
class LoopResult:
    """A verified candidate: the registered T_ij, ICP fitness and RMSE, accepted or not,
    and the information (6 × 6, tofmap.graph.information) of T_ij."""

    candidate: LoopCandidate
    T_ij: np.ndarray
    fitness: float
    rmse_m: float
    accepted: bool
    reason: str
    information: np.ndarray | None = None


def frustum_overlap(points_j: np.ndarray, T_ij: np.ndarray, fov_rad: tuple[float, float],
                    range_m: tuple[float, float]) -> float:
    """Fraction of ``points_j`` (camera j) that camera i sees: inside its horizontal
    and vertical field of view and range, after ``T_ij`` (j → i)."""
    if len(points_j) == 0:
        return 0.0
    p = points_j @ T_ij[:3, :3].T + T_ij[:3, 3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inside = (z > 0) & (np.abs(p[:, 0] / z) <= np.tan(fov_rad[0] / 2)) & \
                 (np.abs(p[:, 1] / z) <= np.tan(fov_rad[1] / 2))
    r = np.linalg.norm(p, axis=1)
    return float((inside & (r >= range_m[0]) & (r <= range_m[1])).mean())


def find_candidates(poses: np.ndarray, clouds: list[o3d.geometry.PointCloud], fov_rad: tuple[float, float],
                    range_m: tuple[float, float], cfg: LoopConfig) -> list[LoopCandidate]:
    """Loop candidates among keyframes with poses ``poses`` (K, 4, 4) and camera-frame
    ``clouds``: near ones with overlapping frustums, then (if enabled) farther ones."""
    centres = poses[:, :3, 3]
    near: list[LoopCandidate] = []
    far: list[tuple[float, LoopCandidate]] = []
    for j in range(len(poses)):
        earlier = np.arange(0, j - cfg.min_gap)
        if not len(earlier):
            continue
        dist = np.linalg.norm(centres[earlier] - centres[j], axis=1)
        pts = np.asarray(clouds[j].points)
        pts = pts[::max(1, len(pts) // cfg.overlap_points)]
        near_i = earlier[dist <= cfg.near_m]
        found = []
        for i in near_i[np.argsort(dist[near_i])][:cfg.max_near_tested]:
            T_ij = np.linalg.inv(poses[i]) @ poses[j]
            ov = frustum_overlap(pts, T_ij, fov_rad, range_m)
            if ov >= cfg.min_overlap:
                found.append(LoopCandidate(int(i), j, "near", ov, T_ij))
        found.sort(key=lambda c: -c.overlap)
        near += found[:cfg.per_keyframe]
        if cfg.global_registration and not found:
            for i in earlier[(dist > cfg.near_m) & (dist <= cfg.far_m)]:
                far.append((float(dist[i]), LoopCandidate(int(i), j, "global", 0.0,
                                                          np.linalg.inv(poses[i]) @ poses[j])))
    far.sort(key=lambda dc: dc[0])
    return near + [c for _, c in far[:cfg.max_global]]


def segment_cloud(k: int, poses: np.ndarray, clouds: list[o3d.geometry.PointCloud], cfg: LoopConfig
                  ) -> o3d.geometry.PointCloud:
    """Keyframe k's cloud with its ``cfg.segment`` neighbours either side, in camera k's
    frame (placed by the estimate), voxelised."""
    inv = np.linalg.inv(poses[k])
    near = range(max(0, k - cfg.segment), min(len(clouds), k + cfg.segment + 1))
    return merged_at_poses([clouds[m] for m in near], [inv @ poses[m] for m in near], cfg.segment_voxel_m)


def refine_icp(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, init: np.ndarray,
               cfg: LoopConfig) -> Fit:
    """Point-to-plane ICP (``VERIFICATION_ICP``) from ``init`` (4 × 4, source → target),
    coarse to fine over ``cfg.icp_distances_m``; where that moved the source's points by
    more than the finest distance (RMS), also at the finest distance alone: the ``Fit``
    of whichever fits better there (higher fitness, then lower RMSE). The coarse stages reach an estimate that is far off, but
    where the views overlap partly they can also pull one that was close into a
    look-alike (TUM fr1_xyz at 224×171: frames 260 and 380 registered 24 cm off by the
    coarse-to-fine run, 0.4 cm by the fine one, at higher fitness and lower RMSE)."""
    aligner = Open3dPointToPlane(VERIFICATION_ICP)
    best = aligner.fit(source, target, init, [Stage(d, cfg.icp_iterations) for d in cfg.icp_distances_m])
    if len(cfg.icp_distances_m) < 2:
        return best
    pts = np.asarray(source.points)[::10]
    moved = pts @ (best.T[:3, :3] - init[:3, :3]).T + (best.T[:3, 3] - init[:3, 3])
    if len(pts) and float(np.sqrt(np.mean(np.sum(moved ** 2, axis=1)))) > cfg.icp_distances_m[-1]:
        fine = aligner.fit(source, target, init, [Stage(cfg.icp_distances_m[-1], cfg.icp_iterations)])
        if (fine.fitness, -fine.rmse) > (best.fitness, -best.rmse):
            best = fine
    return best


def _fpfh(cloud: o3d.geometry.PointCloud, cfg: LoopConfig):
    down = cloud.voxel_down_sample(cfg.fpfh_voxel_m)
    feat = o3d_registration.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_radius_m, max_nn=100))
    return down, feat


def global_registration(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                        cfg: LoopConfig) -> np.ndarray:
    """T (source → target) from FPFH feature matches by RANSAC (open3d), seeded for repeatability."""
    o3d.utility.random.seed(0)
    src, fs = _fpfh(source, cfg)
    tgt, ft = _fpfh(target, cfg)
    checkers = [o3d_registration.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                o3d_registration.CorrespondenceCheckerBasedOnDistance(cfg.ransac_distance_m)]
    res = o3d_registration.registration_ransac_based_on_feature_matching(
        src, tgt, fs, ft, True, cfg.ransac_distance_m, o3d_registration.TransformationEstimationPointToPoint(False), 3, checkers,
        o3d_registration.RANSACConvergenceCriteria(100000, 0.999))
    return np.asarray(res.transformation)


def verify(c: LoopCandidate, poses: np.ndarray, clouds: list[o3d.geometry.PointCloud], cfg: LoopConfig,
           sigma_m: float, max_correspondence_m: float, degenerate_eigen: float) -> LoopResult:
    """Register the segment around j to the segment around i (from the estimate, or
    from global registration for "global" candidates); check fitness, RMSE and that the
    overlap constrains at least ``cfg.min_constrained_directions`` directions; attach
    the point-to-plane information (tofmap.graph.information, with ``sigma_m``,
    ``max_correspondence_m``, ``degenerate_eigen``) at the registered pose."""
    source = segment_cloud(c.j, poses, clouds, cfg)
    target = segment_cloud(c.i, poses, clouds, cfg)
    if len(source.points) < 50 or len(target.points) < 50:
        return LoopResult(c, c.T_ij_estimate, 0.0, float("nan"), False, "too few points")
    init = global_registration(source, target, cfg) if c.kind == "global" else c.T_ij_estimate
    T, fitness, rmse = refine_icp(source, target, init, cfg)[:3]
    if fitness < cfg.min_fitness:
        return LoopResult(c, T, fitness, rmse, False, f"fitness {fitness:.2f} < {cfg.min_fitness:g}")
    if rmse > cfg.max_rmse_m:
        return LoopResult(c, T, fitness, rmse, False, f"RMSE {rmse * 100:.1f} cm > {cfg.max_rmse_m * 100:g} cm")
    got = point_to_plane_information(source, target, T, max_correspondence_m, sigma_m, degenerate_eigen)
    if got.constrained_directions < cfg.min_constrained_directions:
        return LoopResult(c, T, fitness, rmse, False, f"the overlap constrains {got.constrained_directions} of 6 "
                          f"directions (< {cfg.min_constrained_directions})", got.information)
    return LoopResult(c, T, fitness, rmse, True, "ICP verified", got.information)
