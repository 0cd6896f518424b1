"""simulate() writes a recording folder as docs/recording.md describes, deterministically
and atomically."""
from __future__ import annotations

import tomllib

import numpy as np
import pytest

from tofmap.errors import TofmapError
from tofmap.read.frames_npz import NpzFrames
from tofmap.read.navdata_text import read_navdata_text
from tofmap.sim import SCENARIOS, SimConfig, simulate
from tofmap.sim import record as simulate_module
from tofmap.trajectory import read_tum

HEADER = ("time[s]:state:roll[deg]:pitch[deg]:yaw[deg]:ax[g]:ay[g]:az[g]:gx[deg/s]:gy[deg/s]:gz[deg/s]:"
          "mx[uT]:my[uT]:mz[uT]:vx[mm/s]:vy[mm/s]:vz[mm/s]:altitude[mm]")


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_recording_layout(scenario, tmp_path):
    out = simulate(scenario, tmp_path / "rec", seed=3, frames=6, still_s=0.5)
    assert out == tmp_path / "rec"
    for name in ("recording.toml", "navdata.txt", "frames/frames.txt", "groundtruth.tum", "scene.ply"):
        assert (out / name).is_file(), name
    assert (out / "navdata.txt").read_text().splitlines()[0] == HEADER
    meta = tomllib.loads((out / "recording.toml").read_text())
    assert meta["recording"]["name"] == scenario
    assert meta["camera"]["width"] == 224 and meta["camera"]["fx"] == pytest.approx(186.3993, abs=1e-3)
    assert meta["clock"]["camera_offset_s"] == 0.0
    sim = meta["simulation"]
    assert sim["seed"] == 3 and sim["frames"] == 6 and sim["duration_s"] == pytest.approx(1.2)
    assert set(sim["outliers"]) == {"roll", "pitch", "ax", "ay", "az", "gx", "gy", "gz"}

    nav = read_navdata_text(out / "navdata.txt")
    assert not nav.report.findings
    assert nav.rate_hz() == pytest.approx(200, rel=0.01) and nav.duration_s() == pytest.approx(1.2, abs=0.01)
    frames = NpzFrames(out / "frames")
    assert len(frames.timestamps) == 6
    f = frames._read(2)
    assert f.xyz.shape == (171, 224, 3) and np.isfinite(f.xyz).any()
    gt = read_tum(out / "groundtruth.tum")
    assert len(gt) == len(nav.table) and gt.t[0] == sim["t0"]
    # camera stamps: true instant (k + 0.5)/fps after t0, plus the injected offset
    true_t = sim["t0"] + (np.arange(6) + 0.5) / 5.0
    np.testing.assert_allclose(frames.timestamps - true_t, sim["camera_offset_s"], atol=5 * sim["camera_jitter_s"])


def test_frames_render_the_ground_truth_pose(tmp_path):
    """Noiseless: every frame's points, put in the world by the true pose at the frame's
    true time, lie on the scene surface."""
    import open3d as o3d
    out = simulate("flight", tmp_path / "rec", frames=8, still_s=0.0, config=SimConfig.noiseless())
    meta = tomllib.loads((out / "recording.toml").read_text())["simulation"]
    gt = read_tum(out / "groundtruth.tum")
    frames = NpzFrames(out / "frames")
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(out / "scene.ply")))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    T_bc = np.asarray(tomllib.loads((out / "recording.toml").read_text())["camera"]["T_body_camera"])
    for k in (0, 7):
        t_true = frames.timestamps[k] - meta["camera_offset_s"]
        T = gt.interpolate(np.array([t_true])).matrices()[0] @ T_bc
        xyz = frames._read(k).xyz
        pts = xyz[np.isfinite(xyz[..., 2])]
        w = (pts @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        d = rc.compute_distance(o3d.core.Tensor(w)).numpy()
        assert np.percentile(d, 99) < 2e-3                  # int16 mm storage and pose interpolation


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    a = simulate("hallway", tmp_path / "a", seed=5, frames=3, still_s=0.2)
    b = simulate("hallway", tmp_path / "b", seed=5, frames=3, still_s=0.2)
    c = simulate("hallway", tmp_path / "c", seed=6, frames=3, still_s=0.2)
    for name in ("navdata.txt", "frames/000001.npz", "frames/frames.txt", "recording.toml"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    for name in ("navdata.txt", "frames/000001.npz", "frames/frames.txt"):
        assert (a / name).read_bytes() != (c / name).read_bytes(), name


def test_refuses_bad_arguments(tmp_path):
    with pytest.raises(TofmapError, match="unknown scenario"):
        simulate("garden", tmp_path / "x")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    with pytest.raises(TofmapError, match="output folder exists.*--overwrite"):
        simulate("workspace", tmp_path / "full", frames=2, still_s=0.2)
    with pytest.raises(TofmapError, match="not a tofmap run"):  # not replaced even when asked
        simulate("workspace", tmp_path / "full", frames=2, still_s=0.2, overwrite=True)
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"
    with pytest.raises(TofmapError, match="frames must be"):
        simulate("workspace", tmp_path / "y", frames=100000, still_s=0.2)
    (tmp_path / "empty").mkdir()
    simulate("workspace", tmp_path / "empty", frames=2, still_s=0.2)
    assert (tmp_path / "empty" / "recording.toml").is_file()


def test_atomic_when_writing_fails(tmp_path, monkeypatch):
    real = simulate_module.write_npz_frame
    written = []

    def failing(path, *args, **kwargs):
        if len(written) == 3:
            raise RuntimeError("disk on fire")
        written.append(path)
        real(path, *args, **kwargs)

    monkeypatch.setattr(simulate_module, "write_npz_frame", failing)
    with pytest.raises(RuntimeError, match="disk on fire"):
        simulate("workspace", tmp_path / "rec", frames=6, still_s=0.2)
    assert not (tmp_path / "rec").exists()
    assert list(tmp_path.iterdir()) == []                  # temporary folder removed too


def test_default_scenarios_have_the_intended_size():
    from tofmap.sim.motion import build_motion
    from tofmap.sim.record import frame_times
    sizes = {s: len(frame_times(build_motion(s, 30.0).duration_s, 5.0)) for s in SCENARIOS}
    assert sizes["hallway"] == 900
    assert 300 <= sizes["flight"] <= 450 and 500 <= sizes["workspace"] <= 600


def test_noisy_navdata_statistics(tmp_path):
    """Defaults: still-segment noise as configured, outliers beyond the plausible ranges."""
    out = simulate("flight", tmp_path / "rec", seed=1, frames=60, still_s=12.0)
    nav = read_navdata_text(out / "navdata.txt").table
    meta = tomllib.loads((out / "recording.toml").read_text())["simulation"]
    still = nav[nav["t"] < meta["events_t"]["takeoff"] - 0.5]
    assert (still["state"] == 2).all() and (still["vx"] == 0).all() and (nav["vz"] == 0).all()
    g = 9.80665
    gz = np.rad2deg(still["gz"].to_numpy())
    gz = gz[np.abs(gz) < 125]
    assert np.std(gz) == pytest.approx(SimConfig().imu.gyro_noise_deg_s[2], rel=0.1)
    az = still["az"].to_numpy() / g
    az = az[(az > 0.6875) & (az < 1.3125)]
    bias = meta["injected"]["accel_bias_g"][2]
    assert np.mean(az) == pytest.approx(1.0 + bias, abs=1e-3)
    assert still["altitude"].to_numpy() == pytest.approx(0.1, abs=0.02)
    n_out = int(np.sum(np.abs(np.rad2deg(nav["roll"])) > 37.5))
    assert n_out == meta["outliers"]["roll"]
    yaw = nav["yaw"].to_numpy()
    assert (yaw > -np.pi).all() and (yaw <= np.pi).all()
