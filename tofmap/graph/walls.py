"""Wall-direction edges: a heading reference from the building itself.

Indoors, walls are vertical and mostly parallel or perpendicular to each other. A
wall seen again — or a wall parallel or perpendicular to one seen before — fixes the
camera's heading about the world vertical without any overlap between the views,
which is what a corridor flown without a loop lacks: the navigation's yaw drifts
(gyro, firmware estimate) and its position error grows with the path.

Each keyframe's kept points (camera frame C), averaged in pixel blocks, are searched
for vertical planes (RANSAC, then a least-squares fit of the inliers); a plane counts
as a wall when its normal, put into the world by the keyframe's current pose T_WC (the
world's z must be up: a navigation with tilt), is within ``max_tilt_rad`` of
horizontal, it spans ``min_extent_m`` along the wall and it is flat (no step along it:
``max_structure_ratio``). A wall's azimuth (rad, about world +z) is taken
modulo 90°, and walls are grouped into families in time order: a wall within
``gate_rad`` of a family's latest azimuth joins it, else it starts a new family (a
building's walls at other angles make families of their own). Every member is tied
to the family's first ``anchors`` members by an edge that says "rotate about the
vertical until the azimuths agree (mod 90°)": rotation = the current relative
rotation corrected by that yaw, information only on the rotation about the world
vertical in the source keyframe's frame (1/rad²; nothing on the other two rotations
or on translation), from the two plane fits' azimuth σ and ``wall_sigma_rad`` (how
far real walls are from exactly parallel or perpendicular), divided among the
member wall's anchors. The edges go to the pose graph as uncertain edges; the line
process drops those the rest of the graph contradicts grossly (a wall a few degrees off
parallel: a member's edges share its weight, so each alone asks little), and the gate
and the flatness test keep the rest out.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from tofmap.frames.prepare import PreparedFrame, organised_normals

QUARTER = np.pi / 2
UP = np.array([0.0, 0.0, 1.0])


@dataclass
class WallConfig:
    """Wall detection and wall-direction edges (metres, radians)."""

    enabled: bool = True
    block_px: int = 4                   # pixel blocks averaged into one point (``block_points``)
    max_planes: int = 3                 # planes searched per keyframe
    #: points whose normal is this close to horizontal are the walls' candidates
    candidate_tilt_rad: float = float(np.radians(30.0))
    #: RANSAC scores a hypothesis by its points this close: tight, so that a plane tilted to
    #: catch two parallel surfaces a step apart (a wall and a shelf's back 2 cm proud of it)
    #: scores below the wall alone
    ransac_distance_m: float = 0.005
    #: the least-squares refit keeps points within 3 robust σ of the plane, at least 3 mm
    #: and at most this far (half a typical 2 cm step: a shelf, a door frame)
    plane_distance_m: float = 0.01
    ransac_iterations: int = 100        # two-point hypotheses per plane
    min_points: int = 100               # inliers (block points) of a plane at least
    min_fraction: float = 0.05          # ... and this fraction of the keyframe's block points
    #: 2 × the RMS spread of the wall's points along it (horizontally) at least: 0.87 m of
    #: wall seen evenly
    min_extent_m: float = 0.5
    max_tilt_rad: float = float(np.radians(10.0))   # normal from horizontal at most
    max_sigma_rad: float = float(np.radians(1.0))   # azimuth σ of the plane fit at most
    #: a wall joins a family within this of the family's latest azimuth (mod 90°): the latest,
    #: not the first, so that a family follows the heading's drift between sightings
    gate_rad: float = float(np.radians(2.0))
    #: a plane is flat where the mean residual of each point's ``structure_neighbours``
    #: nearest inliers stays near what noise alone leaves (RMS residual / √k: 0.29 for
    #: k = 12); a step along the wall (a shelf's back, a door frame, a fit tilted to
    #: catch both) makes it approach the residual itself (0.6–0.8 in the simulated room)
    structure_neighbours: int = 12
    max_structure_ratio: float = 0.45
    anchors: int = 5                    # a family's first members every later member is tied to
    #: σ of a building's walls about exactly parallel or perpendicular (and of a plane's
    #: systematic fit error: flatness, the sensor's multipath)
    wall_sigma_rad: float = float(np.radians(0.2))


@dataclass
class Wall:
    """A vertical plane in keyframe ``keyframe`` (index into the keyframe list): unit
    normal in its camera frame, world azimuth (rad) at the keyframe's current pose, the
    fit's azimuth σ (rad), its inliers, and its flatness test: the RMS of the residuals'
    local means and the RMS residual (m)."""

    keyframe: int
    normal_C: np.ndarray
    azimuth: float
    sigma: float
    points: int
    structure_m: float = 0.0
    residual_m: float = 0.0


@dataclass
class WallEdge:
    """An edge from keyframe j (source) to keyframe i (target): T_ij = T_i⁻¹·T_j with the
    yaw the walls ask for, and its information (6 × 6, rotation about the vertical only)."""

    i: int
    j: int
    T_ij: np.ndarray
    information: np.ndarray
    yaw_rad: float                      # the correction of j's heading the walls ask for


def wrap_quarter(angle: np.ndarray | float) -> np.ndarray | float:
    """An angle (rad) modulo 90°, into [−45°, 45°)."""
    return (np.asarray(angle) + QUARTER / 2) % QUARTER - QUARTER / 2


def block_points(xyz: np.ndarray, block: int, spread: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Points and normals (camera frame) for the wall search from an organised frame's
    kept points (H, W, 3; NaN where removed): the mean of each ``block`` × ``block``
    pixel block whose pixels are all kept and whose ranges span at most ``spread`` of
    the block's mean range (a fraction; a wall seen at 80° incidence spans 11 % over 4
    pixels, a depth edge more), and
    its normal from the block image (``organised_normals``). A pixel-block mean is a
    point of the plane at any angle; a voxel centroid averages the part of the noisy
    sheet of points its cube cuts, which is off the wall where the wall crosses the grid
    obliquely (simulated room, walls at the true poses: azimuth spread 0.28° from the
    voxel cloud, 0.16° from block points, before the flatness test)."""
    h, w = (xyz.shape[0] // block) * block, (xyz.shape[1] // block) * block
    tiles = xyz[:h, :w].reshape(h // block, block, w // block, block, 3).astype(np.float64)
    with np.errstate(invalid="ignore"):
        mean = tiles.mean(axis=(1, 3))
        rng = np.linalg.norm(tiles, axis=-1)
        centre = np.linalg.norm(mean, axis=-1)
        span = rng.max(axis=(1, 3)) - rng.min(axis=(1, 3))
    ok = np.isfinite(mean[..., 2]) & (span <= spread * centre)
    mean[~ok] = np.nan
    normals = organised_normals(mean)
    good = ok & np.isfinite(normals).all(axis=-1)
    return mean[good], normals[good]


def wall_search_points(frame: PreparedFrame, block_px: int) -> tuple[np.ndarray, np.ndarray]:
    """A prepared frame's points and normals for the wall search (camera frame):
    ``block_points`` of an organised frame, the voxel cloud of an unorganised one."""
    if frame.organised:
        return block_points(frame.xyz, block_px)
    return np.asarray(frame.cloud.points), np.asarray(frame.cloud.normals)


def detect_walls(points: np.ndarray, normals: np.ndarray | None, T_WC: np.ndarray, keyframe: int,
                 cfg: WallConfig) -> list[Wall]:
    """The walls among one keyframe's ``points`` (M, 3, camera frame; ``block_points``)
    at its pose T_WC (world z up): among the points whose normal is within
    ``candidate_tilt_rad`` of horizontal (all, without normals), vertical planes by
    two-point RANSAC (seeded by the keyframe index, so runs repeat), each refitted by
    least squares to its inliers and kept where it passes the checks of the module
    docstring."""
    total = len(points)
    need = max(cfg.min_points, cfg.min_fraction * total)
    R = T_WC[:3, :3]
    up_C = R.T @ UP
    rest = points if normals is None else points[np.abs(normals @ up_C) < np.sin(cfg.candidate_tilt_rad)]
    rng = np.random.default_rng(keyframe)
    walls: list[Wall] = []
    for _ in range(cfg.max_planes):
        if len(rest) < max(need, 3):
            break
        pairs = rng.integers(0, len(rest), size=(cfg.ransac_iterations, 2))
        a, b = rest[pairs[:, 0]], rest[pairs[:, 1]]
        hypotheses = np.cross(b - a, up_C)           # normals of vertical planes through both points
        length = np.linalg.norm(hypotheses, axis=1)
        ok = length > 1e-6
        hypotheses, a = hypotheses[ok] / length[ok, None], a[ok]
        if not len(a):
            break
        offsets = np.einsum("hj,hj->h", hypotheses, a)
        counts = (np.abs(rest @ hypotheses.T - offsets) < cfg.ransac_distance_m).sum(axis=0)
        best = int(np.argmax(counts))
        inliers = np.abs(rest @ hypotheses[best] - offsets[best]) < cfg.ransac_distance_m
        for _refit in range(3):   # least squares, then its own points within 3 robust σ (3 mm–1 cm)
            if inliers.sum() < 3:          # no plane to fit (the size test follows the refit)
                break
            centre = rest[inliers].mean(axis=0)
            vt = np.linalg.svd(rest[inliers] - centre, full_matrices=False)[2]
            off = (rest - centre) @ vt[2]
            sigma_pt = 1.4826 * np.median(np.abs(off[inliers]))
            inliers = np.abs(off) < min(cfg.plane_distance_m, max(3 * sigma_pt, 3e-3))
        plane, rest = rest[inliers], rest[~inliers]
        if len(plane) < need:
            break
        centred = plane - plane.mean(axis=0)
        _, s, vt = np.linalg.svd(centred, full_matrices=False)
        n_W = R @ vt[2]
        if abs(n_W[2]) > np.sin(cfg.max_tilt_rad):
            continue
        along_W = np.cross(UP, n_W)
        along_W /= np.linalg.norm(along_W)
        spread = float(np.sqrt(np.mean((centred @ (R.T @ along_W)) ** 2)))   # m, RMS along the wall
        if 2 * spread < cfg.min_extent_m:
            continue
        residual = s[2] / np.sqrt(len(plane))                                  # m, RMS off the plane
        off = centred @ vt[2]
        near = cKDTree(plane).query(plane, k=min(cfg.structure_neighbours, len(plane)))[1]
        structure = float(np.sqrt(np.mean(off[near].mean(axis=1) ** 2)))     # m, the residual's local mean
        sigma = float(residual / (spread * np.sqrt(len(plane))))               # rad: σ_pt / √(Σ d²)
        if sigma > cfg.max_sigma_rad or structure > cfg.max_structure_ratio * residual:
            continue
        walls.append(Wall(keyframe, vt[2], float(np.arctan2(n_W[1], n_W[0])), sigma, len(plane), structure,
                          float(residual)))
    return walls


def wall_edges(kf_poses: np.ndarray, points: list[tuple[np.ndarray, np.ndarray | None]], cfg: WallConfig
               ) -> tuple[list[WallEdge], list[Wall], int]:
    """Wall-direction edges of keyframes with poses ``kf_poses`` (K, 4, 4, T_WC, world z
    up) and camera-frame ``points`` (points, normals or None: ``block_points``); also the
    walls found and the number of families."""
    walls = [w for k, (p, n) in enumerate(points) for w in detect_walls(p, n, kf_poses[k], k, cfg)]
    families: list[dict] = []             # {"anchors": [Wall], "latest": azimuth}
    edges: list[WallEdge] = []
    for w in walls:
        offsets = [abs(wrap_quarter(w.azimuth - f["latest"])) for f in families]
        if not offsets or min(offsets) > cfg.gate_rad:
            families.append({"anchors": [w], "latest": w.azimuth})
            continue
        family = families[int(np.argmin(offsets))]
        family["latest"] = w.azimuth
        anchors = [a for a in family["anchors"] if a.keyframe != w.keyframe]
        for a in anchors:
            edges.append(_edge(a, w, kf_poses, cfg, len(anchors)))
        if len(family["anchors"]) < cfg.anchors:
            family["anchors"].append(w)
    return edges, walls, len(families)


def _edge(anchor: Wall, member: Wall, kf_poses: np.ndarray, cfg: WallConfig, shares: int) -> WallEdge:
    """The edge tying ``member``'s keyframe j to ``anchor``'s i: j's heading turned by
    the azimuth difference (mod 90°), information about the vertical in j's frame."""
    i, j = anchor.keyframe, member.keyframe
    yaw = -float(wrap_quarter(member.azimuth - anchor.azimuth))
    R_i, R_j = kf_poses[i, :3, :3], kf_poses[j, :3, :3]
    T_ij = np.linalg.inv(kf_poses[i]) @ kf_poses[j]
    T_ij[:3, :3] = R_i.T @ Rotation.from_rotvec(yaw * UP).as_matrix() @ R_j
    variance = anchor.sigma ** 2 + member.sigma ** 2 + cfg.wall_sigma_rad ** 2
    up_j = R_j.T @ UP
    info = np.zeros((6, 6))
    info[:3, :3] = np.outer(up_j, up_j) / (variance * shares)
    return WallEdge(i, j, T_ij, info, yaw)
