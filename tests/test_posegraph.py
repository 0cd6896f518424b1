"""The pose graph stage (tofmap.graph): information matrices, keyframes, spreading of
corrections, and on a simulated loop (the hallway's `loop` scenario) an injected drift
removed by the loop closures while a false loop is rejected."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from tofmap.errors import TofmapError
from tofmap.frames.prepare import FramePrepConfig
from tofmap.graph.information import point_to_plane_information
from tofmap.graph.keyframes import keyframe_clouds, select_keyframes
from tofmap.graph.loops import LoopCandidate, LoopResult, verify
from tofmap.graph.optimise import GraphConfig, nav_noise_from, optimise_keyframes, spread_corrections
from tofmap.nav.noise import NavNoise
from tofmap.read.recording import open_recording
from tofmap.sim import simulate
from shared_data import SHARED
from poses import pose


def plane_cloud(x, y, z, normal) -> tuple[np.ndarray, np.ndarray]:
    """Points (x, y, z: arrays or one constant) and their normals."""
    n = max(np.size(v) for v in (x, y, z))
    pts = np.column_stack([np.broadcast_to(v, (n,)) for v in (x, y, z)])
    return pts, np.tile(normal, (n, 1))


def corridor(end_wall: bool) -> o3d.geometry.PointCloud:
    """Walls y = ±1.1 m, floor z = −1, ceiling z = 1.7, x ∈ [0.5, 4] (camera-centred
    points; the corridor's axis is x), optionally an end wall at x = 4."""
    rng = np.random.default_rng(0)
    n = 1500
    x = rng.uniform(0.5, 4.0, n)
    parts = [plane_cloud(x, 1.1, rng.uniform(-1, 1.7, n), (0, -1, 0)),
             plane_cloud(x, -1.1, rng.uniform(-1, 1.7, n), (0, 1, 0)),
             plane_cloud(x, rng.uniform(-1.1, 1.1, n), -1.0, (0, 0, 1)),
             plane_cloud(x, rng.uniform(-1.1, 1.1, n), 1.7, (0, 0, -1))]
    if end_wall:
        parts.append(plane_cloud(4.0, rng.uniform(-1.1, 1.1, n), rng.uniform(-1, 1.7, n), (-1, 0, 0)))
    c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate([p for p, _ in parts])))
    c.normals = o3d.utility.Vector3dVector(np.concatenate([nn for _, nn in parts]).astype(float))
    return c


def test_corridor_information_has_no_weight_along_the_axis():
    axis = np.array([0, 0, 0, 1.0, 0, 0])                    # translation along x
    open_ = point_to_plane_information(corridor(False), corridor(False), np.eye(4), 0.1, 0.01)
    closed = point_to_plane_information(corridor(True), corridor(True), np.eye(4), 0.1, 0.01)
    lam_open = np.linalg.eigvalsh(open_.information)
    assert axis @ open_.information @ axis < 1e-9 * lam_open.max()
    assert open_.constrained_directions == 5
    # raw normal equations (no weak-direction cut) see the same: no normal has an x component
    raw = point_to_plane_information(corridor(False), corridor(False), np.eye(4), 0.1, 0.01, degenerate_eigen=0.0)
    assert axis @ raw.information @ axis < 1e-9 * np.linalg.eigvalsh(raw.information).max()
    # an end wall constrains the axis: 1/σ² times the share of points on it (1/5)
    assert closed.constrained_directions == 6
    assert axis @ closed.information @ axis == pytest.approx(0.2 / 0.01 ** 2, rel=0.05)
    assert open_.fitness == pytest.approx(1.0)


def test_navigation_information_trusts_attitude_more_than_position():
    noise = NavNoise(gyro_density=1e-4, gyro_bias=2e-4, gyro_scale=0.01, velocity_density=0.02,
                     velocity_bias=0.01, velocity_scale=0.05)
    rel = pose((0, 0, np.radians(10.0)), (0.5, 0, 0))
    info = noise.information(rel, 2.0)
    var_rot = 1e-8 * 2 + (2e-4 * 2) ** 2 + (0.01 * np.radians(10.0)) ** 2
    var_t = 0.02 ** 2 * 2 + (0.01 * 2) ** 2 + (0.05 * 0.5) ** 2 + var_rot * 0.25
    np.testing.assert_allclose(np.diag(info), [1 / var_rot] * 3 + [1 / var_t] * 3, rtol=1e-9)
    # σ_θ ≈ 0.1°, σ_t ≈ 4 cm: the attitude error moves a point 1 m away by a twentieth of that
    assert np.degrees(info[0, 0] ** -0.5) < 0.15 and info[3, 3] ** -0.5 > 0.03


def test_nav_noise_falls_back_to_its_defaults_without_a_calibration():
    noise = nav_noise_from(None)
    assert noise.source == "defaults" and noise.gyro_density == NavNoise.gyro_density


def test_keyframes_by_motion_and_gap():
    n = 40
    poses = np.stack([pose((0, 0, 0), (0.0625 * k, 0, 0)) for k in range(n)])   # exact in binary
    kf = select_keyframes(poses, max_gap_frames=100, min_translation_m=0.3, min_rotation_rad=1.0)
    np.testing.assert_array_equal(kf, [0, 5, 10, 15, 20, 25, 30, 35, 39])
    still = np.tile(np.eye(4), (n, 1, 1))
    np.testing.assert_array_equal(select_keyframes(still, 15, 0.3, 1.0), [0, 15, 30, 39])
    turning = np.stack([pose((0, 0, np.radians(4.0) * k)) for k in range(n)])
    assert np.diff(select_keyframes(turning, 100, 0.3, np.radians(15.0)))[:-1].tolist() == [4] * 9


def test_spread_corrections_interpolates_between_keyframes():
    n = 11
    t = np.arange(n, dtype=float)
    poses = np.stack([pose((0, 0, 0), (k, 0, 0)) for k in range(n)])
    kf = np.array([0, 10])
    after = poses[kf].copy()
    after[1] = pose((0, 0, np.radians(10.0)), (0, 0, 0)) @ poses[10]      # last keyframe turned 10° about the origin
    out = spread_corrections(poses, t, kf, poses[kf], after)
    np.testing.assert_allclose(out[0], poses[0], atol=1e-12)
    np.testing.assert_allclose(out[10], after[1], atol=1e-12)
    # frame 5: half the rotation correction, position halfway between uncorrected and fully corrected
    yaw5 = Rotation.from_matrix(out[5, :3, :3]).as_euler("ZYX")[0]
    assert np.degrees(yaw5) == pytest.approx(5.0)
    full = Rotation.from_euler("z", np.radians(10.0)).apply([5.0, 0, 0])
    np.testing.assert_allclose(out[5, :3, 3], 0.5 * np.array([5.0, 0, 0]) + 0.5 * full, atol=1e-12)


# ---------------------------------------------------------------- the simulated loop


def inject_drift(T: np.ndarray, yaw_per_rad: float = 0.01, trans_per_m=(0.03, -0.02, 0.005)) -> np.ndarray:
    """Navigation-like drift on camera poses T_WC: each step's yaw error a fraction
    (gyro scale) of the angle it turned, its translation error a fraction of the distance."""
    out = T.copy()
    for k in range(1, len(T)):
        step = np.linalg.inv(T[k - 1]) @ T[k]
        turned = Rotation.from_matrix(step[:3, :3]).magnitude()
        moved = np.linalg.norm(step[:3, 3])
        new = out[k - 1] @ step
        new[:3, :3] = Rotation.from_euler("z", yaw_per_rad * turned).as_matrix() @ new[:3, :3]
        new[:3, 3] += np.asarray(trans_per_m) * moved
        out[k] = new
    return out


def end_error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """End-point error (m) and its rotation (deg), first-pose aligned."""
    d = np.linalg.inv(np.linalg.inv(T_true[0]) @ T_true[-1]) @ (np.linalg.inv(T[0]) @ T[-1])
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(Rotation.from_matrix(d[:3, :3]).magnitude()))


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    """The simulated loop (230 frames), its true camera poses, a drifted copy, the
    drifted copy's keyframes and their clouds."""
    rec = open_recording(simulate("loop", tmp_path_factory.mktemp("graph") / "loop", seed=1, still_s=3.0))
    sim = rec.meta["simulation"]
    true_t = sim["t0"] + (np.arange(len(rec.frames)) + 0.5) / rec.camera.fps
    T_true = rec.ground_truth.interpolate(true_t).matrices() @ rec.camera.T_body_camera
    T_drift = inject_drift(T_true)
    cfg = GraphConfig()
    kf = select_keyframes(T_drift, cfg.keyframe_max_gap, cfg.keyframe_translation_m, cfg.keyframe_rotation_rad)
    clouds = keyframe_clouds(rec, kf, FramePrepConfig())
    return rec, T_true, T_drift, kf, clouds


@pytest.mark.slow
def test_injected_drift_on_a_loop_is_removed(loop):
    rec, T_true, T_drift, kf, clouds = loop
    cfg = GraphConfig()
    before = end_error(T_drift, T_true)
    assert before[0] > 0.3 and before[1] > 3.0            # 10 m path, 540° turned
    res = optimise_keyframes(rec.frames.timestamps, T_drift, kf, clouds, cfg, nav_poses=T_drift,
                             nav_noise=nav_noise_from(None))
    after = end_error(res.trajectory.matrices(), T_true)
    assert after[0] < 0.05 and after[1] < 1.0
    accepted = res.accepted_loops
    assert accepted and all(lp["frames"][0] < 30 and lp["frames"][1] > 190 for lp in accepted)  # start ↔ end
    # every frame is moved toward the truth, not only the keyframes
    err_before = np.linalg.norm(T_drift[:, :3, 3] - T_true[:, :3, 3], axis=1)
    err_after = np.linalg.norm(res.trajectory.matrices()[:, :3, 3] - T_true[:, :3, 3], axis=1)
    assert err_after.max() < 0.5 * err_before.max()


@pytest.mark.slow
def test_false_loop_is_rejected_and_true_loops_kept(loop):
    rec, T_true, T_drift, kf, clouds = loop
    cfg = GraphConfig()
    kp = T_drift[kf]
    # a candidate between two places that do not look alike (the start facing the end wall,
    # mid-corridor facing the other way) claimed to coincide: ICP verification rejects it
    mid = int(np.argmin(np.abs(kp[:, 0, 3] - 5.5)))
    bogus = LoopCandidate(0, mid, "near", 1.0, np.eye(4))
    checked = verify(bogus, kp, clouds, cfg.loops, cfg.icp_sigma_m, cfg.icp_max_correspondence_m, cfg.degenerate_eigen)
    assert not checked.accepted, checked
    # a loop given from outside with a wrong relative pose (0.5 m and 8° off the truth)
    # and an ICP-sized information: the line process prunes it
    i, j = 1, len(kf) - 1
    T_true_ij = np.linalg.inv(T_true[kf[i]]) @ T_true[kf[j]]
    wrong = T_true_ij @ pose((0, np.radians(8.0), 0), (0.5, 0, 0))
    given = LoopResult(LoopCandidate(i, j, "given", 0.0, np.linalg.inv(kp[i]) @ kp[j]), wrong, 0.0, float("nan"),
                       True, "given", information=np.diag([3e3] * 3 + [5e3] * 3))
    res = optimise_keyframes(rec.frames.timestamps, T_drift, kf, clouds, cfg, nav_poses=T_drift,
                             nav_noise=nav_noise_from(None), extra_loops=[given])
    report = {lp["kind"]: [] for lp in res.loops}
    for lp in res.loops:
        report[lp["kind"]].append(lp)
    assert [lp["kept_by_optimiser"] for lp in report["given"]] == [False]
    assert len(res.accepted_loops) >= 3
    assert end_error(res.trajectory.matrices(), T_true)[0] < 0.05


@pytest.mark.slow
def test_optimise_run_and_rebuild_map_on_a_registration(tmp_path):
    from tofmap.graph.run import graph_frames, optimise_run
    from tofmap.mapping.build import rebuild_map
    from tofmap.registration.methods import RegistrationConfig
    from tofmap.mapping.build import MapConfig
    from tofmap.registration.pipeline import register_recording

    rec = open_recording(simulate("workspace", tmp_path / "ws", seed=2, frames=25, still_s=2.0))
    reg_cfg, map_cfg = RegistrationConfig(method=1), MapConfig(map="voxel", mesh="tsdf")
    run = register_recording(rec, reg_cfg, map_cfg, progress=False)
    res = optimise_run(rec, run, GraphConfig(), reg_cfg)
    assert len(res.trajectory) == len(rec.frames) and res.keyframes[0] == 0 and res.keyframes[-1] == 24
    assert res.nav_noise is not None and res.nav_noise.source.startswith("calibration")
    assert "optimisation" in res.timings_s
    table = graph_frames(run.frames, run.trajectory.matrices(), res)
    assert table["keyframe"].sum() == len(res.keyframes) and "loop_with" in table
    vmap, mesher, _ = rebuild_map(rec, res.trajectory.matrices(), map_cfg, reg_cfg.frames)
    assert len(vmap.to_open3d().points) > 1000 and mesher is not None
    # the rebuilt map of the unchanged poses is the registration's map
    vmap0, _, _ = rebuild_map(rec, run.trajectory.matrices(), MapConfig(map="voxel", mesh="none"), reg_cfg.frames)
    assert len(vmap0.to_open3d().points) == len(run.voxel_map.to_open3d().points)
    with pytest.raises(TofmapError, match="25 frames"):
        optimise_run(rec, type(run)(run.trajectory.interpolate(run.trajectory.t[:10]), run.frames, [], None,
                                    run.voxel_map, None), GraphConfig(), reg_cfg)


@pytest.mark.slow
def test_global_registration_recovers_a_loop_the_estimate_has_lost(loop):
    """Two views of the corridor's closed end 2 s apart, with an estimate 1 m and 40° off:
    ICP from the estimate fails, FPFH + RANSAC then ICP finds the true relative pose."""
    rec, T_true, T_drift, kf, clouds = loop
    cfg = GraphConfig()
    i, j = 0, 1
    T_true_ij = np.linalg.inv(T_true[kf[i]]) @ T_true[kf[j]]
    lost = T_true_ij @ pose((0, np.radians(40.0), 0), (1.0, 0, 0.3))
    args = (cfg.loops, cfg.icp_sigma_m, cfg.icp_max_correspondence_m, cfg.degenerate_eigen)
    near = verify(LoopCandidate(i, j, "near", 0.0, lost), T_true[kf], clouds, *args)
    off = np.linalg.inv(T_true_ij) @ near.T_ij
    assert not near.accepted or np.linalg.norm(off[:3, 3]) > 0.2
    found = verify(LoopCandidate(i, j, "global", 0.0, lost), T_true[kf], clouds, *args)
    assert found.accepted, found.reason
    err = np.linalg.inv(T_true_ij) @ found.T_ij
    assert np.linalg.norm(err[:3, 3]) < 0.05 and np.degrees(Rotation.from_matrix(err[:3, :3]).magnitude()) < 1.0


@pytest.mark.slow
def test_globally_consistent_run_writes_a_complete_output(tmp_path):
    import json

    from tofmap.graph.run import write_loops
    from tofmap.pipeline import globally_consistent
    from tofmap.registration.methods import RegistrationConfig
    from tofmap.mapping.build import MapConfig
    from tofmap.registration.pipeline import register_recording
    from tofmap.run_files import write_run

    rec = open_recording(simulate("workspace", tmp_path / "ws", seed=2, frames=25, still_s=2.0))
    reg_cfg, map_cfg = RegistrationConfig(method=1), MapConfig(mesh="none")
    run = register_recording(rec, reg_cfg, map_cfg, progress=False)
    new, result = globally_consistent(rec, run, reg_cfg, map_cfg)
    summary = write_run(tmp_path / "out", new, rec, reg_cfg, map_cfg, 0.0)
    write_loops(tmp_path / "out" / "loops.json", result)
    assert "pose_graph" in summary["timings_s"] and any("pose graph:" in n for n in summary["notes"])
    doc = json.loads((tmp_path / "out" / "loops.json").read_text())
    assert doc["keyframes"][0] == 0 and len(doc["loops"]) == len(result.loops)
    header = (tmp_path / "out" / "frames.csv").read_text().splitlines()[0]
    assert "keyframe" in header and "loop_with" in header
    from tofmap import load_run
    loaded = load_run(tmp_path / "out")                    # the inspection tools read it as any run
    assert int(loaded.frames["keyframe"].sum()) == len(result.keyframes)


@pytest.mark.slow
def test_a_wrong_registration_step_the_navigation_disagrees_with_is_removed(loop):
    """The registration jumps 0.4 m sideways in one step (as ICP can in a fast turn) while
    the navigation does not: navigation and ICP are separate odometry edges, so the loop
    closures can undo the jump (summed onto the registered step, the jump would be as
    certain as the navigation)."""
    rec, T_true, T_drift, kf, clouds = loop
    cfg = GraphConfig()
    k = int(np.searchsorted(kf, 120))
    jump = pose((0, 0, 0), (0.0, 0.4, 0.0))                 # world-frame step at keyframe k
    T_reg = T_true.copy()
    T_reg[kf[k]:] = jump @ T_reg[kf[k]:]
    assert end_error(T_reg, T_true)[0] > 0.35
    # the noise the navigation's still calibration gave on a simulated recording (door-loop):
    # visual-odometry velocity density 1 mm/s/√Hz, so the navigation's step is certain
    calibrated = NavNoise(6.4e-5, 1.65e-4, 0.01, 0.00107, 0.0034, 0.05, source="calibration")
    res = optimise_keyframes(rec.frames.timestamps, T_reg, kf, clouds, cfg, nav_poses=T_true, nav_noise=calibrated)
    assert res.accepted_loops
    # (one odometry edge with the summed information left 4.0 cm and 0.86° here)
    metres, degrees = end_error(res.trajectory.matrices(), T_true)
    assert metres < 0.02 and degrees < 0.3


@pytest.mark.slow
def test_cli_register_global(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    rec = simulate("workspace", tmp_path / "ws", seed=2, frames=25, still_s=2.0)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, str(root / "cli.py"), "register", str(rec), "-o", str(out), "--method", "1",
                        "--mesh", "none", "--global"], capture_output=True, text=True, cwd=root)
    assert r.returncode == 0, r.stderr
    assert "pose graph:" in r.stdout and "loops.json" in r.stdout
    doc = json.loads((out / "loops.json").read_text())
    assert doc["keyframes"][0] == 0
    summary = json.loads((out / "summary.json").read_text())
    assert "pose_graph" in summary["timings_s"]
    assert "loop_with" in (out / "frames.csv").read_text().splitlines()[0]
    assert doc["walls"]["walls"] > 0 and any("wall directions:" in n for n in summary["notes"])
    assert "mapping" in summary["timings_s"] and (out / "map.ply").stat().st_size > 10_000  # mapped once, after
    cmd = [sys.executable, str(root / "cli.py"), "register", str(rec), "--method", "1", "--mesh", "none"]
    r = subprocess.run(cmd + ["-o", str(tmp_path / "plain"), "--global", "--no-walls"], capture_output=True, text=True,
                       cwd=root)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "plain" / "loops.json").read_text())["walls"]["edges"] == 0
    r = subprocess.run(cmd + ["-o", str(tmp_path / "bad"), "--no-walls"], capture_output=True, text=True, cwd=root)
    assert r.returncode == 2 and "--no-walls needs --global" in r.stderr


TUM_FR1 = SHARED / "tum_fr1_xyz_a"


@pytest.mark.skipif(not (TUM_FR1 / "depth.txt").exists(),
                    reason="../shared/data/tum_fr1_xyz_a not present (set TOFMAP_SHARED_DATA)")
def test_loop_icp_keeps_a_close_estimate_out_of_a_look_alike():
    """Real Kinect views 4 s apart (TUM fr1_xyz frames 260 and 380 at 224×171) from an
    estimate 2 cm and 0.5° off the truth: coarse to fine (0.3, 0.15, 0.08 m) alone ends
    24 cm away, at lower fitness at 0.08 m than ICP at 0.08 m alone; the verification's
    ICP keeps the latter."""
    from tofmap.frames.prepare import prepare_frame
    from tofmap.graph.loops import VERIFICATION_ICP, LoopConfig, refine_icp
    from tofmap.read.tum_rgbd import TumDepthFrames
    from tofmap.registration.aligner import Stage
    from tofmap.registration.icp import Open3dPointToPlane
    from tofmap.trajectory import read_tum

    frames = TumDepthFrames(TUM_FR1, resize_to=(224, 171))
    gt = read_tum(TUM_FR1 / "groundtruth.txt")
    fa, fb = frames[260], frames[380]
    Ta, Tb = gt.interpolate(np.array([fa.t, fb.t])).matrices()
    T_true = np.linalg.inv(Ta) @ Tb
    init = T_true @ pose(np.radians([0.5, 0.0, 0.0]), (0.02, 0.0, 0.0))
    target, source = prepare_frame(fa, FramePrepConfig()).cloud, prepare_frame(fb, FramePrepConfig()).cloud
    cfg = LoopConfig()

    def error_m(T):
        return float(np.linalg.norm((np.linalg.inv(T_true) @ T)[:3, 3]))

    stages = [Stage(d, cfg.icp_iterations) for d in cfg.icp_distances_m]
    T_c2f = Open3dPointToPlane(VERIFICATION_ICP).fit(source, target, init, stages).T  # without the fine-only run
    assert error_m(T_c2f) > 0.1                          # the look-alike the coarse stage leads to
    T, fitness, rmse = refine_icp(source, target, init, cfg)[:3]
    assert error_m(T) < 0.02 and fitness > 0.7 and rmse < 0.03


@pytest.mark.slow
def test_keyframes_kept_during_the_registration_are_those_picked_afterwards(tmp_path):
    """``tofmap.register`` with the graph keeps the keyframes as the registration hands over
    its final poses (segments stitched) and maps once, after the graph: the same graph
    result as keyframes re-read afterwards, and a full map."""
    from tofmap.graph.run import keyframe_collector, optimise_run
    from tofmap.pipeline import globally_consistent
    from tofmap.registration.methods import RegistrationConfig
    from tofmap.mapping.build import MapConfig
    from tofmap.registration.pipeline import register_recording

    rec = open_recording(simulate("workspace", tmp_path / "ws", seed=2, frames=40, still_s=2.0))
    reg_cfg, map_cfg = RegistrationConfig(method=4, segment=15), MapConfig(mesh="none")
    cfg = GraphConfig(keyframe_max_gap=3)
    collected = keyframe_collector(cfg)
    run = register_recording(rec, reg_cfg, map_cfg, progress=False, keyframes=collected, build_map=False)
    kf = select_keyframes(run.trajectory.matrices(), cfg.keyframe_max_gap, cfg.keyframe_translation_m,
                          cfg.keyframe_rotation_rad)
    assert sorted(collected.kept) == kf[:-1].tolist() or sorted(collected.kept) == kf.tolist()
    assert all(collected.get(int(k)) is not None for k in kf)          # the last frame too
    kept = optimise_run(rec, run, cfg, reg_cfg, collected=collected)
    reread = optimise_run(rec, run, cfg, reg_cfg)
    np.testing.assert_allclose(kept.trajectory.matrices(), reread.trajectory.matrices(), atol=1e-9)
    assert kept.walls == reread.walls and kept.walls["walls"] > 0
    new, _ = globally_consistent(rec, run, reg_cfg, map_cfg, cfg, collected=collected, map_built=False)
    assert "mapping" in new.timings_s and len(new.map_cloud().points) > 1000
