"""KISS-ICP backend (tofmap.registration.kiss) on a short simulated workspace turn.

40 frames at 5 Hz (2 s still, then the start of the turn, ≈ 20° in all). Measured when
written (seed 3): KISS-ICP alone ATE (first-pose aligned) 0.033 m and 2.5° rotation
error at the end; with the navigation's relative motions as prediction 0.028 m and
1.6°; the navigation itself 0.009 m and 0.2°. The bounds below leave about 1.5–2×
headroom: KISS-ICP's point-to-point ICP under-turns on this planar room (see
docs/registration_benchmark.md), so these are "it tracks" bounds, not accuracy goals.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("kiss_icp")

from tofmap.demo import camera_trajectory  # noqa: E402
from tofmap.evaluation.trajectory import ate  # noqa: E402
from tofmap.frames.prepare import FramePrepConfig, prepare_frame  # noqa: E402
from tofmap.nav.estimate import estimate_navigation  # noqa: E402
from tofmap.nav.priors import navigation_camera_poses  # noqa: E402
from tofmap.read.recording import open_recording  # noqa: E402
from tofmap.registration.kiss import kiss_config, kiss_odometry  # noqa: E402
from tofmap.sim import simulate  # noqa: E402
from tofmap.trajectory import Trajectory  # noqa: E402


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    path = simulate("workspace", tmp_path_factory.mktemp("kiss") / "ws", seed=3, still_s=2.0, frames=40)
    return open_recording(path)


def _errors(rec, poses):
    gt, idx = camera_trajectory(rec)
    assert len(idx) == len(poses)
    G = gt.matrices()
    P = G[0] @ np.linalg.inv(poses[0]) @ poses  # first-pose aligned
    ate_m = ate(Trajectory.from_matrices(gt.t, P), gt, align="first")["rmse"]
    end = np.linalg.inv(G[-1]) @ P[-1]
    turn = np.degrees(Rotation.from_matrix((np.linalg.inv(G[0]) @ G[-1])[:3, :3]).magnitude())
    return ate_m, float(np.degrees(Rotation.from_matrix(end[:3, :3]).magnitude())), turn


def test_config_scaled_to_tof_range():
    cfg = kiss_config(max_range=4.0, min_range=0.1)
    assert cfg.mapping.voxel_size == pytest.approx(0.04)
    assert cfg.data.deskew is False
    assert cfg.adaptive_threshold.initial_threshold == pytest.approx(0.08)
    assert kiss_config(voxel_size=0.1).mapping.voxel_size == pytest.approx(0.1)


def test_kiss_alone_tracks_raw_frames(rec):
    poses = kiss_odometry(rec.frames)
    assert poses.shape == (len(rec.frames), 4, 4)
    assert np.isfinite(poses).all()
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    ate_m, rot_deg, turn = _errors(rec, poses)
    assert turn > 15.0  # the recording does turn
    assert ate_m < 0.08, ate_m
    assert rot_deg < 4.0, rot_deg


def test_kiss_with_navigation_prior_on_prepared_frames(rec):
    nav = estimate_navigation(rec.navdata, None, None)
    N, covered = navigation_camera_poses(rec, nav, rec.camera_offset_s, 0.05)
    assert covered.all()
    prepared = [prepare_frame(f, FramePrepConfig()) for f in rec.frames]
    poses = kiss_odometry(prepared, priors=N)
    assert poses.shape == (len(prepared), 4, 4)
    assert np.isfinite(poses).all()
    np.testing.assert_allclose(poses[0], N[0], atol=1e-9)  # starts at the navigation's first pose
    ate_m, rot_deg, _ = _errors(rec, poses)
    assert ate_m < 0.06, ate_m
    assert rot_deg < 3.0, rot_deg


def test_priors_shape_checked(rec):
    with pytest.raises(ValueError):
        kiss_odometry([np.zeros((10, 3))], priors=np.eye(4))


def test_backend_prepares_each_frame_once_and_maps_at_kiss_poses(rec, monkeypatch):
    import tofmap.frames.prefetch as prefetch
    import tofmap.registration.pipeline as pipeline
    from tofmap.registration.methods import RegistrationConfig

    calls = []
    real = prefetch.prepare_frame
    monkeypatch.setattr(prefetch.PreparedFrames, "process_min_frames", 10 ** 9)  # a thread: calls counted here
    monkeypatch.setattr(prefetch, "prepare_frame", lambda f, cfg: calls.append(f.index) or real(f, cfg))
    run = pipeline.register_recording(rec, RegistrationConfig(method=4, backend="kiss-icp"),
                                      pipeline.MapConfig(map="voxel", mesh="none"), progress=False)
    assert sorted(calls) == list(range(len(rec.frames)))  # one preparation per frame
    nav = estimate_navigation(rec.navdata, None, None)
    N, _ = navigation_camera_poses(rec, nav, rec.camera_offset_s, 0.05)
    expected = kiss_odometry([real(f, FramePrepConfig()) for f in rec.frames], priors=N)
    np.testing.assert_allclose(run.trajectory.matrices(), expected, atol=1e-9)
    assert len(run.voxel_map) > 1000
