"""ToF camera model: a pinhole (pmd Pico Flexx by default) ray cast against the scene
with open3d's RaycastingScene, then range noise, flying pixels at depth edges, random
dropouts, the working range and an amplitude threshold.

Pixel (u, v) looks along d_C = ((u − cx)/fx, (v − cy)/fy, 1) in the camera frame C
(x right, y down, z forward); the point is range · d_C/|d_C| (metres, frame C).
Amplitude = amplitude_at_1m · reflectivity · cos(incidence) / range² (+ noise).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.ndimage import maximum_filter, minimum_filter

from tofmap.sim.config import CameraConfig
from tofmap.sim.scenes import Scene

_FAR = 1e9   # stands in for a missed ray in the depth-edge filters (never mixed in)


@dataclass
class ToFImage:
    """One frame: ``xyz`` (H, W, 3) float32 metres in frame C, NaN where invalid;
    ``confidence`` (H, W) in [0, 1], 0 where invalid; ``amplitude`` (H, W) gray values."""

    xyz: np.ndarray
    confidence: np.ndarray
    amplitude: np.ndarray


class ToFCamera:
    """Renders ToF frames of ``scene`` from body poses T_WB."""

    def __init__(self, scene: Scene, cfg: CameraConfig):
        self.cfg = cfg
        self.raycaster = scene.raycaster
        self.reflectivity = np.append(scene.reflectivity, 0.0)   # last entry: ray missed
        u, v = np.meshgrid(np.arange(cfg.width), np.arange(cfg.height))
        d = np.stack([(u - cfg.cx) / cfg.fx, (v - cfg.cy) / cfg.fy, np.ones_like(u, float)], axis=-1)
        self.dirs_c = (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(-1, 3)
        self.T_body_camera = np.asarray(cfg.T_body_camera, float)

    def render(self, T_world_body: np.ndarray, rng: np.random.Generator) -> ToFImage:
        cfg = self.cfg
        shape = (cfg.height, cfg.width)
        T = T_world_body @ self.T_body_camera
        dirs_w = self.dirs_c @ T[:3, :3].T
        rays = np.empty((len(dirs_w), 6), np.float32)
        rays[:, :3] = T[:3, 3]
        rays[:, 3:] = dirs_w
        hit = self.raycaster.cast_rays(o3d.core.Tensor(rays))
        r_true = hit["t_hit"].numpy().astype(np.float64)
        ok = np.isfinite(r_true)
        prim = np.where(ok, hit["primitive_ids"].numpy(), len(self.reflectivity) - 1).astype(np.int64)
        cos_inc = np.abs(np.einsum("ij,ij->i", hit["primitive_normals"].numpy(), dirs_w))
        r_safe = np.where(ok, r_true, 1.0)
        amp = np.where(ok, cfg.amplitude_at_1m * self.reflectivity[prim] * cos_inc / r_safe ** 2, 0.0)

        n1, n2, n3 = rng.standard_normal((3, len(rays)))
        u1, u2, u3 = rng.random((3, len(rays)))
        amp = np.maximum(amp * (1.0 + cfg.amplitude_noise_rel * n1) + cfg.amplitude_noise * n2 * ok, 0.0)
        r = r_safe + (cfg.depth_noise_m + cfg.depth_noise_rel * r_safe) * n3

        # flying pixels: mix foreground and background range across depth edges
        near = minimum_filter(np.where(ok, r_true, _FAR).reshape(shape), size=3).ravel()
        far = maximum_filter(np.where(ok, r_true, -_FAR).reshape(shape), size=3).ravel()
        flying = ok & (far - near > cfg.flying_pixel_jump_m) & (u1 < cfg.flying_pixel_prob)
        r = np.where(flying, near + u2 * (far - near), r)

        valid = (ok & (r >= cfg.range_m[0]) & (r <= cfg.range_m[1]) & (amp >= cfg.amplitude_min)
                 & (u3 >= cfg.dropout_prob))
        xyz = np.where(valid[:, None], r[:, None] * self.dirs_c, np.nan).astype(np.float32)
        conf = np.clip((amp - cfg.amplitude_min) / (cfg.amplitude_full_confidence - cfg.amplitude_min), 0, 1) * valid
        return ToFImage(xyz.reshape(*shape, 3), conf.reshape(shape).astype(np.float32),
                        amp.reshape(shape).astype(np.float32))
