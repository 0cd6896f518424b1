"""Wall-direction edges (tofmap.graph.walls): walls found and measured, the heading
drift they see, families, and on the simulated corridor an injected heading drift
removed by the graph where no loop exists."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from tofmap.frames.prepare import FramePrepConfig
from tofmap.graph.keyframes import prepared_keyframes, select_keyframes
from tofmap.graph.optimise import GraphConfig, nav_noise_from, optimise_keyframes
from tofmap.graph.walls import WallConfig, block_points, detect_walls, wall_edges, wrap_quarter
from tofmap.read.recording import open_recording
from tofmap.sim import simulate
from poses import yaw_pose


def box_room(rng: np.random.Generator, wall_yaw_deg: float = 0.0, shelf: bool = False) -> np.ndarray:
    """World points (z up): walls y = ±1.1 along x ∈ [0.5, 3.5], floor z = −1, ceiling
    z = 1.5, 3 mm noise, all turned by ``wall_yaw_deg`` about z; with ``shelf``, a board
    2 cm proud of the y = 1.1 wall over a third of it."""
    n = 2000
    x = rng.uniform(0.5, 3.5, n)
    z = rng.uniform(-1.0, 1.5, n)
    parts = [np.c_[x, np.full(n, 1.1), z], np.c_[x, np.full(n, -1.1), z],
             np.c_[x, rng.uniform(-1.1, 1.1, n), np.full(n, -1.0)],
             np.c_[x, rng.uniform(-1.1, 1.1, n), np.full(n, 1.5)]]
    pts = np.concatenate(parts)
    if shelf:
        on = (pts[:, 1] == 1.1) & (pts[:, 0] > 2.5)
        pts[on, 1] -= 0.02
    pts += rng.normal(0.0, 0.003, pts.shape)
    return Rotation.from_euler("z", wall_yaw_deg, degrees=True).apply(pts)


def camera_points(world: np.ndarray, T_WC: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The points in the camera frame of the true pose T_WC, and their normals."""
    c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector((world - T_WC[:3, 3]) @ T_WC[:3, :3]))
    c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(0.15, 20))
    return np.asarray(c.points), np.asarray(c.normals)


def test_walls_are_found_and_floor_and_ceiling_left_out():
    rng = np.random.default_rng(0)
    true = yaw_pose(10.0)
    points = camera_points(box_room(rng), true)
    walls = detect_walls(*points, true, 0, WallConfig())
    assert len(walls) == 2                                    # the two walls, not floor or ceiling
    for w in walls:
        assert abs(np.degrees(wrap_quarter(w.azimuth))) < 0.05
        assert 0 < w.sigma < np.radians(0.05)
    # at a pose 1° off in yaw, the walls' azimuth is 1° off
    off = detect_walls(*points, yaw_pose(11.0), 0, WallConfig())
    assert [np.degrees(wrap_quarter(w.azimuth)) for w in off] == pytest.approx([1.0, 1.0], abs=0.05)


def test_a_board_proud_of_the_wall_does_not_turn_it():
    """A step of 2 cm (shelf, door frame) along a wall is not fitted as one tilted plane."""
    rng = np.random.default_rng(1)
    points = camera_points(box_room(rng, shelf=True), np.eye(4))
    walls = detect_walls(*points, np.eye(4), 0, WallConfig())
    def worst(found):
        return max(abs(np.degrees(wrap_quarter(w.azimuth))) for w in found)
    assert len(walls) >= 2 and worst(walls) < 0.1         # the wall and the board, each flat
    # with wide inlier bands the step is fitted as one tilted plane: the flatness test refuses it
    wide = WallConfig(ransac_distance_m=0.04, plane_distance_m=0.04)
    kept = detect_walls(*points, np.eye(4), 0, wide)
    assert kept and worst(kept) < 0.1
    assert worst(detect_walls(*points, np.eye(4), 0, replace(wide, max_structure_ratio=1.0))) > 0.1


def test_wall_edges_ask_for_the_heading_drift_and_walls_at_other_angles_make_a_family():
    rng = np.random.default_rng(2)
    world = box_room(rng)
    drift_deg = [0.0, 0.3, 0.6, 0.9, 1.2, 1.5]
    true = [yaw_pose(5.0 * k, (0.2 * k, 0, 0)) for k in range(len(drift_deg))]
    points = [camera_points(world, T) for T in true]
    estimate = np.stack([yaw_pose(drift, T[:3, 3]) @ T for drift, T in zip(drift_deg, true)])
    # a seventh keyframe sees a room turned by 30°: a family of its own, no edge
    true.append(np.eye(4))
    points.append(camera_points(box_room(rng, wall_yaw_deg=30.0), np.eye(4)))
    estimate = np.concatenate([estimate, np.eye(4)[None]])
    cfg = WallConfig(anchors=2)
    edges, walls, families = wall_edges(estimate, points, cfg)
    assert len(walls) == 14 and families == 2
    assert edges and all(e.j < 6 and e.i < 6 for e in edges)
    for e in edges:
        assert np.degrees(e.yaw_rad) == pytest.approx(-(drift_deg[e.j] - drift_deg[e.i]), abs=0.05)
        # applied to j's pose, the edge's rotation puts j where i's pose and the truth say
        R_j = estimate[e.i, :3, :3] @ e.T_ij[:3, :3]
        err = Rotation.from_matrix(R_j @ true[e.j][:3, :3].T).as_euler("ZYX", degrees=True)
        assert abs(err[0] - drift_deg[e.i]) < 0.05
        # information only about the vertical in j's frame
        up_j = estimate[e.j, :3, :3].T @ np.array([0, 0, 1.0])
        rot = e.information[:3, :3]
        assert np.allclose(rot, np.trace(rot) * np.outer(up_j, up_j))
        assert not e.information[3:].any() and not e.information[:, 3:].any()


@pytest.fixture(scope="module")
def corridor(tmp_path_factory):
    """200 frames of the simulated hallway, true camera poses and a copy with a heading
    drift of 0.005°/frame (1° at the end) that bends the path."""
    rec = open_recording(simulate("hallway", tmp_path_factory.mktemp("walls") / "hallway", seed=3,
                                  frames=200, still_s=2.0))
    sim = rec.meta["simulation"]
    true_t = sim["t0"] + (np.arange(len(rec.frames)) + 0.5) / rec.camera.fps
    T_true = rec.ground_truth.interpolate(true_t).matrices() @ rec.camera.T_body_camera
    drifted = T_true.copy()
    for k in range(1, len(T_true)):
        step = np.linalg.inv(T_true[k - 1]) @ T_true[k]
        drifted[k] = drifted[k - 1] @ step
        drifted[k, :3, :3] = Rotation.from_euler("z", 0.005, degrees=True).as_matrix() @ drifted[k, :3, :3]
    cfg = GraphConfig()
    kf = select_keyframes(drifted, cfg.keyframe_max_gap, cfg.keyframe_translation_m, cfg.keyframe_rotation_rad)
    prepared = list(prepared_keyframes(rec, kf, FramePrepConfig()))
    walls = [block_points(p.xyz, cfg.walls.block_px) for p in prepared]
    return rec, T_true, drifted, kf, [p.cloud for p in prepared], walls


def end_heading_and_position_error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    d = np.linalg.inv(T_true[-1]) @ T[-1]
    yaw = Rotation.from_matrix(T[-1, :3, :3] @ T_true[-1, :3, :3].T).as_euler("ZYX", degrees=True)[0]
    return abs(float(yaw)), float(np.linalg.norm(d[:3, 3]))


@pytest.mark.slow
def test_injected_heading_drift_in_a_corridor_is_removed_by_the_walls(corridor):
    rec, T_true, drifted, kf, clouds, walls = corridor
    cfg = GraphConfig()
    before = end_heading_and_position_error(drifted, T_true)
    assert before[0] > 0.9 and before[1] > 0.1
    args = (rec.frames.timestamps, drifted, kf, clouds, cfg)
    kw = dict(nav_poses=drifted, nav_noise=nav_noise_from(None))
    # no loop in a straight corridor: without the walls the graph changes nothing
    plain = optimise_keyframes(*args, **kw)
    assert not plain.accepted_loops and not plain.optimised
    res = optimise_keyframes(*args, wall_points=walls, **kw)
    assert res.walls["families"] == 1 and res.walls["kept"] > 0.9 * res.walls["edges"] > 0
    after = end_heading_and_position_error(res.trajectory.matrices(), T_true)
    # most of the heading error goes (the odometry edges, which carry the drift with their
    # confidence, keep some), and with it most of the sideways error it caused
    assert after[0] < 0.25 * before[0] and after[1] < 0.5 * before[1]


def test_block_points_lie_on_an_oblique_wall_and_skip_depth_edges():
    """Pixel-block means of a noisy organised frame sit on the plane (no voxel-grid
    bias); a block across a depth edge is left out."""
    h, w, f = 171, 224, 190.0
    u, v = np.meshgrid(np.arange(w) - (w - 1) / 2, np.arange(h) - (h - 1) / 2)
    rays = np.stack([u / f, v / f, np.ones_like(u)], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    normal = np.array([np.sin(np.radians(55.0)), 0.0, -np.cos(np.radians(55.0))])   # seen 55° obliquely
    rng_true = 2.0 / -(rays @ normal)                     # the plane n·p = −2
    rng_true[:, 150:] = 1.0                                # something at 1 m range on the right
    noisy = rng_true + np.random.default_rng(4).normal(0, 0.01, rng_true.shape)
    xyz = (noisy[..., None] * rays).astype(np.float32)
    pts, nrm = block_points(xyz, 4)
    on_plane = np.abs(pts @ normal + 2.0) < 0.05
    near = np.abs(np.linalg.norm(pts, axis=1) - 1.0) < 0.05
    assert np.all(on_plane | near)                         # no block mixes the two
    off = pts[on_plane] @ normal + 2.0
    assert on_plane.sum() > 1000 and abs(off.mean()) < 1e-3
    assert np.all(np.abs(nrm[on_plane] @ normal) > 0.99)


def test_walls_are_searched_only_where_the_poses_keep_the_vertical():
    from types import SimpleNamespace

    from tofmap.graph.run import vertical_known
    from tofmap.registration.methods import RegistrationConfig

    run = SimpleNamespace(nav=SimpleNamespace(known=("tilt", "yaw", "position")))
    assert vertical_known(run, RegistrationConfig(method=4)) is True
    assert vertical_known(SimpleNamespace(nav=SimpleNamespace(known=("tilt",))), RegistrationConfig(method=4)) is True
    assert "ICP's" in vertical_known(run, RegistrationConfig(method=3))
    assert "ICP's" in vertical_known(run, RegistrationConfig(method=4, backend="kiss-icp"))
    assert "unknown" in vertical_known(SimpleNamespace(nav=None), RegistrationConfig(method=4))
