"""Clouds merged into one: each placed at its pose, merged, then voxelised."""
from __future__ import annotations

from typing import Iterable

import numpy as np
import open3d as o3d


def merged_at_poses(clouds: Iterable[o3d.geometry.PointCloud], poses: Iterable[np.ndarray] | None,
                    voxel: float) -> o3d.geometry.PointCloud:
    """The clouds, each a copy moved by its pose (4 × 4, into the common frame; None:
    the clouds are in it already), merged in order, voxel-downsampled at ``voxel`` (m),
    normals normalised again (voxel averaging shortens them)."""
    merged = o3d.geometry.PointCloud()
    if poses is None:
        for c in clouds:
            merged += c
    else:
        for c, T in zip(clouds, poses):
            merged += o3d.geometry.PointCloud(c).transform(T)
    merged = merged.voxel_down_sample(voxel)
    merged.normalize_normals()
    return merged
