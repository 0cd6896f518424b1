"""Surface meshes (world frame W, metres): TSDF fusion of organised frames and
Poisson reconstruction of an oriented point cloud, both with open3d."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c

from tofmap.read.recording import CameraModel

#: Pico Flexx pinhole defaults (px) for recordings that give no intrinsics
PICO_FLEXX_INTRINSICS = (112 / np.tan(np.radians(31.0)), 85.5 / np.tan(np.radians(22.5)), 111.5, 85.0)


class TsdfMesher:
    """TSDF fusion of organised frames in an open3d ``VoxelBlockGrid`` (sparse blocks
    of 8³ voxels, CPU, grown as the map grows).

    Intrinsics in pixels for a ``width`` × ``height`` image, pixel centres at integer
    (u, v); lengths in metres. Each frame's Z channel is used as its depth image.
    (open3d 0.20's legacy ``ScalableTSDFVolume`` drops metre float depth: it allocates
    its blocks with depth divided by 1000, so it is not used.)
    """

    def __init__(self, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                 voxel_length: float = 0.02, sdf_trunc: float = 0.08, depth_max: float = 4.0, stride: int = 1):
        """``stride``: the frames come thinned to every stride-th row and column
        (``tofmap.frames.prepare.thinned``); intrinsics and size are the native ones."""
        fx, fy, cx, cy = fx / stride, fy / stride, cx / stride, cy / stride
        width, height = -(-int(width) // stride), -(-int(height) // stride)
        self.width, self.height = int(width), int(height)
        self.depth_max = float(depth_max)
        self.frames_without_depth = 0
        self.trunc_voxels = float(sdf_trunc) / float(voxel_length)
        self.intrinsic = o3c.Tensor(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), o3c.float64)
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32), attr_channels=(1, 1),
            voxel_size=float(voxel_length), block_resolution=8, block_count=2048, device=o3c.Device("CPU:0"))

    @classmethod
    def for_camera(cls, camera: CameraModel, **kwargs) -> "TsdfMesher":
        """A mesher with the recording's intrinsics, or the Pico Flexx defaults."""
        given = (camera.fx, camera.fy, camera.cx, camera.cy)
        fx, fy, cx, cy = PICO_FLEXX_INTRINSICS if any(v is None for v in given) else given
        return cls(fx, fy, cx, cy, camera.width, camera.height, **kwargs)

    def integrate(self, frame_xyz: np.ndarray, T_WC: np.ndarray) -> bool:
        """Fuse one organised frame: ``frame_xyz`` (H, W, 3) camera frame C (m, NaN
        invalid) seen from pose ``T_WC`` (4 × 4, world ← camera). A frame without depth
        within ``depth_max`` adds nothing: it is counted in ``frames_without_depth`` and
        False is returned."""
        xyz = np.asarray(frame_xyz)
        if xyz.shape != (self.height, self.width, 3):
            raise ValueError(f"frame is {xyz.shape}, the mesher expects ({self.height}, {self.width}, 3)")
        z = xyz[..., 2]
        valid = np.isfinite(z) & (z > 0) & (z <= self.depth_max)
        if not valid.any():  # open3d raises "No block is touched" on such a frame
            self.frames_without_depth += 1
            return False
        depth = np.where(valid, z, 0.0).astype(np.float32)
        image = o3d.t.geometry.Image(o3c.Tensor(depth))
        extrinsic = o3c.Tensor(np.linalg.inv(np.asarray(T_WC, dtype=np.float64)))  # camera ← world
        blocks = self.grid.compute_unique_block_coordinates(
            image, self.intrinsic, extrinsic, 1.0, self.depth_max, trunc_voxel_multiplier=self.trunc_voxels)
        self.grid.integrate(blocks, image, self.intrinsic, extrinsic, 1.0, self.depth_max,
                            trunc_voxel_multiplier=self.trunc_voxels)
        return True

    def mesh(self, min_observations: int = 1) -> o3d.geometry.TriangleMesh:
        """The zero level set of the voxels observed in at least ``min_observations``
        frames, as a triangle mesh with vertex normals (world frame, m); empty when
        nothing was reconstructed."""
        try:
            mesh = self.grid.extract_triangle_mesh(weight_threshold=min_observations - 0.5).to_legacy()
        except RuntimeError:  # open3d 0.20 raises instead of returning an empty mesh
            return o3d.geometry.TriangleMesh()
        mesh.compute_vertex_normals()
        return mesh

    def point_cloud(self, min_observations: int = 1) -> o3d.geometry.PointCloud:
        """The surface points (zero crossings of the fused TSDF, interpolated between
        voxels) of the voxels observed in at least ``min_observations`` frames, with
        normals (world frame, m); empty when nothing was reconstructed."""
        try:
            cloud = self.grid.extract_point_cloud(weight_threshold=min_observations - 0.5).to_legacy()
        except RuntimeError:  # open3d 0.20 raises on an empty grid
            return o3d.geometry.PointCloud()
        return cloud


def poisson_mesh(cloud: o3d.geometry.PointCloud, depth: int = 9, trim_quantile: float = 0.02,
                 normal_radius: float = 0.1) -> o3d.geometry.TriangleMesh:
    """Screened Poisson surface of ``cloud`` (octree ``depth``), without the vertices
    of the lowest ``trim_quantile`` of density (surface invented far from any point).
    A cloud without normals gets them estimated (``normal_radius`` m) and oriented
    consistently; orient them towards the sensor beforehand where that is known."""
    if not cloud.has_normals():
        cloud = o3d.geometry.PointCloud(cloud)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
        cloud.orient_normals_consistent_tangent_plane(15)
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=depth)
    density = np.asarray(density)
    if len(density) and trim_quantile > 0:
        mesh.remove_vertices_by_mask(density < np.quantile(density, trim_quantile))
    mesh.compute_vertex_normals()
    return mesh
