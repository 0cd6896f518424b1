"""ardrone_autonomy MATLAB exports: column mapping to SI, gyro matching, OptiTrack, errors."""
from __future__ import annotations


import numpy as np
import pytest
import scipy.io
from scipy.spatial.transform import Rotation, Slerp

from tofmap.errors import TofmapError
from tofmap.read.ardrone_mat import read_ardrone_mat
from tofmap.read.recording import open_recording
from shared_data import SHARED

FLIGHT = SHARED / "ardrone2" / "getExpData7_24_8.mat"
needs_flight = pytest.mark.skipif(not FLIGHT.exists(),
                                  reason="../shared/data/ardrone2/getExpData7_24_8.mat not present "
                                         "(set TOFMAP_SHARED_DATA)")
N = 50


def topics(n=N):
    t = 1000.0 + 0.005 * np.arange(n)
    yaw = np.linspace(170, 180, n)
    nav = {"stampTime": t, "recordTime": t, "rot": np.vstack([np.full(n, 2.0), np.full(n, -1.0), yaw]),
           "aLin": np.vstack([np.zeros(n), np.zeros(n), np.ones(n)]), "vLin": np.vstack([np.full(n, 500.0),
                                                                                          np.zeros(n), np.zeros(n)]),
           "altd": np.full(n, 800, np.uint16), "motor": np.full((4, n), 200, np.uint8)}
    t_imu = t + 0.001
    imu = {"stampTime": t_imu, "orient": np.tile([0, 0, 0, 1.0], (n, 1)).T,
           "vAng": np.vstack([np.zeros(n), np.zeros(n), 0.1 * (t_imu - 1000)])}
    t_ot = 999.9 + np.arange(40) / 120
    q = Rotation.from_euler("z", np.linspace(0, 0.5, 40)[:, None]).as_quat()  # x, y, z, w
    ot = {"stampTime": t_ot, "pos": np.vstack([np.linspace(0, 1, 40), np.zeros(40), np.full(40, 0.8)]), "orient": q.T}
    return {"ardroneNav": nav, "ardroneImu": imu, "optitrack": ot}


def save(path, top):
    scipy.io.savemat(path, {"topicsOut": top})
    return path


def test_columns_in_si(tmp_path):
    nav, traj = read_ardrone_mat(save(tmp_path / "f.mat", topics()))
    tab = nav.table
    assert list(tab.columns) == ["t", "roll", "pitch", "yaw", "ax", "ay", "az", "gx", "gy", "gz", "vx", "vy", "vz",
                                 "altitude", "motor1", "motor2", "motor3", "motor4"]
    assert nav.units["yaw"] == "rad" and nav.file_units["az"] == "g" and nav.units["vx"] == "m/s"
    row = tab.iloc[0]
    assert row["roll"] == pytest.approx(np.radians(2)) and row["pitch"] == pytest.approx(np.radians(-1))
    assert row["az"] == pytest.approx(9.80665) and row["vx"] == pytest.approx(0.5)
    assert row["altitude"] == pytest.approx(0.8) and row["motor3"] == 200
    assert tab["yaw"].iloc[-1] == pytest.approx(np.pi)  # 180° wraps into (-π, π]
    assert nav.rate_hz() == pytest.approx(200) and not nav.report.lines()
    assert len(traj) == 40 and traj.positions[-1] == pytest.approx([1, 0, 0.8])


def test_gyro_is_interpolated_to_nav_times_and_gaps_counted(tmp_path):
    top = topics()
    imu = top["ardroneImu"]
    keep = np.r_[0:20, 30:N]  # gyro samples 20-29 missing: 55 ms without a gyro sample
    imu.update(stampTime=imu["stampTime"][keep], orient=imu["orient"][:, keep], vAng=imu["vAng"][:, keep])
    nav, _ = read_ardrone_mat(save(tmp_path / "f.mat", top))
    gz = nav.table["gz"].to_numpy()
    t = nav.t - 1000
    ok = np.isfinite(gz)
    np.testing.assert_allclose(gz[ok][1:], 0.1 * t[ok][1:], atol=1e-12)  # linear signal: interpolation is exact
    assert gz[0] == pytest.approx(0.1 * 0.001)  # before the first gyro sample (1 ms later): held
    missing = np.flatnonzero(~ok)  # nav samples more than 2 gyro periods (10 ms) from a gyro sample
    assert missing.tolist() == list(range(22, 29))
    (finding,) = [f for (s, k), f in nav.report.findings.items() if "without a gyro sample" in k]
    assert finding.count == len(missing) and finding.positions[0] == f"sample {missing[0]}"


def test_time_problems_are_reported(tmp_path):
    top = topics()
    t = top["ardroneNav"]["stampTime"]
    t[10] = t[9]
    t[30:] += 1.0
    nav, _ = read_ardrone_mat(save(tmp_path / "f.mat", top))
    assert nav.report.count("navdata", "duplicate timestamps") == 1
    assert nav.report.findings[("navdata", "gaps")].positions == ["sample 30"]


def test_optitrack_checks(tmp_path):
    top = topics()
    top["optitrack"]["orient"][:, 5] = 0.0  # tracking lost
    nav, traj = read_ardrone_mat(save(tmp_path / "f.mat", top))
    assert len(traj) == 39 and nav.report.count("optitrack", "poses without a finite position and unit "
                                                             "quaternion, dropped") == 1
    top = topics()
    top["optitrack"]["orient"] = top["optitrack"]["orient"][[3, 0, 1, 2]]  # stored w first
    with pytest.raises(TofmapError, match="check the quaternion order") as e:
        read_ardrone_mat(save(tmp_path / "f.mat", top))
    assert e.value.field == "topicsOut.optitrack.orient"
    top = topics()
    del top["optitrack"]
    assert read_ardrone_mat(save(tmp_path / "f.mat", top))[1] is None


@pytest.mark.parametrize("edit, field", [
    (lambda top: top["ardroneNav"].pop("aLin"), "topicsOut.ardroneNav.aLin"),
    (lambda top: top.pop("ardroneImu"), "topicsOut.ardroneImu"),
    (lambda top: top["ardroneNav"].update(rot=np.zeros((2, N))), "topicsOut.ardroneNav.rot"),
])
def test_missing_or_malformed_fields(tmp_path, edit, field):
    top = topics()
    edit(top)
    with pytest.raises(TofmapError) as e:
        read_ardrone_mat(save(tmp_path / "f.mat", top))
    assert e.value.field == field and "f.mat" in e.value.path


def test_not_an_export(tmp_path):
    scipy.io.savemat(tmp_path / "f.mat", {"expData": {"a": 1}})
    with pytest.raises(TofmapError, match="no variable 'topicsOut' \\(found expData\\)"):
        read_ardrone_mat(tmp_path / "f.mat")
    with pytest.raises(TofmapError, match="file not found"):
        read_ardrone_mat(tmp_path / "missing.mat")


@needs_flight
def test_real_flight():
    nav, traj = read_ardrone_mat(FLIGHT)
    assert len(nav.table) == 5807 and nav.rate_hz() == pytest.approx(200, rel=0.03)
    still = nav.table.iloc[:100]  # motors start at sample 105
    assert (still[["motor1", "motor2", "motor3", "motor4"]] == 0).all().all() and still["altitude"].max() == 0
    # the firmware accelerometer reads 0.93 g at rest on this drone, not 1 g
    assert 8.8 < still["az"].mean() < 10.3 and abs(still["ax"].mean()) < 0.5 and abs(still["ay"].mean()) < 0.5
    assert nav.table[["gx", "gy", "gz"]].notna().all().all()  # the gyro shares the navdata stamps
    assert nav.table["altitude"].max() == pytest.approx(0.809)
    # 617 of the 4320 OptiTrack samples repeat the previous pose exactly (marker dropouts held by the
    # exporter, up to 0.3 s): they are dropped and counted, never used as measurements
    held = nav.report.count("optitrack", "poses repeating the previous one exactly (marker dropout held), dropped")
    assert held == 617 and len(traj) == 4320 - held
    # OptiTrack yaw follows the firmware yaw through a full turn, up to a constant offset
    t = nav.t[(nav.t > traj.t[0]) & (nav.t < traj.t[-1])]
    ot_yaw = Slerp(traj.t, traj.rotations)(t).as_euler("ZYX")[:, 0]
    fw_yaw = np.interp(t, nav.t, np.unwrap(nav.table["yaw"].to_numpy()))
    assert np.ptp(fw_yaw) > np.radians(300)
    diff = np.angle(np.exp(1j * (ot_yaw - fw_yaw)))
    spread = np.angle(np.exp(1j * (diff - np.median(diff))))
    assert np.degrees(np.abs(spread)).mean() < 10
    assert np.degrees(Slerp(traj.t, traj.rotations)(t).magnitude()).max() < 181  # sanity: valid rotations
    tilt = np.degrees(np.arccos(traj.rotations.apply([0, 0, 1])[:, 2]))
    assert tilt.max() < 25  # upright throughout


def test_folder_reads_its_one_export_beside_other_mats(tmp_path):
    """The shared ardrone2 folder's layout: noise tests and a post-processed copy sorted before
    the export; the folder reads the .mat holding topicsOut, and two exports ask for the file."""
    scipy.io.savemat(tmp_path / "ardroneImuNoiseTest.mat", {"time": np.arange(3.0), "x": np.zeros(3)})
    scipy.io.savemat(tmp_path / "expData.mat", {"expData": {"a": 1}})
    save(tmp_path / "getExpData.mat", topics())
    rec = open_recording(tmp_path)
    assert rec.format == "ardrone-mat" and len(rec.navdata.table) == N
    save(tmp_path / "second.mat", topics())
    with pytest.raises(TofmapError, match=r"2 ardrone_autonomy exports \(getExpData.mat, second.mat\)"):
        open_recording(tmp_path)
    assert open_recording(tmp_path / "second.mat").format == "ardrone-mat"
