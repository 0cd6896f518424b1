"""Unorganised point-cloud frames: ``frames.txt`` (``t file`` a line, t in s on the
camera clock) and one ``.ply`` or ``.pcd`` a frame, points in metres in the camera
frame C. Read with open3d; NaN and infinite points are dropped on reading, and only
points with z > 0 count as valid (``Frame.valid``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d

from tofmap.errors import TofmapError
from tofmap.read.frames import Frame, FrameSource
from tofmap.read.frames_npz import INDEX_NAME, read_frame_index
from tofmap.read.text import check_regular_file

SUFFIXES = (".ply", ".pcd")


class CloudFrames(FrameSource):
    """Frames listed in ``frames.txt`` as ``t file.ply`` / ``t file.pcd``, returned as
    unorganised frames: ``xyz`` (N, 1, 3) float32, ``organised=False``."""

    format_name = "cloud"

    def __init__(self, folder: str | Path):
        self.path = Path(folder)
        index = self.path / INDEX_NAME
        self.timestamps, self.names = read_frame_index(index)
        for k, name in enumerate(self.names):
            if Path(name).suffix.lower() not in SUFFIXES:
                raise TofmapError(f"'{name}' is not a .ply or .pcd file", path=index, frame=k)

    def describe(self, i: int) -> str:
        return str(self.path / self.names[i])

    def _read(self, i: int) -> Frame:
        where = self.describe(i)
        check_regular_file(where, i)
        # open3d does not raise on a bad file: it warns and returns an empty cloud
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            cloud = o3d.io.read_point_cloud(where, remove_nan_points=True, remove_infinite_points=True)
        points = np.asarray(cloud.points, dtype=np.float32)
        if len(points) == 0:
            raise TofmapError("empty or unreadable point cloud (no finite points)", path=where, frame=i)
        return Frame(i, float(self.timestamps[i]), points.reshape(-1, 1, 3), organised=False)
