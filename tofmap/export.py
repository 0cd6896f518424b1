"""Writing models a user opens: point clouds (binary PLY/PCD) and triangle meshes
(PLY/OBJ/GLB), atomically."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import open3d as o3d

from tofmap.atomic import atomic_path
from tofmap.errors import TofmapError

if TYPE_CHECKING:
    import trimesh

MESH_FORMATS = (".ply", ".obj", ".glb")


def write_point_cloud(path: str | Path, cloud: o3d.geometry.PointCloud) -> None:
    """Write a binary PLY or PCD (by the extension) atomically; open3d's silent
    failure becomes an error."""
    path = Path(path)
    with atomic_path(path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), cloud, write_ascii=False, compressed=False):
            raise TofmapError("could not write the point cloud", path=path)


def to_trimesh(mesh: o3d.geometry.TriangleMesh) -> trimesh.Trimesh:
    """The open3d mesh as a trimesh (vertices in metres, vertex normals and colours
    kept), unprocessed so vertex order is unchanged."""
    import trimesh  # on first use: it takes ~0.7 s to import

    colors = None
    if mesh.has_vertex_colors():
        colors = (np.asarray(mesh.vertex_colors).clip(0, 1) * 255).round().astype(np.uint8)
    return trimesh.Trimesh(vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.triangles),
                           vertex_normals=np.asarray(mesh.vertex_normals) if mesh.has_vertex_normals() else None,
                           vertex_colors=colors, process=False)


def write_mesh(path: str | Path, mesh: o3d.geometry.TriangleMesh) -> None:
    """Write a triangle mesh as binary PLY, OBJ or binary glTF (.glb), by the
    extension, atomically. An empty mesh is an error, not an empty file."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_FORMATS:
        raise TofmapError(f"cannot write a mesh as '{suffix}'; use one of {', '.join(MESH_FORMATS)}", path=path)
    if len(mesh.vertices) == 0 or len(mesh.triangles) == 0:
        raise TofmapError("the mesh is empty (no triangles): nothing was reconstructed to write", path=path)
    tm = to_trimesh(mesh)
    with atomic_path(path) as tmp:
        try:
            tm.export(str(tmp), file_type=suffix[1:])
        except Exception as exc:  # trimesh raises assorted errors; the user needs the file named
            raise TofmapError(f"could not write the mesh: {exc}", path=path) from exc
