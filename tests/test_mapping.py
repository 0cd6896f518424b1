"""The voxel map, TSDF / Poisson meshes and model export, on analytic scenes and a
simulated recording."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from tofmap.demo import camera_trajectory
from tofmap.errors import TofmapError
from tofmap.export import canonical_order, write_mesh, write_point_cloud
from tofmap.mapping import TsdfMesher, VoxelMap, poisson_mesh
from tofmap.read.recording import DEFAULT_T_BODY_CAMERA, CameraModel, open_recording
from tofmap.sim import simulate

W, H = 224, 171
FX, FY, CX, CY = 186.4, 206.4, 111.5, 85.0
ROOM_LO, ROOM_HI = np.array([-2.0, -1.8, 0.0]), np.array([2.2, 2.0, 2.5])


def camera_pose(position, yaw, pitch=0.0) -> np.ndarray:
    """T_WC of a camera on a body at ``position`` with yaw / pitch (rad)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch, 0.0]).as_matrix()
    T[:3, 3] = position
    return T @ np.array(DEFAULT_T_BODY_CAMERA)


def render(T_WC: np.ndarray, planes: list[tuple[np.ndarray, float]], depth_max: float = 4.0) -> np.ndarray:
    """Organised (H, W, 3) camera-frame XYZ of the nearest plane n·x = d hit by each pixel ray."""
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u)], axis=-1)
    R, t = T_WC[:3, :3], T_WC[:3, 3]
    lam = np.full((H, W), np.inf)
    for n, d in planes:
        denom = (rays @ R.T) @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            hit = (d - n @ t) / denom
        lam = np.where((hit > 1e-6) & (hit < lam), hit, lam)
    xyz = rays * lam[..., None]
    xyz[~(lam <= depth_max)] = np.nan
    return xyz.astype(np.float32)


def room_planes():
    eye = np.eye(3)
    return [(eye[i], ROOM_LO[i]) for i in range(3)] + [(eye[i], ROOM_HI[i]) for i in range(3)]


def room_distance(p: np.ndarray) -> np.ndarray:
    """Distance (m) from points inside the room to its nearest wall, floor or ceiling."""
    return np.minimum(np.abs(p - ROOM_LO), np.abs(p - ROOM_HI)).min(axis=1)


def to_world(xyz: np.ndarray, T_WC: np.ndarray) -> np.ndarray:
    p = xyz.reshape(-1, 3).astype(np.float64)
    return p @ T_WC[:3, :3].T + T_WC[:3, 3]


@pytest.fixture(scope="module")
def room_views():
    poses = [camera_pose([0.1, 0.2, 1.2], yaw, pitch) for yaw in np.radians(np.arange(0, 360, 45))
             for pitch in (0.0, 0.35)]
    return [(render(T, room_planes()), T) for T in poses]


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    out = simulate("workspace", tmp_path_factory.mktemp("sim") / "ws", seed=1, frames=20, still_s=2.0)
    rec = open_recording(out)
    traj, indices = camera_trajectory(rec)
    return rec, [(rec.frames[int(i)].xyz, T) for i, T in zip(indices, traj.matrices())]


# ---------------------------------------------------------------- voxel map
def test_voxel_map_points_lie_on_the_surface_and_are_voxel_means(room_views):
    vm = VoxelMap(0.02)
    world = [to_world(xyz, T) for xyz, T in room_views]
    for p in world:
        vm.integrate(p)                               # NaN rows (no return) are skipped
    pts = np.vstack(world)
    pts = pts[np.isfinite(pts).all(axis=1)]
    assert len(vm) > 10_000 and vm.counts().sum() == len(pts)
    assert room_distance(vm.points()).max() < vm.voxel_size
    # the hash table agrees with a brute-force grouping of all points by voxel
    idx, inverse = np.unique(np.floor(pts / 0.02).astype(np.int64), axis=0, return_inverse=True)
    inverse = inverse.ravel()
    means = np.stack([np.bincount(inverse, pts[:, j]) for j in range(3)], axis=1) / np.bincount(inverse)[:, None]
    assert len(vm) == len(idx)
    ours = vm.points()
    order = np.lexsort(np.floor(ours / 0.02).astype(np.int64).T[::-1])
    np.testing.assert_allclose(ours[order], means, atol=1e-12)
    assert len(vm.to_open3d().points) == len(vm)


def test_voxel_map_memory_is_flat_in_the_number_of_frames(room_views):
    frames = [to_world(xyz[::3, ::3], T) for xyz, T in room_views[:4]]

    def mapped(n):
        vm = VoxelMap(0.03)
        for k in range(n):
            vm.integrate(frames[k % len(frames)])
        return vm

    few, many = mapped(300), mapped(3000)
    assert len(few) == len(many) > 1000
    assert few.nbytes == many.nbytes
    assert many.counts().sum() == 10 * few.counts().sum()
    np.testing.assert_allclose(few.points(), many.points(), atol=1e-9)


def test_voxel_map_colours_are_averaged():
    vm = VoxelMap(0.1)
    p = np.array([[0.01, 0.01, 0.01], [0.02, 0.02, 0.02], [1.05, 0.0, 0.0]])
    vm.integrate(p, colors=np.array([[1.0, 0, 0], [0, 0, 1.0], [0, 1.0, 0]]))
    cloud = vm.to_open3d()
    got = {tuple(np.round(q, 3)): tuple(c) for q, c in zip(np.asarray(cloud.points), np.asarray(cloud.colors))}
    assert got[(0.015, 0.015, 0.015)] == (0.5, 0.0, 0.5) and got[(1.05, 0.0, 0.0)] == (0.0, 1.0, 0.0)
    with pytest.raises(ValueError):
        vm.integrate(p)


def test_denoise_counts_other_voxels_within_the_radius():
    vm = VoxelMap(0.01)
    vm.integrate(np.array([[0.0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [1, 1, 1]]))
    assert len(vm.denoise(min_count=1, knn_k=2, radius=0.1)) == 3
    assert len(vm.denoise(min_count=1, knn_k=3, radius=0.1)) == 0
    assert len(vm.denoise(min_count=2, knn_k=0)) == 0


def test_voxel_map_rejects_points_it_cannot_index():
    vm = VoxelMap(0.02)
    with pytest.raises(TofmapError, match="beyond"):
        vm.integrate(np.array([[1e5, 0.0, 0.0]]))
    vm.integrate(np.full((5, 3), np.nan))
    assert len(vm) == 0 and vm.points().shape == (0, 3)


def test_denoise_removes_isolated_points_and_keeps_the_surface(room_views):
    vm = VoxelMap(0.02)
    for xyz, T in room_views:
        for _ in range(2):                           # every surface voxel seen at least twice
            vm.integrate(to_world(xyz, T))
    rng = np.random.default_rng(3)
    stray = rng.uniform(ROOM_LO + 0.5, ROOM_HI - 0.5, (40, 3))  # ≥ 0.5 m from every surface
    vm.integrate(stray)
    surface = len(vm) - 40

    by_count = vm.denoise(min_count=2, knn_k=0)
    by_isolation = vm.denoise(min_count=1, knn_k=3, radius=0.1)
    for clean in (by_count, by_isolation):
        assert room_distance(clean.points()).max() < 0.02
        assert len(clean) >= 0.99 * surface
    assert len(by_count) == surface
    assert len(vm) == surface + 40                   # denoise returns a copy
    both = vm.denoise()
    assert room_distance(both.points()).max() < 0.02 and len(both) >= 0.99 * surface
    both.integrate(stray)                            # the copy is a working map
    assert len(both) == len(vm.denoise()) + 40


# ---------------------------------------------------------------- meshes
def test_tsdf_mesh_of_a_plane_lies_on_the_plane():
    n = np.array([1.0, 0.0, 0.0])                     # the wall x = 2 m
    mesher = TsdfMesher(FX, FY, CX, CY, W, H, voxel_length=0.02, sdf_trunc=0.08)
    for k, (dy, yaw) in enumerate([(0.0, 0.0), (0.3, 0.15), (-0.3, -0.15), (0.0, 0.3)]):
        mesher.integrate(render(camera_pose([0.0, dy, 1.0 + 0.05 * k], yaw), [(n, 2.0)]), camera_pose(
            [0.0, dy, 1.0 + 0.05 * k], yaw))
    mesh = mesher.mesh()
    v = np.asarray(mesh.vertices)
    assert len(mesh.triangles) > 1000 and mesh.has_vertex_normals()
    err = np.abs(v @ n - 2.0)
    assert np.median(err) < 0.005 and err.max() < 0.02
    # normals face the camera (−x)
    assert np.median(np.asarray(mesh.vertex_normals)[:, 0]) < -0.9


def test_tsdf_mesh_of_the_simulated_workspace_lies_on_the_scene(workspace):
    rec, views = workspace
    mesher = TsdfMesher.for_camera(rec.camera)
    for xyz, T in views:
        mesher.integrate(xyz, T)
    mesh = mesher.mesh()
    assert len(mesh.triangles) > 10_000
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(rec.path / "scene.ply"))))
    d = scene.compute_distance(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32))).numpy()
    assert np.median(d) < 0.015 and np.percentile(d, 90) < 0.03

    vm = VoxelMap(0.02)
    for xyz, T in views:
        vm.integrate(to_world(xyz, T))
    d = scene.compute_distance(o3d.core.Tensor(vm.points().astype(np.float32))).numpy()
    assert np.median(d) < 0.015                      # the simulated points' own median is 8 mm


def test_tsdf_mesher_defaults_and_shape_check():
    mesher = TsdfMesher.for_camera(CameraModel())  # no intrinsics: Pico Flexx defaults
    assert mesher.intrinsic.numpy()[0, 0] == pytest.approx(112 / np.tan(np.radians(31)))
    assert len(mesher.mesh().triangles) == 0
    with pytest.raises(ValueError):
        mesher.integrate(np.zeros((10, 10, 3), np.float32), np.eye(4))


def test_tsdf_skips_and_counts_frames_without_depth():
    """A frame that sees nothing (all NaN, or everything beyond depth_max) adds nothing and
    is counted; open3d itself raises on such a frame."""
    n = np.array([1.0, 0.0, 0.0])
    mesher = TsdfMesher(FX, FY, CX, CY, W, H, voxel_length=0.02, sdf_trunc=0.08, depth_max=4.0)
    empty = np.full((H, W, 3), np.nan)
    far = render(camera_pose([0.0, 0.0, 1.0], 0.0), [(n, 6.0)])       # a wall 6 m away
    assert not mesher.integrate(empty, np.eye(4)) and not mesher.integrate(far, camera_pose([0.0, 0.0, 1.0], 0.0))
    assert mesher.frames_without_depth == 2 and len(mesher.mesh().vertices) == 0
    assert mesher.integrate(render(camera_pose([0.0, 0.0, 1.0], 0.0), [(n, 2.0)]), camera_pose([0.0, 0.0, 1.0], 0.0))
    assert mesher.frames_without_depth == 2 and len(mesher.mesh().vertices) > 1000


def test_poisson_mesh_of_a_sphere():
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=0.5, resolution=60)
    cloud = sphere.sample_points_uniformly(20_000, use_triangle_normal=True)
    mesh = poisson_mesh(cloud, depth=7)
    r = np.linalg.norm(np.asarray(mesh.vertices), axis=1)
    assert len(mesh.triangles) > 1000 and np.abs(r - 0.5).max() < 0.02
    cloud.normals = o3d.utility.Vector3dVector()   # normals estimated and oriented when missing
    r = np.linalg.norm(np.asarray(poisson_mesh(cloud, depth=7).vertices), axis=1)
    assert np.median(np.abs(r - 0.5)) < 0.01


# ---------------------------------------------------------------- export
@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_point_cloud_export_round_trips(tmp_path, room_views, suffix):
    vm = VoxelMap(0.05)
    for xyz, T in room_views:
        vm.integrate(to_world(xyz, T))
    path = tmp_path / f"map{suffix}"
    write_point_cloud(path, vm.to_open3d())
    back = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    points = vm.points()
    np.testing.assert_allclose(back, points[canonical_order(points)], atol=1e-9)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]
    # the same points in another order give the same bytes
    shuffled = vm.to_open3d().select_by_index(np.random.default_rng(1).permutation(len(points)).tolist())
    again = tmp_path / "again" / path.name
    write_point_cloud(again, shuffled)
    assert again.read_bytes() == path.read_bytes()


@pytest.fixture(scope="module")
def plane_mesh():
    mesher = TsdfMesher(FX, FY, CX, CY, W, H, voxel_length=0.04, sdf_trunc=0.12)
    T = camera_pose([0.0, 0.0, 1.0], 0.0)
    mesher.integrate(render(T, [(np.array([1.0, 0, 0]), 2.0)]), T)
    return mesher.mesh()


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_mesh_export_round_trips(tmp_path, plane_mesh, suffix):
    path = tmp_path / f"model{suffix}"
    write_mesh(path, plane_mesh)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]
    n_faces = len(plane_mesh.triangles)
    lo, hi = plane_mesh.get_min_bound(), plane_mesh.get_max_bound()
    if suffix == ".glb":  # glTF's +Y up: (x, z, −y) of the world (tests/test_export_formats.py)
        lo, hi = np.array([lo[0], lo[2], -hi[1]]), np.array([hi[0], hi[2], -lo[1]])
    tm = trimesh.load(path, force="mesh")
    assert len(tm.faces) == n_faces
    np.testing.assert_allclose(tm.bounds, [lo, hi], atol=1e-5)
    back = o3d.io.read_triangle_mesh(str(path))
    assert len(back.triangles) == n_faces
    np.testing.assert_allclose(back.get_min_bound(), lo, atol=1e-5)


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_mesh_export_is_canonical(tmp_path, plane_mesh, suffix):
    """The same mesh with its vertices and triangles in another order: the same bytes,
    every triangle's winding kept."""
    rng = np.random.default_rng(2)
    perm = rng.permutation(len(plane_mesh.vertices))
    rank = np.empty_like(perm)
    rank[perm] = np.arange(len(perm))
    tri = rank[np.asarray(plane_mesh.triangles)][rng.permutation(len(plane_mesh.triangles))]
    tri = np.roll(tri, 1, axis=1)  # each triangle from its next vertex: the same winding
    other = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(plane_mesh.vertices)[perm]),
                                      o3d.utility.Vector3iVector(tri))
    other.vertex_normals = o3d.utility.Vector3dVector(np.asarray(plane_mesh.vertex_normals)[perm])
    write_mesh(tmp_path / f"a{suffix}", plane_mesh)
    write_mesh(tmp_path / f"b{suffix}", other)
    assert (tmp_path / f"a{suffix}").read_bytes() == (tmp_path / f"b{suffix}").read_bytes()
    back = o3d.io.read_triangle_mesh(str(tmp_path / f"a{suffix}"))
    back.compute_triangle_normals()
    plane_mesh.compute_triangle_normals()
    assert np.allclose(np.asarray(back.triangle_normals).mean(axis=0),
                       np.asarray(plane_mesh.triangle_normals).mean(axis=0), atol=1e-6)


def test_write_mesh_refuses_empty_meshes_and_unknown_formats(tmp_path, plane_mesh):
    with pytest.raises(TofmapError, match="empty"):
        write_mesh(tmp_path / "empty.ply", o3d.geometry.TriangleMesh())
    with pytest.raises(TofmapError, match="'.stl'"):
        write_mesh(tmp_path / "model.stl", plane_mesh)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- fused point map
def plane_rms(p: np.ndarray) -> float:
    """RMS distance (m) of points from their least-squares plane."""
    c = p - p.mean(axis=0)
    return float(np.sqrt(np.mean((c @ np.linalg.svd(c, full_matrices=False)[2][2]) ** 2)))


def test_tsdf_map_fuses_range_noise_that_a_voxel_map_keeps():
    """A wall 3 m away seen 30 times with 1.5 cm range noise (a Pico Flexx at 3 m): the
    voxel means keep the noise's spread across voxels, the TSDF's surface averages it."""
    n, d = np.array([1.0, 0.0, 0.0]), 3.0
    rng = np.random.default_rng(0)
    vm = VoxelMap(0.02)
    tsdf = TsdfMesher(FX, FY, CX, CY, W, H, voxel_length=0.03, sdf_trunc=0.09)
    for k in range(30):
        T = camera_pose([0.0, 0.02 * (k % 5), 1.2 + 0.01 * (k % 3)], 0.05 * np.sin(k))
        xyz = render(T, [(n, d)])
        r = np.linalg.norm(xyz, axis=-1, keepdims=True)
        xyz = (xyz * (1 + rng.normal(0, 0.015, r.shape) / r)).astype(np.float32)  # noise along the ray
        vm.integrate(to_world(xyz, T))
        tsdf.integrate(xyz, T)
    inner = lambda p: p[(np.abs(p[:, 1]) < 0.8) & (np.abs(p[:, 2] - 1.2) < 0.6) & (np.abs(p[:, 0] - d) < 0.1)]
    raw, fused = plane_rms(inner(vm.points())), plane_rms(inner(np.asarray(tsdf.point_cloud().points)))
    assert raw > 0.015                     # measured 2.2 cm: the slab of voxels the noise fills
    assert fused < 0.2 * raw and fused < 0.004  # measured 0.18 cm


def test_tsdf_map_of_the_simulated_workspace_is_closer_to_the_scene(workspace):
    rec, views = workspace
    tsdf, vm = TsdfMesher.for_camera(rec.camera, voxel_length=0.03, sdf_trunc=0.09), VoxelMap(0.02)
    for xyz, T in views:
        tsdf.integrate(xyz, T)
        vm.integrate(to_world(xyz, T))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(rec.path / "scene.ply"))))
    dist = lambda p: scene.compute_distance(o3d.core.Tensor(np.asarray(p, np.float32))).numpy()
    d_tsdf, d_vox = dist(tsdf.point_cloud().points), dist(vm.points())
    # measured 90th percentiles 0.9 cm (TSDF) and 2.9 cm (voxel means) from the scene's surface
    assert np.percentile(d_tsdf, 90) < 0.5 * np.percentile(d_vox, 90) and np.percentile(d_tsdf, 90) < 0.015


def test_tsdf_takes_frames_thinned_by_a_pixel_stride():
    from tofmap.frames.prepare import pixel_stride

    assert pixel_stride((171, 224), 224 * 171) == 1 and pixel_stride((480, 640), 224 * 171) == 3
    # native intrinsics of an image three times as large; stride 3 gives this module's camera
    mesher = TsdfMesher(3 * FX, 3 * FY, 3 * CX, 3 * CY, 3 * W, 3 * H, voxel_length=0.03, sdf_trunc=0.09, stride=3)
    assert (mesher.width, mesher.height) == (W, H)
    np.testing.assert_allclose(mesher.intrinsic.numpy()[:2, :3], [[FX, 0, CX], [0, FY, CY]])
    T = camera_pose([0.0, 0.0, 1.2], 0.0)
    mesher.integrate(render(T, [(np.array([1.0, 0.0, 0.0]), 2.0)]), T)
    p = np.asarray(mesher.point_cloud().points)
    assert len(p) > 1000 and np.abs(p[:, 0] - 2.0).max() < 0.01
