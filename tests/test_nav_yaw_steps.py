"""Steps of the firmware yaw and the magnetometer heading, found against the integrated
gyro and removed (``tofmap.nav.yaw_steps``), on simulated and real recordings."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from shared_data import SHARED
from tofmap.nav.config import NavConfig
from tofmap.nav.estimate import estimate_navigation
from tofmap.nav.yaw_steps import FIRMWARE, MAGNETOMETER, find_yaw_steps, remove_steps
from tofmap.read.recording import open_recording
from tofmap.sim import SimConfig, simulate
from tofmap.units import wrap_angle

ARDRONE = SHARED / "ardrone2" / "getExpData7_24_8.mat"
SIZES_DEG = (5.0, 45.0, 140.0, 180.0)
STILL_S = 10.0


@pytest.fixture(scope="module")
def sim_flight(tmp_path_factory):
    """A simulated flight without the firmware's own take-off yaw jump, few frames."""
    d = SimConfig()
    cfg = replace(d, camera=replace(d.camera, fps=0.1, write_amplitude=False),
                  attitude=replace(d.attitude, takeoff_yaw_jump_deg=0.0))
    rec = open_recording(simulate("flight", tmp_path_factory.mktemp("yawsteps") / "flight", seed=5,
                                  still_s=STILL_S, config=cfg))
    return rec, estimate_navigation(rec.navdata)


@pytest.fixture(scope="module")
def real_flight():
    if not ARDRONE.exists():
        pytest.skip(f"shared real AR.Drone flight not found: {ARDRONE}")
    rec = open_recording(ARDRONE)
    return rec, estimate_navigation(rec.navdata)


def takeoff_s(rec) -> float:
    """Seconds from the first navdata sample to take-off: the simulation's event, or
    the first non-zero ultrasonic altitude (it reads 0 on the ground)."""
    t = rec.navdata.table["t"].to_numpy()
    events = rec.meta.get("simulation", {}).get("events_t", {})
    if "takeoff" in events:
        return float(events["takeoff"] - t[0])
    alt = rec.navdata.table["altitude"].to_numpy()
    return float(t[np.argmax(alt > 0)] - t[0])


def with_step(rec, column_change, at_s: float):
    """A copy of the recording's navdata with ``column_change(table, after)`` applied from ``at_s`` on."""
    nav = rec.navdata
    table = nav.table.copy()
    t = table["t"].to_numpy()
    column_change(table, t >= t[0] + at_s)
    return replace(nav, table=table)


def firmware_step(deg: float):
    def change(table, after):
        table.loc[after, "yaw"] = wrap_angle(table.loc[after, "yaw"].to_numpy() + math.radians(deg))
    return change


def yaw_rmse_deg(a, b) -> float:
    """RMSE (deg) of the world-vertical component of the rotation between two estimates."""
    e = (a.rotations() * b.rotations().inv()).as_rotvec()[:, 2]
    return math.degrees(float(np.sqrt(np.mean(e ** 2))))


def check_one_step(res, source: str, deg: float, at_s: float, tol_deg: float = 0.3) -> None:
    steps = [s for s in res.inputs.yaw_steps if s.source == source]
    assert len(steps) == 1, res.notes
    s = steps[0]
    assert abs(s.t - at_s) < 0.011
    assert abs(math.degrees(wrap_angle(s.size - math.radians(deg)))) < tol_deg
    note = next(n for n in res.notes if n.startswith(f"{source}: 1 step removed"))
    assert f"t={s.t:.2f} s" in note


# ---------------------------------------------------------------- the detector itself
def fast_turns(rate_hz=200.0, seconds=20.0, seed=0):
    """Gyro yaw with back-and-forth turns at up to 100 °/s and a firmware yaw that
    follows them (offset, 0.01° noise, 0.05°/√s random walk)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 1.0 / rate_hz)
    rate = np.radians(100.0) * np.sign(np.sin(2 * np.pi * t / 3.0)) * (t > 2.0)
    rate = np.convolve(rate, np.ones(20) / 20, mode="same")          # 0.1 s rate ramps
    ref = np.cumsum(rate) / rate_hz
    fw = wrap_angle(ref + 1.0 + rng.standard_normal(len(t)) * math.radians(0.01)
                    + np.cumsum(rng.standard_normal(len(t))) * math.radians(0.05) / math.sqrt(rate_hz))
    return t, wrap_angle(ref), fw


def test_fast_turns_seen_by_the_gyro_are_no_step():
    t, ref, fw = fast_turns()
    assert find_yaw_steps(t, fw, ref, [slice(0, len(t))], 200.0, FIRMWARE) == []


@pytest.mark.parametrize("deg", SIZES_DEG)
def test_a_step_during_a_fast_turn_is_found_and_removed(deg):
    t, ref, fw = fast_turns()
    k = int(np.searchsorted(t, 9.0))
    ramp = np.clip((np.arange(len(t)) - k + 1) / 3.0, 0.0, 1.0)        # over 3 samples
    stepped = wrap_angle(fw + ramp * math.radians(deg))
    steps = find_yaw_steps(t, stepped, ref, [slice(0, len(t))], 200.0, FIRMWARE)
    assert len(steps) == 1 and abs(steps[0].index - k) <= 2
    assert abs(math.degrees(wrap_angle(steps[0].size - math.radians(deg)))) < 0.05
    fixed = remove_steps(stepped, steps)
    outside = np.abs(np.arange(len(t)) - k) > 3
    assert np.degrees(np.abs(wrap_angle(fixed - fw))[outside]).max() < 0.05


def test_spikes_and_short_segments_are_no_step():
    t, ref, fw = fast_turns()
    spiky = fw.copy()
    spiky[1000:1003] += math.radians(30.0)                               # 3 samples, back again
    assert find_yaw_steps(t, spiky, ref, [slice(0, len(t))], 200.0, FIRMWARE) == []
    assert find_yaw_steps(t[:30], fw[:30], ref[:30], [slice(0, 30)], 200.0, FIRMWARE) == []
    nan = fw.copy()
    nan[::7] = np.nan
    assert find_yaw_steps(t, nan, ref, [slice(0, len(t))], 200.0, FIRMWARE) == []


# ---------------------------------------------------------------- simulated flight
def test_simulated_flight_without_steps_reports_none(sim_flight):
    rec, base = sim_flight
    assert base.inputs.yaw_steps == []
    assert not any("step" in n for n in base.notes)


#: (fixture, seconds after take-off of the mid-flight step, tolerance of the step's size °):
#: the real firmware's own yaw changes by ~0.5° at its take-off (below the threshold), in the size
FLIGHTS = {"sim_flight": (15.0, 0.3), "real_flight": (12.0, 0.7)}


@pytest.mark.parametrize("flight", sorted(FLIGHTS))
@pytest.mark.parametrize("deg", SIZES_DEG)
@pytest.mark.parametrize("when", ["take-off", "mid-flight"])
def test_firmware_yaw_step_in_a_flight(request, flight, deg, when):
    rec, base = request.getfixturevalue(flight)
    later, tol = FLIGHTS[flight]
    at = takeoff_s(rec) + (0.0 if when == "take-off" else later)
    res = estimate_navigation(with_step(rec, firmware_step(deg), at))
    check_one_step(res, FIRMWARE, deg, at, tol_deg=tol)
    assert yaw_rmse_deg(res, base) < 0.5


def test_magnetometer_heading_step_in_a_simulated_flight(sim_flight):
    rec, base = sim_flight
    deg, at = 45.0, takeoff_s(rec) + 15.0
    hard_iron = np.array(rec.meta["simulation"]["injected"]["mag_hard_iron_uT"]) * 1e-6

    def turn_field(table, after):  # the field (hard iron apart) turned: heading + deg
        c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        mx, my = (table.loc[after, k].to_numpy() - h for k, h in (("mx", hard_iron[0]), ("my", hard_iron[1])))
        table.loc[after, "mx"] = c * mx + s * my + hard_iron[0]
        table.loc[after, "my"] = -s * mx + c * my + hard_iron[1]

    res = estimate_navigation(with_step(rec, turn_field, at))
    check_one_step(res, MAGNETOMETER, deg, at, tol_deg=1.0)  # the heading's noise: ~1.5° a sample
    assert [s for s in res.inputs.yaw_steps if s.source == FIRMWARE] == []
    assert yaw_rmse_deg(res, base) < 0.5
    ekf_base = estimate_navigation(rec.navdata, NavConfig(method="ekf"))
    ekf = estimate_navigation(with_step(rec, turn_field, at), NavConfig(method="ekf"))
    check_one_step(ekf, MAGNETOMETER, deg, at, tol_deg=1.0)
    assert yaw_rmse_deg(ekf, ekf_base) < 0.5


# ---------------------------------------------------------------- the real AR.Drone flight
def test_real_flight_without_steps_reports_none(real_flight):
    rec, base = real_flight
    assert base.inputs.yaw_steps == []
    assert not any("step" in n for n in base.notes)


def test_the_ekf_gets_the_step_free_firmware_yaw(real_flight):
    rec, _ = real_flight
    at = takeoff_s(rec)
    base = estimate_navigation(rec.navdata, NavConfig(method="ekf"))
    res = estimate_navigation(with_step(rec, firmware_step(140.0), at), NavConfig(method="ekf"))
    check_one_step(res, FIRMWARE, 140.0, at, tol_deg=0.7)
    assert yaw_rmse_deg(res, base) < 0.5


def test_tofmap_nav_summary_lists_the_steps(real_flight):
    from tofmap.nav_run import format_navigation_summary, summarise_navigation

    rec, base = real_flight
    at = takeoff_s(rec)
    res = estimate_navigation(with_step(rec, firmware_step(140.0), at))
    summary = summarise_navigation(res, rec, NavConfig())
    [step] = summary["yaw_steps_removed"]
    assert step["source"] == FIRMWARE and abs(step["t_s"] - at) < 0.011 and abs(step["size_deg"] - 140.0) < 0.7
    assert any(line.startswith("  note: firmware yaw: 1 step removed (t=") for line in format_navigation_summary(summary))
    assert summarise_navigation(base, rec, NavConfig())["yaw_steps_removed"] == []
