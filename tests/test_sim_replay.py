"""Hybrid recordings (``tofmap simulate replay``): a flight's navdata written unchanged, ToF
frames ray-cast at its motion-capture poses through the marker → body → camera chain,
dropouts marked. Checked on a synthetic ardrone_autonomy export whose answer is known (a
simulated flight with a marker turned on its body and a held dropout), and on the real one."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.io
from scipy.spatial.transform import Rotation

from tofmap.cli import main
from tofmap.errors import TofmapError
from tofmap.evaluation.navigation import evaluate_navigation
from tofmap.evaluation.trajectory import associate
from tofmap.nav.estimate import estimate_navigation
from tofmap.read.recording import open_recording
from tofmap.sim import SimConfig, simulate
from tofmap.sim.replay import DROPOUT_S, replay
from tofmap.trajectory import Trajectory, read_tum
from shared_data import SHARED

FLIGHT = SHARED / "ardrone2" / "getExpData7_24_8.mat"
#: the synthetic source's marker on its body (R_BM) and its held dropout (s after the start)
MARKER = Rotation.from_euler("ZYX", [93.0, 2.0, -1.5], degrees=True)
DROPOUT = (12.0, 12.4)
MOCAP_HZ = 120.0


def ardrone_export(sim_folder, path):
    """The simulated flight as ardrone_autonomy exports it: navdata in the export's units at
    the navdata times, OptiTrack at 120 Hz tracking a marker turned by ``MARKER`` on the
    body, its poses held (repeated exactly) through ``DROPOUT``."""
    rec = open_recording(sim_folder)
    tab = rec.navdata.table
    t = tab["t"].to_numpy()
    nav = {"stampTime": t, "recordTime": t,
           "rot": np.degrees(tab[["roll", "pitch", "yaw"]].to_numpy().T),
           "aLin": tab[["ax", "ay", "az"]].to_numpy().T / 9.80665,
           "vLin": tab[["vx", "vy", "vz"]].to_numpy().T * 1000.0,
           "altd": tab["altitude"].to_numpy() * 1000.0, "motor": np.zeros((4, len(t)))}
    imu = {"stampTime": t, "orient": np.tile([0, 0, 0, 1.0], (len(t), 1)).T,
           "vAng": tab[["gx", "gy", "gz"]].to_numpy().T}
    truth = rec.ground_truth
    t_ot = np.arange(truth.t[0], truth.t[-1], 1.0 / MOCAP_HZ)
    body = truth.interpolate(t_ot)
    # a motion-capture system's jitter (10 µm): a still body never repeats a pose exactly
    pos = body.positions + np.random.default_rng(0).normal(0.0, 1e-5, body.positions.shape)
    q = (body.rotations * MARKER).as_quat()
    held = (t_ot > truth.t[0] + DROPOUT[0]) & (t_ot < truth.t[0] + DROPOUT[1])
    first = np.flatnonzero(held)[0] - 1
    pos[held], q[held] = pos[first], q[first]
    ot = {"stampTime": t_ot, "pos": pos.T, "orient": q.T}
    scipy.io.savemat(path, {"topicsOut": {"ardroneNav": nav, "ardroneImu": imu, "optitrack": ot}})
    return path, truth


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay")
    cfg = SimConfig()
    sim = simulate("flight", root / "sim", seed=7, still_s=3.0, config=replace(
        cfg, camera=replace(cfg.camera, fps=0.2, write_amplitude=False)))  # the source's frames are not used
    source, truth = ardrone_export(sim, root / "flight.mat")
    out = replay(source, root / "hybrid", seed=2, frames=80)
    return {"source": source, "truth": truth, "hybrid": out, "root": root}


def test_the_navdata_are_written_unchanged(synthetic):
    src, hyb = open_recording(synthetic["source"]), open_recording(synthetic["hybrid"])
    a, b = src.navdata.table, hyb.navdata.table
    assert list(b.columns) == list(a.columns) and len(a) == len(b)
    np.testing.assert_allclose(b["t"], a["t"], rtol=0, atol=1e-6)        # the file's microseconds
    for name in a.columns[1:]:
        np.testing.assert_allclose(b[name], a[name], rtol=1e-14, atol=1e-14, err_msg=name)


def test_the_marker_body_camera_chain_is_the_true_one(synthetic):
    hyb = open_recording(synthetic["hybrid"])
    meta = hyb.meta["replay"]
    T_BM = np.asarray(meta["T_body_marker"])
    assert np.degrees((Rotation.from_matrix(T_BM[:3, :3]).inv() * MARKER).magnitude()) < 0.5
    shift = np.asarray(meta["mocap_to_scene_m"])
    gt = read_tum(synthetic["hybrid"] / "groundtruth.tum")
    truth = synthetic["truth"]
    inside = (gt.t > truth.t[0]) & (gt.t < truth.t[-1])
    held = (gt.t > truth.t[0] + DROPOUT[0] - 0.01) & (gt.t < truth.t[0] + DROPOUT[1] + 0.01)
    true_body = truth.interpolate(gt.t[inside & ~held])
    np.testing.assert_allclose(gt.positions[inside & ~held] - shift, true_body.positions, atol=6e-5)  # the jitter
    angle = np.degrees((gt.rotations[inside & ~held].inv() * true_body.rotations).magnitude())
    assert angle.max() < 0.5                                             # R_BM's estimate only
    # every frame shows the scene where its recorded pose says: points on the scene's surface
    import open3d as o3d
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(synthetic["hybrid"] / "scene.ply")))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    t_frames = hyb.frames.timestamps
    T_SC = gt.interpolate(t_frames).matrices() @ hyb.camera.T_body_camera
    for k in (0, 30, 79):
        pts = hyb.frames[k].points()
        world = pts @ T_SC[k][:3, :3].T + T_SC[k][:3, 3]
        d = scene.compute_distance(o3d.core.Tensor(world.astype(np.float32))).numpy()
        assert np.median(d) < 0.01, k


def test_frames_are_timed_at_the_rate_and_dropouts_are_marked_and_not_evaluated(synthetic):
    hyb = open_recording(synthetic["hybrid"])
    src = open_recording(synthetic["source"])
    t = hyb.frames.timestamps
    start = max(src.navdata.table["t"].iloc[0], src.ground_truth.t[0])
    np.testing.assert_allclose(t, start + (np.arange(80) + 0.5) / 5.0, atol=1e-6)
    meta = hyb.meta["replay"]
    t0 = synthetic["truth"].t[0]
    inside = [k for k, tk in enumerate(t) if t0 + DROPOUT[0] + DROPOUT_S / 2 < tk < t0 + DROPOUT[1] - DROPOUT_S / 2]
    assert inside and set(inside) <= set(meta["frames_in_mocap_dropouts"])
    assert all(t0 + DROPOUT[0] - 0.05 < t[k] < t0 + DROPOUT[1] + 0.05 for k in meta["frames_in_mocap_dropouts"])
    gt = read_tum(synthetic["hybrid"] / "groundtruth.tum")
    estimate = Trajectory(t, gt.interpolate(t).positions, gt.interpolate(t).rotations)
    matched, _ = associate(estimate, gt)                                 # as `tofmap evaluate` pairs them
    kept = set(np.flatnonzero(np.isin(t, matched.t)))
    assert kept == set(range(80)) - set(meta["frames_in_mocap_dropouts"])


def test_navigation_alone_errs_on_the_hybrid_as_on_its_source(synthetic):
    def attitude(rec, with_offset):
        nav = estimate_navigation(rec.navdata)
        t = nav.states["t"].to_numpy()
        return evaluate_navigation(t, nav.sources, nav.states[["x", "y", "z"]].to_numpy(), rec.ground_truth,
                                   with_body_offset=with_offset)

    src = attitude(open_recording(synthetic["source"]), True)
    hyb = attitude(open_recording(synthetic["hybrid"]), False)
    for axis in ("yaw", "pitch", "roll"):
        assert hyb["attitude"]["fused"][f"rmse_{axis}_deg"] == pytest.approx(
            src["attitude"]["fused"][f"rmse_{axis}_deg"], abs=0.01), axis
    assert hyb["position"]["position_rmse_m"] == pytest.approx(src["position"]["position_rmse_m"], abs=1e-3)


def test_a_source_without_ground_truth_or_an_existing_output_is_refused(synthetic, tmp_path):
    sim = synthetic["root"] / "sim"
    no_truth = tmp_path / "no_truth.mat"
    data = scipy.io.loadmat(synthetic["source"], squeeze_me=True, struct_as_record=False)["topicsOut"]
    scipy.io.savemat(no_truth, {"topicsOut": {"ardroneNav": {k: getattr(data.ardroneNav, k)
                                                             for k in data.ardroneNav._fieldnames},
                                              "ardroneImu": {k: getattr(data.ardroneImu, k)
                                                             for k in data.ardroneImu._fieldnames}}})
    with pytest.raises(TofmapError, match="no ground truth"):
        replay(no_truth, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    with pytest.raises(TofmapError):
        replay(synthetic["source"], synthetic["hybrid"], frames=2)      # a recording is never replaced unasked
    assert sim.exists()


def test_the_command_line(synthetic, tmp_path, capsys):
    main(["simulate", "replay", str(synthetic["source"]), str(tmp_path / "h"), "--frames", "3"])
    assert "wrote" in capsys.readouterr().out and len(open_recording(tmp_path / "h").frames) == 3
    for args, message in [(["simulate", "replay", str(synthetic["source"])], "replay takes SOURCE and OUT"),
                          (["simulate", "flight", str(tmp_path / "f"), "--scene", "room"], "--scene is for replay"),
                          (["simulate", "replay", str(synthetic["source"]), str(tmp_path / "g"), "--still", "2"],
                           "--still and --navdata-layout are for scenarios")]:
        with pytest.raises(SystemExit) as caught:
            main(args)
        assert caught.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.skipif(not FLIGHT.exists(), reason="../shared/data/ardrone2/getExpData7_24_8.mat not present")
@pytest.mark.slow
def test_the_real_flight_replays_with_its_own_navigation_errors(tmp_path):
    out = replay(FLIGHT, tmp_path / "hybrid", seed=1)
    hyb, src = open_recording(out), open_recording(FLIGHT)
    meta = hyb.meta["replay"]
    # the reader's finding: the rigid body's x axis about 90–95° about z from the drone's
    yaw = Rotation.from_matrix(np.asarray(meta["T_body_marker"])[:3, :3]).as_euler("ZYX", degrees=True)[0]
    assert 85 < abs(yaw) < 100
    assert len(hyb.frames) == 146 and meta["frames_in_mocap_dropouts"]   # the export's held poses
    navs = [estimate_navigation(r.navdata) for r in (src, hyb)]
    errors = [evaluate_navigation(n.states["t"].to_numpy(), n.sources, n.states[["x", "y", "z"]].to_numpy(),
                                  r.ground_truth, with_body_offset=r.format == "ardrone-mat")
              for n, r in zip(navs, (src, hyb))]
    for axis in ("yaw", "pitch", "roll"):
        assert errors[1]["attitude"]["fused"][f"rmse_{axis}_deg"] == pytest.approx(
            errors[0]["attitude"]["fused"][f"rmse_{axis}_deg"], abs=0.01)
    assert errors[1]["position"]["drift_percent"] == pytest.approx(errors[0]["position"]["drift_percent"], abs=0.01)
