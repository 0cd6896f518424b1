"""Information matrices (inverse covariances) of relative poses, in the form open3d's
pose graph uses: 6 × 6 over the twist δ = (ω, v) of the edge residual
X⁻¹·T_t⁻¹·T_s = Exp(δ) — ω (rad) a rotation and v (m) a translation, both in the
*source* node's frame (camera frame C of the earlier or later keyframe).

- ICP (point-to-plane): Λ = H / (N_s · σ²), H = Σ JᵢᵀJᵢ over correspondences with
  Jᵢ = [pᵢ × nᵢ, nᵢ] (pᵢ a source point, nᵢ its target normal, both in the source
  frame), N_s the number of source points and σ (m) the noise of a fully constrained
  direction. A direction every normal points along gets 1/σ² times the overlap
  fraction; one no normal has a component along (a corridor's axis) gets ~0, and
  weakly constrained ones (``tofmap.registration.aligner.degeneracy``, the aligner's
  own test) are set to exactly 0: ICP's result there is noise.
- Navigation: drift of the integrated sensors over the edge's Δt (s), from the
  calibration's white-noise densities and bias instabilities and scale-factor
  uncertainties (``tofmap.nav.noise.NavNoise``, shared with method 4's navigation/ICP
  fusion); diagonal, isotropic in rotation and translation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from tofmap.registration.aligner import DEGENERATE_EIGEN, degeneracy, normal_equations
from tofmap.rigid import skew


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
                               degenerate_eigen: float = DEGENERATE_EIGEN) -> IcpInformation:
    """Λ of the pose of ``source`` relative to ``target`` (which needs normals) at
    ``T_target_source`` (source → target); correspondences are nearest target points
    within ``max_correspondence_m``. Directions whose eigenvalue of the normal equations
    per correspondence — in the aligner's twist (``normal_equations``: rotation about the
    centroid, scaled by the cloud's size so that both parts are in metres) — falls below
    ``degenerate_eigen`` (1 for a direction every normal points along) get no information."""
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
    # normal equations in the analysis twist ξ_a = (ω·L, v + ω × c): a rotation about the
    # centroid c, v_c its translation; ξ_a = to_analysis · (ω, v), the twist about the origin
    h_a, c, length = normal_equations(ps, n_src)
    to_analysis = np.block([[np.eye(3) * length, np.zeros((3, 3))], [-skew(c), np.eye(3)]])
    lam, _, vec, weak = degeneracy(h_a / hit.sum(), 1, degenerate_eigen)   # per correspondence
    good = ~weak
    h_kept = (vec[:, good] * lam[good]) @ vec[:, good].T * hit.sum()
    info = to_analysis.T @ h_kept @ to_analysis / (len(p) * sigma_m ** 2)
    return IcpInformation(info, float(hit.mean()), int(good.sum()))
