"""The pose graph stage: keyframes of a registered trajectory as nodes, odometry and
loop-closure edges with information matrices, open3d's global optimisation
(Levenberg–Marquardt with the line process, which weighs and prunes the uncertain loop
edges), and the keyframes' corrections spread to every frame.

Nodes are camera poses T_WC (camera → world, W the navigation world). An edge from
source keyframe j to target keyframe i (i < j) carries T_ij = T_i⁻¹·T_j (j's camera →
i's camera) and Λ over the twist in j's frame (tofmap.graph.information).
- Odometry (consecutive keyframes), two edges: the registered relative motion with
  Λ_ICP (point-to-plane normal equations of j's cloud against i's at that motion) +
  ``min_information``·I (keeps directions nothing constrains, e.g. a corridor's axis
  without navigation, from leaving the system singular); and the navigation's relative
  motion with Λ_nav (its drift over Δt), where the navigation covers both keyframes.
- Loop closures (tofmap.graph.loops): ICP-verified, Λ_ICP of the two segment clouds at
  the registered pose, ``uncertain`` — the line process gives each a confidence
  (μ / (μ + eᵀΛe))², e its residual after optimisation, and open3d drops those below
  ``edge_prune_threshold``; μ is ``loop_chi2``: a loop whose Mahalanobis residual
  eᵀΛe exceeds it is rejected.
- Wall directions (tofmap.graph.walls), where the world's z is up: vertical planes
  seen again, or parallel or perpendicular to one seen before, tie a keyframe's
  heading to earlier ones; information on the rotation about the vertical only,
  ``uncertain`` like the loops.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from tofmap.graph.information import point_to_plane_information
from tofmap.graph.loops import LoopConfig, LoopResult, find_candidates, verify
from tofmap.graph.walls import WallConfig, wall_edges
from tofmap.nav.inputs import NavResult
from tofmap.nav.noise import NavNoise
from tofmap.registration.aligner import DEGENERATE_EIGEN
from tofmap.rigid import twist
from tofmap.trajectory import Trajectory

o3d_registration = o3d.pipelines.registration


@dataclass
class GraphConfig:
    """Settings of the pose graph (metres, radians, seconds)."""

    keyframe_max_gap: int = 10              # frames between keyframes at most
    keyframe_translation_m: float = 0.3
    keyframe_rotation_rad: float = float(np.radians(15.0))
    #: σ (m) of a fully constrained direction of an ICP relative pose (see information.py)
    icp_sigma_m: float = 0.01
    icp_max_correspondence_m: float = 0.1
    #: eigenvalue per correspondence (rotation scaled by the cloud's size) below which a
    #: direction gets no ICP information — the aligner's threshold
    degenerate_eigen: float = DEGENERATE_EIGEN
    min_information: float = 1e-3           # 1/m², 1/rad² added to every ICP odometry edge (σ ≈ 30 m / 30 rad)
    #: line-process threshold μ on a loop edge's Mahalanobis residual eᵀΛe (χ² with 6
    #: degrees of freedom at 99.9 % is 22.5)
    loop_chi2: float = 22.5
    edge_prune_threshold: float = 0.25
    loops: LoopConfig = field(default_factory=LoopConfig)
    walls: WallConfig = field(default_factory=WallConfig)


@dataclass
class GraphResult:
    """Corrected camera poses of every frame, the keyframes (frame indices), their poses
    before and after, one report per loop candidate, the wall-direction edges' counts
    (walls, families, edges, kept by the optimiser), whether the optimiser ran, timings
    and notes."""

    trajectory: Trajectory
    keyframes: np.ndarray
    keyframe_poses_before: np.ndarray
    keyframe_poses_after: np.ndarray
    loops: list[dict]
    nav_noise: NavNoise | None
    walls: dict[str, int] = field(default_factory=dict)
    #: whether the optimiser ran (a verified loop or a wall edge): then every pose moves, as the
    #: odometry's navigation and ICP edges are re-weighed too
    optimised: bool = False
    timings_s: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def accepted_loops(self) -> list[dict]:
        return [lp for lp in self.loops if lp["accepted"]]


def nav_noise_from(nav: NavResult | None) -> NavNoise:
    """The navigation noise model from the navigation's still calibration
    (``NavNoise.from_calibration``), ``NavNoise``'s defaults where it has none."""
    return NavNoise.from_calibration(nav.inputs.calibration if nav is not None else None)


def spread_corrections(poses: np.ndarray, t: np.ndarray, keyframes: np.ndarray, before: np.ndarray,
                       after: np.ndarray) -> np.ndarray:
    """Every frame's pose corrected like its keyframes: frame f between keyframes a and
    b (by time, u ∈ [0, 1]) gets the rotation correction slerped between C_a and C_b
    (C = T_after·T_before⁻¹) and the position interpolated linearly between C_a·p_f and
    C_b·p_f; frames outside the keyframes take the nearest one's correction."""
    C = after @ np.linalg.inv(before)
    tk = t[keyframes]
    b = np.clip(np.searchsorted(tk, t, side="right"), 1, len(keyframes) - 1)
    a = b - 1
    span = np.where(tk[b] > tk[a], tk[b] - tk[a], 1.0)
    u = np.clip((t - tk[a]) / span, 0.0, 1.0)
    if len(keyframes) == 1:
        a = b = np.zeros(len(t), dtype=int)
    Ra, Rb = Rotation.from_matrix(C[a, :3, :3]), Rotation.from_matrix(C[b, :3, :3])
    R_corr = Ra * Rotation.from_rotvec((Ra.inv() * Rb).as_rotvec() * u[:, None])
    p = poses[:, :3, 3]
    pa = np.einsum("nij,nj->ni", C[a, :3, :3], p) + C[a, :3, 3]
    pb = np.einsum("nij,nj->ni", C[b, :3, :3], p) + C[b, :3, 3]
    out = poses.copy()
    out[:, :3, :3] = (R_corr * Rotation.from_matrix(poses[:, :3, :3])).as_matrix()
    out[:, :3, 3] = (1 - u[:, None]) * pa + u[:, None] * pb
    return out


def optimise_keyframes(t: np.ndarray, poses: np.ndarray, keyframes: np.ndarray,
                       clouds: list[o3d.geometry.PointCloud], cfg: GraphConfig,
                       nav_poses: np.ndarray | None = None, nav_covered: np.ndarray | None = None,
                       nav_noise: NavNoise | None = None, fov_deg: tuple[float, float] = (62.0, 45.0),
                       range_m: tuple[float, float] = (0.1, 4.0), extra_loops: list[LoopResult] | None = None,
                       wall_points: list[tuple[np.ndarray, np.ndarray | None]] | None = None,
                       progress: bool = False, nav_scales: np.ndarray | None = None) -> GraphResult:
    """The graph stage on frames in memory: ``t`` (N,) s, ``poses`` (N, 4, 4) T_WC,
    ``keyframes`` frame indices with their camera-frame ``clouds``; navigation camera
    poses (N, 4, 4) with their covered mask and noise model add navigation information
    to the odometry edges, each block's variance times the mean of ``nav_scales`` ((N, 2):
    per frame the scale of the rotation's and the translation's, as the registration's
    prior check found them; None: 1) over the frames the edge spans. ``extra_loops``: loop constraints given from outside (e.g.
    marked by hand, with their information) — not verified by ICP, the optimiser alone
    judges them. ``wall_points``: each keyframe's points and normals for the wall search
    (``tofmap.graph.walls.block_points``, camera frame), where the world's z is up (a
    navigation with tilt); None: no wall-direction edges."""
    timings: dict[str, float] = {}
    notes: list[str] = []
    t0 = time.perf_counter()
    K = len(keyframes)
    kf_poses = poses[keyframes]
    graph = o3d_registration.PoseGraph()
    for T in kf_poses:
        graph.nodes.append(o3d_registration.PoseGraphNode(T))
    use_nav = nav_poses is not None and nav_noise is not None
    for a in range(K - 1):
        i, j = keyframes[a], keyframes[a + 1]
        T_ij = np.linalg.inv(poses[i]) @ poses[j]
        info = point_to_plane_information(clouds[a + 1], clouds[a], T_ij, cfg.icp_max_correspondence_m,
                                          cfg.icp_sigma_m, cfg.degenerate_eigen).information
        graph.edges.append(o3d_registration.PoseGraphEdge(a + 1, a, T_ij, info + cfg.min_information * np.eye(6), uncertain=False))
        if use_nav and (nav_covered is None or (nav_covered[i] and nav_covered[j])):
            nav_ij = np.linalg.inv(nav_poses[i]) @ nav_poses[j]
            nav_info = nav_noise.information(nav_ij, t[j] - t[i])
            if nav_scales is not None:
                d = np.repeat(np.nanmean(nav_scales[i + 1:j + 1], axis=0) ** -0.5, 3)
                nav_info = nav_info * d[:, None] * d[None, :]
            graph.edges.append(o3d_registration.PoseGraphEdge(a + 1, a, nav_ij, nav_info, uncertain=False))
    timings["odometry_edges"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    candidates = find_candidates(kf_poses, clouds, tuple(np.radians(fov_deg)), range_m, cfg.loops)
    results = [verify(c, kf_poses, clouds, cfg.loops, cfg.icp_sigma_m, cfg.icp_max_correspondence_m,
                      cfg.degenerate_eigen)
               for c in tqdm(candidates, desc="loop candidates", unit="pair", disable=not progress, mininterval=0.5)]
    results += list(extra_loops or [])
    loop_info: dict[tuple[int, int], np.ndarray] = {}
    for r in results:
        if r.accepted:
            c = r.candidate
            loop_info[(c.j, c.i)] = r.information
            graph.edges.append(o3d_registration.PoseGraphEdge(c.j, c.i, r.T_ij, r.information, uncertain=True))
    timings["loop_closures"] = time.perf_counter() - t1

    t_walls = time.perf_counter()
    use_walls = wall_points is not None and cfg.walls.enabled
    walls_edges, walls, families = wall_edges(kf_poses, wall_points, cfg.walls) if use_walls else ([], [], 0)
    for w in walls_edges:
        graph.edges.append(o3d_registration.PoseGraphEdge(w.j, w.i, w.T_ij, w.information, uncertain=True))
    timings["wall_edges"] = time.perf_counter() - t_walls

    t2 = time.perf_counter()
    surviving: dict[tuple[int, int], float] = {}
    kept_walls = 0
    optimised = bool(loop_info or walls_edges)
    if optimised:
        # open3d's μ = preference · mean(Λ₅₅ over *all* edges), wall edges (Λ₅₅ = 0) included
        mean_info = float(np.mean([np.asarray(e.information)[5, 5] for e in graph.edges]))
        option = o3d_registration.GlobalOptimizationOption(max_correspondence_distance=1.0,
                                              edge_prune_threshold=cfg.edge_prune_threshold,
                                              preference_loop_closure=cfg.loop_chi2 / mean_info, reference_node=0)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            o3d_registration.global_optimization(graph, o3d_registration.GlobalOptimizationLevenbergMarquardt(),
                                    o3d_registration.GlobalOptimizationConvergenceCriteria(), option)
        # open3d removes the pruned edges; a wall edge is the uncertain edge without translation
        # information (a loop given from outside that constrains rotation only would count too)
        is_wall = [e.uncertain and not np.asarray(e.information)[3:, 3:].any() for e in graph.edges]
        surviving = {(e.source_node_id, e.target_node_id): float(e.confidence)
                     for e, wall in zip(graph.edges, is_wall) if e.uncertain and not wall}
        kept_walls = int(sum(is_wall))
    after = np.stack([np.asarray(n.pose) for n in graph.nodes])
    timings["optimisation"] = time.perf_counter() - t2

    report = []
    for r in results:
        c = r.candidate
        key = (c.j, c.i)
        residual = None
        if key in loop_info:  # eᵀΛe of the loop edge at the optimised poses
            e = twist(np.linalg.inv(r.T_ij) @ np.linalg.inv(after[c.i]) @ after[c.j])
            residual = float(e @ loop_info[key] @ e)
        asked = np.linalg.inv(c.T_ij_estimate) @ r.T_ij      # what the loop asks to change
        report.append({
            "keyframes": [c.i, c.j], "frames": [int(keyframes[c.i]), int(keyframes[c.j])], "kind": c.kind,
            "overlap": c.overlap, "fitness": r.fitness, "rmse_m": r.rmse_m, "verified": r.accepted,
            "verification": r.reason, "kept_by_optimiser": key in surviving, "confidence": surviving.get(key),
            "mahalanobis_residual": residual, "accepted": r.accepted and key in surviving,
            "correction_m": float(np.linalg.norm(asked[:3, 3])),
            "correction_deg": float(np.degrees(Rotation.from_matrix(asked[:3, :3]).magnitude())),
        })
    if not loop_info:
        notes.append(f"no verified loop closure among {len(results)} candidates")
    wall_counts = {"walls": len(walls), "families": families, "edges": len(walls_edges), "kept": kept_walls}
    if use_walls:
        notes.append(f"wall directions: {len(walls)} walls in {families} families, {kept_walls} of "
                     f"{len(walls_edges)} wall-direction edges kept by the optimiser")
    if not loop_info and not walls_edges:
        notes.append("nothing to optimise: poses unchanged")
    t3 = time.perf_counter()
    corrected = spread_corrections(poses, t, keyframes, kf_poses, after)
    timings["spread"] = time.perf_counter() - t3
    return GraphResult(Trajectory.from_matrices(t, corrected), keyframes, kf_poses, after, report, nav_noise,
                       wall_counts, optimised, timings, notes)
