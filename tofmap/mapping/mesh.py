"""Surface meshes (world frame W, metres): TSDF fusion of organised frames (with the
frames' mean amplitude on its surface points) and Poisson reconstruction of an oriented
point cloud, both with open3d."""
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

    With ``amplitude`` the grid also fuses the frames' amplitude (gray value, sensor
    units) in its colour channels as (a·h, h, 0), h = 1 for a frame that has an
    amplitude image and 0 for one that has none: both are running means with the same
    weights, so their ratio is the mean amplitude over the frames that had one.
    """

    def __init__(self, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                 voxel_length: float = 0.02, sdf_trunc: float = 0.08, depth_max: float = 4.0, stride: int = 1,
                 amplitude: bool = False):
        """``stride``: the frames come thinned to every stride-th row and column
        (``tofmap.frames.prepare.thinned``); intrinsics and size are the native ones.
        ``amplitude``: fuse the frames' amplitude too (``surface``)."""
        fx, fy, cx, cy = fx / stride, fy / stride, cx / stride, cy / stride
        width, height = -(-int(width) // stride), -(-int(height) // stride)
        self.width, self.height = int(width), int(height)
        self.depth_max = float(depth_max)
        self.frames_without_depth = 0
        self.amplitude = bool(amplitude)
        self.frames_without_amplitude = 0   # with ``amplitude``: frames that came without one
        self.trunc_voxels = float(sdf_trunc) / float(voxel_length)
        self.intrinsic = o3c.Tensor(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), o3c.float64)
        names, channels = (("tsdf", "weight", "color"), (1, 1, 3)) if self.amplitude else (("tsdf", "weight"), (1, 1))
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=names, attr_dtypes=(o3c.float32,) * len(names), attr_channels=channels,
            voxel_size=float(voxel_length), block_resolution=8, block_count=2048, device=o3c.Device("CPU:0"))

    @classmethod
    def for_camera(cls, camera: CameraModel, **kwargs) -> "TsdfMesher":
        """A mesher with the recording's intrinsics, or the Pico Flexx defaults."""
        given = (camera.fx, camera.fy, camera.cx, camera.cy)
        fx, fy, cx, cy = PICO_FLEXX_INTRINSICS if any(v is None for v in given) else given
        return cls(fx, fy, cx, cy, camera.width, camera.height, **kwargs)

    def integrate(self, frame_xyz: np.ndarray, T_WC: np.ndarray, amplitude: np.ndarray | None = None) -> bool:
        """Fuse one organised frame: ``frame_xyz`` (H, W, 3) camera frame C (m, NaN
        invalid) seen from pose ``T_WC`` (4 × 4, world ← camera), with its ``amplitude``
        (H, W) where the mesher fuses amplitude (a frame without one is counted in
        ``frames_without_amplitude``). A frame without depth within ``depth_max`` adds
        nothing: it is counted in ``frames_without_depth`` and False is returned."""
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
        if not self.amplitude:
            self.grid.integrate(blocks, image, self.intrinsic, extrinsic, 1.0, self.depth_max,
                                trunc_voxel_multiplier=self.trunc_voxels)
            return True
        fused = np.zeros((self.height, self.width, 3), np.float32)   # (a·h, h, 0)
        if amplitude is None:
            self.frames_without_amplitude += 1
        else:
            amp = np.asarray(amplitude, dtype=np.float32)
            if amp.shape != (self.height, self.width):
                raise ValueError(f"amplitude is {amp.shape}, the mesher expects ({self.height}, {self.width})")
            has = valid & np.isfinite(amp)
            fused[..., 0] = np.where(has, amp, 0.0)
            fused[..., 1] = has
        self.grid.integrate(blocks, image, o3d.t.geometry.Image(o3c.Tensor(fused)), self.intrinsic, self.intrinsic,
                            extrinsic, 1.0, self.depth_max, trunc_voxel_multiplier=self.trunc_voxels)
        return True

    def mesh(self, min_observations: int = 1) -> o3d.geometry.TriangleMesh:
        """The zero level set of the voxels observed in at least ``min_observations``
        frames, as a triangle mesh with vertex normals (world frame, m); empty when
        nothing was reconstructed."""
        try:
            mesh = self.grid.extract_triangle_mesh(weight_threshold=min_observations - 0.5).to_legacy()
        except RuntimeError:  # open3d 0.20 raises instead of returning an empty mesh
            return o3d.geometry.TriangleMesh()
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.zeros((0, 3)))  # the fused amplitude is no colour
        mesh.compute_vertex_normals()
        return mesh

    def point_cloud(self, min_observations: int = 1) -> o3d.geometry.PointCloud:
        """The surface points (zero crossings of the fused TSDF, interpolated between
        voxels) of the voxels observed in at least ``min_observations`` frames, with
        normals (world frame, m); empty when nothing was reconstructed."""
        return self.surface(min_observations)[0]

    def surface(self, min_observations: int = 1) -> tuple[o3d.geometry.PointCloud, np.ndarray | None]:
        """``point_cloud`` and, where the mesher fuses amplitude, each surface point's
        mean amplitude (sensor units, interpolated like the point; NaN where no frame
        that saw it had an amplitude), else None."""
        try:
            fused = self.grid.extract_point_cloud(weight_threshold=min_observations - 0.5)
        except RuntimeError:  # open3d 0.20 raises on an empty grid
            return o3d.geometry.PointCloud(), (np.zeros(0) if self.amplitude else None)
        amplitude = None
        if self.amplitude:
            c = fused.point.colors.numpy().astype(np.float64)
            with np.errstate(invalid="ignore", divide="ignore"):
                amplitude = np.where(c[:, 1] > 0, c[:, 0] / c[:, 1], np.nan)
        cloud = fused.to_legacy()
        cloud.colors = o3d.utility.Vector3dVector(np.zeros((0, 3)))
        return cloud, amplitude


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
