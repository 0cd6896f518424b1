"""Method 4's fusion of ICP with the navigation's relative motion by information
(tofmap.registration.icp): exact prior components are kept, zero prior information
leaves ICP's result, weak directions keep the prior, the weights follow the
information; and on a simulated turn the fused method 4 does not accumulate ICP's
translation drift; the innovation gate refuses ICP's translation far beyond the
navigation's σ and keeps it within."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from tofmap.registration.aligner import EXACT_INFORMATION
from tofmap.registration.aligner import IcpConfig
from tofmap.registration.icp import Open3dPointToPlane
from planes import planes
from poses import pose


@pytest.fixture(scope="module")
def box():
    """A corner of a room seen from inside: three walls and a floor, everything constrained."""
    return planes([(0, 3.0, (-2.0, 2.0), -1.0), (1, 2.0, (-2.0, 2.5), -1.0), (1, -2.0, (-2.0, 2.5), 1.0),
                   (2, 0.0, (-2.0, 2.5), 1.0)])


def moved_by(cloud, truth):
    """``cloud`` expressed so that ``truth`` (source → target) maps it back onto itself."""
    return o3d.geometry.PointCloud(cloud).transform(np.linalg.inv(truth))


TRUTH = pose([0.004, -0.003, 0.02], [0.04, -0.03, 0.02])


def test_zero_prior_information_leaves_icps_result(box):
    source = moved_by(box, TRUTH)
    prior = pose([0, 0, 0.0], [0.0, 0.0, 0.0])
    plain = Open3dPointToPlane(IcpConfig()).align(source, box, prior, keep_prior_where_degenerate=True)
    zero = Open3dPointToPlane(IcpConfig()).align(source, box, prior, keep_prior_where_degenerate=True, prior_information=np.zeros((6, 6)))
    assert plain.accepted and plain.degenerate == 0
    np.testing.assert_allclose(zero.T, plain.T, atol=1e-9)
    d = np.linalg.inv(TRUTH) @ plain.T
    assert np.linalg.norm(d[:3, 3]) < 2e-3 and Rotation.from_matrix(d[:3, :3]).magnitude() < np.radians(0.05)


def test_exact_prior_components_are_kept(box):
    """Exact information on the camera's position keeps it (the prior's twist is about the
    camera, not the cloud's centroid); ICP then solves the rotation, here the true one."""
    source = moved_by(box, TRUTH)
    prior = pose([0, 0, 0.0], TRUTH[:3, 3])                   # the true position, rotation 1.2° off
    info = np.diag([0.0] * 3 + [EXACT_INFORMATION] * 3)
    res = Open3dPointToPlane(IcpConfig()).align(source, box, prior, prior_information=info)
    np.testing.assert_allclose(res.T[:3, 3], prior[:3, 3], atol=1e-6)
    err = Rotation.from_matrix(TRUTH[:3, :3].T @ res.T[:3, :3]).magnitude()
    assert err < np.radians(0.05)


def test_the_weights_follow_the_information(box):
    """ICP's systematic error (its information's floor) against the prior's information:
    a certain prior wins, an uncertain one yields to ICP, equal ones meet half-way."""
    source = moved_by(box, TRUTH)
    prior = pose(Rotation.from_matrix(TRUTH[:3, :3]).as_rotvec(), TRUTH[:3, 3] + [0.02, 0.0, 0.0])  # 2 cm off in x
    sys_t = 0.01                                              # ICP's translation σ: 1 cm, far above σ²H⁻¹
    systematic = np.diag([1e-12] * 3 + [sys_t ** 2] * 3)
    exact_rot = [EXACT_INFORMATION] * 3

    def x_of(prior_sigma_m):
        info = np.diag(exact_rot + [1.0 / prior_sigma_m ** 2] * 3)
        return Open3dPointToPlane(IcpConfig()).align(source, box, prior, prior_information=info, systematic=systematic).T[0, 3]

    x_true, x_prior = TRUTH[0, 3], prior[0, 3]
    assert x_of(1e-4) == pytest.approx(x_prior, abs=5e-4)
    assert x_of(10.0) == pytest.approx(x_true, abs=1e-3)
    assert x_of(sys_t) == pytest.approx(0.5 * (x_true + x_prior), abs=1.5e-3)


def test_weak_directions_keep_the_prior():
    """A corridor leaves its axis to the prior even where the prior's information is
    weak; across the corridor ICP decides."""
    width = 2.2
    target = planes([(1, width / 2, (0.0, 6.0), -1.0), (1, -width / 2, (0.0, 6.0), 1.0),
                     (2, 0.0, (-1.0, 6.0), 1.0)])
    keep = np.asarray(target.points)[:, 0] < 6.0
    target = target.select_by_index(np.flatnonzero(keep))
    source = o3d.geometry.PointCloud(target).transform(pose([0, 0, 0], [-0.2, 0.05, 0.0]))  # truth: +0.2, −0.05
    prior = pose([0, 0, 0], [0.3, 0.0, 0.0])                 # the navigation: 0.3 m along the corridor
    info = np.diag([1.0 / 0.1 ** 2] * 3 + [1.0 / 0.5 ** 2] * 3)  # weak: σ 0.1 rad, 0.5 m
    res = Open3dPointToPlane(IcpConfig()).align(source, target, prior, keep_prior_where_degenerate=True, prior_information=info)
    assert res.accepted and res.degenerate >= 1
    assert res.T[0, 3] == pytest.approx(0.3, abs=1e-3)       # ICP says nothing along the axis: the prior's
    assert res.T[1, 3] == pytest.approx(-0.05, abs=0.01)     # across it ICP's
    free = Open3dPointToPlane(IcpConfig()).align(source, target, prior, keep_prior_where_degenerate=False, prior_information=info)
    assert abs(free.T[0, 3] - 0.3) > abs(res.T[0, 3] - 0.3)  # without the handling ICP's noise moves it


@pytest.fixture(scope="module")
def turn(tmp_path_factory):
    """The workspace's turn in place, 2 s still then 14 s turning (70°), and its frames."""
    from tofmap.frames.prepare import FramePrepConfig, prepare_frame
    from tofmap.read.recording import open_recording
    from tofmap.sim import simulate

    rec = open_recording(simulate("workspace", tmp_path_factory.mktemp("fusion") / "ws", seed=7, still_s=2.0,
                                  frames=80))
    return rec, [prepare_frame(rec.frames[i], FramePrepConfig()) for i in range(len(rec.frames))]


def known_noise(turn):
    """A navigation with exactly the noise its NavNoise states (0.27 mm and 0.003° a frame)
    along the turn's true motion: (noise, register(cfg, nav_noise) -> poses, end_error(poses),
    the navigation's own end error)."""
    from tofmap.evaluation.run import body_to_camera
    from tofmap.nav.noise import NavNoise
    from tofmap.registration.registrar import Registrar
    from tofmap.trajectory import read_tum

    rec, frames = turn
    G = body_to_camera(read_tum(rec.path / "groundtruth.tum"), rec.camera.T_body_camera) \
        .interpolate(rec.frames.timestamps).matrices()
    dt = float(np.median(np.diff(rec.frames.timestamps)))
    noise = NavNoise(gyro_density=1e-4, gyro_bias=0.0, gyro_scale=0.0, velocity_density=6e-4, velocity_bias=0.0,
                     velocity_scale=0.0)
    rng = np.random.default_rng(0)
    nav = [G[0]]
    for k in range(1, len(G)):
        e = pose(rng.normal(0, noise.gyro_density * np.sqrt(dt), 3), rng.normal(0, noise.velocity_density * np.sqrt(dt), 3))
        nav.append(nav[-1] @ np.linalg.inv(G[k - 1]) @ G[k] @ e)
    nav = np.stack(nav)

    def end_error(P):
        A = G[0] @ np.linalg.inv(P[0]) @ P
        return float(np.linalg.norm(A[-1, :3, 3] - G[-1, :3, 3]))

    def register(cfg, nav_noise):
        reg = Registrar(cfg, nav, np.ones(len(G), bool), lambda f, p: None, nav_noise=nav_noise)
        reg.set_frame_period(dt)
        for f in frames:
            reg.add(f)
        return reg.finish()

    return noise, register, end_error, end_error(nav)


def test_fused_method_4_does_not_accumulate_icps_translation_drift(turn):
    """The known-noise navigation, fused by its stated information (the prior check off),
    bounds the fused trajectory's drift; taking ICP's translation (the navigation's
    translation uninformative, its rotation kept) drifts with ICP's frame-to-map bias."""
    from tofmap.nav.noise import NavNoise
    from tofmap.registration.methods import RegistrationConfig

    noise, register, end_error, nav_error = known_noise(turn)
    fused = register(RegistrationConfig(method=4, adapt_prior=False), noise)
    blind = NavNoise(**{**vars(noise), "velocity_density": 1e3})      # σ ≈ 450 m a frame: no information
    icp_translation = register(RegistrationConfig(method=4, nav_rotation=True, adapt_prior=False), blind)
    bound = nav_error + 0.005
    assert end_error(fused) < bound
    assert end_error(icp_translation) > 2 * bound                     # the drift the fusion removes is there


@pytest.mark.xfail(strict=True, reason="the prior check's 25-frame fit scales a navigation as good as stated up on "
                                       "some frames of this turn (translation variance × 10–50): end error 1.7 cm")
def test_the_prior_check_keeps_a_navigation_as_good_as_stated(turn):
    """With the prior check on (the default) the known-noise navigation bounds the drift too."""
    from tofmap.registration.methods import RegistrationConfig

    noise, register, end_error, nav_error = known_noise(turn)
    assert end_error(register(RegistrationConfig(method=4), noise)) < nav_error + 0.005


def test_the_innovation_gate_rejects_a_confident_icp_far_beyond_the_navigation():
    """ICP against a map shifted 5 cm (a wrong, confident translation: σ²H⁻¹ and the
    floor ~1 mm) disagrees with a navigation of σ 3 mm by 13 σ: gated. Shifted 2 mm
    (within both σ): not gated, and the fusion's result stands."""
    from tofmap.registration.methods import innovation_gate

    room = planes([(0, 3.0, (-2.0, 2.0), -1.0), (1, 2.0, (-2.0, 2.5), -1.0), (1, -2.0, (-2.0, 2.5), 1.0),
                   (2, 0.0, (-2.0, 2.5), 1.0), (2, 2.5, (-2.0, 2.5), -1.0), (0, -3.0, (-2.0, 2.0), 1.0)])
    source = moved_by(room, TRUTH)
    sigma = 3e-3                                                   # the navigation's translation σ (m)
    info = np.diag([EXACT_INFORMATION] * 3 + [1.0 / sigma ** 2] * 3)
    systematic = IcpConfig().systematic()

    def gate(shift):
        target = o3d.geometry.PointCloud(room).translate(shift)    # the map wrong by ``shift``
        res = Open3dPointToPlane(IcpConfig()).align(source, target, TRUTH, prior_information=info, systematic=systematic)
        assert res.accepted and res.degenerate == 0
        d2, dof, limit = innovation_gate(res, TRUTH, info[3:, 3:], info[3:, 3:], 0.999)
        return res, d2, dof, limit

    far, d2, dof, limit = gate(np.array([0.0, 0.05, 0.0]))
    assert dof == 3 and d2 > 10 * limit                           # ~ (50 / 3.3)² = 230 against 16.3
    near, d2, dof, limit = gate(np.array([0.0, 0.002, 0.0]))
    assert d2 < limit
    assert 0 < near.T[1, 3] - TRUTH[1, 3] < 0.002                  # fused: between the navigation and ICP


def test_the_gate_keeps_the_navigation_in_method_4(box):
    """In the Registrar a gated frame takes the navigation's relative motion, flagged."""
    from tofmap.nav.noise import NavNoise
    from tofmap.registration.methods import GATED_SOURCE, RegistrationConfig
    from tofmap.registration.registrar import Registrar

    class Frame:                                                   # the PreparedFrame fields method 4 reads
        def __init__(self, t, cloud):
            self.t, self.cloud, self.source = t, cloud, cloud
            self.xyz = np.zeros((1, 1, 3))

    noise = NavNoise(gyro_density=1e-4, gyro_bias=0.0, gyro_scale=0.0, velocity_density=1e-3, velocity_bias=0.0,
                     velocity_scale=0.0)
    nav = np.stack([np.eye(4), np.eye(4)])                         # the navigation: still
    rows = {}
    for name, shift in (("far", 0.05), ("near", 0.0005)):
        moved = moved_by(box, pose([0, 0, 0], [0.0, shift, 0.0]))  # the frame seen from `shift` away
        reg = Registrar(RegistrationConfig(method=4, nav_rotation=True), nav, np.ones(2, bool), lambda f, p: None,
                        nav_noise=noise)                           # the gate tests the translation, the rotation kept
        reg.add(Frame(0.0, box))
        reg.add(Frame(0.2, moved))
        poses = reg.finish()
        rows[name] = (reg.rows[1]["source"], poses[1][1, 3])
    assert rows["far"] == (GATED_SOURCE, 0.0)
    assert rows["near"][0] == "nav+icp" and rows["near"][1] > 0
