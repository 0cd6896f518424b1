"""Keyframes of a registered trajectory and their clouds (camera frame C, metres)."""
from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from tofmap.frames.prepare import FramePrepConfig, prepare_frame
from tofmap.read.recording import Recording


def select_keyframes(poses: np.ndarray, max_gap_frames: int, min_translation_m: float,
                     min_rotation_rad: float) -> np.ndarray:
    """Frame indices of the keyframes of ``poses`` (N, 4, 4, T_WC): the first and last
    frame, and each frame that has moved ``min_translation_m`` or turned
    ``min_rotation_rad`` from the previous keyframe, or comes ``max_gap_frames`` after it."""
    n = len(poses)
    if n == 0:
        return np.zeros(0, dtype=int)
    rots = Rotation.from_matrix(poses[:, :3, :3])
    keys = [0]
    for k in range(1, n):
        last = keys[-1]
        moved = np.linalg.norm(poses[k, :3, 3] - poses[last, :3, 3])
        turned = (rots[last].inv() * rots[k]).magnitude()
        if k - last >= max_gap_frames or moved >= min_translation_m or turned >= min_rotation_rad:
            keys.append(k)
    if keys[-1] != n - 1:
        keys.append(n - 1)
    return np.asarray(keys, dtype=int)


def keyframe_clouds(rec: Recording, indices: np.ndarray, cfg: FramePrepConfig,
                    progress: bool = False) -> list[o3d.geometry.PointCloud]:
    """The prepared frames' voxel clouds with normals (camera frame) of the frames
    ``indices``, re-read from the recording (frames are read on demand)."""
    return [prepare_frame(rec.frames[int(i)], cfg).cloud
            for i in tqdm(indices, desc="keyframe clouds", unit="frame", disable=not progress, mininterval=0.5)]
