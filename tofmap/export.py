"""Writing models a user opens: point clouds (binary PLY/PCD) and triangle meshes
(PLY/OBJ/GLB), atomically, checked and in a canonical order (the same model gives
the same bytes, whatever order its points, vertices and triangles came in)."""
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


#: odd 64-bit constant (2^64 / golden ratio) mixing a row's words into its sort key
_MIX = np.uint64(0x9E3779B97F4A7C15)


def canonical_order(rows: np.ndarray, *more: np.ndarray | None) -> np.ndarray:
    """A permutation that puts the rows of ``rows`` (with the columns of ``more``, e.g.
    normals, beside them) in an order that depends only on the set of rows, not on
    their order: by a 64-bit key mixed from the rows' bytes, rows with the same key
    by their values (a full sort costs ~5× as much on 10⁶ rows)."""
    columns = np.hstack([np.asarray(rows)] + [m for m in more if m is not None and len(m) == len(rows)])
    n = len(columns)
    if n == 0:
        return np.zeros(0, dtype=int)
    words = np.ascontiguousarray(columns.astype(np.float64) if columns.dtype.kind == "f" else
                                 columns.astype(np.int64)).view(np.uint64)
    key = np.zeros(n, dtype=np.uint64)
    for j in range(words.shape[1]):
        key = (key ^ words[:, j]) * _MIX
        key ^= key >> np.uint64(29)
    order = np.argsort(key, kind="stable")
    tied = key[order][1:] == key[order][:-1]
    if tied.any():  # equal keys (equal rows, or a collision): by the values themselves
        at = np.flatnonzero(np.concatenate([[False], tied]) | np.concatenate([tied, [False]]))
        sub = order[at]
        order[at] = sub[np.lexsort(np.vstack([columns[sub].T[::-1], key[sub][None]]))]
    return order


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
    fields, PCL's packed rgb) by the extension, atomically, points in canonical order
    (``canonical_order``);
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


def to_trimesh(mesh: o3d.geometry.TriangleMesh, canonical: bool = False) -> trimesh.Trimesh:
    """The open3d mesh as a trimesh (vertices in metres, vertex normals and colours
    kept), unprocessed so that the vertex order is the mesh's, or with ``canonical`` in
    canonical order: vertices by ``canonical_order``, each triangle starting at its
    smallest vertex index (winding kept), triangles by ``canonical_order``."""
    import trimesh  # on first use: it takes ~0.7 s to import

    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    normals = np.asarray(mesh.vertex_normals) if mesh.has_vertex_normals() else None
    colors = (np.asarray(mesh.vertex_colors).clip(0, 1) * 255).round().astype(np.uint8) \
        if mesh.has_vertex_colors() else None
    if canonical:
        order = canonical_order(vertices, normals)
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        faces = rank[faces]
        first = faces.argmin(axis=1)
        faces = np.take_along_axis(faces, (first[:, None] + np.arange(3)) % 3, axis=1)
        faces = faces[canonical_order(faces)]
        vertices, normals, colors = (None if a is None else a[order] for a in (vertices, normals, colors))
    return trimesh.Trimesh(vertices=vertices, faces=faces, vertex_normals=normals, vertex_colors=colors,
                           process=False)


def write_mesh(path: str | Path, mesh: o3d.geometry.TriangleMesh) -> None:
    """Write a triangle mesh as binary PLY, OBJ or binary glTF (.glb), by the
    extension: ``write_meshes`` with one path."""
    write_meshes([path], mesh)


def write_meshes(paths: list[str | Path], mesh: o3d.geometry.TriangleMesh) -> None:
    """Write one triangle mesh to each of ``paths`` as binary PLY, OBJ or binary glTF
    (.glb), by the extension, atomically, in canonical order (``to_trimesh``); each
    file is read back (vertex and triangle counts; a GLB's stated length) before it
    takes its name. An empty mesh is an error, not an empty file."""
    paths = [Path(p) for p in paths]
    for path in paths:
        if path.suffix.lower() not in MESH_FORMATS:
            raise TofmapError(f"cannot write a mesh as '{path.suffix.lower()}'; use one of {', '.join(MESH_FORMATS)}",
                              path=path)
    if len(mesh.vertices) == 0 or len(mesh.triangles) == 0:
        raise TofmapError("the mesh is empty (no triangles): nothing was reconstructed to write", path=paths[0])
    tm = to_trimesh(mesh, canonical=True)
    for path in paths:
        with atomic_path(path) as tmp:
            try:
                tm.export(str(tmp), file_type=path.suffix.lower()[1:])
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
