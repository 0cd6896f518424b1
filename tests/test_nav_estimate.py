"""Navigation: calibration, attitude pieces and the fused estimate against simulated truth."""
from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from tofmap.errors import TofmapError
from tofmap.evaluation.attitude import align, attitude_error
from tofmap.nav import attitude as att
from tofmap.nav.calibration import Calibration, calibrate_still, detect_still, fit_hard_iron
from tofmap.nav.config import NavConfig
from tofmap.nav.complementary import firmware_attitude
from tofmap.nav.estimate import estimate_navigation
from tofmap.nav.fit import Hold, fit_to_holds
from tofmap.read.recording import open_recording
from tofmap.sim import SimConfig, simulate
from tofmap.units import STANDARD_GRAVITY

ARDRONE = Path(__file__).resolve().parents[2] / "shared" / "data" / "ardrone2" / "getExpData7_24_8.mat"


def _navdata_only(cfg: SimConfig) -> SimConfig:
    """Few frames (one every 10 s): these tests need the navdata only."""
    return replace(cfg, camera=replace(cfg.camera, fps=0.1, write_amplitude=False))


@pytest.fixture(scope="session")
def sims(tmp_path_factory):
    root = tmp_path_factory.mktemp("nav")
    out = {}
    for name in ("flight", "yaw-holds"):
        out[name] = open_recording(simulate(name, root / name, seed=11, config=_navdata_only(SimConfig())))
    out["noiseless"] = open_recording(simulate("flight", root / "noiseless", seed=11,
                                               config=_navdata_only(SimConfig.noiseless())))
    d = SimConfig()  # constant biases (no in-run drift), so that "the injected bias" is one number
    steady = replace(d, imu=replace(d.imu, gyro_bias_walk_deg_s_sqrt_s=0.0, accel_bias_walk_g_sqrt_s=0.0))
    out["steady"] = open_recording(simulate("yaw-holds", root / "steady", seed=12, config=_navdata_only(steady)))
    return out


def errors(rec, result, source="fused"):
    t = result.states["t"].to_numpy()
    sel = (t >= rec.ground_truth.t[0]) & (t <= rec.ground_truth.t[-1])
    truth = rec.ground_truth.interpolate(t[sel]).rotations
    a, b = align(result.sources["fused"][sel], truth, with_body_offset=False)
    return {k: attitude_error(r[sel], truth, a, b) for k, r in result.sources.items()}


def test_tilt_and_heading_formulas():
    rot = Rotation.from_euler("ZYX", [[0.7, 0.2, -0.3], [-2.0, -0.4, 0.1]])
    f = rot.inv().apply([0, 0, STANDARD_GRAVITY])
    roll, pitch = att.tilt_from_accel(f)
    np.testing.assert_allclose(roll, [-0.3, 0.1], atol=1e-12)
    np.testing.assert_allclose(pitch, [0.2, -0.4], atol=1e-12)
    field_w = np.array([20e-6, 0.0, -40e-6])  # north along +x, pointing down
    yaw = att.heading_from_mag(rot.inv().apply(field_w), roll, pitch)
    np.testing.assert_allclose(yaw, [0.7, -2.0], atol=1e-12)


def test_gyro_integration_of_a_constant_rate():
    t = np.arange(2001) / 200.0
    w = np.tile([0.1, -0.2, 0.3], (len(t), 1))
    r = att.integrate_gyro(t, w, Rotation.identity())
    expect = Rotation.from_rotvec(np.outer(t, [0.1, -0.2, 0.3]))
    assert (r.inv() * expect).magnitude().max() < 1e-9


def test_gyro_integration_order_with_varying_rates():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.004, 0.006, 300))
    w = rng.normal(0, 1.0, (300, 3))                      # rad/s, body axes, changing every sample
    start = Rotation.from_euler("ZYX", [0.7, -0.2, 0.4])
    r = att.integrate_gyro(t, w, start)
    step = start
    for k in range(1, len(t)):                            # R_k = R_k−1 · Exp(ω̄ dt), body rates on the right
        step = step * Rotation.from_rotvec(0.5 * (w[k] + w[k - 1]) * (t[k] - t[k - 1]))
    assert (r[-1].inv() * step).magnitude() < 1e-9
    wrong = start
    for k in range(1, len(t)):
        wrong = Rotation.from_rotvec(0.5 * (w[k] + w[k - 1]) * (t[k] - t[k - 1])) * wrong
    assert (r[-1].inv() * wrong).magnitude() > 1e-3     # the test tells the orders apart


def test_complementary_pulls_a_drifting_gyro_to_the_measurement():
    n = 20000
    gyro = Rotation.from_euler("z", np.linspace(0, 0.2, n)[:, None])  # 11° of drift
    meas = Rotation.identity(n)
    out = att.complementary(gyro, meas, x=0.01, zero_phase=False)
    assert out[-1].magnitude() < np.radians(0.5) < gyro[-1].magnitude()
    held = att.complementary(gyro, meas, x=0.01, zero_phase=False, meas_weight=np.zeros(n))
    assert (held.inv() * gyro).magnitude().max() < 1e-9  # no trust, no pull


def test_blend_tilt_yaw_moves_components_separately():
    a = Rotation.identity()
    b = Rotation.from_rotvec([0.02, 0.0, 0.1])
    np.testing.assert_allclose(att.blend_tilt_yaw(a, b, 1.0, 0.0).as_rotvec(), [0.02, 0, 0], atol=1e-12)
    np.testing.assert_allclose(att.blend_tilt_yaw(a, b, 0.0, 0.5).as_rotvec(), [0, 0, 0.05], atol=1e-12)


def test_firmware_jump_at_take_off_is_removed():
    n = 400
    truth = Rotation.from_euler("z", np.linspace(0, 0.3, n)[:, None])
    fw_euler = truth.as_euler("ZYX")[:, ::-1].copy()
    fw_euler[200:, 2] += np.radians(6.0)        # the AR.Drone's yaw jump ...
    state = np.r_[np.full(200, 2.0), np.full(200, 6.0)]  # ... when it leaves "landed"
    fixed = firmware_attitude(fw_euler, state, truth, window=1)
    assert (fixed.inv() * truth).magnitude().max() < np.radians(0.05)


def test_still_detection_and_calibration_recover_the_injection(sims):
    rec = sims["steady"]
    sim = rec.meta["simulation"]
    nav = rec.navdata
    t0, t1 = detect_still(nav.table, nav.rate_hz())
    true_end = sim["events_t"]["hold0_end"]
    assert t0 == nav.t[0] and true_end - 1.5 < t1 <= true_end
    cal = calibrate_still(nav.table, nav.rate_hz())
    inj = sim["injected"]
    gyro_bias = np.radians(inj["gyro_bias_deg_s"])
    np.testing.assert_allclose(cal.bias("gyro"), gyro_bias, rtol=0.1)
    accel_bias = np.array(inj["accel_bias_g"]) * STANDARD_GRAVITY
    np.testing.assert_allclose(cal.bias("accel"), accel_bias, rtol=0.1)
    noise = sim["config"]["imu"]
    np.testing.assert_allclose(cal.sensors["gyro"].noise_std, np.radians(noise["gyro_noise_deg_s"]), rtol=0.1)
    np.testing.assert_allclose(cal.sensors["mag"].noise_std, np.array(noise["mag_noise_uT"]) * 1e-6, rtol=0.1)
    np.testing.assert_allclose(np.array(cal.sensors["accel"].noise_std)[[0, 2]],
                               np.array(noise["accel_noise_g"])[[0, 2]] * STANDARD_GRAVITY, rtol=0.1)


def test_calibration_file_round_trip(tmp_path, sims):
    nav = sims["yaw-holds"].navdata
    cal = calibrate_still(nav.table, nav.rate_hz())
    cal.save(tmp_path / "calib.toml")
    back = Calibration.load(tmp_path / "calib.toml")
    np.testing.assert_allclose(back.bias("gyro"), cal.bias("gyro"))
    assert back.still_end_s == cal.still_end_s
    assert tomllib.loads((tmp_path / "calib.toml").read_text())["sensors"]["gyro"]["bias"] == cal.sensors["gyro"].bias
    (tmp_path / "bad.toml").write_text("still_start_s = 1\n")
    with pytest.raises(TofmapError, match="not a tofmap calibration"):
        Calibration.load(tmp_path / "bad.toml")


def test_hard_iron_fit_from_turns():
    yaw = np.linspace(0, np.radians(120), 500)
    rot = Rotation.from_euler("ZYX", np.column_stack([yaw, np.full_like(yaw, 0.05), np.zeros_like(yaw)]))
    offset = np.array([3e-6, -2e-6, 0.0])
    m = rot.inv().apply([24e-6, 0, -41e-6]) + offset
    est = fit_hard_iron(m, Rotation.from_euler("z", 0.4) * rot)  # an unknown yaw offset is fine
    np.testing.assert_allclose(est[:2], offset[:2], atol=2e-7)
    assert fit_hard_iron(m[:100], rot[:100]) is None  # 24° of turn is not enough


def test_fused_attitude_beats_every_single_source_on_the_flight(sims):
    rec = sims["flight"]
    res = estimate_navigation(rec.navdata)
    e = errors(rec, res)
    for axis in range(3):
        for source in ("gyro", "accel_mag", "firmware"):
            assert e["fused"].rmse[axis] < e[source].rmse[axis], (axis, source, e[source].rmse, e["fused"].rmse)
    assert e["fused"].rmse.max() < 0.3


def test_noiseless_flight_is_tracked_closely(sims):
    rec = sims["noiseless"]
    res = estimate_navigation(rec.navdata)
    e = errors(rec, res)
    assert e["gyro"].rmse.max() < 0.01   # the gyro alone integrates exactly ...
    assert e["fused"].rmse.max() < 0.05  # ... and the accelerometer/magnetometer pull little
    t = res.states["t"].to_numpy()
    truth = rec.ground_truth.interpolate(t).positions
    drift = np.linalg.norm((res.states[["x", "y", "z"]].to_numpy() - (truth - truth[0]))[-1])
    assert drift < 0.05


def test_gap_restarts_cleanly(sims):
    rec = sims["flight"]
    table = rec.navdata.table
    t = table["t"].to_numpy()
    cut = (t > t[0] + 50) & (t < t[0] + 51)  # one second missing in mid-flight
    nav = replace(rec.navdata, table=table[~cut].reset_index(drop=True), lines=rec.navdata.lines[~cut])
    res = estimate_navigation(nav)
    assert len(res.inputs.gaps) == 1 and res.states["segment"].max() == 1
    assert np.isfinite(res.states.drop(columns="segment").to_numpy()).all()
    e = errors(rec, res)
    assert e["fused"].rmse.max() < 0.5


def test_nan_samples_never_propagate(sims):
    rec = sims["flight"]
    table = rec.navdata.table.copy()
    table.loc[1000:1010, ["gx", "az"]] = np.nan
    res = estimate_navigation(replace(rec.navdata, table=table))
    assert np.isfinite(res.states.drop(columns="segment").to_numpy()).all()
    assert res.inputs.outliers["gx"]["nan"] == 11


def test_fit_to_holds_finds_weights_and_hard_iron(sims):
    rec = sims["yaw-holds"]
    ev = rec.meta["simulation"]["events_t"]
    t0 = rec.navdata.t[0]
    holds = [Hold(ev[f"hold{k}_start"] - t0 + 1, ev[f"hold{k}_end"] - t0 - 1, 0, 0, math.radians(90 * k))
             for k in range(4)]
    cal = fit_to_holds(rec.navdata, holds)
    inj = np.array(rec.meta["simulation"]["injected"]["mag_hard_iron_uT"][:2]) * 1e-6
    np.testing.assert_allclose(cal.mag_hard_iron[:2], inj, atol=0.2e-6)
    assert cal.fit_rmse_deg < 0.3 and 0 <= cal.w_yaw <= 1 and cal.complementary_x > 0
    assert Hold.parse("1:29:90").yaw == pytest.approx(math.pi / 2)
    with pytest.raises(TofmapError, match="END > START"):
        Hold.parse("5:1:0")


def test_navigation_needs_body_axes_gyro_and_accel(sims):
    nav = sims["flight"].navdata
    with pytest.raises(TofmapError, match="gyroscope"):
        estimate_navigation(replace(nav, table=nav.table.drop(columns=["gx"])))
    with pytest.raises(TofmapError, match="body-axis"):
        estimate_navigation(replace(nav, axes="camera"))
    with pytest.raises(TofmapError, match="unknown navigation method"):
        estimate_navigation(nav, NavConfig(method="magic"))


def real_flight_errors():
    rec = open_recording(ARDRONE)
    res = estimate_navigation(rec.navdata)
    t = res.states["t"].to_numpy()
    sel = (t >= rec.ground_truth.t[0]) & (t <= rec.ground_truth.t[-1])
    truth = rec.ground_truth.interpolate(t[sel]).rotations
    a, b = align(res.sources["fused"][sel], truth, with_body_offset=True)
    return b, {k: attitude_error(r[sel], truth, a, b) for k, r in res.sources.items()}


@pytest.mark.skipif(not ARDRONE.exists(), reason="../shared/data/ardrone2 not present")
def test_real_ardrone_flight_fused_tilt_beats_single_sources():
    b, e = real_flight_errors()
    assert abs(b.as_euler("ZYX", degrees=True)[0]) > 60  # OptiTrack's marker is turned on the body
    for axis in (1, 2):  # pitch, roll
        for source in ("gyro", "accel_mag", "firmware"):
            assert e["fused"].rmse[axis] < e[source].rmse[axis]


@pytest.mark.skipif(not ARDRONE.exists(), reason="../shared/data/ardrone2 not present")
@pytest.mark.xfail(strict=True, reason="known shortfall: without a magnetometer the yaw blends gyro and firmware "
                                       "with w_yaw = 0.5, and on this flight the gyro alone is better (1.59° vs 1.74°)")
def test_real_ardrone_flight_fused_yaw_beats_single_sources():
    _, e = real_flight_errors()
    assert e["fused"].rmse[0] < min(e["gyro"].rmse[0], e["firmware"].rmse[0])


def test_nav_and_calibrate_cli(tmp_path, sims):
    import json
    import subprocess
    import sys

    cli = Path(__file__).resolve().parents[1] / "cli.py"
    holds = sims["yaw-holds"]
    ev = holds.meta["simulation"]["events_t"]
    t0 = holds.navdata.t[0]
    hold_args = sum((["--hold", f"{ev[f'hold{k}_start'] - t0 + 1}:{ev[f'hold{k}_end'] - t0 - 1}:{90 * k}"]
                     for k in range(4)), [])
    r = subprocess.run([sys.executable, str(cli), "calibrate", str(holds.path), "-o", str(tmp_path / "calib.toml"),
                        *hold_args], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "fitted to the holds" in r.stdout and Calibration.load(tmp_path / "calib.toml").w_yaw is not None
    out = tmp_path / "nav"
    r = subprocess.run([sys.executable, str(cli), "nav", str(sims["flight"].path), "-o", str(out),
                        "--calibration", str(tmp_path / "calib.toml")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    states = pd.read_csv(out / "nav_states.csv")
    assert list(states.columns[:4]) == ["t", "roll", "pitch", "yaw"] and len(states) == len(sims["flight"].navdata.table)
    summary = json.loads((out / "nav_summary.json").read_text())
    assert summary["accuracy"]["attitude"]["fused"]["rmse_roll_deg"] < 0.3
    for png in ("nav_filter.png", "nav_attitude.png", "nav_position.png"):
        assert (out / png).stat().st_size > 10_000
    bad = subprocess.run([sys.executable, str(cli), "calibrate", str(holds.path), "-o", str(tmp_path / "x.toml"),
                          "--hold", "5:1:0"], capture_output=True, text=True)
    assert bad.returncode == 2 and "END > START" in bad.stderr and "Traceback" not in bad.stderr


def test_states_csv_as_pandas_writes_it(tmp_path, monkeypatch):
    """nav_states.csv's row formatter writes what pandas' to_csv did: t to the
    microsecond, other floats to 9 digits, NaN empty, ints and flags as they are, in
    blocks of rows (the block size made small here so that there are several)."""
    import io
    from types import SimpleNamespace

    from tofmap.nav import outputs

    rng = np.random.default_rng(3)
    n = 257
    states = pd.DataFrame({"t": 1.7e9 + np.cumsum(rng.uniform(0.004, 0.006, n)), "roll": rng.normal(0, 1e-4, n),
                           "x": rng.normal(0, 30, n), "segment": np.arange(n) // 100, "still": rng.random(n) < 0.5})
    states.loc[[0, 7, n - 1], "x"] = np.nan
    states.loc[3, "roll"] = -0.0
    expected = io.StringIO()
    states.assign(t=states["t"].map("{:.6f}".format)).to_csv(expected, index=False, float_format="%.9g")
    monkeypatch.setattr(outputs, "STATES_CSV_ROWS", 100)
    outputs.write_states(tmp_path / "s.csv", SimpleNamespace(states=states))
    outputs.write_states(tmp_path / "empty.csv", SimpleNamespace(states=states.iloc[:0]))
    assert (tmp_path / "s.csv").read_text() == expected.getvalue()
    assert (tmp_path / "empty.csv").read_text() == "t,roll,x,segment,still\n"
