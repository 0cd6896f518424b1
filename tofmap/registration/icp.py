"""Point-to-plane ICP (open3d) that knows when the geometry cannot constrain the motion.

After ICP converges, the point-to-plane normal equations H = Σ JᵢᵀJᵢ (Jᵢ = [(pᵢ−c)×nᵢ / L, nᵢ],
a rotation ω about the source centroid c, scaled by the cloud's size L into metres,
and a translation v) tell which directions the correspondences constrain. An
eigen-direction with λ / N below ``degenerate_eigen`` (N correspondences; λ / N is 1
for a direction every normal points along) is degenerate: there the result keeps the
prior (Zhang, Kaess & Singh, "On degeneracy of optimization-based state estimation
problems", ICRA 2016 — solution remapping). A wall and a floor leave the translation
along both unconstrained; a corridor, the translation along its axis.

A prior with its own information Λ (for example an accelerometer's tilt: information
on the rotation about the world's horizontal axes only) is fused with the ICP result
by weighted least squares in the same linearised coordinates: with ICP's information
H / σ² (σ the inlier RMSE, the usual point-to-plane covariance σ²·H⁻¹; it ignores
correlated map errors, so it is optimistic and the prior's weight a lower bound),
ξ = (H/σ² + Λ)⁻¹ · (H/σ²) · ξ_ICP, ξ measured from the prior; directions neither
constrains keep the prior.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

reg = o3d.pipelines.registration


@dataclass
class IcpConfig:
    """ICP settings (metres)."""

    max_correspondence_m: float = 0.15
    max_iterations: int = 30
    huber_m: float = 0.03              # robust kernel width
    min_fitness: float = 0.3           # fraction of source points with a correspondence
    max_rmse_m: float = 0.05           # inlier RMSE above this: the result is rejected
    #: λ / N below this: the direction counts as unconstrained (on the simulated workspace, 0.02
    #: let weakly constrained directions add ~9 mm a frame of ICP noise; 0.05 removed it)
    degenerate_eigen: float = 0.05


@dataclass
class IcpResult:
    """T (4 × 4, source → target) after ICP and degeneracy handling, with diagnostics.
    ``eigenvalues`` are λ / N of the scaled normal equations, ascending;
    ``degenerate`` the number of directions that kept the prior; ``accepted`` False
    when fitness or RMSE failed (then T is the prior)."""

    T: np.ndarray
    fitness: float
    rmse: float
    eigenvalues: np.ndarray
    degenerate: int
    accepted: bool
    degenerate_directions: np.ndarray  # (k, 6) unit vectors (ω·L, v) that kept the prior


def normal_equations(src: np.ndarray, tgt_normals: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """H (6 × 6) of point-to-plane residuals at transformed source points ``src`` (N, 3)
    with target normals (N, 3); returns (H, centre c, length L)."""
    c = src.mean(axis=0)
    rel = src - c
    length = float(np.sqrt((rel ** 2).sum(axis=1).mean())) or 1.0
    j = np.hstack([np.cross(rel, tgt_normals) / length, tgt_normals])
    return j.T @ j, c, length


def _twist(T_delta: np.ndarray, c: np.ndarray, length: float) -> np.ndarray:
    """(ω·L, v) of x ↦ R(x − c) + c + v, the motion T_delta."""
    R, t = T_delta[:3, :3], T_delta[:3, 3]
    omega = Rotation.from_matrix(R).as_rotvec()
    return np.concatenate([omega * length, R @ c + t - c])


def _from_twist(xi: np.ndarray, c: np.ndarray, length: float) -> np.ndarray:
    R = Rotation.from_rotvec(xi[:3] / length).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c + xi[3:] - R @ c
    return T


#: information standing for "known exactly" (1/rad², 1/m²): a prior component kept as it is
EXACT_INFORMATION = 1e12


def icp(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, prior: np.ndarray,
        cfg: IcpConfig, keep_prior_where_degenerate: bool = True, keep_prior_rotation: bool = False,
        prior_information: np.ndarray | None = None) -> IcpResult:
    """Register ``source`` to ``target`` (which needs normals) from ``prior`` (4 × 4,
    source → target). Directions the geometry cannot constrain keep the prior when
    ``keep_prior_where_degenerate``; with ``keep_prior_rotation`` the result keeps the
    prior's rotation and takes from ICP only the translation that best fits it (the
    linearised constrained optimum v = v_ICP + H_vv⁻¹·H_vω·ω_ICP). With
    ``prior_information`` (6 × 6, of the rotation ω about the target's axes, 1/rad², and
    the translation v of the source's centroid, 1/m²) the prior and ICP are fused by
    their information instead (module docstring; with ``keep_prior_where_degenerate``
    weakly constrained directions keep the prior, else ICP's result stands there
    unless the prior informs them). A result failing fitness or RMSE is the prior."""
    if len(source.points) < 10 or len(target.points) < 10 or not target.has_normals():
        # nothing to register against (e.g. a blank or covered frame): the prior, rejected
        return IcpResult(prior.copy(), 0.0, float("inf"), np.zeros(6), 6, False, np.eye(6))
    estimation = reg.TransformationEstimationPointToPlane(reg.HuberLoss(cfg.huber_m))
    result = reg.registration_icp(source, target, cfg.max_correspondence_m, prior, estimation,
                                  reg.ICPConvergenceCriteria(max_iteration=cfg.max_iterations))
    corr = np.asarray(result.correspondence_set)
    if len(corr) < 10:
        return IcpResult(prior.copy(), float(result.fitness), float("inf"), np.zeros(6), 6, False, np.eye(6))
    T = np.asarray(result.transformation)
    src = (np.asarray(source.points)[corr[:, 0]] @ T[:3, :3].T) + T[:3, 3]
    normals = np.asarray(target.normals)[corr[:, 1]]
    H, c, length = normal_equations(src, normals)
    lam, vec = np.linalg.eigh(H)
    lam_n = lam / len(corr)
    weak = lam_n < cfg.degenerate_eigen
    accepted = result.fitness >= cfg.min_fitness and result.inlier_rmse <= cfg.max_rmse_m
    if not accepted:
        return IcpResult(prior.copy(), float(result.fitness), float(result.inlier_rmse), lam_n, int(weak.sum()),
                         False, vec[:, weak].T)
    if prior_information is not None:
        xi = _twist(T @ np.linalg.inv(prior), c, length)
        scale = np.r_[np.full(3, 1.0 / length), np.ones(3)]           # (ω, v) -> (ω·L, v)
        lam_prior = scale[:, None] * np.asarray(prior_information, dtype=float) * scale[None, :]
        h_icp = H / max(float(result.inlier_rmse), 1e-3) ** 2
        weak_dirs = vec[:, weak] if keep_prior_where_degenerate else np.zeros((6, 0))
        a = h_icp + lam_prior + EXACT_INFORMATION * (weak_dirs @ weak_dirs.T)
        x = np.linalg.solve(a, h_icp @ xi)
        T = _from_twist(x, c, length) @ prior
        return IcpResult(T, float(result.fitness), float(result.inlier_rmse), lam_n, int(weak.sum()), True,
                         vec[:, weak].T)
    if keep_prior_rotation:
        xi = _twist(T @ np.linalg.inv(prior), c, length)
        h_vv, h_vw = H[3:, 3:], H[3:, :3]
        lam_t, vec_t = np.linalg.eigh(h_vv)
        weak_t = lam_t / len(corr) < cfg.degenerate_eigen
        good_t = vec_t[:, ~weak_t]
        # constrained optimum, solved in the well-constrained translation directions only
        rhs = good_t.T @ (h_vv @ xi[3:] + h_vw @ xi[:3])
        v = good_t @ (rhs / lam_t[~weak_t]) if good_t.shape[1] else np.zeros(3)
        T = _from_twist(np.concatenate([np.zeros(3), v]), c, length) @ prior
        directions = np.hstack([np.zeros((int(weak_t.sum()), 3)), vec_t[:, weak_t].T])
        return IcpResult(T, float(result.fitness), float(result.inlier_rmse), lam_n, int(weak_t.sum()), True,
                         directions)
    if keep_prior_where_degenerate and weak.any():
        xi = _twist(T @ np.linalg.inv(prior), c, length)
        good = vec[:, ~weak]
        T = _from_twist(good @ (good.T @ xi), c, length) @ prior
    return IcpResult(T, float(result.fitness), float(result.inlier_rmse), lam_n, int(weak.sum()), True,
                     vec[:, weak].T)
