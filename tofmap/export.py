"""Writing models a user opens: point clouds (binary PLY/PCD, LAS/LAZ) and triangle
meshes (PLY/OBJ/GLB), atomically, checked and in a canonical order (the same model gives
the same bytes, whatever order its points, vertices and triangles came in).

PLY, PCD, OBJ and LAS/LAZ are in tofmap's world frame W (z up, metres); a GLB is in
glTF 2.0's own frame, +Y up: glTF (x, y, z) = W (x, z, −y) (``GLTF_FROM_WORLD``)."""
from __future__ import annotations

import datetime
import json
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
LAS_FORMATS = (".las", ".laz")

#: glTF's frame from the world frame W: glTF is +Y up, so its +Y is W's +z and its +Z is
#: W's −y (x stays x): a rotation of −90° about x (determinant +1, not a mirroring swap)
GLTF_FROM_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

#: LAS coordinates are integers times this scale (m): 0.1 mm steps, rounding ≤ 0.05 mm
LAS_SCALE_M = 1e-4
#: LAS header's system identifier: the frame the coordinates are in (no CRS is written)
LAS_SYSTEM = "tofmap world frame W, z up, m"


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
    """Write one triangle mesh (world frame W) to each of ``paths`` as binary PLY, OBJ
    (both in W) or binary glTF (.glb, in glTF's +Y-up frame: ``GLTF_FROM_WORLD``), by the
    extension, atomically, in canonical order (``to_trimesh``); each file is read back
    (vertex and triangle counts; a GLB's stated length and accessor counts) before it
    takes its name. An empty mesh is an error, not an empty file."""
    paths = [Path(p) for p in paths]
    for path in paths:
        if path.suffix.lower() not in MESH_FORMATS:
            raise TofmapError(f"cannot write a mesh as '{path.suffix.lower()}'; use one of {', '.join(MESH_FORMATS)}",
                              path=path)
    if len(mesh.vertices) == 0 or len(mesh.triangles) == 0:
        raise TofmapError("the mesh is empty (no triangles): nothing was reconstructed to write", path=paths[0])
    world = to_trimesh(mesh, canonical=True)
    referenced = int(np.unique(world.faces).size)  # vertices a triangle uses (OBJ keeps only those)
    gltf = None
    for path in paths:
        tm = world
        if path.suffix.lower() == ".glb":
            if gltf is None:  # rotated, not mirrored: faces and their winding stay
                gltf = world.copy().apply_transform(np.block([[GLTF_FROM_WORLD, np.zeros((3, 1))],
                                                              [np.zeros((1, 3)), np.ones((1, 1))]]))
            tm = gltf
        with atomic_path(path) as tmp:
            try:
                tm.export(str(tmp), file_type=path.suffix.lower()[1:])
            except OSError:
                raise
            except Exception as exc:  # trimesh raises assorted errors; the user needs the file named
                raise TofmapError(f"could not write the mesh: {exc}", path=path) from exc
            _check_mesh(tmp, path, len(tm.vertices), referenced, len(tm.faces))


def glb_counts(path: str | Path) -> tuple[int, int]:
    """(vertices, triangles) of a binary glTF's first mesh primitive, from its JSON
    chunk's accessors (POSITION's count, the indices' count / 3)."""
    with open(path, "rb") as fh:
        head = fh.read(20)
        size = struct.unpack("<I", head[12:16])[0]
        doc = json.loads(fh.read(size))
    primitive = doc["meshes"][0]["primitives"][0]
    accessors = doc["accessors"]
    return accessors[primitive["attributes"]["POSITION"]]["count"], accessors[primitive["indices"]]["count"] // 3


def _check_mesh(tmp: Path, path: Path, n_vertices: int, n_referenced: int, n_triangles: int) -> None:
    """Refuse ``tmp`` (written for ``path``) unless it reads back with ``n_triangles``
    triangles and at least the ``n_referenced`` vertices they use (a GLB: exactly
    ``n_vertices``)."""
    if tmp.suffix.lower() == ".glb":
        with open(tmp, "rb") as fh:
            head = fh.read(12)
        length = struct.unpack("<I", head[8:12])[0] if len(head) == 12 and head[:4] == b"glTF" else -1
        _check_size(tmp, path, length)
        counts = glb_counts(tmp)
        if counts != (n_vertices, n_triangles):
            raise TofmapError(f"could not write: read back {counts[0]} vertices and {counts[1]} triangles of "
                              f"{n_vertices} and {n_triangles}; nothing was left under this name", path=path)
        return
    back = o3d.io.read_triangle_mesh(str(tmp))
    if len(back.triangles) != n_triangles or len(back.vertices) < n_referenced:
        raise TofmapError(f"could not write: read back {len(back.vertices)} vertices and {len(back.triangles)} "
                          f"triangles of {n_referenced} and {n_triangles}; nothing was left under this name", path=path)


def las_intensity(amplitude: np.ndarray | None, n: int) -> np.ndarray:
    """LAS intensities (uint16) of ``n`` points from their mean amplitude: the gray value
    in the sensor's own units, rounded and clipped to 0–65535 (not rescaled: the
    sensor's dynamic range is not in the recording); 0 where a point has none (NaN) and
    for every point without ``amplitude``."""
    if amplitude is None:
        return np.zeros(n, np.uint16)
    a = np.asarray(amplitude, dtype=np.float64)
    return np.clip(np.nan_to_num(np.rint(a), nan=0.0), 0, 65535).astype(np.uint16)


def write_las(path: str | Path, points: np.ndarray, intensity: np.ndarray | None = None,
              day: datetime.date | None = None) -> None:
    """Write (N, 3) points (world frame W, m) with their uint16 ``intensity`` (0
    without) as LAS 1.4, point format 6 (.las) or its LAZ compression (.laz, lazrs), by
    the extension, atomically, points in canonical order. Coordinates are integers
    times ``LAS_SCALE_M`` from an offset at the whole metres below the points; no
    coordinate reference system (a local frame: ``LAS_SYSTEM``); ``day`` the header's
    creation date (default 1970-01-01, so that the same points give the same bytes).
    The file is read back (count, integer coordinates, intensities) before it takes
    its name."""
    import laspy

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in LAS_FORMATS:
        raise TofmapError(f"cannot write LAS points as '{suffix}'; use one of {', '.join(LAS_FORMATS)}", path=path)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    intensity = np.zeros(len(points), np.uint16) if intensity is None else np.asarray(intensity, np.uint16)
    order = canonical_order(points, intensity[:, None].astype(np.float64))
    points, intensity = points[order], intensity[order]
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.offsets = np.floor(points.min(axis=0)) if len(points) else np.zeros(3)
    header.scales = np.full(3, LAS_SCALE_M)
    header.system_identifier = LAS_SYSTEM
    header.generating_software = "tofmap"
    header.creation_date = day or datetime.date(1970, 1, 1)
    header.global_encoding.wkt = True  # LAS 1.4 asks for it with point formats 6–10; no CRS record follows
    las = laspy.LasData(header)
    ints = np.rint((points - header.offsets) / LAS_SCALE_M).astype(np.int64)
    if len(ints) and (ints.max() > np.iinfo(np.int32).max):
        raise TofmapError(f"the map spans more than {np.iinfo(np.int32).max * LAS_SCALE_M / 1000:.0f} km: "
                          "LAS cannot hold it at 0.1 mm steps", path=path)
    las.X, las.Y, las.Z = (ints[:, k].astype(np.int32) for k in range(3))
    las.intensity = intensity
    las.return_number = np.ones(len(points), np.uint8)
    las.number_of_returns = np.ones(len(points), np.uint8)
    with atomic_path(path) as tmp:
        try:
            las.write(str(tmp), do_compress=suffix == ".laz")
        except OSError:
            raise
        except Exception as exc:  # laspy/lazrs raise their own errors; the user needs the file named
            raise TofmapError(f"could not write the points: {exc}", path=path) from exc
        back = laspy.read(str(tmp))
        if back.header.point_count != len(points) or not (
                np.array_equal(back.X, ints[:, 0]) and np.array_equal(back.Y, ints[:, 1])
                and np.array_equal(back.Z, ints[:, 2]) and np.array_equal(back.intensity, intensity)):
            raise TofmapError(f"could not write: read back {back.header.point_count} points of {len(points)} "
                              "or other values; nothing was left under this name", path=path)
