"""Recording layout detection, tofmap's own layout, ground truth, and the info command."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from tofmap.atomic import atomic_path
from tofmap.errors import TofmapError
from tofmap.read.frames_npz import write_frame_index, write_npz_frame
from tofmap.read.navdata_text import write_navdata_text
from tofmap.read.recording import open_recording
from tofmap.trajectory import Trajectory, read_tum, write_tum

ROOT = Path(__file__).resolve().parents[1]


def make_recording(folder: Path, n_frames: int = 3, shape=(171, 224)) -> Path:
    """A tiny recording in tofmap's own layout: a plane 2 m ahead in every frame."""
    folder.mkdir(parents=True)
    (folder / "recording.toml").write_text('[recording]\nname = "tiny"\n[clock]\ncamera_offset_s = 0.01\n')
    t = 1000.0 + np.arange(400) / 200.0
    table = pd.DataFrame({"t": t, "roll": 0.0, "pitch": 0.0, "yaw": 0.1, "ax": 0.0, "ay": 0.0, "az": 9.80665,
                          "gz": 0.0, "state": 3.0})
    write_navdata_text(folder / "navdata.txt", table,
                       {"t": "s", "roll": "deg", "pitch": "deg", "yaw": "deg", "ax": "g", "ay": "g", "az": "g",
                        "gz": "deg/s", "state": ""})
    fdir = folder / "frames"
    fdir.mkdir()
    h, w = shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    xyz = np.stack([(u - w / 2) * 0.01, (v - h / 2) * 0.01, np.full((h, w), 2.0)], axis=-1)
    xyz[0, 0] = np.nan
    names = []
    for k in range(n_frames):
        names.append(f"{k:06d}.npz")
        write_npz_frame(fdir / names[-1], xyz, confidence=np.full((h, w), 0.5), amplitude=np.full((h, w), 100.0))
    write_frame_index(fdir, 1000.2 + np.arange(n_frames) * 0.2, names)
    write_tum(folder / "groundtruth.tum", Trajectory(t, np.zeros((len(t), 3)), Rotation.identity(len(t))))
    return folder


def test_own_layout(tmp_path):
    rec = open_recording(make_recording(tmp_path / "rec"))
    assert rec.format == "tofmap"
    assert len(rec.frames) == 3 and rec.frames.timestamps[1] == pytest.approx(1000.4)
    f = rec.frames[1]
    assert f.shape == (171, 224) and f.xyz.dtype == np.float32
    assert np.isnan(f.xyz[0, 0]).all() and f.valid.sum() == 171 * 224 - 1
    np.testing.assert_allclose(f.xyz[f.valid][:, 2], 2.0, atol=1e-3)  # int16 mm storage
    assert f.confidence[5, 5] == pytest.approx(0.5, abs=0.005)
    assert rec.navdata.table["yaw"].iloc[0] == pytest.approx(0.1)  # SI in, deg on disk, SI out
    assert len(rec.ground_truth) == 400
    assert rec.camera_offset_s == 0.01 and rec.camera.width == 224
    np.testing.assert_allclose(rec.camera.T_body_camera[:3, 2], [1, 0, 0])  # camera z = body x


def test_frames_are_read_lazily(tmp_path, monkeypatch):
    rec = open_recording(make_recording(tmp_path / "rec", n_frames=5))
    import tofmap.read.frames_npz as frames_npz

    opened = []
    real_load = frames_npz.load_npz
    monkeypatch.setattr(frames_npz, "load_npz", lambda p, *a: (opened.append(str(p)), real_load(p, *a))[1])
    rec.frames[3]  # frame 0 is read once too: its shape is the one every frame must have
    assert sorted(Path(p).name for p in opened) == ["000000.npz", "000003.npz"]
    opened.clear()
    rec.frames[4]
    assert [Path(p).name for p in opened] == ["000004.npz"]


def test_wrong_shape_frame_names_the_frame(tmp_path):
    folder = make_recording(tmp_path / "rec")
    write_npz_frame(folder / "frames" / "000002.npz", np.ones((10, 10, 3)))
    rec = open_recording(folder)
    rec.frames[0]
    with pytest.raises(TofmapError) as e:
        list(rec.frames)
    assert e.value.frame == 2 and "000002.npz" in str(e.value) and "expected 171×224" in str(e.value)


def test_unreadable_frame_names_the_frame(tmp_path):
    folder = make_recording(tmp_path / "rec")
    (folder / "frames" / "000001.npz").write_bytes(b"not a zip file")
    with pytest.raises(TofmapError) as e:
        open_recording(folder).frames[1]
    assert e.value.frame == 1 and "000001.npz" in str(e.value)


def test_frame_list_must_increase(tmp_path):
    folder = make_recording(tmp_path / "rec")
    write_frame_index(folder / "frames", np.array([1.0, 1.0, 2.0]), ["000000.npz", "000001.npz", "000002.npz"])
    with pytest.raises(TofmapError, match="not increasing"):
        open_recording(folder)


@pytest.mark.parametrize("toml, match", [
    ("[camera]\nwidht = 3\n", "\\[camera\\] unknown key 'widht' \\(did you mean 'width'\\?\\)"),
    ("[camera\n", "not valid TOML"),
    ("[camera]\nT_body_camera = [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n", "camera.T_body_camera'.*rigid"),
])
def test_bad_recording_toml(tmp_path, toml, match):
    folder = make_recording(tmp_path / "rec")
    (folder / "recording.toml").write_text(toml)
    with pytest.raises(TofmapError, match=match):
        open_recording(folder)


def test_unknown_layout(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(TofmapError, match="cannot tell the recording's layout"):
        open_recording(tmp_path / "empty")
    with pytest.raises(TofmapError, match="unknown format"):
        open_recording(tmp_path / "empty", format="bag")


def test_a_file_given_as_the_recording(tmp_path):
    """A text file is read as a navdata log, whose reader says what is wrong with it; a
    recording's index file is not a recording; a profile is refused where no log is read."""
    rec = make_recording(tmp_path / "rec")
    assert open_recording(rec / "navdata.txt").format == "navdata"
    (tmp_path / "empty.log").write_text("")
    with pytest.raises(TofmapError, match="empty navdata file"):
        open_recording(tmp_path / "empty.log")
    with pytest.raises(TofmapError, match="frames.txt is part of a recording, not one: give its folder"):
        open_recording(rec / "frames" / "frames.txt")
    with pytest.raises(TofmapError, match="a recording is a folder"):
        open_recording(rec / "frames" / "000000.npz")
    shutil.copytree(rec / "frames", tmp_path / "frames_only" / "frames")
    shutil.copy(rec / "recording.toml", tmp_path / "frames_only")
    with pytest.raises(TofmapError, match=r"\(--navdata-profile\) is for navdata logs, and this recording \('tofmap'"):
        open_recording(tmp_path / "frames_only", navdata_profile="psdrone")


def test_frame_gaps_are_reported(tmp_path):
    folder = make_recording(tmp_path / "rec", n_frames=6)
    names = [f"{k:06d}.npz" for k in range(6)]
    write_frame_index(folder / "frames", np.array([0.0, 0.2, 0.4, 1.4, 1.6, 1.8]) + 1000.2, names)
    rec = open_recording(folder)
    assert rec.report.count("frames", "gaps") == 1
    assert rec.report.findings[("frames", "gaps")].positions == ["frame 3"]


def test_tum_trajectory_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(0)
    traj = Trajectory(np.arange(5) + 0.5, rng.normal(size=(5, 3)), Rotation.random(5, random_state=1))
    write_tum(tmp_path / "a.tum", traj, comment="test")
    back = read_tum(tmp_path / "a.tum")
    np.testing.assert_allclose(back.positions, traj.positions, atol=1e-6)
    assert (back.rotations.inv() * traj.rotations).magnitude().max() < 1e-6
    (tmp_path / "b.tum").write_text("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n")
    with pytest.raises(TofmapError, match="line 2: expected 8 values"):
        read_tum(tmp_path / "b.tum")
    (tmp_path / "c.tum").write_text("1 0 0 0 0 0 0 3\n")
    with pytest.raises(TofmapError, match="quaternion norm"):
        read_tum(tmp_path / "c.tum")


def test_interpolation_uses_slerp():
    traj = Trajectory(np.array([0.0, 1.0]), np.array([[0, 0, 0], [2, 0, 0.0]]),
                      Rotation.from_euler("z", [[0], [90]], degrees=True))
    mid = traj.interpolate(np.array([0.5]))
    assert mid.positions[0] == pytest.approx([1, 0, 0])
    assert mid.rotations.as_euler("ZYX", degrees=True)[0] == pytest.approx([45, 0, 0])


def test_atomic_path_leaves_nothing_on_error(tmp_path):
    target = tmp_path / "model.ply"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash")
    assert list(tmp_path.iterdir()) == []


def run_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "cli.py"), *map(str, args)], capture_output=True, text=True)


def test_cli_info_text_and_json(tmp_path):
    folder = make_recording(tmp_path / "rec")
    r = run_cli("info", folder)
    assert r.returncode == 0, r.stderr
    assert "400 samples at 200.0 Hz" in r.stdout and "3 frames" in r.stdout and "224×171" in r.stdout
    assert "ground truth 400 poses" in r.stdout
    r = run_cli("info", folder, "--json")
    s = json.loads(r.stdout)
    assert s["frames"]["count"] == 3 and s["frames"]["resolution"] == [224, 171]
    assert s["navdata"]["columns"]["roll"] == {"unit_in_file": "deg", "unit": "rad"}
    assert s["navdata"]["outliers"]["az"] == 0 and s["ground_truth"]["poses"] == 400


def test_cli_bad_input_is_one_clear_line(tmp_path):
    folder = make_recording(tmp_path / "rec")
    lines = (folder / "navdata.txt").read_text().splitlines()
    lines[7] = lines[7].replace(":", ":oops", 1)
    (folder / "navdata.txt").write_text("\n".join(lines) + "\n")
    r = run_cli("info", folder)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert "navdata.txt, line 8, field 'roll'" in r.stderr
    r = run_cli("info", folder, "--lenient", "--json")
    assert r.returncode == 0
    finding = json.loads(r.stdout)["findings"][0]
    assert finding == {"stream": "navdata", "kind": "malformed lines skipped", "count": 1, "positions": [8],
                       "detail": ""}
    assert "Traceback" not in run_cli("info", tmp_path / "missing").stderr


def test_depth_storage_back_projects_through_the_pinhole(tmp_path):
    h, w = 171, 224
    fx, fy, cx, cy = 186.4, 206.4, 111.5, 85.0
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    z = 1.0 + 0.5 * np.sin(u / 30.0) + 0.002 * v
    xyz = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)
    xyz[10:20, 10:20] = np.nan
    folder = make_recording(tmp_path / "rec", n_frames=1)
    write_npz_frame(folder / "frames" / "000000.npz", xyz, intrinsics=(fx, fy, cx, cy))
    f = open_recording(folder).frames[0]
    assert not f.valid[10:20, 10:20].any() and f.valid.sum() == h * w - 100
    ok = f.valid
    np.testing.assert_allclose(f.xyz[ok], xyz[ok], atol=0.0006 * 1.0 * max(1, np.abs(xyz[ok][:, :2]).max() + 1))
    assert np.abs(f.xyz[ok][:, 2] - xyz[ok][:, 2]).max() <= 0.0005 + 1e-6  # 1 mm quantisation
    assert (folder / "frames" / "000000.npz").stat().st_size < 0.5 * h * w * 6


def test_ground_truth_is_read_when_used_and_navdata_can_be_released(tmp_path, monkeypatch):
    """A registration needs neither a ground truth (read on first use) nor, once its
    navigation is done, the navdata (released; read again, the same, if asked for)."""
    import tofmap.read.recording as recording

    reads = []
    real_tum, real_nav = recording.read_tum, recording.read_navdata
    monkeypatch.setattr(recording, "read_tum", lambda p: (reads.append(Path(p).name), real_tum(p))[1])
    monkeypatch.setattr(recording, "read_navdata", lambda p, **k: (reads.append(Path(p).name),
                                                                       real_nav(p, **k))[1])
    rec = open_recording(make_recording(tmp_path / "rec"))
    assert reads == ["navdata.txt"]
    table = rec.navdata.table.copy()
    rec.release_navdata()
    assert rec._navdata is None and reads == ["navdata.txt"]
    pd.testing.assert_frame_equal(rec.navdata.table, table)
    assert len(rec.ground_truth) == 400 and len(rec.ground_truth) == 400
    assert reads == ["navdata.txt", "navdata.txt", "groundtruth.tum"]
    rec.navdata = None  # set by hand: nothing to read again
    rec.release_navdata()
    assert rec.navdata is None
