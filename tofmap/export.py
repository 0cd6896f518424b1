"""Writing models a user opens: point clouds (binary PLY/PCD), atomically."""
from __future__ import annotations

from pathlib import Path

import open3d as o3d

from tofmap.atomic import atomic_path
from tofmap.errors import TofmapError


def write_point_cloud(path: str | Path, cloud: o3d.geometry.PointCloud) -> None:
    """Write a binary PLY or PCD (by the extension) atomically; open3d's silent
    failure becomes an error."""
    path = Path(path)
    with atomic_path(path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), cloud, write_ascii=False, compressed=False):
            raise TofmapError("could not write the point cloud", path=path)
