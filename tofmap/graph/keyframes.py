"""Keyframes of a registered trajectory and their clouds (camera frame C, metres), picked
afterwards or while the registration runs (``KeyframeCollector``)."""
from __future__ import annotations

from typing import Iterator

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from tofmap.frames.prepare import FramePrepConfig, PreparedFrame, prepare_frame
from tofmap.graph.walls import wall_search_points
from tofmap.read.recording import Recording


def starts_keyframe(frames_since: int, T_last: np.ndarray, T: np.ndarray, max_gap_frames: int,
                    min_translation_m: float, min_rotation_rad: float) -> bool:
    """Whether the frame at pose T (4 × 4, T_WC) is a keyframe, ``frames_since`` frames
    after the last keyframe at T_last: it moved ``min_translation_m`` or turned
    ``min_rotation_rad`` from it, or comes ``max_gap_frames`` after it."""
    moved = np.linalg.norm(T[:3, 3] - T_last[:3, 3])
    turned = Rotation.from_matrix(T_last[:3, :3].T @ T[:3, :3]).magnitude()
    return frames_since >= max_gap_frames or moved >= min_translation_m or turned >= min_rotation_rad


def select_keyframes(poses: np.ndarray, max_gap_frames: int, min_translation_m: float,
                     min_rotation_rad: float) -> np.ndarray:
    """Frame indices of the keyframes of ``poses`` (N, 4, 4, T_WC): the first and last
    frame, and each frame ``starts_keyframe`` picks."""
    n = len(poses)
    if n == 0:
        return np.zeros(0, dtype=int)
    keys = [0]
    for k in range(1, n):
        if starts_keyframe(k - keys[-1], poses[keys[-1]], poses[k], max_gap_frames, min_translation_m,
                           min_rotation_rad):
            keys.append(k)
    if keys[-1] != n - 1:
        keys.append(n - 1)
    return np.asarray(keys, dtype=int)


class KeyframeCollector:
    """What the pose graph needs of each keyframe (its voxel cloud with normals and its
    wall-search points, camera frame), kept while a registration hands over its final
    poses (``add``, the registration's ``on_final``): the keyframes ``select_keyframes``
    picks on the whole trajectory with the same settings, so the graph need not read and
    prepare them again. Holds about 0.1 MB a keyframe."""

    def __init__(self, max_gap_frames: int, min_translation_m: float, min_rotation_rad: float,
                 wall_block_px: int):
        self.rule = (max_gap_frames, min_translation_m, min_rotation_rad)
        self.wall_block_px = wall_block_px
        self.kept: dict[int, tuple[o3d.geometry.PointCloud, tuple[np.ndarray, np.ndarray]]] = {}
        self._last: tuple[int, np.ndarray] | None = None     # the last keyframe: index, pose
        self._latest: PreparedFrame | None = None            # the latest frame (the last is a keyframe)

    def add(self, frames: list[PreparedFrame], poses: np.ndarray) -> None:
        for frame, T in zip(frames, poses):
            if self._last is None or starts_keyframe(frame.index - self._last[0], self._last[1], T, *self.rule):
                self._keep(frame)
                self._last = (frame.index, np.array(T))
            self._latest = frame

    def _keep(self, frame: PreparedFrame) -> None:
        self.kept[frame.index] = (frame.cloud, wall_search_points(frame, self.wall_block_px))

    def picks(self) -> np.ndarray:
        """The keyframes (frame indices) picked so far, the latest frame included."""
        keys = set(self.kept) | ({self._latest.index} if self._latest is not None else set())
        return np.asarray(sorted(keys), dtype=int)

    def get(self, index: int) -> tuple[o3d.geometry.PointCloud, tuple[np.ndarray, np.ndarray]] | None:
        """The kept keyframe ``index`` (None where not kept)."""
        if index not in self.kept and self._latest is not None and self._latest.index == index:
            self._keep(self._latest)
        return self.kept.get(index)


def prepared_keyframes(rec: Recording, indices: np.ndarray, cfg: FramePrepConfig,
                       progress: bool = False) -> Iterator[PreparedFrame]:
    """The frames ``indices`` re-read from the recording (frames are read on demand) and
    prepared, one at a time."""
    for i in tqdm(indices, desc="keyframe clouds", unit="frame", disable=not progress, mininterval=0.5):
        yield prepare_frame(rec.frames[int(i)], cfg)


def keyframe_clouds(rec: Recording, indices: np.ndarray, cfg: FramePrepConfig,
                    progress: bool = False) -> list[o3d.geometry.PointCloud]:
    """The prepared frames' voxel clouds with normals (camera frame) of the frames ``indices``."""
    return [p.cloud for p in prepared_keyframes(rec, indices, cfg, progress)]
