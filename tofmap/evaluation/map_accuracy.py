"""Map accuracy against the true scene surface (simulated recordings' ``scene.ply``).

The standard measures of reconstruction benchmarks, in metres, scene frame (world
frame of the simulation, docs/conventions.md):

- **accuracy**: distance from each map point to the nearest point of the true surface
  (open3d ``RaycastingScene.compute_distance`` on the scene mesh); mean, median and
  90th percentile.
- **completeness**: the fraction of the *visible* true surface that has a map point
  within 2 cm and within 5 cm. The true surface is sampled uniformly by area
  (``SURFACE_SPACING_M``: one sample per 2 cm × 2 cm); a sample is visible if one of
  the ground-truth camera poses could see it: inside the camera's field of view
  (H × V degrees) and range (m), and not hidden — the ray from the camera centre to the
  sample hits the scene no closer than ``OCCLUSION_TOLERANCE_M`` before it. Surfaces the
  camera could see but that return no depth (too dark, too oblique) count as visible.

The map must be in the scene frame already; ``align_map`` puts a run's map there with
the first-pose alignment of its trajectory to the ground truth (as the registration
benchmark's wall check does).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from tofmap.errors import TofmapError
from tofmap.trajectory import Trajectory

SURFACE_SPACING_M = 0.02
OCCLUSION_TOLERANCE_M = 0.01
MAX_VISIBILITY_POSES = 60
THRESHOLDS_M = (0.02, 0.05)


def raycasting_scene(mesh: o3d.geometry.TriangleMesh) -> o3d.t.geometry.RaycastingScene:
    """An open3d raycasting scene holding ``mesh`` (legacy triangle mesh, metres)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def sample_surface(mesh: o3d.geometry.TriangleMesh, spacing_m: float = SURFACE_SPACING_M,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) uniformly distributed by area on ``mesh``, one per spacing² (m²),
    and their triangles' unit normals (N, 3)."""
    v = np.asarray(mesh.vertices, float)
    tri = v[np.asarray(mesh.triangles)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n = max(1, int(round(area.sum() / spacing_m ** 2)))
    rng = np.random.default_rng(seed)
    k = rng.choice(len(tri), size=n, p=area / area.sum())
    u, w = rng.random((2, n))
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    t = tri[k]
    normals = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + w[:, None] * (t[:, 2] - t[:, 0]), normals


def visible_mask(points: np.ndarray, scene: o3d.t.geometry.RaycastingScene, camera_poses: np.ndarray,
                 fov_deg: tuple[float, float], range_m: tuple[float, float], normals: np.ndarray | None = None,
                 tolerance_m: float = OCCLUSION_TOLERANCE_M) -> np.ndarray:
    """Which ``points`` (N, 3, scene frame) at least one camera pose T_WC (K, 4, 4;
    camera frame C: x right, y down, z forward) sees: in the field of view (H × V deg),
    within the range (m) and not occluded by the scene. With the surface ``normals``
    (N, 3), a point whose surface faces away from the camera is skipped before the ray
    test (which would find it hidden: it only saves time)."""
    tan_h, tan_v = np.tan(np.radians(np.asarray(fov_deg, float) / 2))
    pts = np.asarray(points, np.float32)
    nrm = None if normals is None else np.asarray(normals, np.float32)
    seen = np.zeros(len(pts), bool)
    for T in np.asarray(camera_poses, float):
        centre = T[:3, 3].astype(np.float32)
        todo = np.flatnonzero(~seen)
        rel = pts[todo] - centre
        if nrm is not None:
            facing = np.einsum("ij,ij->i", nrm[todo], rel) < 0
            todo, rel = todo[facing], rel[facing]
        p_c = np.einsum("ij,jk->ik", rel, T[:3, :3].astype(np.float32))
        dist = np.sqrt(np.einsum("ij,ij->i", p_c, p_c))
        z = p_c[:, 2]
        ok = (z > 0) & (np.abs(p_c[:, 0]) <= tan_h * z) & (np.abs(p_c[:, 1]) <= tan_v * z) \
            & (dist >= range_m[0]) & (dist <= range_m[1])
        if not ok.any():
            continue
        rays = np.empty((int(ok.sum()), 6), np.float32)
        rays[:, :3] = centre
        rays[:, 3:] = rel[ok] / dist[ok, None]
        t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        seen[todo[ok][t_hit >= dist[ok] - tolerance_m]] = True
    return seen


def map_accuracy(map_points: np.ndarray, scene_mesh: o3d.geometry.TriangleMesh, camera_poses: np.ndarray,
                 fov_deg: tuple[float, float], range_m: tuple[float, float],
                 spacing_m: float = SURFACE_SPACING_M, max_poses: int = MAX_VISIBILITY_POSES) -> dict:
    """Accuracy and completeness (module docstring) of ``map_points`` (N, 3, scene
    frame, m) against ``scene_mesh``, the visible surface taken from the camera poses
    T_WC (K, 4, 4; at most ``max_poses`` of them, evenly spread, are used)."""
    map_points = np.asarray(map_points, float)
    if len(map_points) == 0:
        raise ValueError("the map has no points")
    scene = raycasting_scene(scene_mesh)
    d = scene.compute_distance(o3d.core.Tensor(map_points.astype(np.float32))).numpy().astype(float)
    poses = np.asarray(camera_poses, float)
    poses = poses[np.unique(np.linspace(0, len(poses) - 1, min(max_poses, len(poses))).round().astype(int))]
    surface, normals = sample_surface(scene_mesh, spacing_m)
    visible = surface[visible_mask(surface, scene, poses, fov_deg, range_m, normals)]
    gap = cKDTree(map_points).query(visible, distance_upper_bound=max(THRESHOLDS_M))[0] if len(visible) \
        else np.zeros(0)
    result = {
        "accuracy_mean_m": float(d.mean()), "accuracy_median_m": float(np.median(d)),
        "accuracy_p90_m": float(np.quantile(d, 0.9)),
        "map_points": int(len(map_points)),
        "surface_samples": int(len(surface)), "surface_samples_visible": int(len(visible)),
        "surface_spacing_m": spacing_m, "visibility_poses": int(len(poses)),
    }
    for thr in THRESHOLDS_M:
        result[f"completeness_{thr * 100:.0f}cm"] = float((gap <= thr).mean()) if len(visible) else None
    return result


def first_pose_alignment(est_first: np.ndarray, gt_first: np.ndarray) -> np.ndarray:
    """T (4 × 4) that puts the estimate's world into the ground truth's: the first
    estimated camera pose onto the first true one, T = Q_0 · P_0⁻¹."""
    return np.asarray(gt_first, float) @ np.linalg.inv(np.asarray(est_first, float))


def align_map(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Points (N, 3) moved by the rigid transform T (4 × 4)."""
    return np.asarray(points, float) @ T[:3, :3].T + T[:3, 3]


def evaluate_map(map_path: str | Path, scene_path: str | Path, est: Trajectory, gt: Trajectory,
                 fov_deg: tuple[float, float], range_m: tuple[float, float]) -> dict:
    """Map accuracy of the point cloud ``map_path`` against the mesh ``scene_path``.
    ``est`` and ``gt`` are matched camera trajectories (T_WC, as ``associate`` returns
    them): the map is put into the scene frame by their first-pose alignment, and the
    true poses ``gt`` decide what was visible. TofmapError where nothing of the scene is
    visible from them (not the recording's scene, or a wrong field of view or range)."""
    map_path, scene_path = Path(map_path), Path(scene_path)
    if not map_path.exists():
        raise TofmapError("no map to evaluate: the run wrote no map.ply", path=map_path)
    if not scene_path.exists():
        raise TofmapError("scene mesh not found", path=scene_path)
    mesh = o3d.io.read_triangle_mesh(str(scene_path))
    if not len(mesh.triangles):
        raise TofmapError("not a triangle mesh (no triangles read)", path=scene_path)
    points = np.asarray(o3d.io.read_point_cloud(str(map_path)).points)
    if not len(points):
        raise TofmapError("the map has no points", path=map_path)
    T = first_pose_alignment(est.matrices()[0], gt.matrices()[0])
    result = map_accuracy(align_map(points, T), mesh, gt.matrices(), fov_deg, range_m)
    if result["surface_samples_visible"] == 0:
        raise TofmapError(f"no part of {scene_path.name} is visible from the true poses (field of view "
                          f"{fov_deg[0]:g}° × {fov_deg[1]:g}°, range {range_m[0]:g}–{range_m[1]:g} m): is it this "
                          "recording's scene?", path=scene_path)
    return result | {"map": map_path.name, "scene": str(scene_path), "alignment": "first",
                     "T_scene_map": T.tolist(), "fov_deg": list(fov_deg), "range_m": list(range_m)}
