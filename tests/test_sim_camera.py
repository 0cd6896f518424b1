"""The ToF camera model: geometry against known planes, range limits, dark surfaces."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from tofmap.sim import SimConfig, scenes
from tofmap.sim.camera import ToFCamera
from tofmap.sim.config import CameraConfig


def wall_scene(distance: float, reflectivity: float = 0.7) -> scenes.Scene:
    """A 10 × 10 m wall facing −x at x = distance."""
    mesh = o3d.geometry.TriangleMesh.create_box(0.1, 10.0, 10.0).translate((distance, -5.0, -5.0))
    return scenes.Scene("wall", mesh, np.full(len(mesh.triangles), reflectivity))


def pose(xyz=(0.0, 0.0, 0.0), yaw=0.0, pitch=0.0, roll=0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    T[:3, 3] = xyz
    return T


def test_intrinsics_are_the_pico_flexx():
    c = CameraConfig()
    assert (c.width, c.height) == (224, 171)
    assert c.fx == pytest.approx(112 / np.tan(np.radians(31)))
    assert c.fy == pytest.approx(85.5 / np.tan(np.radians(22.5)))
    assert (c.cx, c.cy) == (111.5, 85.0)


def test_noiseless_wall_is_exact_and_projects_back():
    cam_cfg = SimConfig.noiseless().camera
    img = ToFCamera(wall_scene(2.0), cam_cfg).render(pose(), np.random.default_rng(0))
    assert np.isfinite(img.xyz).all()                       # camera looks along body +x: at the wall
    np.testing.assert_allclose(img.xyz[..., 2], 2.0, atol=1e-5)
    v, u = np.mgrid[0:171, 0:224]
    np.testing.assert_allclose(cam_cfg.fx * img.xyz[..., 0] / img.xyz[..., 2] + cam_cfg.cx, u, atol=1e-3)
    np.testing.assert_allclose(cam_cfg.fy * img.xyz[..., 1] / img.xyz[..., 2] + cam_cfg.cy, v, atol=1e-3)
    assert (img.confidence > 0).all() and (img.confidence <= 1).all()


def test_noisy_wall_within_noise_of_the_plane():
    cfg = CameraConfig()
    img = ToFCamera(wall_scene(2.0), cfg).render(pose(), np.random.default_rng(0))
    z = img.xyz[..., 2]
    valid = np.isfinite(z)
    assert 0.98 < valid.mean() < 1.0                         # random dropouts only
    r = np.linalg.norm(img.xyz[valid], axis=1)
    dev = (z[valid] - 2.0) * r / z[valid]                    # radial deviation from the plane
    sigma = cfg.depth_noise_m + cfg.depth_noise_rel * r
    assert np.abs(dev / sigma).max() < 6
    assert 0.9 < np.std(dev / sigma) < 1.1
    assert (img.confidence[~valid] == 0).all()


@pytest.mark.parametrize("distance", [0.05, 4.5])
def test_outside_the_working_range_is_invalid(distance):
    img = ToFCamera(wall_scene(distance), CameraConfig()).render(pose(), np.random.default_rng(0))
    assert np.isnan(img.xyz).all() and (img.confidence == 0).all()


def test_dark_surface_and_empty_view_are_invalid():
    dark = ToFCamera(wall_scene(1.0, reflectivity=0.001), CameraConfig()).render(pose(), np.random.default_rng(0))
    assert np.isnan(dark.xyz).all()
    away = ToFCamera(wall_scene(2.0), CameraConfig()).render(pose(yaw=np.pi), np.random.default_rng(0))
    assert np.isnan(away.xyz).all()


def test_flying_pixels_only_at_depth_edges():
    """A box 1 m in front of a wall 3 m away: mixed ranges appear only along its outline."""
    wall = o3d.geometry.TriangleMesh.create_box(0.1, 10.0, 10.0).translate((3.0, -5.0, -5.0))
    box = o3d.geometry.TriangleMesh.create_box(0.2, 0.6, 0.6).translate((1.0, -0.3, -0.3))
    mesh = wall + box
    scene = scenes.Scene("edge", mesh, np.full(len(mesh.triangles), 0.7))
    cfg = SimConfig.noiseless().camera
    cfg_fly = CameraConfig(depth_noise_m=0, depth_noise_rel=0, dropout_prob=0, flying_pixel_prob=1.0)
    clean = ToFCamera(scene, cfg).render(pose(), np.random.default_rng(0)).xyz[..., 2]
    fly = ToFCamera(scene, cfg_fly).render(pose(), np.random.default_rng(0)).xyz[..., 2]
    changed = np.abs(fly - clean) > 1e-6
    assert changed.sum() > 50
    mixed = fly[changed]
    assert ((mixed > 0.99) & (mixed < 3.01)).all()
    assert set(np.unique(np.round(clean[~changed], 3))) <= {1.0, 3.0}


def test_hallway_dark_tiles_drop_out():
    scene = scenes.hallway()
    tile = scenes.HALLWAY_TILES[10]
    T = pose((tile - 1.5, 0.0, 1.0), pitch=np.radians(30))    # nose down, looking at the tile
    img = ToFCamera(scene, CameraConfig()).render(T, np.random.default_rng(0))
    pts = img.xyz[np.isfinite(img.xyz[..., 2])]
    T_wc = T @ np.asarray(CameraConfig().T_body_camera)
    w = pts @ T_wc[:3, :3].T + T_wc[:3, 3]
    on_floor = w[:, 2] < 0.05
    dx, dy = np.abs(w[:, 0] - tile), np.abs(w[:, 1])
    inside = on_floor & (dx < scenes.TILE_HALF_M - 0.03) & (dy < scenes.TILE_HALF_M - 0.03)
    ring = on_floor & (np.maximum(dx, dy) > scenes.TILE_HALF_M + 0.03) & (np.maximum(dx, dy) < 0.6)
    assert inside.sum() == 0 and ring.sum() > 500
