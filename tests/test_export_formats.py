"""Outputs other tools open the right way up: mesh.glb in glTF's +Y-up frame,
trajectory.kitti beside trajectory.tum, the map as LAS/LAZ with the frames' mean
amplitude as intensity (tofmap.export, tofmap.trajectory, tofmap.mapping, write_run)."""
from __future__ import annotations

import json
import struct

import laspy
import numpy as np
import open3d as o3d
import pytest
import trimesh

from demo_runs import demo_run
from tofmap.errors import TofmapError
from tofmap.export import GLTF_FROM_WORLD, LAS_SCALE_M, glb_counts, las_intensity, write_las, write_mesh
from tofmap.mapping.mesh import TsdfMesher
from tofmap.mapping.voxel_map import VoxelMap
from tofmap.trajectory import Trajectory, read_tum, write_kitti

H, W = 40, 50
FX = FY = 40.0


def _plane_frame(depth: float = 1.0) -> np.ndarray:
    """(H, W, 3) camera-frame points of a fronto-parallel plane ``depth`` m ahead."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    z = np.full((H, W), depth, np.float32)
    return np.stack([(u - (W - 1) / 2) / FX * z, (v - (H - 1) / 2) / FY * z, z], axis=-1)


@pytest.fixture(scope="module")
def demo4():
    return demo_run(4)


# ------------------------------------------------------------------ mesh.glb: +Y up
def test_glb_is_the_world_mesh_rotated_to_y_up(demo4):
    world = trimesh.load(demo4 / "mesh.ply", process=False)
    gltf = trimesh.load(demo4 / "mesh.glb", force="mesh", process=False)
    assert np.linalg.det(GLTF_FROM_WORLD) == pytest.approx(1.0)              # a rotation, not a mirror
    np.testing.assert_allclose(gltf.vertices, world.vertices @ GLTF_FROM_WORLD.T, atol=1e-6)
    np.testing.assert_array_equal(gltf.faces, world.faces)                   # winding kept
    # the floor (lowest horizontal faces, world z) lies at the glTF's lowest y with its normal along +Y
    up = gltf.face_normals[:, 1]
    floor = (up > 0.95) & (gltf.triangles_center[:, 1] < gltf.bounds[0, 1] + 0.1)
    assert gltf.area_faces[floor].sum() > 0.5, "a floor facing +Y"
    assert gltf.area_faces[(up < -0.95) & (gltf.triangles_center[:, 1] < gltf.bounds[0, 1] + 0.1)].sum() < 0.05
    # glTF's vertical span is the world's z span, its depth the world's −y
    np.testing.assert_allclose(gltf.bounds[:, 1], world.bounds[:, 2], atol=1e-6)
    np.testing.assert_allclose(gltf.bounds[::-1, 2], -world.bounds[:, 1], atol=1e-6)


def test_glb_has_no_node_transform_and_counts_read_back(demo4):
    with open(demo4 / "mesh.glb", "rb") as fh:
        fh.seek(12)
        size = struct.unpack("<I", fh.read(4))[0]
        fh.read(4)
        doc = json.loads(fh.read(size))
    assert all(not ({"matrix", "rotation", "scale", "translation"} & set(n)) for n in doc["nodes"])
    ply = o3d.io.read_triangle_mesh(str(demo4 / "mesh.ply"))
    assert glb_counts(demo4 / "mesh.glb") == (len(ply.vertices), len(ply.triangles))


def test_glb_of_a_box_keeps_the_top_up(tmp_path):
    box = o3d.geometry.TriangleMesh.create_box(2.0, 1.0, 0.5)    # world: 2 m along x, 1 m along y, 0.5 m high
    box.compute_vertex_normals()
    write_mesh(tmp_path / "box.glb", box)
    back = trimesh.load(tmp_path / "box.glb", force="mesh", process=False)
    np.testing.assert_allclose(back.extents, [2.0, 0.5, 1.0], atol=1e-9)  # glTF y: the height
    top = back.triangles_center[:, 1] > 0.49
    np.testing.assert_allclose(back.face_normals[top], np.tile([0, 1, 0], (top.sum(), 1)), atol=1e-9)
    assert back.is_winding_consistent and back.volume > 0                   # outward normals: not mirrored


# ------------------------------------------------------------------ trajectory.kitti
def test_kitti_file_holds_the_tum_poses_in_order(demo4):
    tum = read_tum(demo4 / "trajectory.tum")
    kitti = np.loadtxt(demo4 / "trajectory.kitti").reshape(-1, 3, 4)
    assert len(kitti) == len(tum)
    m = tum.matrices()[:, :3, :]
    np.testing.assert_allclose(kitti[:, :, 3], m[:, :, 3], atol=2e-6)        # TUM keeps 6 decimals
    np.testing.assert_allclose(kitti[:, :, :3], m[:, :, :3], atol=1e-6)
    assert "trajectory.kitti" in json.loads((demo4 / "summary.json").read_text())["files"]


def test_write_kitti_is_row_major_world_from_camera(tmp_path):
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_euler("ZYX", [[0.3, -0.1, 0.2], [-2.0, 0.4, 0.0]])
    traj = Trajectory(np.array([1.0, 2.0]), np.array([[1.0, -2.0, 3.0], [0.5, 0.25, -4.0]]), rot)
    write_kitti(tmp_path / "t.kitti", traj)
    lines = (tmp_path / "t.kitti").read_text().splitlines()
    rows = np.array([[float(v) for v in line.split()] for line in lines])
    assert rows.shape == (2, 12) and "-0.000" not in lines[0]
    np.testing.assert_allclose(rows.reshape(2, 3, 4), traj.matrices()[:, :3, :], atol=1e-9)


# ------------------------------------------------------------------ map.laz / map.las
def test_map_laz_is_map_ply_in_local_metres(demo4):
    las = laspy.read(demo4 / "map.laz")
    ply = np.asarray(o3d.io.read_point_cloud(str(demo4 / "map.ply")).points)
    pts = np.column_stack([las.x, las.y, las.z])
    assert las.header.version == "1.4" and las.header.point_format.id == 6
    assert las.header.parse_crs() is None and list(las.header.scales) == [LAS_SCALE_M] * 3
    assert len(pts) == len(ply)
    np.testing.assert_allclose(las.header.mins, ply.min(axis=0), atol=LAS_SCALE_M)
    np.testing.assert_allclose(las.header.maxs, ply.max(axis=0), atol=LAS_SCALE_M)
    grid = np.rint((ply - las.header.offsets) / LAS_SCALE_M).astype(np.int64)   # 0.1 mm steps
    ints = np.column_stack([las.X, las.Y, las.Z]).astype(np.int64)
    np.testing.assert_array_equal(ints[np.lexsort(ints.T)], grid[np.lexsort(grid.T)])
    np.testing.assert_allclose(np.sort(pts, axis=0), np.sort(ply, axis=0), atol=LAS_SCALE_M / 2 + 1e-9)
    # data/demo has no amplitude: intensity 0, and the run says so
    summary = json.loads((demo4 / "summary.json").read_text())
    assert not las.intensity.any() and "map.laz" in summary["files"]
    assert any("map.laz: intensity 0" in n for n in summary["notes"])


def test_write_las_is_checked_canonical_and_refuses_other_suffixes(tmp_path):
    rng = np.random.default_rng(4)
    p = rng.uniform(-3, 5, (500, 3))
    inten = las_intensity(np.r_[rng.uniform(0, 70000, 499), np.nan], 500)
    assert inten[-1] == 0 and inten.max() == 65535 and inten.dtype == np.uint16
    write_las(tmp_path / "a.las", p, inten)
    order = rng.permutation(500)
    write_las(tmp_path / "b.las", p[order], inten[order])
    assert (tmp_path / "a.las").read_bytes() == (tmp_path / "b.las").read_bytes()
    back = laspy.read(tmp_path / "a.las")
    np.testing.assert_array_equal(np.sort(back.intensity), np.sort(inten))
    assert back.header.creation_date.year == 1970 and back.header.system_identifier.startswith("tofmap")
    with pytest.raises(TofmapError, match="cannot write LAS points as '.xyz'"):
        write_las(tmp_path / "a.xyz", p)
    assert sorted(f.name for f in tmp_path.iterdir()) == ["a.las", "b.las"]


# ------------------------------------------------------------------ amplitude carried into the map
def test_voxel_map_mean_amplitude_over_points_that_had_one():
    vm = VoxelMap(1.0)
    vm.integrate(np.array([[0.5, 0.5, 0.5], [0.6, 0.5, 0.5], [3.5, 0.5, 0.5]]), amplitude=np.array([100, 300, 7]))
    vm.integrate(np.array([[0.4, 0.5, 0.5], [5.5, 0.5, 0.5]]))                 # no amplitude: not counted
    vm.integrate(np.array([[0.5, 0.4, 0.5]]), amplitude=np.array([np.nan]))
    by_x = dict(zip(np.floor(vm.points()[:, 0]).astype(int), vm.amplitudes()))
    assert by_x[0] == pytest.approx(200.0) and by_x[3] == pytest.approx(7.0) and np.isnan(by_x[5])
    dense = vm.denoise(min_count=2, knn_k=0)
    np.testing.assert_allclose(dense.amplitudes(), [200.0])


def test_tsdf_surface_amplitude_is_the_mean_of_frames_with_one():
    mesher = TsdfMesher(FX, FY, (W - 1) / 2, (H - 1) / 2, W, H, voxel_length=0.02, sdf_trunc=0.06, amplitude=True)
    amp = np.where(np.arange(W)[None, :] < W // 2, 100.0, 500.0) * np.ones((H, 1))
    for a in (amp, 3 * amp, None):                                           # mean of 1× and 3×: 2×
        assert mesher.integrate(_plane_frame(), np.eye(4), a)
    cloud, surface_amp = mesher.surface()
    x = np.asarray(cloud.points)[:, 0]
    assert mesher.frames_without_amplitude == 1 and not cloud.has_colors()
    np.testing.assert_allclose(surface_amp[x < -0.05], 200.0, rtol=1e-5)
    np.testing.assert_allclose(surface_amp[x > 0.05], 1000.0, rtol=1e-5)
    assert not mesher.mesh().has_vertex_colors()


@pytest.fixture(scope="module")
def amplitude_run(tmp_path_factory):
    """A short simulated recording with amplitude images, registered by method 3 into a
    run folder with map.las (TSDF map) and one with a voxel map (map.laz)."""
    from tofmap.read.recording import open_recording
    from tofmap.registration.methods import RegistrationConfig
    from tofmap.mapping.build import MapConfig
    from tofmap.registration.pipeline import register_recording
    from tofmap.run_files import write_run
    from tofmap.sim import simulate

    root = tmp_path_factory.mktemp("amp")
    rec_path = simulate("workspace", root / "ws", seed=5, frames=6, still_s=0.0)
    outs = {}
    for name, map_cfg in (("tsdf", MapConfig(las="las", mesh="none")), ("voxel", MapConfig(map="voxel", mesh="none"))):
        rec = open_recording(rec_path)
        cfg = RegistrationConfig(method=3)
        write_run(root / name, register_recording(rec, cfg, map_cfg, progress=False), rec, cfg, map_cfg, 0.0)
        outs[name] = root / name
    rec = open_recording(rec_path)
    amps = np.concatenate([f.amplitude[f.valid] for f in (rec.frames[k] for k in range(len(rec.frames)))])
    return outs, amps, rec_path


def test_map_las_intensity_is_the_frames_amplitude(amplitude_run):
    outs, amps, _ = amplitude_run
    lo, hi = np.percentile(amps, [0.1, 99.9])
    for name, file in (("tsdf", "map.las"), ("voxel", "map.laz")):
        las = laspy.read(outs[name] / file)
        summary = json.loads((outs[name] / "summary.json").read_text())
        assert file in summary["files"] and not any("intensity 0" in n for n in summary["notes"])
        assert len(las.points) == summary["map_points"] > 1000
        inten = las.intensity.astype(float)
        assert (inten > 0).mean() > 0.99, name
        assert lo - 1 <= np.median(inten) <= hi + 1 and inten.max() <= hi * 1.05 + 1, name


@pytest.mark.slow
def test_register_las_option_chooses_the_file(amplitude_run, tmp_path, capsys):
    from tofmap.cli import main

    rec_path = amplitude_run[2]
    for choice, expected in (("las", {"map.las"}), ("none", set())):
        out = tmp_path / choice
        try:
            main(["register", str(rec_path), "-o", str(out), "--method", "3", "--mesh", "none", "--las", choice])
        except SystemExit as exc:
            assert exc.code == 0, capsys.readouterr().err
        assert {p.name for p in out.glob("map.la*")} == expected
        assert json.loads((out / "summary.json").read_text())["map_config"]["las"] == choice
    with pytest.raises(SystemExit) as exc:
        main(["register", str(rec_path), "-o", str(tmp_path / "bad"), "--las", "xyz"])
    assert exc.value.code == 2 and "'xyz' is not one of 'laz', 'las', 'none'" in capsys.readouterr().err


def test_a_mesh_with_unused_vertices_writes_in_every_format(tmp_path):
    """A Poisson mesh cropped by density keeps vertices no triangle uses; OBJ drops them,
    which the read-back check must not take for a truncated file."""
    box = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0)
    unused = np.vstack([np.asarray(box.vertices), [[5.0, 5.0, 5.0], [6.0, 6.0, 6.0]]])
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(unused), box.triangles)
    for name in ("m.ply", "m.obj", "m.glb"):
        write_mesh(tmp_path / name, mesh)
    back = o3d.io.read_triangle_mesh(str(tmp_path / "m.obj"))
    assert len(back.triangles) == 12 and len(back.vertices) >= 8
