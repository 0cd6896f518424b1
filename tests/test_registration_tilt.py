"""Method 4 with an accelerometer-only navigation prior (tilt only) and ICP's fusion
with a partial prior."""
from __future__ import annotations

import os
import shutil

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from tofmap.errors import TofmapError
from tofmap.frames.prepare import FramePrepConfig, prepare_frame
from tofmap.nav.priors import tilt_information
from tofmap.nav.tilt import estimate_tilt, up_rotation
from tofmap.read.navdata_text import write_navdata_text
from tofmap.read.recording import open_recording
from tofmap.registration.aligner import EXACT_INFORMATION
from tofmap.registration.aligner import IcpConfig
from tofmap.registration.icp import Open3dPointToPlane
from tofmap.registration.methods import RegistrationConfig
from tofmap.mapping.build import MapConfig
from tofmap.registration.pipeline import register_recording
from tofmap.rigid import tilt_angle
from tofmap.sim import SimConfig, simulate
from tofmap.trajectory import read_tum

UP = np.array([0.0, 0.0, 1.0])


def tilt_deg(R_a: Rotation, R_b: Rotation) -> np.ndarray:
    """Angle (deg) between the world's up seen in frame a and in frame b: the tilt
    difference, blind to yaw."""
    ua, ub = R_a.inv().apply(UP), R_b.inv().apply(UP)
    return np.degrees(np.arccos(np.clip((ua * ub).sum(axis=-1), -1, 1)))


@pytest.fixture(scope="module")
def accel_only(tmp_path_factory):
    """A simulated flight (take-off and figure-eights: real accelerations) whose
    navdata keeps only the accelerometer."""
    base = tmp_path_factory.mktemp("tilt")
    full = simulate("flight", base / "full", seed=7, still_s=3.0, frames=40)
    rec = open_recording(full)
    out = base / "accel_only"
    out.mkdir()
    for name in ("recording.toml", "groundtruth.tum"):
        shutil.copy(full / name, out / name)
    os.symlink(full / "frames", out / "frames")
    write_navdata_text(out / "navdata.txt", rec.navdata.table[["t", "ax", "ay", "az"]],
                       {"ax": "m/s2", "ay": "m/s2", "az": "m/s2"})
    return full, out


def test_up_rotation_takes_the_measured_up_to_world_z():
    up = Rotation.from_rotvec([[0.1, -0.2, 0.3], [0, 0, 0], [np.pi, 0, 0]]).inv().apply(UP)
    R = up_rotation(up)
    np.testing.assert_allclose(R.apply(up), np.tile(UP, (3, 1)), atol=1e-12)


def test_tilt_prior_follows_the_true_tilt_on_a_flight(accel_only):
    full, path = accel_only
    rec = open_recording(path)
    assert "gx" not in rec.navdata.table
    nav = estimate_tilt(rec.navdata)
    assert nav.known == ("tilt",) and nav.states[["x", "y", "z"]].isna().all().all()
    gt = read_tum(full / "groundtruth.tum")  # world <- body
    t = nav.states["t"].to_numpy()
    inside = (t >= gt.t[0]) & (t <= gt.t[-1])
    err = tilt_deg(nav.rotations()[inside], gt.interpolate(t[inside]).rotations)
    # measured 0.33° rms, 0.34° max: the simulated accelerometer's bias (a still period cannot
    # separate it from tilt without a gyro), the accelerations filtered out
    assert np.sqrt(np.mean(err ** 2)) < 1.0 and err.max() < 1.5
    sigma = nav.states["tilt_sigma_rad"].to_numpy()
    assert (sigma >= 0.009).all() and np.isfinite(sigma).all()


@pytest.mark.slow
def test_method_4_with_an_accelerometer_only_keeps_the_tilt(accel_only):
    full, path = accel_only
    rec = open_recording(path)
    for mode in ("fuse", "keep"):
        run = register_recording(rec, RegistrationConfig(method=4, tilt_prior=mode), MapConfig(mesh="none"),
                                 progress=False)
        assert any("accelerometer's tilt" in n for n in run.notes)
        assert run.frames["source"].str.startswith("prior").sum() >= len(rec.frames) - 1
        gt = read_tum(full / "groundtruth.tum")
        T_bc = rec.camera.T_body_camera
        R_true = gt.interpolate(run.trajectory.t).rotations * Rotation.from_matrix(T_bc[:3, :3])
        err = tilt_deg(run.trajectory.rotations, R_true)
        assert err.max() < 1.5, (mode, err.max())  # measured: fuse 0.35°, keep 0.34°


def test_accelerometer_only_serves_method_4_alone(accel_only):
    _, path = accel_only
    rec = open_recording(path)
    for method in (1, 2):
        with pytest.raises(TofmapError, match="gyroscope"):
            register_recording(rec, RegistrationConfig(method=method), MapConfig(mesh="none"), progress=False)
    with pytest.raises(TofmapError, match="kiss-icp backend takes a full navigation prior"):
        register_recording(rec, RegistrationConfig(method=4, backend="kiss-icp"), MapConfig(mesh="none"),
                           progress=False)


@pytest.fixture(scope="module")
def room_frame(tmp_path_factory):
    rec = open_recording(simulate("workspace", tmp_path_factory.mktemp("tilt") / "ws", seed=6, still_s=2.0,
                                  frames=12, config=SimConfig.noiseless()))
    return prepare_frame(rec.frames[10], FramePrepConfig())


def test_icp_fuses_a_prior_by_its_information(room_frame):
    """Λ = 0 gives plain ICP; an exact tilt prior keeps the prior's tilt and lets ICP
    solve yaw and translation; a finite one lands in between."""
    f = room_frame
    target = o3d.geometry.PointCloud(f.cloud)
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_rotvec([0.02, -0.015, 0.03]).as_matrix()
    truth[:3, 3] = [0.03, -0.02, 0.01]
    moved = o3d.geometry.PointCloud(f.source).transform(np.linalg.inv(truth))
    prior = np.eye(4)
    prior[:3, :3] = Rotation.from_rotvec([0.0, 0.0, 0.0]).as_matrix()  # tilt and yaw 0: tilt off by 1.4°
    cfg = IcpConfig()
    plain = Open3dPointToPlane(cfg).align(moved, target, prior, keep_prior_where_degenerate=False)
    zero = Open3dPointToPlane(cfg).align(moved, target, prior, keep_prior_where_degenerate=False, prior_information=np.zeros((6, 6)))
    np.testing.assert_allclose(zero.T, plain.T, atol=1e-9)
    info = np.zeros((6, 6))
    info[0, 0] = info[1, 1] = EXACT_INFORMATION
    kept = Open3dPointToPlane(cfg).align(moved, target, prior, keep_prior_where_degenerate=False, prior_information=info)
    R_kept = Rotation.from_matrix(kept.T[:3, :3])
    assert tilt_deg(R_kept, Rotation.identity()) < 1e-3  # the prior's tilt
    yaw_true = Rotation.from_matrix(truth[:3, :3]).as_euler("ZYX")[0]
    assert R_kept.as_euler("ZYX")[0] == pytest.approx(yaw_true, abs=np.radians(0.3))
    tilt_plain = tilt_deg(Rotation.from_matrix(plain.T[:3, :3]), Rotation.identity())
    info[0, 0] = info[1, 1] = 1e9  # comparable with ICP's own information here
    mid = Open3dPointToPlane(cfg).align(moved, target, prior, keep_prior_where_degenerate=False, prior_information=info)
    tilt_mid = tilt_deg(Rotation.from_matrix(mid.T[:3, :3]), Rotation.identity())
    assert 1e-3 < tilt_mid < tilt_plain


def test_the_initial_guess_takes_the_priors_tilt_and_keeps_its_yaw_and_position():
    from tofmap.registration.methods import towards_prior
    from tofmap.registration.registrar import Registrar

    guess = np.eye(4)
    guess[:3, :3] = Rotation.from_euler("ZYX", [0.5, 0.05, -0.04]).as_matrix()
    guess[:3, 3] = [1.0, 2.0, 0.5]
    prior = np.eye(4)
    prior[:3, :3] = Rotation.from_euler("ZYX", [-1.0, -0.02, 0.03]).as_matrix()  # other yaw, other tilt
    info = tilt_information(np.array([0.05]))[0]
    out = towards_prior(guess, prior, info)
    R_out = Rotation.from_matrix(out[:3, :3])
    assert tilt_deg(R_out, Rotation.from_matrix(prior[:3, :3])) < 1e-5
    assert R_out.as_euler("ZYX")[0] == pytest.approx(0.5, abs=0.01)  # the guess's yaw (to ~tilt²)
    np.testing.assert_allclose(out[:3, 3], guess[:3, 3])
    for mode in ("fuse", "keep", "guess"):  # the first frame starts from that guess in every mode
        reg = Registrar(RegistrationConfig(method=4, tilt_prior=mode), np.stack([prior]), np.array([True]),
                        lambda f, p: None, tilt_information(np.array([0.05])))
        used = reg.method._prior_information(info)
        assert (np.count_nonzero(used) == 0) == (mode == "guess")


def test_the_guess_moves_to_the_priors_tilt_by_a_fraction():
    from tofmap.registration.methods import towards_prior

    guess = np.eye(4)
    guess[:3, :3] = Rotation.from_euler("ZYX", [0.5, 0.05, -0.04]).as_matrix()
    guess[:3, 3] = [1.0, 2.0, 0.5]
    prior = np.eye(4)
    prior[:3, :3] = Rotation.from_euler("ZYX", [-1.0, -0.02, 0.03]).as_matrix()
    info = tilt_information(np.array([0.05]))[0]
    apart = tilt_angle(guess[:3, :3], prior[:3, :3])
    np.testing.assert_allclose(towards_prior(guess, prior, info, 0.0), guess, atol=1e-12)
    np.testing.assert_allclose(towards_prior(guess, prior, info, 1.0), towards_prior(guess, prior, info), atol=1e-12)
    half = towards_prior(guess, prior, info, 0.5)
    assert tilt_angle(half[:3, :3], prior[:3, :3]) == pytest.approx(apart / 2, rel=1e-6)
    assert tilt_angle(half[:3, :3], guess[:3, :3]) == pytest.approx(apart / 2, rel=1e-6)
    assert Rotation.from_matrix(half[:3, :3]).as_euler("ZYX")[0] == pytest.approx(0.5, abs=0.01)  # yaw kept
    np.testing.assert_allclose(half[:3, 3], guess[:3, 3])
    assert tilt_deg(Rotation.from_matrix(half[:3, :3]), Rotation.from_matrix(guess[:3, :3])) == pytest.approx(
        np.degrees(apart) / 2, rel=1e-6)


def test_the_guess_weighs_the_constant_velocity_guess_against_the_prior_by_their_variances():
    """σ_cv² / (σ_cv² + σ_prior²) of the way to the prior's tilt: wholly before any
    frame is registered and where the tilt is kept exactly."""
    from tofmap.registration.registrar import Registrar

    sigma = 0.05
    info = tilt_information(np.array([sigma]))
    poses = np.stack([np.eye(4)])
    for mode, var, expected in [("fuse", None, 1.0), ("fuse", sigma ** 2, 0.5), ("fuse", 3 * sigma ** 2, 0.75),
                                ("fuse", 0.0, 0.0), ("guess", sigma ** 2, 0.5), ("keep", 0.0, 1.0)]:
        reg = Registrar(RegistrationConfig(method=4, tilt_prior=mode), poses, np.array([True]), lambda f, p: None,
                        info)
        reg.method.cv_tilt_var = var
        assert reg.method._guess_fraction(info[0]) == pytest.approx(expected), (mode, var)


def test_a_noisy_tilt_prior_leaves_the_guess_where_the_motion_puts_it(accel_only):
    """A prior whose tilt jumps ±4° about the truth from frame to frame (σ = 4°, the
    first frame's exact), on frames whose constant-velocity guess is good to a fraction
    of that: after the first frames ICP starts (almost) from the constant-velocity guess,
    not from the prior; the result stays within ICP's own accuracy of the true tilt."""
    from tofmap.registration.icp import Open3dPointToPlane
    from tofmap.registration.registrar import Registrar

    full, _ = accel_only
    rec = open_recording(full)
    frames = [prepare_frame(rec.frames[i], FramePrepConfig()) for i in range(len(rec.frames))]
    gt = read_tum(full / "groundtruth.tum")
    t = np.array([f.t for f in frames])
    true = gt.interpolate(t - rec.camera_offset_s).matrices() @ rec.camera.T_body_camera
    prior = true.copy()
    for k in range(1, len(frames)):  # about world x: a tilt, + on even frames, − on odd
        prior[k, :3, :3] = Rotation.from_rotvec([np.radians(4.0) * (-1) ** k, 0, 0]).as_matrix() @ true[k, :3, :3]
    seen = []
    cfg = RegistrationConfig(method=4)

    class Spy(Open3dPointToPlane):
        def align(self, source, target, init, **kw):
            seen.append(init.copy())
            return super().align(source, target, init, **kw)

    reg = Registrar(cfg, prior, np.ones(len(frames), bool), lambda f, p: None,
                    tilt_information(np.full(len(frames), np.radians(4.0))), aligner=Spy(cfg.icp))
    reg.set_frame_period(float(np.median(np.diff(t))))
    for f in frames:
        reg.add(f)
    poses = reg.finish()
    deg = lambda a, b: np.degrees(tilt_angle(a[:3, :3], b[:3, :3]))  # noqa: E731
    assert deg(seen[0], prior[1]) < 1e-6  # frame 1: no history yet, the prior's tilt
    to_prior = [deg(g, prior[k]) for k, g in enumerate(seen, 1)][5:]
    assert min(to_prior) > 2.0, min(to_prior)  # measured: 3.6–4.4°
    err = [deg(p, q) for p, q in zip(poses, true)][5:]
    assert max(err) < 1.0, max(err)  # measured: 0.35°
