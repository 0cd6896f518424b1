"""Information matrices (inverse covariances) of relative poses, in the form open3d's
pose graph uses: 6 × 6 over the twist δ = (ω, v) of the edge residual
X⁻¹·T_t⁻¹·T_s = Exp(δ) — ω (rad) a rotation and v (m) a translation, both in the
*source* node's frame (camera frame C of the earlier or later keyframe).

- ICP (point-to-plane): Λ = H / (N_s · σ²), H = Σ JᵢᵀJᵢ over correspondences with
  Jᵢ = [pᵢ × nᵢ, nᵢ] (pᵢ a source point, nᵢ its target normal, both in the source
  frame), N_s the number of source points and σ (m) the noise of a fully constrained
  direction. A direction every normal points along gets 1/σ² times the overlap
  fraction; one no normal has a component along (a corridor's axis) gets ~0, and
  weakly constrained ones (eigenvalue per correspondence below ``degenerate_eigen``,
  as in tofmap.registration.icp) are set to exactly 0: ICP's result there is noise.
- Navigation: drift of the integrated sensors over the edge's Δt (s), from the
  calibration's white-noise densities and bias instabilities and scale-factor
  uncertainties (see ``NavNoise``); diagonal, isotropic in rotation and translation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation


def _skew(c: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -c[2], c[1]], [c[2], 0.0, -c[0]], [-c[1], c[0], 0.0]])


@dataclass
class IcpInformation:
    """Λ (6 × 6, rotation first; 1/rad², 1/(rad·m), 1/m²) of a relative pose, the
    fitness (fraction of source points with a correspondence) and how many of the six
    directions the correspondences constrain (Λ is zero in the others)."""

    information: np.ndarray
    fitness: float
    constrained_directions: int


def point_to_plane_information(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                               T_target_source: np.ndarray, max_correspondence_m: float, sigma_m: float,
                               degenerate_eigen: float = 0.05) -> IcpInformation:
    """Λ of the pose of ``source`` relative to ``target`` (which needs normals) at
    ``T_target_source`` (source → target); correspondences are nearest target points
    within ``max_correspondence_m``. Directions whose eigenvalue of the normal equations
    per correspondence — in the analysis twist (rotation about the centroid, scaled by
    the cloud's size so that both parts are in metres, as tofmap.registration.icp) —
    falls below ``degenerate_eigen`` (1 for a direction every normal points along) get
    no information."""
    p = np.asarray(source.points)
    q = np.asarray(target.points)
    none = IcpInformation(np.zeros((6, 6)), 0.0, 0)
    if len(p) == 0 or len(q) == 0 or not target.has_normals():
        return none
    R, t = T_target_source[:3, :3], T_target_source[:3, 3]
    dist, idx = cKDTree(q).query(p @ R.T + t, distance_upper_bound=max_correspondence_m, workers=-1)
    hit = np.isfinite(dist)
    if hit.sum() < 6:
        return none
    ps = p[hit]
    n_src = np.asarray(target.normals)[idx[hit]] @ R          # target normals in the source frame (Rᵀ·n)
    j = np.hstack([np.cross(ps, n_src), n_src])                # rows of the normal equations, twist about the origin
    c = ps.mean(axis=0)
    length = float(np.sqrt(((ps - c) ** 2).sum(axis=1).mean())) or 1.0
    # analysis twist ξ_a = (ω·L, v + ω × c): a rotation about c, v_c its translation
    to_analysis = np.block([[np.eye(3) * length, np.zeros((3, 3))], [-_skew(c), np.eye(3)]])
    j_a = j @ np.linalg.inv(to_analysis)
    lam, vec = np.linalg.eigh(j_a.T @ j_a / hit.sum())
    good = lam >= degenerate_eigen
    h_kept = (vec[:, good] * lam[good]) @ vec[:, good].T * hit.sum()
    info = to_analysis.T @ h_kept @ to_analysis / (len(p) * sigma_m ** 2)
    return IcpInformation(info, float(hit.mean()), int(good.sum()))


@dataclass
class NavNoise:
    """Error growth of the navigation's relative motion over Δt seconds (SI units).

    rotation σ_θ² = N_g²·Δt + (B_g·Δt)² + (s_g·|θ|)²          (rad²)
    translation σ_t² = N_v²·Δt + (B_v·Δt)² + (s_v·d)² + (σ_θ·d)²  (m²)
    with N_g (rad/s/√Hz) and B_g (rad/s) the gyro's white-noise density and bias
    instability, s_g its scale-factor uncertainty (fraction) over the turned angle θ;
    N_v (m/s/√Hz), B_v (m/s) the velocity source's, s_v its scale uncertainty over the
    distance d (m) moved, and the attitude error σ_θ tilting that distance."""

    gyro_density: float
    gyro_bias: float
    gyro_scale: float
    velocity_density: float
    velocity_bias: float
    velocity_scale: float
    source: str = "defaults"

    def information(self, relative: np.ndarray, dt_s: float) -> np.ndarray:
        """Diagonal Λ (6 × 6) of a navigation relative motion ``relative`` (4 × 4) over ``dt_s``."""
        dt = max(float(dt_s), 1e-3)
        angle = float(np.linalg.norm(Rotation.from_matrix(relative[:3, :3]).as_rotvec()))
        d = float(np.linalg.norm(relative[:3, 3]))
        var_rot = self.gyro_density ** 2 * dt + (self.gyro_bias * dt) ** 2 + (self.gyro_scale * angle) ** 2
        var_rot = max(var_rot, 1e-12)
        var_t = (self.velocity_density ** 2 * dt + (self.velocity_bias * dt) ** 2 + (self.velocity_scale * d) ** 2
                 + var_rot * d ** 2)
        var_t = max(var_t, 1e-10)
        return np.diag([1.0 / var_rot] * 3 + [1.0 / var_t] * 3)
