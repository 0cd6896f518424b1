"""Registration: sync, ICP with degeneracy handling, methods 1–4, the CLI outputs."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from tofmap.demo import camera_trajectory
from tofmap.frames.prepare import FramePrepConfig, depth_edge_mask, knn_denoise_organised, knn_denoise_points, \
    organised_normals, prepare_frame
from tofmap.nav.priors import navigation_camera_poses
from tofmap.read.recording import open_recording
from tofmap.registration.aligner import ROTATION_KEPT
from tofmap.registration.aligner import IcpConfig
from tofmap.registration.icp import Open3dPointToPlane
from tofmap.registration.methods import RegistrationConfig
from tofmap.registration.registrar import register_frames
from tofmap.mapping.build import MapConfig
from tofmap.registration.pipeline import register_recording
from tofmap.rigid import blend_se3
from tofmap.sim import SimConfig, simulate
from tofmap.sync import nav_poses_at
from poses import pose

ROOT = Path(__file__).resolve().parents[1]


def rel_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) between two poses."""
    d = np.linalg.inv(a) @ b
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(Rotation.from_matrix(d[:3, :3]).magnitude()))


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return open_recording(simulate("flight", tmp_path_factory.mktemp("reg") / "flight", seed=5, still_s=3.0,
                                   frames=40))


@pytest.fixture(scope="module")
def still_room(tmp_path_factory):
    return open_recording(simulate("workspace", tmp_path_factory.mktemp("reg") / "ws", seed=6, still_s=2.0,
                                   frames=30, config=SimConfig.noiseless()))


def test_blend_se3_slerps_rotation_and_interpolates_translation():
    a, b = pose([0, 0, 0.4], [1, 0, 0]), pose([0, 0, 0.0], [0, 2, 0])
    m = blend_se3(a, b, 0.25)
    np.testing.assert_allclose(m[:3, 3], [0.25, 1.5, 0])
    assert Rotation.from_matrix(m[:3, :3]).as_rotvec() == pytest.approx([0, 0, 0.1])
    assert np.allclose(blend_se3(a, b, 1.0), a) and np.allclose(blend_se3(a, b, 0.0), b)
    np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)  # a rotation, not a mix


def test_sync_interpolates_and_marks_uncovered_frames():
    t = np.array([0.0, 1.0, 2.0, 5.0, 6.0])
    states = pd.DataFrame({"t": t, "x": t, "y": 0.0, "z": 0.0})
    q = Rotation.from_euler("z", t[:, None] * 10, degrees=True).as_quat()
    states[["qx", "qy", "qz", "qw"]] = q
    poses, covered = nav_poses_at(states, np.array([0.5, 1.5, 3.0, 5.5, 7.0]), time_offset_s=0.0, max_gap_s=1.5)
    assert covered.tolist() == [True, True, False, True, False]
    assert poses[0][0, 3] == pytest.approx(0.5)
    assert Rotation.from_matrix(poses[1][:3, :3]).as_euler("ZYX", degrees=True)[0] == pytest.approx(15)
    shifted, _ = nav_poses_at(states, np.array([1.0]), time_offset_s=0.5, max_gap_s=1.5)
    assert shifted[0][0, 3] == pytest.approx(0.5)  # camera clock 0.5 s ahead of the navdata clock


def test_knn_denoising_grid_matches_the_kd_tree_and_edges_are_found():
    rng = np.random.default_rng(0)
    h, w = 40, 50
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    xyz = np.stack([(u - 25) * 0.01, (v - 20) * 0.01, np.full((h, w), 1.0)], axis=-1).astype(np.float32)
    xyz[10, 10] = [0.5, 0.5, 3.0]               # a lone point far behind
    xyz[30:, :, 2] = 2.0                         # a step: the lower rows are a wall behind
    keep = np.ones((h, w), bool)
    grid = knn_denoise_organised(xyz, keep, 3, 0.1, 5)
    tree = knn_denoise_points(xyz.reshape(-1, 3).astype(float), 3, 0.1).reshape(h, w)
    assert not grid[10, 10] and (grid == tree).mean() > 0.999
    edges = depth_edge_mask(xyz + rng.normal(0, 1e-4, xyz.shape).astype(np.float32), 0.03, 0.03)
    assert edges[29:31].all() and edges[10, 10] and edges.sum() < 2 * w + 10


def _knn_window_reference(xyz, keep, k, radius, window):
    """Brute force: every pixel's kept neighbours within radius in its pixel window."""
    h, w = keep.shape
    out = np.zeros_like(keep)
    for y, x in zip(*np.nonzero(keep)):
        win = np.s_[max(0, y - window):y + window + 1, max(0, x - window):x + window + 1]
        d2 = ((xyz[win] - xyz[y, x]) ** 2).sum(axis=-1)
        out[y, x] = ((d2 <= radius ** 2) & keep[win]).sum() - 1 >= k
    return out


def test_knn_denoising_grid_matches_a_brute_force_window_search():
    rng = np.random.default_rng(3)
    h, w = 30, 37
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    # a noisy tilted surface with sparse kept pixels, so that many need rings beyond the first
    xyz = np.stack([(u - 18) * 0.02, (v - 15) * 0.02, 1.0 + 0.01 * u], axis=-1) + rng.normal(0, 0.02, (h, w, 3))
    xyz = xyz.astype(np.float32)
    keep = rng.random((h, w)) < 0.35
    xyz[~keep & (rng.random((h, w)) < 0.5)] = np.nan
    keep &= np.isfinite(xyz[..., 2])
    for window in (1, 3, 5):
        got = knn_denoise_organised(xyz, keep, 3, 0.06, window)
        assert (got == _knn_window_reference(xyz, keep, 3, 0.06, window)).all()
        assert 0 < got.sum() < keep.sum()  # the test has pixels both ways


def test_organised_normals_are_unit_cross_products_facing_the_camera():
    rng = np.random.default_rng(4)
    xyz = rng.normal(0, 0.05, (12, 15, 3)) + np.array([0.0, 0.0, 2.0])
    xyz[5, 6] = np.nan
    n = organised_normals(xyz)
    ref = np.cross(xyz[1:-1, 2:] - xyz[1:-1, :-2], xyz[2:, 1:-1] - xyz[:-2, 1:-1])
    ref /= np.linalg.norm(ref, axis=-1, keepdims=True)
    ref *= np.where((ref * xyz[1:-1, 1:-1]).sum(axis=-1) > 0, -1.0, 1.0)[..., None]
    inner = n[1:-1, 1:-1]
    assert np.isnan(n[0]).all() and np.isnan(n[:, -1]).all()
    assert (np.isfinite(inner) == np.isfinite(ref)).all() and np.isnan(n[4:7, 5:8]).any()
    assert np.allclose(inner[np.isfinite(ref)], ref[np.isfinite(ref)], atol=1e-12)


def test_icp_recovers_a_known_motion(still_room):
    cfg = FramePrepConfig()
    f = prepare_frame(still_room.frames[10], cfg)
    target = o3d.geometry.PointCloud(f.cloud)
    truth = pose([0.01, -0.02, 0.05], [0.04, -0.03, 0.02])  # 3° and 5 cm
    moved = o3d.geometry.PointCloud(f.source).transform(np.linalg.inv(truth))
    res = Open3dPointToPlane(IcpConfig()).align(moved, target, np.eye(4), keep_prior_where_degenerate=False)
    dt, dr = rel_error(truth, res.T)
    assert res.accepted and dt < 0.01 and dr < 0.5


def _moved_frame(still_room):
    """A prepared frame and its ICP source moved by (3, 2, 1) cm and 1.1° about z."""
    f = prepare_frame(still_room.frames[10], FramePrepConfig())
    return f, o3d.geometry.PointCloud(f.source).transform(np.linalg.inv(pose([0.0, 0.0, 0.02], [0.03, 0.02, 0.01])))


@pytest.mark.parametrize("coarse_points", [IcpConfig().coarse_source_points, 100])
def test_icp_wide_stage_on_a_subset_ends_where_all_points_do(still_room, coarse_points):
    f, moved = _moved_frame(still_room)
    assert len(moved.points) > 2 * coarse_points  # the wide stage sees a subset
    res = Open3dPointToPlane(IcpConfig(coarse_source_points=coarse_points)).align(moved, f.cloud, np.eye(4))
    every = Open3dPointToPlane(IcpConfig(coarse_source_points=0)).align(moved, f.cloud, np.eye(4))
    dt, dr = rel_error(every.T, res.T)  # the narrow stage, on all points, ends where it ends from a full wide stage
    assert res.accepted and res.T[1, 3] > 0.005 and dt < 1e-3 and dr < 0.05
    assert abs(res.fitness - every.fitness) < 0.01


@pytest.mark.parametrize("change, keep, sizes", [
    (dict(), True, [834, 2500]),                              # wide stage on every 3rd point, narrow on all
    (dict(), False, [2500, 2500]),                            # ICP alone: the wide stage's path is its result
    (dict(refine_correspondence_m=0.0), True, [2500])],       # one stage: all points
    ids=["prior kept", "icp alone", "one stage"])
def test_icp_gives_the_wide_stage_a_subset_only_before_a_narrow_one_and_with_a_prior(still_room, monkeypatch,
                                                                                     change, keep, sizes):
    from tofmap.registration import icp as icp_module

    f, moved = _moved_frame(still_room)
    assert len(moved.points) == 2500
    seen, real = [], icp_module.o3d_registration.registration_icp

    def spy(source, *args):
        seen.append(len(source.points))
        return real(source, *args)

    monkeypatch.setattr(icp_module.o3d_registration, "registration_icp", spy)
    res = Open3dPointToPlane(IcpConfig(coarse_source_points=1000, **change)).align(moved, f.cloud, np.eye(4), keep_prior_where_degenerate=keep)
    assert seen == sizes and res.accepted


def test_icp_whose_narrow_stage_finds_nothing_keeps_the_subsets_result(still_room):
    f, moved = _moved_frame(still_room)
    n = len(moved.points)
    res = Open3dPointToPlane(IcpConfig(coarse_source_points=100, refine_correspondence_m=1e-9)).align(moved, f.cloud, np.eye(4))
    # the same as one stage on the subset: fitness, normal equations and centre all from its points
    subset = moved.uniform_down_sample(-(-n // 100))
    alone = Open3dPointToPlane(IcpConfig(refine_correspondence_m=0.0)).align(subset, f.cloud, np.eye(4))
    assert res.accepted and res.T[1, 3] > 0.005
    np.testing.assert_allclose(res.T, alone.T, atol=1e-9)
    assert res.fitness == alone.fitness
    np.testing.assert_allclose(res.centre, alone.centre, atol=1e-9)
    np.testing.assert_allclose(res.eigenvalues, alone.eigenvalues, rtol=1e-6)


def corridor(length=6.0, width=2.2, height=2.5, step=0.03) -> o3d.geometry.PointCloud:
    """Two walls and a floor along x, with normals: nothing constrains x."""
    xs = np.arange(0, length, step)
    zs = np.arange(0, height, step)
    ys = np.arange(-width / 2, width / 2, step)
    wall = np.array([[x, y, z] for x in xs for z in zs for y in (-width / 2, width / 2)])
    floor = np.array([[x, y, 0.0] for x in xs for y in ys])
    pts = np.vstack([wall, floor])
    n = np.vstack([np.tile([0, 1, 0], (len(wall), 1)) * np.sign(-wall[:, 1:2]), np.tile([0, 0, 1], (len(floor), 1))])
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    cloud.normals = o3d.utility.Vector3dVector(n.astype(float))
    return cloud


def test_icp_keeps_the_prior_along_a_corridor():
    target = corridor()
    source = o3d.geometry.PointCloud(target).transform(pose([0, 0, 0], [-0.2, 0.05, 0.0]))  # truth: +0.2, −0.05
    prior = pose([0, 0, 0], [0.3, 0.0, 0.0])  # the navigation says 0.3 m along the corridor
    res = Open3dPointToPlane(IcpConfig()).align(source, target, prior, keep_prior_where_degenerate=True)
    assert res.accepted and res.degenerate >= 1
    along = res.degenerate_directions[:, 3:]
    assert np.abs(along[:, 0]).max() > 0.9  # the unconstrained direction is the corridor's axis
    assert res.T[0, 3] == pytest.approx(0.3, abs=1e-6)  # kept from the prior
    assert res.T[1, 3] == pytest.approx(-0.05, abs=0.01)  # across the corridor ICP decides
    plain = Open3dPointToPlane(IcpConfig()).align(source, target, prior, keep_prior_where_degenerate=False)
    assert plain.degenerate >= 1  # flagged either way


def test_method_2_spans_methods_1_and_3(flight):
    nav_cfg = RegistrationConfig(method=1)
    run1 = register_recording(flight, nav_cfg, MapConfig(mesh="none"), progress=False)
    run3 = register_recording(flight, RegistrationConfig(method=3), MapConfig(mesh="none"), progress=False)
    for w, ref in ((1.0, run1), (0.0, run3)):
        run2 = register_recording(flight, RegistrationConfig(method=2, nav_weight=w), MapConfig(mesh="none"),
                                  progress=False)
        np.testing.assert_allclose(run2.trajectory.matrices(), ref.trajectory.matrices(), atol=1e-6)


def test_methods_track_the_simulated_flight(flight):
    gt, _ = camera_trajectory(flight)
    G = gt.matrices()
    for method in (1, 3, 4):
        run = register_recording(flight, RegistrationConfig(method=method), MapConfig(mesh="none"), progress=False)
        P = run.trajectory.matrices()
        # relative motion over the recording (8 s; the drone takes off at 3 s)
        dt, dr = rel_error(np.linalg.inv(G[0]) @ G[-1], np.linalg.inv(P[0]) @ P[-1])
        assert dt < 0.15 and dr < 2.0, (method, dt, dr)
        assert len(run.frames) == len(flight.frames) and run.frames["source"].notna().all()


def test_navigation_poses_use_the_camera_mounting(flight):
    from tofmap.nav.estimate import estimate_navigation

    nav = estimate_navigation(flight.navdata)
    T_WC, covered = navigation_camera_poses(flight, nav, 0.0, 0.05)
    assert covered.all()
    # the camera looks along body +x: its optical axis (z) is the body's x axis in the world
    R_WB = Rotation.from_quat(nav.states[["qx", "qy", "qz", "qw"]].to_numpy()[0])
    np.testing.assert_allclose(T_WC[0][:3, 2], R_WB.apply([1, 0, 0]), atol=0.02)


def test_register_and_evaluate_cli(tmp_path, flight):
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, str(ROOT / "cli.py"), "register", str(flight.path), "-o", str(out),
                        "--method", "4", "--segment", "15"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    for name in ("map.ply", "map.pcd", "mesh.ply", "mesh.obj", "mesh.glb", "trajectory.tum", "frames.csv",
                 "summary.json"):
        assert (out / name).stat().st_size > 0, name
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == 40 and s["method"] == 4 and s["frames_per_second"] > 0 and s["peak_rss_mb"] > 0
    assert s["segments"] == 3 and len(s["stitches"]) == 2
    frames = pd.read_csv(out / "frames.csv")
    assert {"source", "fitness", "rmse_m", "degenerate_directions", "t"} <= set(frames.columns)
    r = subprocess.run([sys.executable, str(ROOT / "cli.py"), "evaluate", str(out), "--ground-truth",
                        str(flight.path / "groundtruth.tum")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    ev = json.loads((out / "evaluation.json").read_text())
    assert {"ate_rmse_m", "rpe_trans_rmse_m", "rpe_rot_rmse_deg", "drift_percent", "frames_evaluated"} <= set(ev)
    assert ev["frames_evaluated"] == 40 and ev["ate_rmse_m"] < 0.1
    bad = subprocess.run([sys.executable, str(ROOT / "cli.py"), "register", str(ROOT / "tests"), "-o",
                          str(tmp_path / "x")], capture_output=True, text=True)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr


@pytest.mark.parametrize("change, with_nav, message", [
    (dict(method=4), False, "method 4 needs navigation"), (dict(method=1), False, "method 1 needs navigation"),
    (dict(method=3, backend="gtsam"), True, "unknown registration backend"),
    (dict(method=5), True, "unknown method 5"),
    (dict(method=2, backend="kiss-icp"), True, "serves methods 3 and 4")])
def test_a_request_the_recording_cannot_serve_fails_before_the_worker_starts(flight, monkeypatch, change,
                                                                           with_nav, message):
    from tofmap.errors import TofmapError
    from tofmap.registration import pipeline

    def no_worker(*args, **kwargs):
        raise AssertionError("the frame-preparation worker started")

    monkeypatch.setattr(pipeline, "PreparedFrames", no_worker)
    rec = flight if with_nav else flight.replace(navdata=None)
    with pytest.raises(TofmapError, match=message):
        register_recording(rec, RegistrationConfig(**change), MapConfig(mesh="none"), progress=False)


def test_method_4_needs_navigation(tmp_path, flight):
    from tofmap.errors import TofmapError

    rec = flight.replace(navdata=None)
    with pytest.raises(TofmapError, match="method 4 needs navigation"):
        register_recording(rec, RegistrationConfig(method=4), MapConfig(mesh="none"), progress=False)
    poses, rows = register_frames([], None, None, RegistrationConfig(method=3))
    assert len(poses) == 0 and rows == []


def test_kiss_icp_backend_with_navigation_prior(flight):
    run = register_recording(flight, RegistrationConfig(method=4, backend="kiss-icp"), MapConfig(mesh="none"),
                             progress=False)
    assert np.isfinite(run.trajectory.matrices()).all() and len(run.frames) == len(flight.frames)
    assert set(run.frames["source"]) == {"kiss-icp (navigation prior)"} and len(run.map_cloud().points) > 1000
    from tofmap.errors import TofmapError

    with pytest.raises(TofmapError, match="serves methods 3 and 4"):
        register_recording(flight, RegistrationConfig(method=1, backend="kiss-icp"), MapConfig(mesh="none"),
                           progress=False)


def test_an_exact_prior_rotation_gives_the_best_translation_for_that_rotation():
    """With the prior's rotation held by exact information, ICP's translation must be the least-squares
    optimum of the point-to-plane residuals at that rotation (checked by brute force)."""
    rng = np.random.default_rng(4)
    room = corridor(length=4.0)
    end = np.array([[x, y, z] for x in (4.0,) for y in np.arange(-1.1, 1.1, 0.03) for z in np.arange(0, 2.5, 0.03)])
    pts = np.vstack([np.asarray(room.points), end])
    nrm = np.vstack([np.asarray(room.normals), np.tile([-1.0, 0, 0], (len(end), 1))])
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    target.normals = o3d.utility.Vector3dVector(nrm)
    truth = pose([0.0, 0.0, 0.02], [0.05, -0.03, 0.01])
    src_pts = pts[rng.choice(len(pts), 3000, replace=False)]
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        (src_pts - truth[:3, 3]) @ truth[:3, :3]))             # so that truth maps source onto target
    prior = pose([0.0, 0.0, 0.025], [0.0, 0.0, 0.0])           # a rotation 0.3° off the truth
    res = Open3dPointToPlane(IcpConfig()).align(source, target, prior, keep_prior_where_degenerate=True, prior_information=ROTATION_KEPT)
    np.testing.assert_allclose(res.T[:3, :3], prior[:3, :3], atol=1e-9)
    # brute force: with the rotation fixed, minimise Σ (n·(R p + t − q))² over t at ICP's correspondences
    tree = o3d.geometry.KDTreeFlann(target)
    moved = np.asarray(source.points) @ prior[:3, :3].T + res.T[:3, 3]
    idx = np.array([tree.search_knn_vector_3d(p, 1)[1][0] for p in moved])
    n, q = nrm[idx], pts[idx]
    rp = np.asarray(source.points) @ prior[:3, :3].T
    a, b = n, np.einsum("ij,ij->i", n, q - rp)
    t_best, *_ = np.linalg.lstsq(a, b, rcond=None)
    assert np.linalg.norm(res.T[:3, 3] - t_best) < 0.003


def test_icp_with_nothing_to_register_against_returns_the_prior():
    empty = o3d.geometry.PointCloud()
    some = corridor(length=1.0)
    res = Open3dPointToPlane(IcpConfig()).align(some, empty, pose([0, 0, 0.1], [1, 2, 3]))
    assert not res.accepted and np.allclose(res.T, pose([0, 0, 0.1], [1, 2, 3]))


@pytest.mark.parametrize("layout", ["npy-stack", "mat", "cloud"])
def test_method_3_registers_other_frame_layouts(tmp_path, still_room, layout):
    """The same frames as a memory-mapped stack, a Royale-style .mat stack and as
    unorganised PLY clouds register alike."""
    import scipy.io

    from tofmap.read.frames_npz import write_frame_index
    from tofmap.read.frames_stack import write_npy_stack

    frames = [still_room.frames[i] for i in range(10)]  # the first 2 s: the rig stands still
    times = np.array([f.t for f in frames])
    folder = tmp_path / layout
    folder.mkdir()
    if layout == "npy-stack":
        write_npy_stack(folder, times, np.stack([f.xyz for f in frames]))
    elif layout == "mat":  # X, Y, Z as H × W × N, NaN-free: invalid pixels are Z = 0 as Royale writes them
        xyz = np.nan_to_num(np.stack([f.xyz for f in frames], axis=-1), nan=0.0)
        scipy.io.savemat(folder / "frames.mat", {"X": xyz[:, :, 0], "Y": xyz[:, :, 1], "Z": xyz[:, :, 2],
                                                 "t": times})
    else:
        names = []
        for f in frames:
            names.append(f"{f.index:06d}.ply")
            o3d.io.write_point_cloud(str(folder / names[-1]), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(f.points())))
        write_frame_index(folder, times, names)
    rec = open_recording(folder)
    assert rec.format == layout and len(rec.frames) == 10
    run = register_recording(rec, RegistrationConfig(method=3), MapConfig(), progress=False)
    # the rig stands still in these frames (noiseless): ICP must not invent motion
    P = run.trajectory.matrices()
    dt, dr = rel_error(P[0], P[-1])
    assert dt < 0.01 and dr < 0.2 and len(run.map_cloud().points) > 1000
    assert (run.voxel_map is None) == (layout != "cloud")  # organised frames: the TSDF map


def test_large_frames_are_thinned_to_the_pixels_registration_needs():
    from tofmap.read.frames import Frame

    u, v = np.meshgrid(np.arange(640.0), np.arange(480.0))
    z = np.full((480, 640), 2.0, np.float32)
    xyz = np.stack([(u - 320) / 525 * z, (v - 240) / 525 * z, z], axis=-1).astype(np.float32)
    p = prepare_frame(Frame(0, 0.0, xyz), FramePrepConfig())
    assert p.xyz.shape == (160, 214, 3) and p.removed["pixel stride"] == 640 * 480 - 160 * 214
    np.testing.assert_array_equal(p.xyz[1, 1], xyz[3, 3])  # every third row and column
    small = prepare_frame(Frame(0, 0.0, xyz[:171, :224]), FramePrepConfig())
    assert small.xyz.shape == (171, 224, 3) and "pixel stride" not in small.removed


def test_local_map_frames_are_spaced_in_time():
    from tofmap.registration.registrar import Registrar

    for period, every in ((0.2, 1), (1 / 30, 6), (0.5, 1)):
        reg = Registrar(RegistrationConfig(method=3), None, None, lambda frames, poses: None)
        reg.set_frame_period(period)
        assert reg.keyframe_every == every


def test_peak_memory_of_a_child_process_is_its_own():
    """summary.json's peak_rss_mb in a process started by a bigger one (the benchmark's
    cells): ru_maxrss would report the parent's peak; the reported figure must not."""
    ballast = np.ones(int(1.5e8))                  # 1.2 GB in this process
    code = "import tofmap.run_files as p; print(p.peak_rss_mb())"
    child = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                                 cwd=Path(__file__).resolve().parents[1]).stdout)
    assert ballast.sum() > 0 and 10 < child < 900


def test_the_run_keeps_the_navigation_states_but_not_its_per_sample_inputs(flight):
    """After the poses at the frame times, a run holds the compact navigation: the same
    states and calibration (its files and the pose graph use only those), no inputs."""
    from tofmap.nav.estimate import estimate_navigation

    full = estimate_navigation(flight.navdata)
    run = register_recording(flight, RegistrationConfig(method=4), MapConfig(mesh="none"), progress=False)
    pd.testing.assert_frame_equal(run.nav.states, full.states)
    np.testing.assert_array_equal(run.nav.rotations().as_quat(), full.rotations().as_quat())
    assert run.nav.sources == {} and run.nav.inputs.gyro is None and run.nav.inputs.t is None
    assert run.nav.inputs.calibration.sensors.keys() == full.inputs.calibration.sensors.keys()
    assert run.nav.inputs.still == full.inputs.still and run.nav.notes == full.notes
    assert run.nav.known == full.known and run.nav.method == full.method
    # the rotation fused by information (the default): no gate; the prior check says what it found
    assert not [n for n in run.notes if n.startswith("innovation gate")]
    for who in ("navigation prior", "ICP"):
        for block in ("rotation", "translation"):
            assert sum(n.startswith(f"{who}'s {block}") for n in run.notes) == 1, (who, block, run.notes)


def test_a_run_given_its_folder_writes_the_navigation_early_and_holds_no_states(flight, tmp_path, monkeypatch):
    """With ``nav_out`` the navigation's files are written once the poses at the frame
    times are taken — the same bytes write_run writes from the states, nav_states.csv
    formatted a block of rows at a time — and the run holds neither states nor navdata."""
    import tofmap.nav.outputs as outputs
    from tofmap.registration.pipeline import write_navigation_files
    from tofmap.run_files import write_run

    cfg, map_cfg = RegistrationConfig(method=4), MapConfig(mesh="none")
    held = register_recording(flight, cfg, map_cfg, progress=False)
    write_run(tmp_path / "held", held, flight, cfg, map_cfg, 0.0)
    monkeypatch.setattr(outputs, "STATES_CSV_ROWS", 7)  # blocks, the last one short
    whole = write_navigation_files(tmp_path / "whole", held.nav)
    run = register_recording(flight, cfg, map_cfg, progress=False, nav_out=tmp_path / "early")
    assert run.nav.states is None and run.nav_files == whole and flight._navdata is None
    summary = write_run(tmp_path / "early", run, flight, cfg, map_cfg, 0.0)
    assert summary["files"] == json.loads((tmp_path / "held" / "summary.json").read_text())["files"]
    for name in whole + ["trajectory.tum", "frames.csv"]:
        assert (tmp_path / "early" / name).read_bytes() == (tmp_path / "held" / name).read_bytes(), name
    for name in whole:
        assert (tmp_path / "whole" / name).read_bytes() == (tmp_path / "held" / name).read_bytes(), name
    assert flight.navdata is not None  # read again for whoever asks
