"""Both aligners behind the seam (tofmap.registration.aligner) pass the same tests: a known
motion, a guess refined against their local map, the corridor's free axis kept from the
prior, and the information they report against a numerical Hessian of the point-to-plane
cost."""
import numpy as np
import open3d as o3d
import pytest

from tofmap.frames.prepare import FramePrepConfig, PreparedFrame, prepare_frame
from tofmap.registration.aligner import IcpConfig
from tofmap.registration.gicp import SmallGicp
from tofmap.registration.icp import Open3dPointToPlane
from tofmap.rigid import so3_exp
from tofmap.read.recording import open_recording
from tofmap.sim import SimConfig, simulate

ALIGNERS = {"small-gicp": SmallGicp, "open3d": Open3dPointToPlane}


def pose(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.asarray(rotvec, float))
    T[:3, 3] = t
    return T


def rel_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) between two poses."""
    d = np.linalg.inv(a) @ b
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def still_frames(tmp_path_factory) -> list[PreparedFrame]:
    """Frames 5–10 of a still, noiseless room scan (each with its own source subsample)."""
    rec = open_recording(simulate("workspace", tmp_path_factory.mktemp("still") / "ws", seed=6, still_s=2.0,
                                  frames=30, config=SimConfig.noiseless()))
    return [prepare_frame(rec.frames[k], FramePrepConfig()) for k in range(5, 11)]


@pytest.fixture(scope="module")
def still_frame(still_frames) -> PreparedFrame:
    return still_frames[-1]


def planes_room(step: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """A room corner seen from inside: floor z = 0, walls x = 2 and y = 1.5 (points, unit
    normals; metres), each a square grid of ``step``."""
    a = np.arange(0.0, 1.5, step)
    u, v = np.meshgrid(a, a, indexing="ij")
    u, v = u.ravel(), v.ravel()
    floor = np.column_stack([0.5 + u, v, np.zeros_like(u)])
    wall_x = np.column_stack([np.full_like(u, 2.0), v, u])
    wall_y = np.column_stack([0.5 + u, np.full_like(u, 1.5), v])
    normals = np.vstack([np.tile([0, 0, 1.0], (len(u), 1)), np.tile([-1.0, 0, 0], (len(u), 1)),
                         np.tile([0, -1.0, 0], (len(u), 1))])
    return np.vstack([floor, wall_x, wall_y]), normals


def cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        c.normals = o3d.utility.Vector3dVector(normals)
    return c


@pytest.mark.parametrize("name", ALIGNERS)
def test_an_aligner_recovers_a_known_motion(still_frame, name):
    truth = pose([0.01, -0.02, 0.05], [0.04, -0.03, 0.02])  # 3° and 5 cm
    moved = o3d.geometry.PointCloud(still_frame.source).transform(np.linalg.inv(truth))
    res = ALIGNERS[name](IcpConfig()).align(moved, o3d.geometry.PointCloud(still_frame.cloud), np.eye(4),
                                            keep_prior_where_degenerate=False)
    dt, dr = rel_error(truth, res.T)
    assert res.accepted and dt < 0.01 and dr < 0.5


@pytest.mark.parametrize("name", ALIGNERS)
def test_an_aligner_refines_a_guess_against_its_local_map(still_frames, name):
    """From a guess 0.3° and 6 mm off (a navigation prior's error between frames) the fit
    against five keyframes ends within 3 mm and 0.2° of the truth; so it does after a
    correction moved the keyframes. (small_gicp's GICP, with the covariances of 834 of the
    frame's points, settles 2 mm and 0.16° from the truth even from the truth on this still,
    noiseless scene; with all 2,500 within 0.1 mm, as open3d's point-to-plane within 2 mm.)"""
    aligner = ALIGNERS[name](IcpConfig())
    local = aligner.local_map(10, 0.05)
    for k, frame in enumerate(still_frames[:-1]):   # five keyframes of the still camera
        local.add(k, frame, np.eye(4))
    truth = pose([0.0, 0.005, -0.008], [0.01, 0.005, -0.005])
    guess = truth @ pose([0.003, -0.003, 0.002], [0.004, -0.003, 0.003])
    moved = o3d.geometry.PointCloud(still_frames[-1].source).transform(np.linalg.inv(truth))
    res = aligner.align(moved, local.target(), guess, keep_prior_where_degenerate=False)
    dt, dr = rel_error(truth, res.T)
    assert res.accepted and dt < 0.003 and dr < 0.2
    shift = pose([0, 0, 0.02], [0.1, 0, 0])
    local.correct(shift, 0)
    again = aligner.align(moved, local.target(), shift @ guess, keep_prior_where_degenerate=False)
    dt, dr = rel_error(shift @ truth, again.T)
    assert again.accepted and dt < 0.003 and dr < 0.2


def corridor(length=6.0, width=2.2, height=2.5, step=0.03) -> o3d.geometry.PointCloud:
    """Two walls and a floor along x, with normals: nothing constrains x."""
    xs, zs, ys = np.arange(0, length, step), np.arange(0, height, step), np.arange(-width / 2, width / 2, step)
    wall = np.array([[x, y, z] for x in xs for z in zs for y in (-width / 2, width / 2)])
    floor = np.array([[x, y, 0.0] for x in xs for y in ys])
    n = np.vstack([np.tile([0, 1, 0], (len(wall), 1)) * np.sign(-wall[:, 1:2]), np.tile([0, 0, 1], (len(floor), 1))])
    return cloud(np.vstack([wall, floor]), n.astype(float))


@pytest.mark.parametrize("name", ALIGNERS)
def test_an_aligner_keeps_the_prior_along_a_corridor(name):
    target = corridor()
    source = o3d.geometry.PointCloud(target).transform(pose([0, 0, 0], [-0.2, 0.05, 0.0]))  # truth: +0.2, −0.05
    prior = pose([0, 0, 0], [0.3, 0.0, 0.0])  # the navigation says 0.3 m along the corridor
    res = ALIGNERS[name](IcpConfig()).align(source, target, prior, keep_prior_where_degenerate=True)
    assert res.accepted and res.degenerate >= 1
    assert np.abs(res.degenerate_directions[:, 3:][:, 0]).max() > 0.9  # the free direction: the corridor's axis
    assert res.T[0, 3] == pytest.approx(0.3, abs=1e-3)                  # kept from the prior
    assert res.T[1, 3] == pytest.approx(-0.05, abs=0.01)                # across the corridor the fit decides


@pytest.mark.parametrize("name", ALIGNERS)
def test_an_aligners_information_is_the_numerical_hessian_of_its_cost(name):
    """Λ = H / σ² (no systematic error, every direction kept) where H is the Hessian of
    ½ Σ (n·x − d)² over a twist (ω about the reported centre, v) at the fit, taken by
    central differences on the exact planes the points lie on."""
    rng = np.random.default_rng(3)
    pts, nrm = planes_room()
    truth = pose([0.01, 0.02, -0.015], [0.02, -0.01, 0.015])
    pick = rng.choice(len(pts), 2000, replace=False)
    src_world, src_n = pts[pick], nrm[pick]
    source = cloud((src_world - truth[:3, 3]) @ truth[:3, :3])  # truth maps it onto the planes
    # every source point registered (small_gicp registers at most gicp_source_points of them)
    res = ALIGNERS[name](IcpConfig(gicp_source_points=0)).align(source, cloud(pts, nrm), np.eye(4),
                                                                keep_prior_where_degenerate=False)
    assert res.accepted and res.degenerate == 0
    fitted = np.asarray(source.points) @ res.T[:3, :3].T + res.T[:3, 3]
    d = np.einsum("ij,ij->i", src_n, src_world)   # each point's plane n·x = d

    def cost(delta: np.ndarray) -> float:
        x = (fitted - res.centre) @ so3_exp(delta[:3]).T + res.centre + delta[3:]
        return 0.5 * float(((np.einsum("ij,ij->i", src_n, x) - d) ** 2).sum())

    h, eye = 1e-4, np.eye(6)
    numeric = np.array([[(cost(h * (eye[i] + eye[j])) - cost(h * (eye[i] - eye[j])) - cost(h * (eye[j] - eye[i]))
                          + cost(-h * (eye[i] + eye[j]))) / (4 * h * h) for j in range(6)] for i in range(6)])
    sigma2 = max(res.rmse, 1e-3) ** 2
    scale = np.abs(numeric).max()
    # the fit's correspondences are its inliers: the few at the corners' edges may be missing
    np.testing.assert_allclose(res.information * sigma2 / scale, numeric / scale, atol=0.03)
