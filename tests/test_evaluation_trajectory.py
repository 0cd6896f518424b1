"""Trajectory evaluation: alignment, ATE, RPE, drift, association, the OUT-folder
evaluation, and agreement with evo (optional)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tofmap.errors import TofmapError
from tofmap.evaluation.run import evaluate_run, format_evaluation
from tofmap.evaluation.trajectory import associate, ate, drift_percent, end_yaw_error_deg, rpe, umeyama
from tofmap.read.recording import DEFAULT_T_BODY_CAMERA
from tofmap.trajectory import Trajectory, read_tum, write_tum

TUM_GT = Path("/work/shared/data/tum_fr1_xyz_a/groundtruth.txt")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def loop(n=200, rate=20.0, t0=1.7e9) -> Trajectory:
    """A 3D loop (not planar, not collinear) with turning orientation, poses T_WC."""
    t = t0 + np.arange(n) / rate
    s = np.linspace(0, 2 * np.pi, n)
    pos = np.column_stack([3 * np.cos(s), 2 * np.sin(s), 1.5 + 0.3 * np.sin(2 * s)])
    rot = Rotation.from_euler("ZYX", np.column_stack([s, 0.1 * np.sin(3 * s), 0.05 * np.cos(s)]))
    return Trajectory(t, pos, rot)


def transformed(traj: Trajectory, R: Rotation, t, s=1.0) -> Trajectory:
    return Trajectory(traj.t.copy(), s * R.apply(traj.positions) + t, R * traj.rotations)


def noisy(traj: Trajectory, seed=0, sigma_m=0.02, sigma_deg=0.5) -> Trajectory:
    rng = np.random.default_rng(seed)
    pos = traj.positions + np.cumsum(rng.normal(0, sigma_m, traj.positions.shape), axis=0) * 0.3 \
        + rng.normal(0, sigma_m, traj.positions.shape)
    rot = Rotation.from_rotvec(np.radians(rng.normal(0, sigma_deg, (len(traj), 3)))) * traj.rotations
    return Trajectory(traj.t.copy(), pos, rot)


R_KNOWN = Rotation.from_euler("ZYX", [40, -10, 25], degrees=True)
T_KNOWN = np.array([1.0, -2.0, 0.5])


# ---------------------------------------------------------------- umeyama, ATE

@pytest.mark.parametrize("with_scale, scale", [(False, 1.0), (True, 2.5)])
def test_umeyama_recovers_transform(with_scale, scale):
    src = np.random.default_rng(1).normal(size=(50, 3))
    dst = scale * R_KNOWN.apply(src) + T_KNOWN
    R, t, s = umeyama(src, dst, with_scale=with_scale)
    np.testing.assert_allclose(R, R_KNOWN.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(t, T_KNOWN, atol=1e-12)
    assert s == pytest.approx(scale, abs=1e-12)


def test_umeyama_rejects_collinear_points():
    src = np.outer(np.arange(10.0), [1, 2, 3])
    with pytest.raises(ValueError, match="degenerate"):
        umeyama(src, src)


def test_umeyama_rejects_a_point_blurred_by_float_noise():
    """A camera turning in place: one position up to 1e-16 m. The cross-covariance's
    singular values are then all noise of one size, so only the sets' own spread shows it."""
    rng = np.random.default_rng(3)
    est = rng.normal(scale=0.05, size=(40, 3))             # an estimate that wanders
    truth = np.array([0.3, -1.0, 1.2]) + 1e-16 * rng.normal(size=(40, 3))
    with pytest.raises(ValueError, match="degenerate"):
        umeyama(est, truth)


def test_evaluate_run_turning_in_place_aligns_centroids(tmp_path):
    """One true camera position (float noise aside): the ATE takes the translation-only
    alignment, the SE(3) optimum there, i.e. the estimate's RMS spread about its centroid."""
    rng = np.random.default_rng(5)
    t = np.arange(60) * 0.2
    yaw = np.radians(np.linspace(0, 300, 60))
    rot = Rotation.from_euler("z", yaw[:, None])
    gt = Trajectory(t, np.array([1.0, 2.0, 1.5]) + 1e-16 * rng.normal(size=(60, 3)), rot)
    est_p = np.cumsum(rng.normal(scale=0.004, size=(60, 3)), axis=0)
    write_tum(tmp_path / "gt.tum", gt)
    out = tmp_path / "run"
    out.mkdir()
    write_tum(out / "trajectory.tum", Trajectory(t, est_p, rot))
    ev = evaluate_run(out, tmp_path / "gt.tum", gt_frame="camera", plot=False, mode="associate")
    assert ev["ate"]["alignment"]["method"] == "translation"
    spread = np.sqrt(((est_p - est_p.mean(axis=0)) ** 2).sum(axis=1).mean())
    assert ev["ate_rmse_m"] == pytest.approx(spread, rel=1e-6)
    assert "translation-only" in "\n".join(format_evaluation(ev))


def test_ate_of_rigid_copy():
    gt = loop()
    est = transformed(gt, R_KNOWN, T_KNOWN)
    res = ate(est, gt, align="se3")
    assert res["rmse"] < 1e-9 and res["max"] < 1e-9 and res["poses"] == len(gt)
    np.testing.assert_allclose(res["alignment"]["rotation"], R_KNOWN.inv().as_matrix(), atol=1e-9)
    assert ate(est, gt, align="none")["rmse"] > 1.0
    assert ate(est, gt, align="first")["rmse"] < 1e-9  # a rigid copy is also aligned by its first pose
    scaled = transformed(gt, R_KNOWN, T_KNOWN, s=0.8)
    assert ate(scaled, gt, align="se3")["rmse"] > 0.1
    sim = ate(scaled, gt, align="sim3")
    assert sim["rmse"] < 1e-9 and sim["alignment"]["scale"] == pytest.approx(1 / 0.8)


def test_ate_statistics_of_constant_offset():
    gt = loop()
    est = Trajectory(gt.t, gt.positions + [0.3, 0.0, 0.4], gt.rotations)
    res = ate(est, gt, align="none")
    for key in ("rmse", "mean", "median", "min", "max"):
        assert res[key] == pytest.approx(0.5)
    assert res["std"] == pytest.approx(0.0, abs=1e-12)


# ---------------------------------------------------------------- RPE, drift

def test_rpe_constant_step_error():
    """Each estimated step is the true step followed by a fixed error pose D: E_i = D."""
    gt = loop(n=100)
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec([0, 0, np.radians(0.7)]).as_matrix()
    D[:3, 3] = [0.01, -0.02, 0.0]
    Q = gt.matrices()
    P = [np.eye(4)]
    for k in range(1, len(gt)):
        P.append(P[-1] @ np.linalg.inv(Q[k - 1]) @ Q[k] @ D)
    est = Trajectory.from_matrices(gt.t, np.array(P))
    res = rpe(est, gt, delta=1, unit="frames")
    assert res["pairs"] == len(gt) - 1
    for key in ("rmse", "mean", "median", "min", "max"):
        assert res["translation"][key] == pytest.approx(np.hypot(0.01, 0.02), abs=1e-9)
        assert res["rotation"][key] == pytest.approx(0.7, abs=1e-9)
    assert rpe(est, gt, delta=3, all_pairs=True)["pairs"] == len(gt) - 3
    assert rpe(est, gt, delta=3)["pairs"] == len(range(0, len(gt), 3)) - 1


def test_rpe_invariant_to_rigid_transform_and_units():
    gt = loop()
    est = noisy(gt)
    a = rpe(est, gt)
    b = rpe(transformed(est, R_KNOWN, T_KNOWN), gt)
    assert a["translation"]["rmse"] == pytest.approx(b["translation"]["rmse"], rel=1e-9)
    assert a["rotation"]["rmse"] == pytest.approx(b["rotation"]["rmse"], rel=1e-9)
    # 20 Hz: 0.5 s is 10 frames
    sec = rpe(gt, gt, delta=0.5, unit="seconds")
    assert sec["pairs"] == len(range(0, len(gt), 10)) - 1 and sec["translation"]["max"] < 1e-12
    assert rpe(est, gt, delta=1.0, unit="meters")["pairs"] > 5
    with pytest.raises(ValueError):
        rpe(est, gt, delta=1.5, unit="frames")


def test_drift_percent_of_linear_drift():
    t = np.arange(101) * 0.1
    truth = np.column_stack([t, np.zeros_like(t), np.zeros_like(t)])  # 10 m along x
    gt = Trajectory(t, truth, Rotation.identity(len(t)))
    drifted = truth + np.column_stack([np.zeros_like(t), 0.02 * t, np.zeros_like(t)])  # 0.2 m at the end
    est = transformed(Trajectory(t, drifted, Rotation.identity(len(t))), R_KNOWN, T_KNOWN)
    assert drift_percent(est, gt) == pytest.approx(2.0, rel=1e-9)   # first-pose alignment
    assert drift_percent(est, gt, align="none") > 10
    still = Trajectory(t, np.zeros((len(t), 3)), Rotation.identity(len(t)))
    assert drift_percent(still, still) is None


# ---------------------------------------------------------------- association

def ramp_gt(gap=None) -> Trajectory:
    """100 Hz ground truth moving 1 m/s along x and turning 1 rad/s about z."""
    t = np.round(np.arange(0.0, 1.0, 0.01), 10)
    if gap is not None:
        t = t[(t < gap[0]) | (t > gap[1])]
    return Trajectory(t, np.column_stack([t, 0 * t, 0 * t]), Rotation.from_rotvec(np.outer(t, [0, 0, 1])))


def at_times(t) -> Trajectory:
    t = np.asarray(t, float)
    return Trajectory(t, np.zeros((len(t), 3)), Rotation.identity(len(t)))


def test_associate_nearest_one_to_one():
    gt = ramp_gt()
    e, g = associate(at_times([0.101, 0.104, 0.5, 2.0]), gt, max_dt=0.01, mode="associate")
    np.testing.assert_allclose(e.t, [0.101, 0.104, 0.5])
    np.testing.assert_allclose(g.t, [0.10, 0.11, 0.5])  # 0.10 is taken by the closer 0.101
    np.testing.assert_allclose(g.positions[:, 0], g.t)
    e, g = associate(at_times([0.2, 0.3]), gt, max_dt=0.001, offset=0.05, mode="associate")
    np.testing.assert_allclose(e.t, [0.2, 0.3])
    np.testing.assert_allclose(g.t, [0.25, 0.35])
    e, g = associate(at_times([0.2055]), gt, max_dt=0.004, mode="associate")
    assert len(e) == len(g) == 0


def test_associate_interpolate():
    gt = ramp_gt(gap=(0.4, 0.6))
    e, g = associate(at_times([0.1234, 0.5, 0.3, 2.0]), gt, offset=0.01)
    np.testing.assert_allclose(e.t, [0.1234, 0.3])       # 0.51 is in a 0.2 s gap, 2.01 outside
    np.testing.assert_allclose(g.t, [0.1334, 0.31])
    np.testing.assert_allclose(g.positions[:, 0], [0.1334, 0.31], atol=1e-12)
    np.testing.assert_allclose(g.rotations.magnitude(), [0.1334, 0.31], atol=1e-12)
    with pytest.raises(ValueError):
        associate(at_times([0.1]), gt, mode="nearest")


# ---------------------------------------------------------------- evaluate_run

def camera_run(tmp_path, gt_cam: Trajectory, est: Trajectory) -> Path:
    out = tmp_path / "out"
    write_tum(out / "trajectory.tum", est, comment="estimate, world <- camera")
    write_tum(tmp_path / "gt.tum", gt_cam, comment="ground truth, world <- camera")
    return out


def test_evaluate_run_writes_json_and_plot(tmp_path):
    dense = loop(n=800, rate=200.0)                       # 200 Hz ground truth
    t_est = np.r_[dense.t[::40] + 0.001, dense.t[-1] + 0.1]  # 5 Hz; the last frame is past the ground truth
    est = Trajectory(t_est, *_at(dense, np.minimum(t_est, dense.t[-1])))
    est = transformed(noisy(est, sigma_m=0.01), R_KNOWN, T_KNOWN)  # the estimate's own world
    out = camera_run(tmp_path, dense, est)
    d = evaluate_run(out, tmp_path / "gt.tum")
    on_disk = json.loads((out / "evaluation.json").read_text())
    assert on_disk == d
    for key in ("ate_rmse_m", "rpe_trans_rmse_m", "rpe_rot_rmse_deg", "drift_percent", "frames_evaluated"):
        assert key in d
    assert d["frames_evaluated"] == len(est) - 1 and d["frames_estimated"] == len(est)
    assert 0.001 < d["ate_rmse_m"] < 0.1
    assert d["ate"]["alignment"]["method"] == "se3" and d["drift"]["alignment"] == "first"
    png = (out / "trajectory_top.png").read_bytes()
    assert png[:8] == PNG_SIGNATURE and len(png) > 5000
    lines = format_evaluation(d)
    assert any("ATE" in s for s in lines) and any("RPE" in s for s in lines)
    assert not list(out.glob(".*tmp*"))                   # atomic writes leave nothing behind
    d2 = evaluate_run(out, dense, plot=False, mode="associate")
    assert d2["plot"] is None and d2["frames_evaluated"] == len(est) - 1


def _at(traj: Trajectory, t):
    i = traj.interpolate(t)
    return i.positions, i.rotations


def test_evaluate_run_body_ground_truth(tmp_path):
    """Ground truth world <- body on the navdata clock, estimate = the true camera poses
    on the camera clock (offset 12 ms): after conversion and offset the errors vanish."""
    body = loop(n=800, rate=200.0)
    T_BC = np.array(DEFAULT_T_BODY_CAMERA)
    T_BC[:3, 3] = [0.1, 0.0, -0.05]
    t_nav = body.t[5:-5:40]
    cam = Trajectory.from_matrices(t_nav + 0.012, body.interpolate(t_nav).matrices() @ T_BC)
    out = tmp_path / "out"
    write_tum(out / "trajectory.tum", cam)
    write_tum(tmp_path / "groundtruth.tum", body, comment="world <- body")
    d = evaluate_run(out, tmp_path / "groundtruth.tum", gt_frame="body", T_body_camera=T_BC, time_offset=0.012)
    assert d["frames_evaluated"] == len(cam)
    assert d["ate_rmse_m"] < 1e-5 and d["rpe_trans_rmse_m"] < 1e-5 and d["rpe_rot_rmse_deg"] < 1e-3
    assert d["drift"]["end_error_m"] < 1e-5 and d["drift"]["end_yaw_error_deg"] < 1e-4
    assert np.allclose(d["drift"]["T_gt_est"], np.eye(4), atol=1e-5)
    wrong = evaluate_run(out, tmp_path / "groundtruth.tum", gt_frame="body", time_offset=0.012, plot=False)
    assert wrong["rpe_rot_rmse_deg"] < 1e-3 and wrong["rpe_trans_rmse_m"] > 1e-3  # lever arm ignored
    as_camera = evaluate_run(out, tmp_path / "groundtruth.tum", time_offset=0.012, plot=False)
    assert as_camera["rpe_rot_rmse_deg"] > 1.0                                     # frames not converted
    assert as_camera["drift"]["end_yaw_error_deg"] is None                        # no body to take a yaw of


def test_end_yaw_error_is_the_last_body_yaw_after_first_pose_alignment():
    """The estimate in another world (rotated, tilted, shifted), its last body pose turned
    2.5° more about the vertical than the truth, its lever arm kept: 2.5°, whatever the world."""
    gt = loop(n=50)
    T_BC = np.array(DEFAULT_T_BODY_CAMERA)
    T_BC[:3, 3] = [0.1, 0.0, -0.05]
    body = gt.matrices() @ np.linalg.inv(T_BC)
    body[-1, :3, :3] = Rotation.from_euler("z", 2.5, degrees=True).as_matrix() @ body[-1, :3, :3]  # Rz·R_WB
    other = np.eye(4)
    other[:3, :3] = Rotation.from_euler("ZYX", [70, 5, -3], degrees=True).as_matrix()
    other[:3, 3] = [4.0, -1.0, 0.3]
    est = Trajectory.from_matrices(gt.t, other @ body @ T_BC)
    assert end_yaw_error_deg(est, gt, T_BC) == pytest.approx(2.5, abs=1e-9)
    assert end_yaw_error_deg(gt, gt, T_BC) == pytest.approx(0.0, abs=1e-9)


def test_evaluate_run_errors(tmp_path):
    gt = loop()
    with pytest.raises(TofmapError, match="trajectory.tum"):
        evaluate_run(tmp_path / "missing", gt)
    out = camera_run(tmp_path, gt, gt)
    with pytest.raises(TofmapError, match="nope.tum"):
        evaluate_run(out, tmp_path / "nope.tum")
    late = Trajectory(gt.t + 1000.0, gt.positions, gt.rotations)
    with pytest.raises(TofmapError, match=r"trajectory\.tum: no estimated pose matches"):
        evaluate_run(out, late)
    short = Trajectory(np.r_[gt.t[-1] - 0.01, gt.t[-1]], gt.positions[-2:], gt.rotations[-2:])  # 10 ms of truth
    with pytest.raises(TofmapError, match="only 1 estimated pose"):
        evaluate_run(out, short)
    with pytest.raises(TofmapError, match="rigid"):
        evaluate_run(out, gt, gt_frame="body", T_body_camera=np.eye(3))
    assert not (out / "evaluation.json").exists()


# ---------------------------------------------------------------- evo (optional, GPL: test only)

def _evo(traj: Trajectory):
    from evo.core.trajectory import PoseTrajectory3D

    q = traj.rotations.as_quat()
    return PoseTrajectory3D(traj.positions.copy(), q[:, [3, 0, 1, 2]], traj.t.copy())


def _evo_metrics(est: Trajectory, gt: Trajectory, max_diff: float):
    import copy

    from evo.core import metrics, sync

    ref_e, est_e = sync.associate_trajectories(_evo(gt), _evo(est), max_diff=max_diff)
    out = {"n": est_e.num_poses, "est_t": est_e.timestamps, "ref_t": ref_e.timestamps}
    for relation in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_deg):
        m = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames)
        m.process_data((ref_e, est_e))
        out[f"rpe_{relation.name}"] = m.get_all_statistics()
    m = metrics.RPE(metrics.PoseRelation.translation_part, delta=0.5, delta_unit=metrics.Unit.meters, all_pairs=True)
    m.process_data((ref_e, est_e))
    out["rpe_meters_all"] = m.get_all_statistics()
    for name, scale in (("se3", False), ("sim3", True)):
        aligned = copy.deepcopy(est_e)
        aligned.align(ref_e, correct_scale=scale)
        m = metrics.APE(metrics.PoseRelation.translation_part)
        m.process_data((ref_e, aligned))
        out[f"ate_{name}"] = m.get_all_statistics()
    return out


def _compare_with_evo(est: Trajectory, gt: Trajectory, max_diff: float = 0.01):
    ev = _evo_metrics(est, gt, max_diff)
    e, g = associate(est, gt, max_dt=max_diff, mode="associate")
    assert len(e) == ev["n"] > 10
    np.testing.assert_array_equal(e.t, ev["est_t"])
    np.testing.assert_array_equal(g.t, ev["ref_t"])
    stats = ("rmse", "mean", "median", "std", "min", "max")
    for align in ("se3", "sim3"):
        ours = ate(e, g, align=align)
        for k in stats:
            assert ours[k] == pytest.approx(ev[f"ate_{align}"][k], abs=1e-6), (align, k)
    r = rpe(e, g, delta=1, unit="frames")
    r_m = rpe(e, g, delta=0.5, unit="meters", all_pairs=True)
    for k in stats:
        assert r["translation"][k] == pytest.approx(ev["rpe_translation_part"][k], abs=1e-6), k
        assert r["rotation"][k] == pytest.approx(ev["rpe_rotation_angle_deg"][k], abs=1e-6), k
        assert r_m["translation"][k] == pytest.approx(ev["rpe_meters_all"][k], abs=1e-6), k
    return ev


def test_matches_evo_synthetic():
    pytest.importorskip("evo")
    gt = loop(n=2000, rate=100.0)
    rng = np.random.default_rng(3)
    t_est = gt.t[10:-10:3] + rng.uniform(-0.004, 0.004, len(gt.t[10:-10:3]))   # ~33 Hz, jittered
    est = transformed(noisy(Trajectory(t_est, *_at(gt, t_est)), seed=4), R_KNOWN, T_KNOWN, s=1.05)
    _compare_with_evo(est, gt)


def test_matches_evo_tum_fr1_xyz():
    pytest.importorskip("evo")
    if not TUM_GT.exists():
        pytest.skip(f"{TUM_GT} not available")
    gt = read_tum(TUM_GT)
    sub = Trajectory(gt.t[::3] + 0.002, gt.positions[::3], gt.rotations[::3])   # 30 Hz-ish, shifted 2 ms
    est = transformed(noisy(sub, seed=5, sigma_m=0.005, sigma_deg=0.3), R_KNOWN, T_KNOWN)
    ev = _compare_with_evo(est, gt)
    assert ev["ate_se3"]["rmse"] > 0.005


# ---------------------------------------------------------------- evaluate_against_recording
def test_ground_truth_file_and_frame_come_from_the_recording(tmp_path):
    from types import SimpleNamespace

    from tofmap.evaluation.run import ground_truth_file, ground_truth_frame

    (tmp_path / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n")
    (tmp_path / "truth.tum").write_text("# ground truth: world <- body\n")
    rec = SimpleNamespace(path=tmp_path, meta={})
    assert ground_truth_file(rec) == tmp_path / "groundtruth.txt"
    assert ground_truth_frame(tmp_path / "groundtruth.txt") == "camera"
    rec.meta = {"ground_truth": {"file": "truth.tum"}}  # recording.toml [ground_truth] file wins
    assert ground_truth_file(rec) == tmp_path / "truth.tum" and ground_truth_frame(tmp_path / "truth.tum") == "body"
    rec.meta = {"ground_truth": {"file": "gone.tum"}}
    assert ground_truth_file(rec) is None
    with pytest.raises(TofmapError, match="cannot read the ground truth"):
        ground_truth_frame(tmp_path / "gone.tum")


def test_evaluate_against_recording_takes_everything_from_the_run_s_recording(tmp_path):
    from demo_runs import DEMO, copy_run, demo_run
    from tofmap.evaluation.run import evaluate_against_recording
    from tofmap.read.recording import open_recording

    out = copy_run(demo_run(method=1), tmp_path / "run")
    stored = json.loads((out / "evaluation.json").read_text())
    d = evaluate_against_recording(out, scene=None, plot=False)  # the recording from summary.json
    rec = open_recording(DEMO)
    assert d["compared"]["ground_truth"] == str(DEMO / "groundtruth.tum")
    assert d["compared"]["ground_truth_frame"] == "body" and d["compared"]["time_offset_s"] == rec.camera_offset_s
    np.testing.assert_allclose(d["compared"]["T_body_camera"], rec.camera.T_body_camera)
    assert d["ate_rmse_m"] == stored["ate_rmse_m"] and "map" not in d and d["notes"] == []
    # the recording moved away: the ground truth must be given; default mounting, offset 0, said so
    s = json.loads((out / "summary.json").read_text())
    (out / "summary.json").write_text(json.dumps(s | {"recording": str(tmp_path / "gone")}))
    with pytest.raises(TofmapError, match="cannot tell the run's recording"):
        evaluate_against_recording(out, plot=False)
    d = evaluate_against_recording(out, ground_truth=DEMO / "groundtruth.tum", plot=False)
    assert d["compared"]["time_offset_s"] == 0.0 and d["compared"]["ground_truth_frame"] == "body"
    assert d["notes"] == [f"the recording {tmp_path / 'gone'} is not there: default camera mounting, clock offset 0 s"]
    assert f"note: {d['notes'][0]}" in format_evaluation(d)


def test_a_tum_file_never_writes_a_negative_zero(tmp_path):
    """A residue of −1e-19 m (a pose graph's correction of the anchored first pose) and its
    +1e-19 twin write the same bytes; −0.6 µm still keeps its sign."""
    from tofmap.trajectory import Trajectory, read_tum, write_tum

    texts = []
    for x in (-1e-19, 1e-19):
        T = np.eye(4)
        T[:3, 3] = [x, -6e-7, 2.0]
        write_tum(tmp_path / "t.tum", Trajectory.from_matrices(np.array([1.0]), T[None]))
        texts.append((tmp_path / "t.tum").read_text())
    assert texts[0] == texts[1]
    assert texts[0].splitlines()[-1].split()[1:4] == ["0.000000", "-0.000001", "2.000000"]
    np.testing.assert_allclose(read_tum(tmp_path / "t.tum").positions, [[0.0, -1e-6, 2.0]])
