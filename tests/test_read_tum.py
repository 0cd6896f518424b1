"""TUM RGB-D layout: depth back-projection, resampling, accelerometer, real fr1_xyz data."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from tofmap.errors import TofmapError
from tofmap.read.tum_rgbd import (FR1_DISTORTION, FR1_INTRINSICS, TumDepthFrames, read_tum_accelerometer,
                                  read_tum_groundtruth)
from shared_data import SHARED

FR1 = SHARED / "tum_fr1_xyz_a"
needs_fr1 = pytest.mark.skipif(not (FR1 / "depth.txt").exists(),
                               reason="../shared/data/tum_fr1_xyz_a not present (set TOFMAP_SHARED_DATA)")
INTR = {"fx": 50.0, "fy": 52.0, "cx": 31.5, "cy": 22.0}


def write_depth(folder: Path, images, times=None):
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    times = np.arange(len(images)) * 0.1 + 100.0 if times is None else times
    lines = ["# depth maps", "# timestamp filename"]
    for t, img in zip(times, images):
        name = f"depth/{t:.6f}.png"
        assert o3d.io.write_image(str(folder / name), o3d.geometry.Image(np.ascontiguousarray(img)))
        lines.append(f"{t:.6f} {name}")
    (folder / "depth.txt").write_text("\n".join(lines) + "\n")


def test_constant_plane_back_projects_to_z_2m(tmp_path):
    depth = np.full((48, 64), 10000, np.uint16)  # 2 m at 5000 units/m
    depth[5, 6] = 0
    write_depth(tmp_path, [depth, depth])
    src = TumDepthFrames(tmp_path, INTR)
    f = src[1]
    assert len(src) == 2 and f.shape == (48, 64) and f.xyz.dtype == np.float32 and f.t == pytest.approx(100.1)
    assert np.isnan(f.xyz[5, 6]).all() and f.valid.sum() == 48 * 64 - 1
    np.testing.assert_allclose(f.xyz[f.valid][:, 2], 2.0)
    np.testing.assert_allclose(f.xyz[0, 0], [-31.5 / 50 * 2, -22 / 52 * 2, 2], rtol=1e-6)
    np.testing.assert_allclose(f.xyz[47, 63], [(63 - 31.5) / 50 * 2, (47 - 22) / 52 * 2, 2], rtol=1e-6)


def test_default_intrinsics_are_fr1_pinhole(tmp_path):
    write_depth(tmp_path, [np.full((480, 640), 5000, np.uint16)])
    src = TumDepthFrames(tmp_path)
    assert src.intrinsics()["fx"] == 517.3 and src.intrinsics()["distortion"] is None
    np.testing.assert_allclose(src[0].xyz[0, 0], [-318.6 / 517.3, -255.3 / 516.5, 1.0], rtol=1e-6)
    only_scale = TumDepthFrames(tmp_path, {"depth_scale": 1000.0})  # the fr1 pinhole with another scale
    assert only_scale.intrinsics()["cx"] == 318.6 and only_scale[0].xyz[0, 0, 2] == pytest.approx(5.0)


def test_distortion_rays_reproject_to_their_pixels(tmp_path):
    # the fr1 model over a 64×48 image with the fr1 field of view
    intr = {"fx": 51.73, "fy": 51.65, "cx": 31.86, "cy": 25.53, "distortion": FR1_DISTORTION}
    write_depth(tmp_path, [np.full((48, 64), 7500, np.uint16)])
    xyz = TumDepthFrames(tmp_path, intr)[0].xyz.astype(np.float64)
    x, y = xyz[..., 0] / xyz[..., 2], xyz[..., 1] / xyz[..., 2]
    k1, k2, p1, p2, k3 = FR1_DISTORTION
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    u = intr["fx"] * (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)) + intr["cx"]
    v = intr["fy"] * (y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y) + intr["cy"]
    uu, vv = np.meshgrid(np.arange(64), np.arange(48))
    np.testing.assert_allclose(u, uu, atol=1e-4)
    np.testing.assert_allclose(v, vv, atol=1e-4)
    np.testing.assert_allclose(xyz[..., 2], 1.5)
    assert abs(x[0, 0]) < 31.86 / 51.73  # barrel: the corner ray is pulled in
    with pytest.raises(TofmapError, match="cannot be inverted"):
        TumDepthFrames(tmp_path, {**intr, "distortion": [-5, 0, 0, 0, 0]})[0]


def test_resize_to_pico_flexx_resolution(tmp_path):
    cols = np.tile(np.arange(640, dtype=np.uint16) + 5000, (480, 1))  # depth encodes the column
    write_depth(tmp_path, [cols])
    src = TumDepthFrames(tmp_path, resize_to=(224, 171))
    f = src[0]
    assert f.shape == (171, 224)
    intr = src.intrinsics()
    assert intr["fx"] == pytest.approx(517.3 * 224 / 640) and intr["fy"] == pytest.approx(516.5 * 171 / 480)
    assert intr["cx"] == pytest.approx((318.6 + 0.5) * 224 / 640 - 0.5)
    src_col = np.round(f.xyz[0, :, 2] * 5000).astype(int) - 5000  # nearest source column of each output column
    np.testing.assert_array_equal(src_col, np.floor((np.arange(224) + 0.5) * 640 / 224).astype(int))
    # an output pixel's ray passes through the source pixel centre it was sampled from (within half a pixel)
    u_src = f.xyz[0, :, 0] / f.xyz[0, :, 2] * 517.3 + 318.6
    assert np.abs(u_src - src_col).max() <= 0.5 + 1e-3


def test_stride_keeps_every_kth_image(tmp_path):
    write_depth(tmp_path, [np.full((4, 5), 1000 * (k + 1), np.uint16) for k in range(5)])
    src = TumDepthFrames(tmp_path, INTR, stride=2)
    assert len(src) == 3 and src[2].xyz[0, 0, 2] == pytest.approx(1.0) and src[1].t == pytest.approx(100.2)
    with pytest.raises(TofmapError, match="stride must be a positive integer"):
        TumDepthFrames(tmp_path, INTR, stride=0)


def test_bad_depth_images_name_the_frame(tmp_path):
    write_depth(tmp_path, [np.full((4, 5), 1000, np.uint16), np.full((4, 5), 10, np.uint8),
                           np.full((6, 5), 1000, np.uint16), np.full((4, 5), 1000, np.uint16)])
    (tmp_path / "depth" / "100.300000.png").unlink()
    src = TumDepthFrames(tmp_path, INTR)
    src[0]
    for i, match in [(1, "is uint8, expected uint16"), (2, "expected 5×4 like the first frame"), (3, "not found")]:
        with pytest.raises(TofmapError, match=match) as e:
            src[i]
        assert e.value.frame == i


@pytest.mark.parametrize("intr, match", [
    ({"fx": 500, "fy": 500, "cx": 3}, "lack cy"),
    ({"fx": -1, "fy": 500, "cx": 3, "cy": 4}, "fx = -1.0 must be finite and positive"),
    ({"fx": 1, "fy": 1, "cx": 3, "cy": 4, "distortion": [1, 2]}, "4 or 5 finite numbers"),
])
def test_bad_intrinsics(tmp_path, intr, match):
    write_depth(tmp_path, [np.full((4, 5), 1000, np.uint16)])
    with pytest.raises(TofmapError, match=match):
        TumDepthFrames(tmp_path, intr)


def test_accelerometer_findings(tmp_path):
    path = tmp_path / "accelerometer.txt"
    rows = [f"{100 + 0.01 * k:.6f} 0.1 -9.8 0.2" for k in range(20)]
    rows[5] = rows[4]                              # duplicate
    rows[15:] = [f"{101 + 0.01 * k:.6f} 0 -9.8 0" for k in range(5)]  # gap before file line 18
    path.write_text("# accelerometer data\n# timestamp ax ay az\n" + "\n".join(rows) + "\n")
    nav = read_tum_accelerometer(path)
    assert list(nav.table.columns) == ["t", "ax", "ay", "az"] and nav.units["ay"] == "m/s2"
    # Kinect axes (x left, y up, z forward) turned into the camera's (x right, y down, z forward)
    assert nav.table["ay"].iloc[0] == 9.8 and nav.table["ax"].iloc[0] == -0.1 and nav.table["az"].iloc[0] == 0.2
    assert nav.lines[0] == 3 and nav.axes == "camera"
    assert nav.report.count("navdata", "duplicate timestamps") == 1
    assert 18 in nav.report.findings[("navdata", "gaps")].positions
    path.write_text("1.0 0 0 9.8\n1.1 0 x 9.8\n1.2 0 0\n1.3 0 0 9.8\n")
    with pytest.raises(TofmapError, match="'x' is not a number") as e:
        read_tum_accelerometer(path)
    assert e.value.line == 2 and e.value.field == "ay"
    nav = read_tum_accelerometer(path, lenient=True)
    assert len(nav.table) == 2 and nav.report.count("navdata", "malformed lines skipped") == 2


def world_points(src, gt, i):
    f = src[i]
    T = gt.interpolate([f.t]).matrices()[0]
    return f.points() @ T[:3, :3].T + T[:3, 3]


def overlap_cm(src, gt, a, b):
    d, _ = cKDTree(world_points(src, gt, a)).query(world_points(src, gt, b)[::4])
    return float(np.median(d)) * 100


@needs_fr1
def test_fr1_xyz_depth_frames():
    src = TumDepthFrames(FR1)
    assert len(src) == 400
    f = src[0]
    assert f.shape == (480, 640)
    assert 0.6 < f.valid.mean() < 0.9
    z = f.xyz[..., 2][f.valid]
    assert 0.3 < z.min() and z.max() < 5.0


@needs_fr1
def test_fr1_xyz_frames_overlap_under_ground_truth():
    gt = read_tum_groundtruth(FR1 / "groundtruth.txt")
    assert len(gt) == 1521
    pinhole = overlap_cm(TumDepthFrames(FR1), gt, 0, 30)
    assert pinhole < 3.0
    # the documented default: the fr1 distortion does not improve the registered depth
    assert pinhole <= overlap_cm(TumDepthFrames(FR1, {**FR1_INTRINSICS, "distortion": FR1_DISTORTION}), gt, 0, 30)
    assert overlap_cm(TumDepthFrames(FR1, resize_to=(224, 171)), gt, 0, 30) < 3.0


@needs_fr1
def test_fr1_xyz_accelerometer():
    nav = read_tum_accelerometer(FR1 / "accelerometer.txt")
    assert abs(len(nav.table) - 7635) < 10
    f = nav.table[["ax", "ay", "az"]].to_numpy()
    norm = np.linalg.norm(f, axis=1)
    assert norm.mean() == pytest.approx(9.81, abs=0.2)
    # the specific force points up: along the ground truth's world z seen from the camera
    gt = read_tum_groundtruth(FR1 / "groundtruth.txt")
    t = nav.table["t"].to_numpy()
    inside = (t > gt.t[0]) & (t < gt.t[-1])
    up = gt.interpolate(t[inside]).rotations.inv().apply([0.0, 0.0, 1.0])
    mean_f = f[inside].mean(axis=0) / np.linalg.norm(f[inside].mean(axis=0))
    angle = np.degrees(np.arccos(mean_f @ up.mean(axis=0) / np.linalg.norm(up.mean(axis=0))))
    assert angle < 12.0  # measured 9°: the Kinect accelerometer's bias / mounting against the mocap's z


@needs_fr1
def test_fr1_xyz_ground_truth_motion_is_what_the_depth_shows():
    """Depth units, intrinsics and the camera frame against the motion capture: frames 10
    apart (0.33 s), ICP started at the ground truth's relative pose stays near it, and
    the rotation and translation it settles on are the truth's to a few per cent (a
    depth scale of 1000/m would give 5×, a mirrored axis a ratio below 0). Measured on
    8 pairs: rotation 0.92, translation 1.03 (docs/recording.md, TUM section)."""
    from scipy.spatial.transform import Rotation

    reg = o3d.pipelines.registration
    src = TumDepthFrames(FR1)
    gt = read_tum_groundtruth(FR1 / "groundtruth.txt")
    G = gt.interpolate(src.timestamps).matrices()

    def cloud(i):
        p = src[i].xyz[::3, ::3].reshape(-1, 3)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p[np.isfinite(p[:, 2])].astype(np.float64)))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
        return pc

    rot, trans = np.zeros(2), np.zeros(2)
    for i in range(0, 390, 50):
        T_gt = np.linalg.inv(G[i]) @ G[i + 10]  # frame i+10 -> frame i
        res = reg.registration_icp(cloud(i + 10), cloud(i), 0.02, T_gt, reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(max_iteration=60))
        T = np.asarray(res.transformation)
        assert res.fitness > 0.6
        rg, re_ = (Rotation.from_matrix(M[:3, :3]).as_rotvec() for M in (T_gt, T))
        rot += [re_ @ rg, rg @ rg]
        trans += [T[:3, 3] @ T_gt[:3, 3], T_gt[:3, 3] @ T_gt[:3, 3]]
    assert rot[0] / rot[1] == pytest.approx(1.0, abs=0.12)
    assert trans[0] / trans[1] == pytest.approx(1.0, abs=0.08)
