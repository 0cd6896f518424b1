"""Clock offset (camera − navdata) from ICP odometry against the gyro: the matching on
exact rotations, the cases where it is not observable, and end to end on simulated
recordings with injected offsets (recording.toml does not tell them)."""
from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tofmap.read.recording import open_recording
from tofmap.sim import SimConfig, simulate
from tofmap.sim.motion import build_motion
from tofmap.sync_offset import (TimeOffsetConfig, estimate_time_offset, format_time_offset, gyro_attitude,
                                match_rotations)

ROOT = Path(__file__).resolve().parents[1]
FPS, RATE = 5.0, 200.0


def run_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "cli.py"), *map(str, args)], capture_output=True, text=True)


def synthetic(offset_s: float, scenario: str = "wiggle", seconds: float = 30.0, rot_noise: float = 0.002,
              seed: int = 0, body_rate=None):
    """Frames stamped on a camera clock ``offset_s`` ahead of the navdata clock, body
    orientations with per-frame noise (rad), and a 200 Hz gyro with noise, from a
    scenario's true motion (or a given ``body_rate(τ)`` integrated)."""
    rng = np.random.default_rng(seed)
    tau = (np.arange(int(seconds * FPS)) + 0.5) / FPS
    tn = np.arange(int(seconds * RATE) + 40) / RATE - 0.1
    if body_rate is None:
        motion = build_motion(scenario, 2.0)
        R_true, gyro = motion.rotation(tau), motion.body_rate(tn)
    else:
        gyro = body_rate(tn)
        _, R_dense, _ = gyro_attitude(tn, gyro)
        R_true = Rotation.from_quat(np.array([R_dense[int(np.argmin(np.abs(tn - x)))].as_quat() for x in tau]))
    R_body = R_true * Rotation.from_rotvec(rng.standard_normal((len(tau), 3)) * rot_noise)
    gyro = gyro + rng.standard_normal(gyro.shape) * np.radians(0.05)
    gt, R_gyro, gdt = gyro_attitude(tn, gyro)
    return tau + offset_s, R_body, np.ones(len(tau), bool), gt, R_gyro, gdt


@pytest.mark.parametrize("offset_ms", [-80.0, -30.0, 0.0, 45.0, 80.0])
def test_offset_is_recovered_from_noisy_rotations_with_the_conventions_sign(offset_ms):
    est = match_rotations(*synthetic(offset_ms / 1e3, seed=int(offset_ms) + 100))
    assert est.observable, est.notes
    err = est.offset_s - offset_ms / 1e3
    assert abs(err) < 1e-3 and abs(err) < 3 * est.sigma_stat_s  # no ICP here: the statistical σ alone
    assert est.correlation_peak > 0.9 and est.gain == pytest.approx(1.0, abs=0.02)
    assert est.searched_s == pytest.approx((-0.5, 0.5))


def test_search_is_centred_on_the_known_offset():
    est = match_rotations(*synthetic(0.6), prior_offset_s=0.55)
    assert est.observable and est.offset_s == pytest.approx(0.6, abs=1e-3)
    assert est.searched_s == pytest.approx((0.05, 1.05))


def test_still_rig_is_not_observable():
    est = match_rotations(*synthetic(0.02, body_rate=lambda t: np.zeros((len(t), 3))))
    assert not est.observable and est.offset_s is None and est.sigma_s is None
    assert "barely rotates" in est.notes[0]
    assert "not observable" in "\n".join(format_time_offset(est))


def test_constant_rate_turn_is_not_observable():
    """Turning at a constant 10 °/s: shifting the windows changes nothing."""
    est = match_rotations(*synthetic(0.02, body_rate=lambda t: np.tile([0.0, 0.0, np.radians(10.0)], (len(t), 1))))
    assert not est.observable and est.offset_s is None
    assert "uncertainty" in est.notes[-1] and "not applied" in est.notes[-1]


def test_offset_beyond_the_search_range_is_not_applied():
    est = match_rotations(*synthetic(0.3), config=TimeOffsetConfig(max_lag_s=0.1))
    assert not est.observable and "edge of the search range" in est.notes[-1]


def test_windows_over_rejected_frames_are_left_out_and_counted():
    t, R, usable, gt, Rg, gdt = synthetic(0.045)
    usable[[20, 21, 60]] = False
    est = match_rotations(t, R, usable, gt, Rg, gdt)
    # 5-frame windows: frames 20–21 spoil the 7 windows starting at 15…21, frame 60 the 6 at 55…60
    assert est.windows_left_out["icp rejected"] == 13
    assert est.observable and abs(est.offset_s - 0.045) < 1e-3


# ---- end to end: simulated recordings, ICP odometry ---------------------------------

def simulated_wiggle(folder: Path, offset_s: float, seed: int, frames: int = 80) -> Path:
    """A 16 s hand-held wiggle whose camera clock runs ``offset_s`` ahead; its
    recording.toml says camera_offset_s = 0 (the offset is not known)."""
    cfg = SimConfig()
    cfg = replace(cfg, clock=replace(cfg.clock, camera_offset_s=offset_s),
                  camera=replace(cfg.camera, write_amplitude=False))
    return simulate("wiggle", folder, seed=seed, still_s=2.0, frames=frames, config=cfg)


@pytest.mark.slow
@pytest.mark.parametrize("offset_ms,seed", [(-80.0, 21), (-30.0, 22), (0.0, 23), (80.0, 25)])
def test_injected_offsets_are_recovered_within_5_ms(tmp_path, offset_ms, seed):
    rec = open_recording(simulated_wiggle(tmp_path / "rec", offset_ms / 1e3, seed))
    assert rec.camera_offset_s == 0.0 and rec.meta["simulation"]["camera_offset_s"] == offset_ms / 1e3
    nav = None
    if offset_ms == -30.0:  # the calibrated gyro of a navigation already computed
        from tofmap.nav.estimate import estimate_navigation
        nav = estimate_navigation(rec.navdata)
    est = estimate_time_offset(rec, nav=nav)
    assert est.observable, est.notes
    err = est.offset_s - offset_ms / 1e3
    assert abs(err) < 0.005, format_time_offset(est)
    assert abs(err) < 3 * est.sigma_s and est.sigma_s < 0.005


@pytest.mark.slow
def test_cli_register_estimates_applies_and_records_the_offset(tmp_path):
    rec = simulated_wiggle(tmp_path / "rec", 0.045, seed=24)
    out = tmp_path / "out"
    r = run_cli("register", rec, "-o", out, "--method", "3", "--mesh", "none", "--estimate-time-offset")
    assert r.returncode == 0, r.stderr
    assert "clock offset camera − navdata: +4" in r.stdout and "time_offset.json" in r.stdout
    est = json.loads((out / "time_offset.json").read_text())
    assert est["observable"] and abs(est["offset_s"] - 0.045) < 0.005 and 0 < est["sigma_s"] < 0.005
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["time_offset_s"] == est["offset_s"]  # applied
    assert "time_offset.json" in summary["files"] and f"wrote {out}/: " in r.stdout
    note = next(n for n in summary["notes"] if n.startswith("clock offset estimated and applied"))
    assert f"{est['offset_s'] * 1e3:+.1f} ± {est['sigma_s'] * 1e3:.1f} ms" in note


@pytest.mark.slow
def test_cli_register_global_with_estimated_offset_registers_and_optimises_at_it(tmp_path):
    """--global and --estimate-time-offset together: the offset estimated, the registration
    and the pose graph at it (the graph takes the registration's navigation poses), both
    files written and listed, and the report shows the loop closures."""
    from tofmap.config import RunConfig
    from tofmap.pipeline import register
    from tofmap.registration.methods import RegistrationConfig
    from tofmap.nav.priors import navigation_camera_poses
    from tofmap.mapping.build import MapConfig

    rec = simulated_wiggle(tmp_path / "rec", -0.06, seed=28)
    out = tmp_path / "out"
    r = run_cli("register", rec, "-o", out, "--method", "4", "--mesh", "none", "--estimate-time-offset", "--global")
    assert r.returncode == 0, r.stderr
    assert "clock offset camera − navdata: not observable" not in r.stdout and "pose graph:" in r.stdout
    est = json.loads((out / "time_offset.json").read_text())
    assert est["observable"] and abs(est["offset_s"] + 0.06) < 0.005
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["time_offset_s"] == est["offset_s"]
    assert {"time_offset.json", "loops.json"} <= set(summary["files"]) and "pose_graph" in summary["timings_s"]
    assert any(n.startswith("clock offset estimated and applied") for n in summary["notes"])
    loops = json.loads((out / "loops.json").read_text())
    assert loops["keyframes"][0] == 0 and "navigation noise from calibration" in loops["notes"]
    r = run_cli("report", out)
    assert r.returncode == 0, r.stderr
    page = (out / "report.html").read_text()
    assert "loop candidates accepted" in page and f"{len(loops['keyframes'])} keyframes;" in page
    # the library path: the run the graph takes carries the navigation poses at the estimated offset
    recording, cfg = open_recording(rec), RegistrationConfig(method=4)
    config = RunConfig(registration=cfg, map=MapConfig(mesh="none"), estimate_time_offset=True)
    done = register(recording, config, nav_folder=tmp_path / "lib")
    assert done.time_offset.offset_s == pytest.approx(est["offset_s"], abs=1e-9) and done.graph is None
    assert done.registration.nav.states is None  # written into the folder: the states are the files' now
    from tofmap.nav.estimate import estimate_navigation

    nav = estimate_navigation(recording.navdata)
    expected, covered = navigation_camera_poses(recording, nav, est["offset_s"], cfg.max_sync_gap_s)
    assert covered.any() and np.allclose(done.registration.nav_poses[covered], expected[covered])


def test_cli_refuses_both_offset_options(tmp_path):
    r = run_cli("register", tmp_path, "-o", tmp_path / "out", "--time-offset", "0.01", "--estimate-time-offset")
    assert r.returncode == 2 and "exclude each other" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_cli_sync_on_a_still_recording_reports_not_observable(tmp_path):
    folder = simulate("workspace", tmp_path / "still", seed=26, still_s=30.0, frames=25,
                      config=replace(SimConfig(), clock=replace(SimConfig().clock, camera_offset_s=0.03)))
    r = run_cli("sync", folder)
    assert r.returncode == 0, r.stderr
    assert "not observable" in r.stdout and "barely rotates" in r.stdout
    r = run_cli("sync", folder, "--json", "--knn-k", "5", "--knn-radius", "0.05")  # register's denoising options
    assert r.returncode == 0, r.stderr
    est = json.loads(r.stdout)
    assert est["observable"] is False and est["offset_s"] is None and est["rms_rate_deg_s"] < 1.0


def test_recording_without_gyro_is_refused(tmp_path):
    folder = simulate("workspace", tmp_path / "rec", seed=27, still_s=2.0, frames=3)
    nav = folder / "navdata.txt"  # the simulator writes a gyro: take its columns out
    lines = nav.read_text().splitlines()
    header = lines[0].split(":")
    keep = [i for i, h in enumerate(header) if not h.startswith(("gx", "gy", "gz"))]
    nav.write_text("\n".join(":".join(line.split(":")[i] for i in keep) for line in lines) + "\n")
    r = run_cli("sync", folder)
    assert r.returncode == 2 and "gyroscope" in r.stderr and "Traceback" not in r.stderr


def test_wiggle_scenario_turns_about_all_axes_between_still_periods():
    m = build_motion("wiggle", 3.0)
    assert m.duration_s == pytest.approx(48.0)
    tau = np.arange(0.0, m.duration_s, 0.01)
    rate = np.degrees(np.abs(m.body_rate(tau)))
    still = (tau < 3.0) | (tau > 43.0)
    # still before and after (the 20 Hz spline rings by < 0.01 °/s)
    assert rate[still].max() < 0.01 and np.allclose(m.euler(tau[still])[:, 0], np.radians(-90.0), atol=1e-4)
    assert (rate[~still].max(axis=0) > 5.0).all() and rate.max() < 30.0  # every axis turns, at most ~25 °/s
    assert np.ptp(m.position(tau), axis=0).max() < 0.05                 # held in place: a hand's sway
