"""ROS bags (tofmap.read.rosbag, written by tofmap.sim.rosbag): frames read lazily and
exactly, Navdata/Imu/pose topics in SI, topic selection, bad bags in one line, and the
same trajectory and navigation as the folder or .mat they were written from."""
import json
import pickle
import shutil
import types
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from shared_data import SHARED
from tofmap.cli import main
from tofmap.errors import TofmapError
from tofmap.nav.estimate import estimate_navigation
from tofmap.read.navdata_text import NavData, write_navdata_text
from tofmap.read.recording import open_recording
from tofmap.read.rosbag import cloud_frame, open_rosbag, parse_topics
from tofmap.sim import sensors
from tofmap.sim.record import simulate
from tofmap.sim.rosbag import write_rosbag
from tofmap.trajectory import read_tum

TUM = SHARED / "tum_fr1_xyz_a"
ARDRONE = SHARED / "ardrone2" / "getExpData7_24_8.mat"
IMU_COLUMNS = ["t", "ax", "ay", "az", "gx", "gy", "gz"]


def run(*args) -> None:
    main([str(a) for a in args])


def one_line_error(capsys, *args) -> str:
    with pytest.raises(SystemExit) as exc:
        run(*args)
    assert exc.value.code != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    """8 simulated frames whose navdata is the IMU's (t, ax ay az, gx gy gz: float64 in a
    bag's sensor_msgs/Imu as in navdata.txt)."""
    rec = simulate("workspace", tmp_path_factory.mktemp("sim") / "rec", seed=4, frames=8, still_s=2)
    table = open_recording(rec).navdata.table[IMU_COLUMNS]
    write_navdata_text(rec / "navdata.txt", table, sensors.FILE_UNITS)
    return rec


@pytest.fixture(scope="module")
def bags(sim, tmp_path_factory) -> dict:
    """The simulation as a ROS1 bag of PointCloud2, a ROS2 MCAP bag of PointCloud2 and a
    ROS2 sqlite3 bag of depth images, each beside a copy of its recording.toml."""
    rec = open_recording(sim)
    out = {}
    for name, kw in (("ros1.bag", dict(ros=1)), ("mcap", dict(ros=2, storage="mcap")),
                     ("db3", dict(ros=2, frames_as="depth"))):
        folder = tmp_path_factory.mktemp(name.replace(".", "_"))
        path = write_rosbag(rec, folder / name, **kw)
        shutil.copy(sim / "recording.toml", (path if path.is_dir() else folder) / "recording.toml")
        out[name] = path
    return out


def test_frames_are_read_lazily_and_exactly_in_any_order(sim, bags):
    folder = open_recording(sim)
    for name, path in bags.items():
        rec = open_recording(path)
        assert rec.format == "rosbag" and rec.report.lines() == []
        np.testing.assert_array_equal(rec.frames.timestamps, folder.frames.timestamps)
        source = pickle.loads(pickle.dumps(rec.frames))  # as the prefetch worker gets it: no open reader
        for i in (5, 6, 2, 7, 0, 1):
            a, b = folder.frames[i], source[i]
            np.testing.assert_array_equal(a.xyz, b.xyz, err_msg=f"{name} frame {i}")
            if name != "db3":  # depth images carry no confidence or amplitude
                np.testing.assert_array_equal(a.confidence, b.confidence)
                np.testing.assert_array_equal(a.amplitude, b.amplitude)
        pd.testing.assert_frame_equal(rec.navdata.table[IMU_COLUMNS], folder.navdata.table[IMU_COLUMNS])
        gt, truth = rec.ground_truth, folder.ground_truth
        np.testing.assert_array_equal(gt.t, truth.t)
        np.testing.assert_allclose(gt.positions, truth.positions, atol=1e-12)
    assert open_recording(bags["db3"]).camera.fx == folder.camera.fx  # from the bag's CameraInfo


@pytest.mark.slow
def test_bag_and_folder_register_to_the_same_trajectory(sim, bags, tmp_path):
    run("register", sim, "-o", tmp_path / "folder", "--method", "4", "--mesh", "none")
    ref = read_tum(tmp_path / "folder" / "trajectory.tum")
    for name in ("ros1.bag",):
        run("register", bags[name], "-o", tmp_path / name, "--method", "4", "--mesh", "none")
        got = read_tum(tmp_path / name / "trajectory.tum")
        np.testing.assert_array_equal(got.t, ref.t)
        assert np.abs(got.positions - ref.positions).max() <= 1e-9, name
        assert (got.rotations * ref.rotations.inv()).magnitude().max() <= 1e-9, name


def _navdata_recording(table: pd.DataFrame):
    nav = NavData(table=table, units={}, file_units={})
    return types.SimpleNamespace(path=Path("table"), frames=None, navdata=nav, ground_truth=None)


def test_navdata_and_imu_fields_are_converted_to_si(tmp_path):
    t = 1_600_000_000.0 + np.arange(4) * 0.005
    table = pd.DataFrame({"t": t, "state": 3.0, "roll": np.radians(10.0), "pitch": np.radians(-5.0),
                          "yaw": np.radians(170.0), "ax": 9.80665, "ay": 0.0, "az": -9.80665, "vx": 1.0, "vy": -0.25,
                          "vz": 0.0, "altitude": 1.5, "gx": 0.1, "gy": -0.2, "gz": np.arange(4) * 0.01})
    bag = write_rosbag(_navdata_recording(table), tmp_path / "nav.bag")
    nav = open_rosbag(bag).navdata
    got = nav.table
    np.testing.assert_array_equal(got["t"], t)
    for name, value, tol in (("state", 3, 0), ("roll", np.radians(10.0), 1e-7), ("pitch", np.radians(-5.0), 1e-7),
                             ("yaw", np.radians(170.0), 1e-7), ("ax", 9.80665, 1e-6), ("az", -9.80665, 1e-6),
                             ("vx", 1.0, 1e-9), ("vy", -0.25, 1e-9), ("altitude", 1.5, 0)):
        np.testing.assert_allclose(got[name], value, atol=tol, err_msg=name)
    np.testing.assert_array_equal(got["gz"], table["gz"])  # the Imu's float64, at the Navdata times
    assert nav.units["roll"] == "rad" and nav.file_units["roll"] == "deg" and nav.file_units["altitude"] == "mm"
    imu_only = write_rosbag(_navdata_recording(table[IMU_COLUMNS]), tmp_path / "imu.bag")
    assert list(open_rosbag(imu_only).navdata.table.columns) == IMU_COLUMNS


def _cloud_message(fields, data, height, width, step):
    field = [types.SimpleNamespace(name=n, offset=o, datatype=d, count=1) for n, o, d in fields]
    return types.SimpleNamespace(fields=field, is_bigendian=False, point_step=step, row_step=step * width,
                                 height=height, width=width, data=np.frombuffer(data, dtype=np.uint8))


def test_pico_flexx_driver_cloud_fields():
    """x y z noise float32, intensity uint16, gray uint8 (point_step 19, as pico_flexx_driver
    publishes), organised 2 × 3 with a NaN point, and the same points unorganised."""
    dtype = np.dtype({"names": ["x", "y", "z", "noise", "intensity", "gray"],
                      "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "u1"], "offsets": [0, 4, 8, 12, 16, 18],
                      "itemsize": 19})
    pts = np.zeros(6, dtype)
    pts["x"], pts["y"], pts["z"] = np.arange(6), -np.arange(6), 1.0 + np.arange(6)
    pts["z"][4] = np.nan
    pts["intensity"] = 1000 + np.arange(6)
    fields = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("noise", 12, 7), ("intensity", 16, 4), ("gray", 18, 2)]
    frame = cloud_frame(_cloud_message(fields, pts.tobytes(), 2, 3, 19), 0, 1.0, "test")
    assert frame.organised and frame.shape == (2, 3) and frame.confidence is None
    assert frame.valid.sum() == 5 and np.isnan(frame.xyz[1, 1]).all()
    np.testing.assert_array_equal(frame.amplitude.ravel(), 1000 + np.arange(6))
    np.testing.assert_array_equal(frame.xyz[0, 2], [2.0, -2.0, 3.0])
    flat = cloud_frame(_cloud_message(fields, pts.tobytes(), 1, 6, 19), 0, 1.0, "test")
    assert not flat.organised and flat.points().shape == (5, 3)
    with pytest.raises(TofmapError, match="no field z"):
        cloud_frame(_cloud_message(fields[:2], pts.tobytes(), 2, 3, 19), 3, 1.0, "b.bag")


def test_topics_are_named_or_found_by_type(sim, bags, tmp_path, capsys):
    assert parse_topics("frames=/a, navdata=/b") == {"frames": "/a", "navdata": "/b"}
    with pytest.raises(TofmapError, match="unknown role 'depth'"):
        parse_topics("depth=/x")
    with pytest.raises(TofmapError, match=r"role 'frames' given twice \(/a, /b\)"):
        parse_topics("frames=/a,frames=/b")
    with pytest.raises(TofmapError, match="expected ROLE=/topic"):
        parse_topics("")
    rec = open_recording(sim)
    two = write_rosbag(rec, tmp_path / "two.bag", topics={"frames": "/cam_a/points"})
    err = one_line_error(capsys, "info", two, "--topics", "frames=/pico_flexx/points")
    assert "no such topic in the bag; its topics: /ardrone/imu (sensor_msgs/msg/Imu)" in err
    err = one_line_error(capsys, "info", two, "--topics", "frames=/ardrone/imu")
    assert "the topic is sensor_msgs/msg/Imu, a frames topic is sensor_msgs/msg/PointCloud2 or" in err
    run("info", two, "--topics", "frames=/cam_a/points,imu=/ardrone/imu")
    assert "8 frames" in capsys.readouterr().out
    err = one_line_error(capsys, "info", sim, "--topics", "frames=/x")
    assert "topics (--topics) are for ROS bags" in err
    err = one_line_error(capsys, "info", two, "--navdata-profile", "psdrone")
    assert "--navdata-profile) is for navdata logs, and this recording ('rosbag' layout) reads none" in err


def test_bad_bags_get_one_line(sim, bags, tmp_path, capsys):
    (tmp_path / "text.bag").write_text("not a bag\n")
    assert "text.bag: not a readable ROS1 bag (File magic is invalid)" in one_line_error(
        capsys, "info", tmp_path / "text.bag")
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bags["ros1.bag"].read_bytes()[:200_000])
    assert "index is damaged or missing (cut short while recording?): `rosbag reindex` it" in one_line_error(
        capsys, "info", cut)
    mcap = next(bags["mcap"].glob("*.mcap"))
    (tmp_path / "cut.mcap").write_bytes(mcap.read_bytes()[:200_000])
    assert "cut.mcap: not a readable ROS2 bag" in one_line_error(capsys, "info", tmp_path / "cut.mcap")
    (tmp_path / "no_metadata").mkdir()
    (tmp_path / "no_metadata" / mcap.name).write_bytes(mcap.read_bytes())
    err = one_line_error(capsys, "info", tmp_path / "no_metadata")
    assert f"ROS bag file(s) ({mcap.name}) but no metadata.yaml: give the bag file itself" in err
    rec = open_recording(sim)
    poses = write_rosbag(types.SimpleNamespace(path=sim, frames=None, navdata=None, ground_truth=rec.ground_truth),
                         tmp_path / "poses.bag")
    err = one_line_error(capsys, "info", poses)
    assert "the bag has no frames (sensor_msgs/PointCloud2 or Image) and no navdata" in err
    assert "its topics: /groundtruth/pose (geometry_msgs/msg/PoseStamped)" in err


def test_unknown_depth_encoding_names_the_frame(bags):
    rec = open_recording(bags["db3"])
    raw = rec.frames._raw(0)  # the message of frame 0, re-encoded as 8-bit
    msg = rec.frames._bag.deserialize(raw, rec.frames.msgtype, "x")
    msg.encoding = "8UC1"
    with pytest.raises(TofmapError, match=r"frame 0: depth image encoding '8UC1' is not read; tofmap reads 16UC1"):
        rec.frames._frame(msg, 0, rec.frames.describe(0))


@pytest.mark.slow
@pytest.mark.skipif(not TUM.exists(), reason=f"shared TUM data not at {TUM}")
def test_tum_depth_bag_registers_like_the_tum_folder(tmp_path):
    """TUM's own bag layout: 32FC1 metres on /camera/depth/image, fr1 intrinsics on
    /camera/depth/camera_info, the ground truth as PoseStamped; 20 real frames."""
    part = tmp_path / "tum20"
    part.mkdir()
    lines = [ln for ln in (TUM / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    (part / "depth.txt").write_text("\n".join(lines[:20]) + "\n")
    (part / "depth").mkdir()
    for line in lines[:20]:
        shutil.copy(TUM / line.split()[1], part / line.split()[1])
    shutil.copy(TUM / "groundtruth.txt", part / "groundtruth.txt")
    (tmp_path / "bag").mkdir()
    bag = write_rosbag(open_recording(part), tmp_path / "bag" / "fr1_xyz.bag", frames_as="depth",
                       topics={"depth": "/camera/depth/image", "camera_info": "/camera/depth/camera_info",
                               "ground_truth": "/tum/groundtruth"})
    rec = open_recording(bag)
    assert rec.frames.topic == "/camera/depth/image" and rec.camera.fx == 517.3 and len(rec.ground_truth) > 100
    for target, name in ((part, "run_folder"), (bag, "run_bag")):
        run("register", target, "-o", tmp_path / name, "--method", "3", "--mesh", "none")
    ref, got = read_tum(tmp_path / "run_folder" / "trajectory.tum"), read_tum(tmp_path / "run_bag" / "trajectory.tum")
    np.testing.assert_array_equal(got.t, ref.t)
    assert np.abs(got.positions - ref.positions).max() <= 1e-9
    assert (got.rotations * ref.rotations.inv()).magnitude().max() <= 1e-9
    # evaluated without --ground-truth: the folder by its groundtruth.txt, the bag by its pose
    # topic, in the frame its recording.toml declares (TUM's poses are world <- camera)
    (tmp_path / "bag" / "recording.toml").write_text('[ground_truth]\nframe = "world <- camera"\n')
    for name in ("run_folder", "run_bag"):
        run("evaluate", tmp_path / name, "--no-plot")
    a, b = (json.loads((tmp_path / n / "evaluation.json").read_text()) for n in ("run_folder", "run_bag"))
    assert b["compared"]["ground_truth_frame"] == "camera" and "/tum/groundtruth" not in str(a)
    assert b["ate"]["rmse"] == pytest.approx(a["ate"]["rmse"], abs=1e-6) and a["ate"]["rmse"] < 0.05


@pytest.mark.slow
@pytest.mark.skipif(not ARDRONE.exists(), reason=f"shared AR.Drone data not at {ARDRONE}")
def test_real_ardrone_navdata_as_a_bag_navigates_like_the_mat(tmp_path):
    mat = open_recording(ARDRONE)
    (tmp_path / "bag").mkdir()
    bag = write_rosbag(mat, tmp_path / "bag" / "flight.bag")
    rec = open_recording(bag)
    assert rec.frames is None and len(rec.navdata.table) == len(mat.navdata.table) == 5807
    a, b = estimate_navigation(mat.navdata).states, estimate_navigation(rec.navdata).states  # what `tofmap nav` writes
    pd.testing.assert_frame_equal(a, b)  # the export's values are float32 (as ardrone_autonomy sent them): exact
