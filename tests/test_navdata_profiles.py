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
    log.write_text("Var1,Var2,Var3,Var4,Var5\n1000,10,2560,50,x\n1005,10,2560,50,x\n1010,-5,2048,-20,z\n")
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
    (VAR_PROFILE.replace("sign = -1", "sign = -2"), "field 'fields.Var4.sign': expected 1 or -1, found -2"),
    (VAR_PROFILE.replace('unit = "deg/s"', 'unit = "furlong"'), "unknown unit 'furlong'"),
    (VAR_PROFILE.replace("repeats = true", "repeat = true"), r"\[quirks\] unknown key 'repeat'"),
    (VAR_PROFILE.replace('column = "gz", unit = "deg/s"', 'column = "roll", unit = "deg"'),
     "field 'fields.Var4': column 'roll' is written by more than one field: fields.Var2 and fields.Var4"),
])
def test_bad_profiles_are_one_clear_line(tmp_path, text, match):
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(TofmapError, match=match) as e:
        load_profile(tmp_path / "bad.toml")
    assert "bad.toml" in str(e.value)


def refused(tmp_path, text: str, name: str = "bad.toml") -> str:
    """The one-line TofmapError of loading profile ``text`` (naming the file)."""
    (tmp_path / name).write_text(text)
    with pytest.raises(TofmapError) as e:
        load_profile(tmp_path / name)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{tmp_path / name}, field '"), msg
    return msg


QUIRKS = VAR_PROFILE.replace("Var4 = {", 'Var5 = { column = "altitude_demo", unit = "cm" }\nVar4 = {')


@pytest.mark.parametrize("old, new, key, expected", [
    ("repeats = true", 'state_from = ["Var5"]', "quirks.state_from", "a non-empty string, found ['Var5']"),
    ("repeats = true", 'zero_rows = "Var5"', "quirks.zero_rows", "a list of field names, found 'Var5'"),
    ("repeats = true", "zero_rows = [5]", "quirks.zero_rows", "a list of field names, found [5]"),
    ("repeats = true", 'repeats = "false"', "quirks.repeats", "true or false, found 'false'"),
    ('name = "matlab-vars"', 'name = ""', "profile.name", "a non-empty string, found ''"),
    ('name = "matlab-vars"', "name = 5", "profile.name", "a non-empty string, found 5"),
    ('description = "a MATLAB export with Var1..Var5 headers"', "description = 5", "profile.description",
     "text, found 5"),
    ('field = "Var1"', 'field = ""', "time.field", "a non-empty string, found ''"),
    ('unit = "ms"', "unit = 1e-3", "time.unit", "text, found 0.001"),
    ('column = "roll"', 'column = ""', "fields.Var2.column", "a non-empty string, found ''"),
    ('column = "roll"', "column = 5", "fields.Var2.column", "a non-empty string, found 5"),
])
def test_every_key_is_type_checked(tmp_path, old, new, key, expected):
    assert old in QUIRKS
    assert refused(tmp_path, QUIRKS.replace(old, new)).endswith(f"field '{key}': expected {expected}")


def test_quirk_values_are_read_as_written(tmp_path):
    (tmp_path / "ok.toml").write_text(QUIRKS.replace("repeats = true", 'repeats = false\nzero_rows = ["Var5"]'))
    p = load_profile(tmp_path / "ok.toml")
    assert p.repeats is False and p.zero_rows == ("Var5",)


@pytest.mark.parametrize("spec, key, message", [
    ('{ column = "Roll", unit = "deg" }', "fields.Var2.column",
     "column 'Roll' differs from a standard column only in case (did you mean 'roll'?)"),
    ('{ column = "ALTITUDE", unit = "m" }', "fields.Var2.column",
     "column 'ALTITUDE' differs from a standard column only in case (did you mean 'altitude'?)"),
    ('{ column = "t", unit = "s" }', "fields.Var2.column", "column 't' is the timestamp, written by [time] field"),
    ('{ column = "roll", unit = "mT" }', "fields.Var2.unit",
     "column 'roll' is an angle (rad, mrad, deg, mdeg), found unit 'mT'"),
    ('{ column = "roll", unit = "m" }', "fields.Var2.unit", "column 'roll' is an angle (rad, mrad, deg, mdeg), "
                                                            "found unit 'm'"),
    ('{ column = "roll" }', "fields.Var2.unit", "column 'roll' is an angle (rad, mrad, deg, mdeg): state its unit"),
    ('{ column = "mx", scale = 0.1 }', "fields.Var2.unit", "column 'mx' is a magnetic flux density "
                                                           "(T, mT, uT, nT, gauss, mgauss): state its unit"),
    ('{ column = "state", unit = "m" }', "fields.Var2.unit", "column 'state' is dimensionless ('', -, 1, %), "
                                                             "found unit 'm'"),
    ('{ column = "gz", unit = "furlong" }', "fields.Var2.unit",
     "unknown unit 'furlong'; column 'gz' is an angular rate (rad/s, deg/s, mdeg/s)"),
])
def test_standard_columns_take_their_own_units(tmp_path, spec, key, message):
    text = VAR_PROFILE.replace('{ column = "roll", unit = "deg" }', spec)
    assert refused(tmp_path, text).endswith(f"field '{key}': {message}")


def test_other_columns_are_kept_with_any_unit(tmp_path):
    text = VAR_PROFILE.replace("Var4 = {", 'Var5 = { column = "Battery_level", unit = "%" }\n'
                               'Var6 = { column = "mag_x_counts" }\nVar7 = { column = "state", unit = "" }\nVar4 = {')
    (tmp_path / "ok.toml").write_text(text)
    log = tmp_path / "export.csv"
    log.write_text("Var1,Var2,Var3,Var4,Var5,Var6,Var7\n1000,10,2560,50,80,-12,3\n1005,11,2560,50,79,-13,3\n")
    nav = read_navdata(log, profile=tmp_path / "ok.toml")
    assert nav.table["Battery_level"].tolist() == pytest.approx([0.8, 0.79])
    assert nav.table["mag_x_counts"].tolist() == [-12, -13] and nav.table["state"].tolist() == [3, 3]
    assert (nav.units["Battery_level"], nav.units["mag_x_counts"]) == ("1", "1")


def test_unknown_units_are_listed_as_written(tmp_path):
    msg = refused(tmp_path, VAR_PROFILE.replace('unit = "ms"', 'unit = "m"'))
    assert msg.endswith("field 'time.unit': the timestamp is a time (s, ms, us, ns), found unit 'm'")
    msg = refused(tmp_path, VAR_PROFILE.replace('unit = "ms"', 'unit = "hours"'))
    assert msg.endswith("unknown unit 'hours'; the timestamp is a time (s, ms, us, ns)")
    msg = refused(tmp_path, VAR_PROFILE.replace('unit = "ms"\n', ""))
    assert msg.endswith("field 'time.unit': the timestamp is a time (s, ms, us, ns): state its unit")
    msg = refused(tmp_path, VAR_PROFILE.replace("Var4 = {", 'Var5 = { column = "battery", unit = "furlong" }\n'
                                                "Var4 = {"))
    assert "field 'fields.Var5.unit': unknown unit 'furlong'; known units: " in msg
    listed = msg.split("known units: ")[1].split(", ")
    assert {"T", "mT", "uT", "nT", "gauss", "deg/s", "m/s^2", "''", "%"} <= set(listed)
    assert not {"t", "mt", "ut", "nt", "g_mag", "text"} & set(listed)


def test_two_writers_of_state_are_refused(tmp_path):
    text = QUIRKS.replace("repeats = true", 'state_from = "Var5"').replace(
        "Var3 = { column = \"az\"", "Var6 = { column = \"state\" }\nVar3 = { column = \"az\"")
    assert refused(tmp_path, text).endswith(
        "field 'quirks.state_from': column 'state' is written by more than one field: fields.Var6 and "
        "quirks.state_from (state_from derives column 'state')")


@pytest.mark.parametrize("name", ["psdrone", "tofmap", "ardrone-rostopic"])
def test_a_users_profile_cannot_take_a_built_in_name(tmp_path, name):
    msg = refused(tmp_path, VAR_PROFILE.replace('name = "matlab-vars"', f'name = "{name}"'))
    assert msg.endswith(f"field 'profile.name': name '{name}' is a built-in profile's; choose another")
    shipped = navdata_profile.PROFILE_FOLDER / "ardrone_rostopic.toml"
    assert load_profile(shipped).name == "ardrone-rostopic" == known_profiles()["ardrone-rostopic"].name


def test_repeats_compare_every_raw_field(tmp_path):
    """A line equal to the previous one in its mapped fields but not in an unmapped one is
    kept; one equal in every field but the time is a re-written packet; one equal in the
    time too is counted apart, once (not also as a duplicate timestamp)."""
    (tmp_path / "vars.toml").write_text(VAR_PROFILE)
    log = tmp_path / "export.csv"
    log.write_text("Var1,Var2,Var3,Var4,Var5\n"
                   "1000,10,2560,50,x\n"
                   "1005,10,2560,50,y\n"     # Var5 differs: kept
                   "1010,10,2560,50,y\n"     # a new timestamp: dropped
                   "1010,10,2560,50,y\n"     # timestamp too: dropped, counted apart
                   "1015,-5,2048,-20,z\n"
                   "1015,-5,2048,-20,w\n")   # a duplicate timestamp, not a repeat
    nav = read_navdata(log, profile=tmp_path / "vars.toml")
    assert nav.lines.tolist() == [2, 3, 6, 7]
    found = {k: f.positions for (_, k), f in nav.report.findings.items()}
    assert found["lines repeating the previous line exactly, timestamp too, dropped"] == [5]
    assert next(v for k, v in found.items() if "with a new timestamp" in k) == [4]
    assert found["duplicate timestamps"] == [7]


def test_the_documented_profile_example_loads(tmp_path):
    """The TOML block under "Writing a profile" in docs/recording.md, as written, reads a log."""
    doc = (Path(__file__).resolve().parents[1] / "docs" / "recording.md").read_text()
    block = doc[doc.index("**Writing a profile**"):].split("```toml\n", 1)[1].split("```", 1)[0]
    (tmp_path / "lab.toml").write_text(block)
    profile = load_profile(tmp_path / "lab.toml")
    assert profile.name == "lab-export" and profile.state_from == "Var5" and profile.repeats
    header = ",".join(f"Var{k}" for k in range(1, 20))
    row = ["0"] * 19
    row[1], row[4], row[13], row[14], row[15], row[16] = "3", "120", "2048", "2048", "2560", "164"
    later = list(row)
    later[0] = "0.005"
    (tmp_path / "log.csv").write_text("\n".join([header, ",".join(row), ",".join(later)]) + "\n")
    nav = read_navdata(tmp_path / "log.csv", profile=tmp_path / "lab.toml")
    assert nav.lines.tolist() == [2] and nav.table["state"].tolist() == [3]
    assert nav.table["az"][0] == pytest.approx(STANDARD_GRAVITY) and nav.table["altitude_demo"][0] == 1.2
    assert np.degrees(nav.table[["pitch", "gx"]].iloc[0]).tolist() == pytest.approx([-3, 10], rel=1e-5)


@pytest.mark.parametrize("header, why", [
    ("time:foo:bar", "no field has a [unit]"),
    ("time[s]:ax[furlong]", "unknown unit 'furlong'"),
    ("roll[deg]:ax[g]", "the first field must be the timestamp"),
])
def test_a_header_no_reader_knows_lists_the_profiles(tmp_path, capsys, header, why):
    log = tmp_path / "log.txt"
    log.write_text(f"# a comment\n{header}\n1:2:3\n")
    with pytest.raises(TofmapError) as e:
        read_navdata(log)
    msg = str(e.value)
    assert msg.startswith(f"{log}, line 2: no navdata profile reads this header, nor tofmap's name[unit] layout (")
    assert why in msg and "\n" not in msg
    assert "known navdata profiles: psdrone, ardrone-rostopic, tofmap" in msg and "--navdata-profile FILE" in msg
    with pytest.raises(SystemExit):
        main(["info", str(log), "--format", "navdata"])
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "known navdata profiles" in err
    with pytest.raises(TofmapError, match="first field must be the timestamp|not of the form|unknown unit"):
        read_navdata(log, profile="tofmap")                   # named: the name[unit] reader's own error


def test_an_empty_log_says_so(tmp_path):
    log = tmp_path / "log.txt"
    log.write_text("# nothing\n\n")
    with pytest.raises(TofmapError, match="empty navdata file"):
        read_navdata(log)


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
