"""The study's ps_drone navdata log: its exact layout (header, raw counts, quirks) read into
SI, the same attitude as tofmap's layout of the same samples, the gyro scale fitted by
calibrate, logs as recordings (a bare file, a folder with a .txt log and frames), and
real AR.Drone 2.0 packets written in that layout."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from shared_data import SHARED
from tofmap.cli import main
from tofmap.errors import TofmapError
from tofmap.nav.calibration import calibrate_still, fit_gyro_scale
from tofmap.nav.estimate import estimate_navigation
from tofmap.read.frames_npz import write_frame_index, write_npz_frame
from tofmap.read.navdata_profile import PSDRONE_HEADER, read_navdata
from tofmap.read.navdata_text import read_navdata_text, write_navdata_text
from tofmap.read.recording import open_recording
from tofmap.sim.psdrone import simulate_psdrone_log
from tofmap.sim.sensors import FILE_UNITS
from tofmap.units import STANDARD_GRAVITY

PACKETS = SHARED / "ardrone_packets" / "sampledata.js"
ZERO = "repeating the previous one exactly"


@pytest.fixture(scope="module")
def wiggle(tmp_path_factory):
    """A 40 s ps_drone log of the wiggle scenario (turns about all three axes)."""
    folder = tmp_path_factory.mktemp("psdrone")
    log, injected = simulate_psdrone_log(folder / "flight_log.txt", "wiggle", seed=4, still_s=8.0, duration_s=40.0)
    return log, injected, read_navdata(log.path)


def test_conversion_constants_and_quirks_by_hand(tmp_path):
    rows = ["1500000000.0:5:2:30:120:100:100:50:0:0:0:0:0:0:0:0:0:0:0",             # raw packet not yet there
            "1500000000.005:5:2:30:120:100:100:50:1:2:3:1150:1150:2048:2048:2560:164:-82:20",
            "1500000000.01:5:2:30:120:100:100:50:1:2:3:1150:1150:2048:2048:2560:164:-82:20",  # re-written
            "1500000000.0151:5:2:30:0:0:0:0:1:2:3:1150:1150:2560:1536:2048:0:0:0"]
    path = tmp_path / "log.txt"
    path.write_text(PSDRONE_HEADER + "\n" + "\n".join(rows) + "\n")
    nav = read_navdata(path)
    tab = nav.table
    assert nav.profile == "psdrone" and nav.lines.tolist() == [3, 5]
    assert tab["t"].tolist() == pytest.approx([1500000000.005, 1500000000.0151], abs=1e-7)
    assert tab["az"][0] == pytest.approx(STANDARD_GRAVITY) and tab["ax"][0] == 0 == tab["ay"][0]
    assert tab[["ax", "ay", "az"]].iloc[1].tolist() == pytest.approx([STANDARD_GRAVITY, -STANDARD_GRAVITY, 0])
    assert np.degrees(tab[["gx", "gy", "gz"]].iloc[0]).tolist() == pytest.approx([10.0, -5.0, 20 / 16.4])
    assert np.degrees(tab[["roll", "pitch", "yaw"]].iloc[0]).tolist() == pytest.approx([2.0, -5.0, -30.0])
    assert tab["altitude_demo"][0] == pytest.approx(1.2) and tab["altitude"][0] == pytest.approx(1.15)
    assert tab[["vx", "vy", "vz"]].iloc[0].tolist() == pytest.approx([0.1, -0.1, -0.05])
    assert tab["state"].tolist() == [3, 2]                                  # demo_alt 0: not flying
    found = {f.kind: f for f in nav.report.findings.values()}
    assert [f.positions for k, f in found.items() if "all 0" in k] == [[2]]
    assert [f.positions for k, f in found.items() if ZERO in k] == [[4]]
    assert [f.positions for k, f in found.items() if "velocity exactly 0" in k] == [[5]]


def test_reader_gives_the_simulated_samples(wiggle):
    log, _, nav = wiggle
    assert len(nav.table) == len(log.samples)
    for col in log.samples.columns:
        assert np.allclose(nav.table[col], log.samples[col], rtol=0, atol=1e-12), col
    assert nav.report.count("navdata", next(k for _, k in nav.report.findings if ZERO in k)) == \
        len(log.repeated_lines) > 0
    found = {k: f for (_, k), f in nav.report.findings.items()}
    assert next(f for k, f in found.items() if ZERO in k).positions == log.repeated_lines[:20]
    assert next(f for k, f in found.items() if "all 0" in k).positions == log.zero_lines == [2]
    assert found["gaps"].count >= 1 and "longest 0." in found["gaps"].detail


@pytest.mark.slow
def test_same_attitude_as_the_same_samples_in_tofmap_layout(wiggle, tmp_path):
    log, _, nav = wiggle
    units = {c: FILE_UNITS[c] for c in log.samples.columns}
    write_navdata_text(tmp_path / "navdata.txt", log.samples, units)
    ours = read_navdata_text(tmp_path / "navdata.txt")
    for col in ("roll", "pitch", "yaw"):
        assert np.degrees(np.abs(ours.table[col] - nav.table[col])).max() < 1e-4
    a, b = estimate_navigation(nav).states, estimate_navigation(ours).states
    for col in ("roll", "pitch", "yaw"):
        diff = np.degrees(np.abs(np.angle(np.exp(1j * (a[col] - b[col])))))
        assert diff.max() < 0.01, col


def test_gyro_scale_fitted_within_2_percent(wiggle):
    _, injected, nav = wiggle
    cal = calibrate_still(nav.table, nav.rate_hz())
    fit = fit_gyro_scale(nav, cal)
    assert set(fit) == {"x", "y", "z"}
    for k, axis in enumerate("xyz"):
        truth = injected["gyro_counts_per_deg_s"][k]
        assert fit[axis]["sign"] == 1
        assert abs(fit[axis]["counts_per_deg_s"] / truth - 1) < 0.02, axis


def test_flipped_gyro_sign_is_found(tmp_path):
    rows = []
    for k in range(4000):           # still 5 s, then yaw turning at 20 °/s; Wz written with the wrong sign
        t = k / 200
        turning = t > 5
        yaw = -20.0 * max(t - 5, 0)   # ps_drone yaw is clockwise: a counter-clockwise turn decreases it
        wz = -int(round(16.4 * 20.0)) if turning else 0
        rows.append(f"{1.6e9 + t!r}:0:0:{yaw:.3f}:100:0:0:0:1:2:3:1000:1000:2048:2048:2560:{k % 3}:{k % 2}:{wz + 25}")
    path = tmp_path / "log.txt"
    path.write_text(PSDRONE_HEADER + "\n" + "\n".join(rows) + "\n")
    nav = read_navdata(path)
    fit = fit_gyro_scale(nav, calibrate_still(nav.table, nav.rate_hz(), (nav.t[0], nav.t[0] + 4.5)))
    assert set(fit) == {"z"} and fit["z"]["sign"] == -1
    assert fit["z"]["counts_per_deg_s"] == pytest.approx(-16.4, rel=0.01)    # signed: counts per °/s about +z


def _frames(folder, n=3):
    frames = folder / "frames"
    frames.mkdir()
    xyz = np.ones((4, 5, 3))
    for k in range(n):
        write_npz_frame(frames / f"{k:06d}.npz", xyz)
    write_frame_index(frames, 1700000002.0 + np.arange(n) * 0.2, [f"{k:06d}.npz" for k in range(n)])


def test_bare_log_and_folder_with_a_txt_log(wiggle, tmp_path):
    log, _, _ = wiggle
    rec = open_recording(log.path)
    assert rec.format == "navdata" and rec.frames is None and rec.navdata.profile == "psdrone"
    folder = tmp_path / "rec"
    folder.mkdir()
    (folder / "pico_flight_3.txt").write_bytes(log.path.read_bytes())
    _frames(folder)
    rec = open_recording(folder)
    assert rec.format == "npz" and len(rec.frames) == 3 and rec.navdata_file.name == "pico_flight_3.txt"
    assert rec.report.count("navdata", next(k for _, k in rec.report.findings if ZERO in k)) > 0
    (folder / "second.txt").write_bytes(log.path.read_bytes())
    with pytest.raises(TofmapError, match=r"2 navdata logs \(pico_flight_3.txt, second.txt\).*\[navdata\] file"):
        open_recording(folder)


def test_cli_info_on_a_bare_log(wiggle, capsys):
    log, _, _ = wiggle
    main(["info", str(log.path), "--json"])
    s = json.loads(capsys.readouterr().out)
    assert s["format"] == "navdata" and s["navdata"]["profile"] == "psdrone"
    kinds = {f["kind"]: f["count"] for f in s["findings"]}
    assert kinds[next(k for k in kinds if ZERO in k)] == len(log.repeated_lines)
    assert kinds[next(k for k in kinds if "all 0" in k)] == 1
    main(["info", str(log.path)])
    assert "profile psdrone" in capsys.readouterr().out


def _packets() -> list[dict]:
    text = PACKETS.read_text()
    return json.loads(text[text.index("["): text.rindex("]") + 1])


@pytest.mark.skipif(not PACKETS.exists(), reason="../shared/data/ardrone_packets not present")
def test_real_packets_in_the_psdrone_layout(tmp_path):
    """10 real AR.Drone 2.0 navdata packets (moresheth/dronemap, test fixture use only),
    written as ps_drone logs them: demo attitude, velocities, raw magnetometer,
    ultrasonic and IMU counts."""
    packets = _packets()
    rows = []
    for p in packets:
        d, raw, alt, mag = p["demo"], p["rawMeasures"], p["altitude"], p["magneto"]
        t = 1432778632.0 + (p["time"] - packets[0]["time"]) / 1000   # packet time in ms
        fields = [d["rotation"]["pitch"], d["rotation"]["roll"], d["rotation"]["yaw"], d["altitude"],
                  *(d["velocity"][a] for a in "xyz"), mag["mx"], mag["my"], mag["mz"], alt["vision"], alt["raw"],
                  *(raw["accelerometers"][a] for a in "xyz"), *(raw["gyroscopes"][a] for a in "xyz")]
        rows.append(":".join([repr(round(t, 6))] + [str(v) for v in fields]))
    path = tmp_path / "packets.txt"
    path.write_text(PSDRONE_HEADER + "\n" + "\n".join(rows) + "\n")
    nav = read_navdata(path)
    tab = nav.table
    assert len(tab) == 10 and not nav.report.count("navdata", "malformed lines skipped")
    g = np.linalg.norm(tab[["ax", "ay", "az"]].to_numpy(), axis=1) / STANDARD_GRAVITY
    assert 0.95 < g.mean() < 1.10 and (tab["az"] > 0.9 * STANDARD_GRAVITY).all()     # z up: +1 g
    # the firmware's own gyro (phys_measures, °/s, its axes y right, z down) against the raw counts
    phys_y = np.mean([p["physMeasures"]["gyroscopes"]["y"] for p in packets])
    assert phys_y < -10 and abs(math.degrees(tab["gy"].mean()) - (-phys_y)) < 3.0     # y left: sign flipped
    assert math.degrees(tab["pitch"].mean()) == pytest.approx(6.82, abs=0.01)         # SDK θ −6.82°: nose down
    assert math.degrees(tab["yaw"].mean()) == pytest.approx(-35.259, abs=0.001)       # SDK ψ clockwise
    assert tab["altitude"].tolist() == pytest.approx([0.238] * 10, abs=0.0015)         # altitude.raw, mm
