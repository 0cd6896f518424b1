"""Writing models a user opens: point clouds (binary PLY/PCD) and triangle meshes
(PLY/OBJ/GLB), atomically, checked and in a canonical order (the same model gives
the same bytes: points and vertices sorted by coordinates, triangles by vertex)."""
from __future__ import annotations

import struct
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import open3d as o3d

from tofmap.atomic import atomic_path
from tofmap.errors import TofmapError

if TYPE_CHECKING:
    import trimesh

MESH_FORMATS = (".ply", ".obj", ".glb")
CLOUD_FORMATS = (".ply", ".pcd")


def canonical_order(points: np.ndarray, *more: np.ndarray | None) -> np.ndarray:
    """The permutation sorting rows by x, then y, then z (then the columns of ``more``,
    e.g. normals, for equal points)."""
    keys = [points] + [m for m in more if m is not None and len(m) == len(points)]
    columns = np.hstack(keys)
    return np.lexsort(columns.T[::-1]) if len(columns) else np.zeros(0, dtype=int)


def _cloud_arrays(cloud: o3d.geometry.PointCloud) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    points = np.asarray(cloud.points, dtype=np.float64)
    normals = np.asarray(cloud.normals, dtype=np.float64) if cloud.has_normals() else None
    colors = (np.asarray(cloud.colors).clip(0, 1) * 255).round().astype(np.uint8) if cloud.has_colors() else None
    order = canonical_order(points, normals)
    return points[order], None if normals is None else normals[order], None if colors is None else colors[order]


def _records(columns: dict[str, tuple[str, np.ndarray]]) -> np.ndarray:
    """One structured row per point from named columns (name → (dtype, values))."""
    n = len(next(iter(columns.values()))[1])
    rows = np.empty(n, dtype=[(name, dtype) for name, (dtype, _) in columns.items()])
    for name, (_, values) in columns.items():
        rows[name] = values
    return rows


def _ply_cloud(points, normals, colors) -> tuple[bytes, np.ndarray]:
    columns = {c: ("<f8", points[:, k]) for k, c in enumerate("xyz")}
    if normals is not None:
        columns |= {c: ("<f8", normals[:, k]) for k, c in enumerate(("nx", "ny", "nz"))}
    if colors is not None:
        columns |= {c: ("u1", colors[:, k]) for k, c in enumerate(("red", "green", "blue"))}
    kinds = {"<f8": "double", "u1": "uchar"}
    header = "ply\nformat binary_little_endian 1.0\ncomment tofmap: world frame, metres\n" \
             f"element vertex {len(points)}\n" + "".join(f"property {kinds[t]} {n}\n" for n, (t, _) in columns.items()) \
             + "end_header\n"
    return header.encode("ascii"), _records(columns)


def _pcd_cloud(points, normals, colors) -> tuple[bytes, np.ndarray]:
    columns = {c: ("<f4", points[:, k]) for k, c in enumerate("xyz")}
    if normals is not None:
        columns |= {c: ("<f4", normals[:, k]) for k, c in enumerate(("normal_x", "normal_y", "normal_z"))}
    if colors is not None:  # PCL's packed rgb: 0x00RRGGBB stored in a float field
        c = colors.astype(np.uint32)
        columns["rgb"] = ("<u4", (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2])
    n = len(columns)
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
              f"FIELDS {' '.join(columns)}\nSIZE {' '.join(['4'] * n)}\n"
              f"TYPE {' '.join(['F'] * n)}\nCOUNT {' '.join(['1'] * n)}\n"
              f"WIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA binary\n")
    return header.encode("ascii"), _records(columns)


def write_point_cloud(path: str | Path, cloud: o3d.geometry.PointCloud) -> None:
    """Write a binary PLY (double x y z, nx ny nz, uchar red green blue) or PCD (float
    fields, PCL's packed rgb) by the extension, atomically, points in canonical order;
    the size written is checked before the file takes its name."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in CLOUD_FORMATS:
        raise TofmapError(f"cannot write a point cloud as '{suffix}'; use one of {', '.join(CLOUD_FORMATS)}",
                          path=path)
    header, rows = (_ply_cloud if suffix == ".ply" else _pcd_cloud)(*_cloud_arrays(cloud))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(rows.tobytes())
        _check_size(tmp, path, len(header) + rows.nbytes)


def _check_size(tmp: Path, path: Path, expected: int) -> None:
    size = tmp.stat().st_size
    if size != expected:
        raise TofmapError(f"could not write: {size} of {expected} bytes were written; nothing was left under "
                          "this name", path=path)


def canonical_mesh(mesh: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    """``mesh`` with vertices in canonical order, each triangle starting at its smallest
    vertex index (winding kept) and triangles sorted."""
    vertices = np.asarray(mesh.vertices)
    normals = np.asarray(mesh.vertex_normals) if mesh.has_vertex_normals() else None
    order = canonical_order(vertices, normals)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    tri = rank[np.asarray(mesh.triangles)]
    first = tri.argmin(axis=1)
    tri = np.take_along_axis(tri, (first[:, None] + np.arange(3)) % 3, axis=1)
    tri = tri[np.lexsort(tri.T[::-1])]
    out = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices[order]), o3d.utility.Vector3iVector(tri))
    if normals is not None:
        out.vertex_normals = o3d.utility.Vector3dVector(normals[order])
    if mesh.has_vertex_colors():
        out.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_colors)[order])
    return out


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
    extension, atomically, in canonical order (``canonical_mesh``); the file is read
    back (vertex and triangle counts; a GLB's stated length) before it takes its name.
    An empty mesh is an error, not an empty file."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_FORMATS:
        raise TofmapError(f"cannot write a mesh as '{suffix}'; use one of {', '.join(MESH_FORMATS)}", path=path)
    if len(mesh.vertices) == 0 or len(mesh.triangles) == 0:
        raise TofmapError("the mesh is empty (no triangles): nothing was reconstructed to write", path=path)
    tm = to_trimesh(canonical_mesh(mesh))
    with atomic_path(path) as tmp:
        try:
            tm.export(str(tmp), file_type=suffix[1:])
        except OSError:
            raise
        except Exception as exc:  # trimesh raises assorted errors; the user needs the file named
            raise TofmapError(f"could not write the mesh: {exc}", path=path) from exc
        _check_mesh(tmp, path, len(mesh.vertices), len(mesh.triangles))


def _check_mesh(tmp: Path, path: Path, n_vertices: int, n_triangles: int) -> None:
    if tmp.suffix.lower() == ".glb":
        with open(tmp, "rb") as fh:
            head = fh.read(12)
        length = struct.unpack("<I", head[8:12])[0] if len(head) == 12 and head[:4] == b"glTF" else -1
        _check_size(tmp, path, length)
        return
    back = o3d.io.read_triangle_mesh(str(tmp))
    if len(back.triangles) != n_triangles or len(back.vertices) < n_vertices:
        raise TofmapError(f"could not write: read back {len(back.vertices)} vertices and {len(back.triangles)} "
                          f"triangles of {n_vertices} and {n_triangles}; nothing was left under this name", path=path)
