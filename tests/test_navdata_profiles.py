"""Navdata column profiles: a user's TOML profile, detection and its errors, the shipped
ardrone-rostopic profile on the real AR.Drone 2.0 flight written as `rostopic echo -p`."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from shared_data import SHARED
from tofmap.cli import main
from tofmap.errors import TofmapError
from tofmap.read import navdata_profile
from tofmap.read.ardrone_mat import read_ardrone_mat
from tofmap.read.navdata_profile import known_profiles, load_profile, read_navdata
from tofmap.read.recording import open_recording
from tofmap.units import STANDARD_GRAVITY

FLIGHT = SHARED / "ardrone2" / "getExpData7_24_8.mat"

VAR_PROFILE = """
[profile]
name = "matlab-vars"
description = "a MATLAB export with Var1..Var5 headers"
delimiter = ","

[time]
field = "Var1"
unit = "ms"

[fields]
Var2 = { column = "roll", unit = "deg" }
Var3 = { column = "az", unit = "g", offset = 2048, scale = 0.001953125 }
Var4 = { column = "gz", unit = "deg/s", scale = 0.1, sign = -1 }

[quirks]
repeats = true
"""


def test_a_users_toml_profile(tmp_path):
    (tmp_path / "vars.toml").write_text(VAR_PROFILE)
    log = tmp_path / "export.csv"
    log.write_text("Var1,Var2,Var3,Var4,Var5\n1000,10,2560,50,x\n1005,10,2560,50,y\n1010,-5,2048,-20,z\n")
    nav = read_navdata(log, profile=tmp_path / "vars.toml")
    assert nav.profile == "matlab-vars" and nav.t.tolist() == pytest.approx([1.0, 1.01])
    assert np.degrees(nav.table["roll"]).tolist() == pytest.approx([10, -5])
    assert nav.table["az"].tolist() == pytest.approx([STANDARD_GRAVITY, 0])
    assert np.degrees(nav.table["gz"]).tolist() == pytest.approx([-5, 2])
    kinds = {k: f for (_, k), f in nav.report.findings.items()}
    assert next(f for k, f in kinds.items() if "repeating" in k).positions == [3]
    assert next(f for k, f in kinds.items() if "does not map" in k).detail == "Var5"


def test_an_unknown_header_names_the_profiles(tmp_path):
    log = tmp_path / "log.txt"
    log.write_text("stamp;roll;pitch\n1;2;3\n")
    with pytest.raises(TofmapError) as e:
        read_navdata(log)
    msg = str(e.value)
    assert "\n" not in msg and str(log) in msg and "line 1" in msg
    assert "psdrone, ardrone-rostopic, tofmap" in msg and "--navdata-profile FILE" in msg


@pytest.mark.parametrize("text, match", [
    (VAR_PROFILE.replace("sign = -1", "sign = -2"), "'sign' must be 1 or -1"),
    (VAR_PROFILE.replace('unit = "deg/s"', 'unit = "furlong"'), "unknown unit 'furlong'"),
    (VAR_PROFILE.replace("repeats = true", "repeat = true"), r"\[quirks\] unknown key 'repeat'"),
    (VAR_PROFILE.replace('column = "gz"', 'column = "roll"'), "column 'roll' is written by more than one field"),
])
def test_bad_profiles_are_one_clear_line(tmp_path, text, match):
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(TofmapError, match=match) as e:
        load_profile(tmp_path / "bad.toml")
    assert "bad.toml" in str(e.value)


def test_a_profile_whose_fields_the_header_lacks(tmp_path, capsys):
    log = tmp_path / "log.txt"
    log.write_text("time[s]:roll[deg]\n1:2\n")
    with pytest.raises(TofmapError, match=r"lacks field\(s\) 'time\(python\)', 'pitch'"):
        read_navdata(log, profile="psdrone")
    with pytest.raises(SystemExit):
        main(["info", str(log), "--navdata-profile", "nosuch"])
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown navdata profile 'nosuch'" in err and "psdrone" in err


def test_psdrone_constants():
    p = known_profiles()["psdrone"]
    by = {f.field: f for f in p.fields}
    assert (by["Ax"].offset, 1 / by["Ax"].scale, by["Ax"].unit) == (2048, 512, "g")
    assert (1 / by["Wz"].scale, by["Wz"].unit, by["Wz"].sign) == (16.4, "deg/s", 1)
    assert (by["pitch"].sign, by["roll"].sign, by["yaw"].sign) == (-1, 1, -1)
    assert (by["demo_alt"].unit, by["alt_raw"].unit, by["Vx"].unit) == ("cm", "mm", "mm/s")


ROSTOPIC_FIELDS = ["batteryPercent", "state", "magX", "magY", "magZ", "pressure", "temp", "wind_speed", "wind_angle",
                   "wind_comp_angle", "rotX", "rotY", "rotZ", "altd", "vx", "vy", "vz", "ax", "ay", "az",
                   "motor1", "motor2", "motor3", "motor4", "tags_count", "tm"]


def write_rostopic_csv(path, nav_mat):
    """ardroneNav of the .mat as `rostopic echo -p /ardrone/navdata` prints it."""
    import scipy.io

    top = scipy.io.loadmat(str(nav_mat), squeeze_me=True, struct_as_record=False)["topicsOut"].ardroneNav
    n = len(top.stampTime)
    values = {"rotX": top.rot[0], "rotY": top.rot[1], "rotZ": top.rot[2], "altd": top.altd,
              "vx": top.vLin[0], "vy": top.vLin[1], "vz": top.vLin[2], "ax": top.aLin[0], "ay": top.aLin[1],
              "az": top.aLin[2], **{f"motor{k + 1}": top.motor[k] for k in range(4)}}
    header = ["%time", "field.header.seq", "field.header.stamp", "field.header.frame_id"] + \
        [f"field.{f}" for f in ROSTOPIC_FIELDS]
    lines = [",".join(header)]
    for k in range(n):
        stamp = int(round(float(top.stampTime[k]) * 1e9))
        row = [str(int(round(float(top.recordTime[k]) * 1e9))), str(k), str(stamp), "ardrone_base_link"]
        row += [repr(float(values[f][k])) if f in values else ("3" if f == "state" else "0") for f in ROSTOPIC_FIELDS]
        lines.append(",".join(row))
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.skipif(not FLIGHT.exists(), reason="../shared/data/ardrone2 not present")
def test_rostopic_csv_of_the_real_flight_matches_the_mat_reader(tmp_path, capsys):
    csv = tmp_path / "navdata.csv"
    write_rostopic_csv(csv, FLIGHT)
    mat, _ = read_ardrone_mat(FLIGHT)
    nav = read_navdata(csv)                                   # detected from the header
    assert nav.profile == "ardrone-rostopic" and len(nav.table) == len(mat.table)
    assert np.abs(nav.t - mat.t).max() < 1e-6
    for col in ("roll", "pitch", "yaw", "ax", "ay", "az", "vx", "vy", "vz", "altitude", "motor1"):
        assert np.allclose(nav.table[col], mat.table[col], rtol=1e-12, atol=1e-12), col
    main(["info", str(csv), "--navdata-profile", "ardrone-rostopic"])
    out = capsys.readouterr().out
    assert "profile ardrone-rostopic" in out and "layout: navdata" in out


IMU_PROFILE = """
[profile]
name = "my-imu-logger"
delimiter = ";"

[time]
field = "stamp"
unit = "ms"

[fields]
ax = { column = "ax", unit = "g" }
ay = { column = "ay", unit = "g" }
az = { column = "az", unit = "g" }
gx = { column = "gx", unit = "deg/s" }
gy = { column = "gy", unit = "deg/s" }
gz = { column = "gz", unit = "deg/s" }
"""


@pytest.mark.skipif(not FLIGHT.exists(), reason="../shared/data/ardrone2 not present")
def test_a_run_records_the_profile_file_it_was_read_with(tmp_path, monkeypatch):
    """The real flight's IMU in a user's own layout: `tofmap nav LOG --navdata-profile FILE`
    (a relative path) names the file absolutely in nav_summary.json's read_options, and the
    log read again with them is the same table."""
    table = read_ardrone_mat(FLIGHT)[0].table
    (tmp_path / "flight").mkdir()
    log = tmp_path / "flight" / "imu.log"
    rows = ["stamp;ax;ay;az;gx;gy;gz"] + [
        ";".join([f"{r.t * 1e3:.3f}"] + [repr(getattr(r, a) / STANDARD_GRAVITY) for a in ("ax", "ay", "az")]
                 + [repr(float(np.degrees(getattr(r, g)))) for g in ("gx", "gy", "gz")])
        for r in table.itertuples()]
    log.write_text("\n".join(rows) + "\n")
    mine = tmp_path / "profiles" / "my_logger.toml"
    mine.parent.mkdir()
    mine.write_text(IMU_PROFILE)
    monkeypatch.chdir(mine.parent)
    main(["nav", str(log), "-o", str(tmp_path / "nav"), "--navdata-profile", "my_logger.toml"])
    summary = json.loads((tmp_path / "nav" / "nav_summary.json").read_text())
    assert summary["read_options"] == {"navdata_profile": str(mine)}
    monkeypatch.chdir(tmp_path)
    again = open_recording(summary["recording"], **summary["read_options"]).navdata
    assert again.profile == "my-imu-logger" and len(again.table) == len(table)
    assert np.allclose(again.table["gz"], table["gz"], rtol=1e-9, atol=1e-12)
