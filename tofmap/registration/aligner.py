"""The aligner seam: register a source cloud to a target (a local map, a segment cloud, a
keyframe) from an initial guess, and say how well the fit constrains each direction.

An ``Aligner`` returns an ``Alignment``: the pose T (4 × 4, source → target, metres), the
fitness and inlier RMSE (m), the 6 × 6 information of the fit and its degenerate
directions. Twists and information are in (rotation, translation) order, as the whole
registration stage uses them. Two aligners implement it: ``tofmap.registration.icp.Open3dPointToPlane``
(open3d's point-to-plane ICP, the default) and ``tofmap.registration.gicp.SmallGicp`` (small_gicp's
GICP). Each fits in its own way (``Fit``); what follows the fit is
here, the same for both (``fuse``).

After the fit converges, the point-to-plane normal equations H = Σ JᵢᵀJᵢ (Jᵢ = [(pᵢ−c)×nᵢ / L, nᵢ],
a rotation ω about the source centroid c, scaled by the cloud's size L into metres,
and a translation v) of its correspondences tell which directions they constrain. An
eigen-direction with λ / N below ``degenerate_eigen`` (N correspondences; λ / N is 1
for a direction every normal points along) is degenerate, and so is a translation
whose eigenvalue of the translation block H_vv is (weak even with the rotation held, as
a gyro all but holds it): the fit gives no information there (Zhang, Kaess & Singh, "On degeneracy of optimization-based state estimation
problems", ICRA 2016 — solution remapping). A wall and a floor leave the translation
along both unconstrained; a corridor, the translation along its axis. ``normal_equations``
and ``degeneracy`` are the two functions callers with a pose of their own use too (the pose
graph's ICP information).

The fit's result ξ_ICP (measured from the prior, in those coordinates) is fused with the
prior by weighted least squares, ξ = (Λ_ICP + Λ)⁻¹ · Λ_ICP · ξ_ICP: Λ the prior's
information (``prior_information``), Λ_ICP = V·(σ²·diag(1/λ) + Vᵀ·Σ_s·V)⁻¹·Vᵀ the fit's over its
constrained eigen-directions V — the usual point-to-plane covariance σ²·H⁻¹ (σ the
inlier RMSE), which ignores correlated errors of the map and the frame and so is
optimistic, plus ``systematic`` Σ_s, the error registration against a local map makes beyond it.
Directions neither informs keep the prior. Without a prior's information (Λ = 0) the
result is the fit's in the constrained directions and the prior's in the degenerate ones.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np
import open3d as o3d

from tofmap.frames.prepare import PreparedFrame
from tofmap.rigid import from_twist_about, twist_about, twist_shift

#: λ / N below this: the direction counts as unconstrained (on the simulated workspace, 0.02
#: let weakly constrained directions add ~9 mm a frame of ICP noise; 0.05 removed it)
DEGENERATE_EIGEN = 0.05
#: information standing for "known exactly" (1/rad², 1/m²): a prior component kept as it is
EXACT_INFORMATION = 1e12
#: a prior's information keeping its rotation exactly and saying nothing of its translation
ROTATION_KEPT = np.diag([EXACT_INFORMATION] * 3 + [0.0] * 3)


@dataclass
class Alignment:
    """T (4 × 4, source → target) after the fit and its fusion with the prior, with
    diagnostics. ``eigenvalues`` are λ / N of the scaled normal equations, ascending;
    ``degenerate`` the number of directions that kept the prior; ``accepted`` False when
    fitness or RMSE failed (then T is the prior)."""

    T: np.ndarray
    fitness: float
    rmse: float
    eigenvalues: np.ndarray
    degenerate: int
    accepted: bool
    degenerate_directions: np.ndarray  # (k, 6) unit vectors (ω·L, v) that kept the prior
    #: the fit's information Λ (6 × 6; 1/rad², 1/m²) over (ω about the centroid, target
    #: axes; the centroid's translation), systematic error included; zero where it gave none
    information: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    centre: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))  # the centroid c (m, target frame)
    #: the fit's own pose before its fusion with the prior (None: not kept); arbitrary along
    #: the directions ``information`` says nothing of
    fit_T: np.ndarray | None = None


@dataclass
class IcpConfig:
    """Registration settings of both aligners (metres); the fields an aligner does not use
    say whose they are."""

    max_correspondence_m: float = 0.15
    #: after converging with max_correspondence_m, ICP goes on with this narrower gate (0: not):
    #: a wide gate lets pairs across depth edges and into scene parts the map has not seen yet
    #: pull the pose back toward the map (coarse to fine, as open3d's multi-scale ICP)
    refine_correspondence_m: float = 0.05
    #: iterations of the wide gate's stage, which only has to bring the fit within the narrow
    #: gate, and of the narrow gate's, which converges (TUM fr1_xyz's method 4: 10 narrow-gate
    #: iterations 2.68 cm ATE, 30: 2.45 cm; 15 wide-gate ones cost the simulations < 1 mm of ATE)
    max_iterations: int = 15
    refine_iterations: int = 30
    #: the wide gate's stage registers every k-th source point, at most this many (0: all), where
    #: the narrow stage follows with all of them and the directions ICP cannot constrain keep the
    #: prior (``keep_prior_where_degenerate``: method 4, segment stitching): it only has to bring
    #: the fit within the narrow gate, and an iteration costs in proportion to the points. A
    #: frame's 2,500 give 834 (k = 3): ICP's CPU per frame −25 % on the hallway, method 4's ATE
    #: within the spread of the source subsample's seed. ICP alone (methods 2, 3) keeps every
    #: point: where it ends along a corridor's free axis is where the wide stage's path took it,
    #: and with the subset the hallway's method 3 drifted 64 % instead of 25 %
    #: (docs/registration.md, "When a stage stops")
    coarse_source_points: int = 1000
    #: each stage stops when an iteration changes the fitness by less than converged_fitness and
    #: the inlier RMSE by less than converged_rmse_m (open3d's test). open3d's default 1e-6 for the
    #: fitness asks for the very same number of correspondences (one of 2,500 source points is
    #: 4e-4), so ICP went on while points crossed the gate at the cloud's edges, often for all its
    #: iterations; 1e-3 lets two points do so. Method 4, one run each (docs/registration.md):
    #: main-process CPU on the hallway 81 -> 62 s, TUM fr1_xyz ATE 2.45 -> 2.48 cm
    converged_fitness: float = 1e-3
    converged_rmse_m: float = 1e-6
    huber_m: float = 0.03              # open3d: robust kernel width (0: none, least squares)
    #: small_gicp: the cost, "gicp" (Segal et al., distribution to distribution) or "point-to-plane"
    gicp_cost: str = "gicp"
    #: small_gicp: neighbours of each point its covariance (and normal) is estimated from
    gicp_neighbours: int = 10
    #: small_gicp: a stage stops when an iteration moves the pose by less than both (rad, m)
    gicp_rotation_epsilon_rad: float = 1e-4
    gicp_translation_epsilon_m: float = 1e-4
    #: small_gicp: registers every k-th of a frame's source points, at most this many (0: all):
    #: each point's covariance costs a nearest-neighbour search
    gicp_source_points: int = 1000
    #: small_gicp: iterations of the wide gate's stage (max_iterations is open3d's). GICP's wide
    #: stage only has to bring the fit within the narrow gate; left longer it follows pairs across
    #: depth edges (method 4, one run each, 5 against 15: hallway ATE 0.78 against 2.49 cm, drift
    #: 0.02 against 0.13 %; workspace 2.57 against 2.23 cm; docs/registration_benchmark.md)
    gicp_wide_iterations: int = 5
    #: small_gicp: the local map's KD-tree target is made again after this many new keyframes
    #: (its normals and covariances cost a neighbour search a point; workspace, method 4: every
    #: keyframe 2.95 cm at 24 frames/s, every 5th 2.23 cm at 30 frames/s)
    gicp_map_refresh: int = 5
    #: small_gicp: threads of its C++ loops. One: the frame preparation has a process of its own
    #: on the second core
    gicp_threads: int = 1
    min_fitness: float = 0.3           # fraction of source points with a correspondence
    max_rmse_m: float = 0.05           # inlier RMSE above this: the result is rejected
    degenerate_eigen: float = DEGENERATE_EIGEN  # λ / N below this: the direction is unconstrained
    #: σ of frame-to-local-map ICP's own error per frame beyond σ²·H⁻¹ (rotation about the
    #: source centroid, rad; the centroid's translation, m; isotropic), measured against ground
    #: truth on the simulated hallway and flight (docs/registration.md); used where ICP is fused
    systematic_rotation_rad: float = 1.1e-3
    systematic_translation_m: float = 1.3e-3

    def systematic(self) -> np.ndarray:
        """Σ_s (6 × 6; rad², m²) from the two σ."""
        return np.diag([self.systematic_rotation_rad ** 2] * 3 + [self.systematic_translation_m ** 2] * 3)


@dataclass(frozen=True)
class Stage:
    """One ICP stage: correspondences within ``distance_m`` (m), at most ``iterations``,
    over every ``every``-th source point, from the previous stage's pose; its result
    replaces the previous stage's only with at least ``min_correspondences``."""

    distance_m: float
    iterations: int
    every: int = 1
    min_correspondences: int = 0


class Fit(NamedTuple):
    """A staged ICP's own result: T (4 × 4, source → target), fitness, inlier RMSE (m),
    the correspondences (K, 2: source index, target index) and the source points (M, 3,
    source frame) the source indices refer to."""

    T: np.ndarray
    fitness: float
    rmse: float
    correspondences: np.ndarray
    points: np.ndarray


#: correspondences a fit needs at least (fewer: the prior, rejected)
MIN_CORRESPONDENCES = 10


def icp_stages(cfg: IcpConfig, n_source: int, keep_prior_where_degenerate: bool) -> list[Stage]:
    """The wide gate's stage, then (``cfg.refine_correspondence_m``) the narrow one's;
    the wide one over a subset of the ``n_source`` points where the prior keeps the
    degenerate directions (``IcpConfig.coarse_source_points``)."""
    refine = 0 < cfg.refine_correspondence_m < cfg.max_correspondence_m
    every = 1
    if refine and keep_prior_where_degenerate and 0 < cfg.coarse_source_points < n_source:
        every = -(-n_source // cfg.coarse_source_points)  # k = ⌈n / N⌉
    wide = Stage(cfg.max_correspondence_m, cfg.max_iterations, every)
    return [wide, Stage(cfg.refine_correspondence_m, cfg.refine_iterations, 1, MIN_CORRESPONDENCES)] if refine \
        else [wide]


class LocalMap(Protocol):
    """What a frame registers to: the last keyframes placed in the world (T_WC), in the
    form the aligner registers to (``target``)."""

    def add(self, frame_index: int, frame: PreparedFrame, T_WC: np.ndarray) -> None: ...

    def correct(self, correction: np.ndarray, from_frame: int) -> None:
        """Move the keyframes from ``from_frame`` on by a world-frame correction (4 × 4)."""
        ...

    def target(self) -> Any: ...


class Aligner(Protocol):
    """Aligns ``source`` to ``target`` from ``init`` (4 × 4, source → target).
    ``target``: an open3d cloud with normals, or a ``local_map``'s ``target()``.
    ``prior_information``: Λ (6 × 6) of ``init`` over the world twist Exp(δ)·init, δ = (ω, v)
    about the source's origin (1/rad², 1/m²); None: none. ``systematic``: Σ_s (6 × 6; rad²,
    m²) of the aligner's own error beyond its fit's; None: none. With
    ``keep_prior_where_degenerate`` the degenerate directions keep the prior."""

    def local_map(self, frames: int, voxel: float) -> LocalMap:
        """An empty local map of ``frames`` keyframes at a resolution of ``voxel`` (m)."""
        ...

    def align(self, source: o3d.geometry.PointCloud, target: Any, init: np.ndarray, *,
              prior_information: np.ndarray | None = None, systematic: np.ndarray | None = None,
              keep_prior_where_degenerate: bool = True) -> Alignment: ...


def normal_equations(src: np.ndarray, tgt_normals: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """H (6 × 6) of point-to-plane residuals at transformed source points ``src`` (N, 3)
    with target normals (N, 3), over the twist (ω·L, v): a rotation ω about the points'
    centroid c scaled by their RMS distance L from it, so both parts are in metres, and
    the centroid's translation v; returns (H, c, L)."""
    c = src.mean(axis=0)
    rel = src - c
    length = float(np.sqrt((rel ** 2).sum(axis=1).mean())) or 1.0
    j = np.hstack([np.cross(rel, tgt_normals) / length, tgt_normals])
    return j.T @ j, c, length


class Degeneracy(NamedTuple):
    """The eigen-decomposition of normal equations H over N correspondences:
    ``eigenvalues`` of H (ascending), ``per_correspondence`` λ / N (1 for a direction every
    normal points along), ``directions`` the eigenvectors (columns) and ``weak`` the mask of
    those with λ / N below the threshold."""

    eigenvalues: np.ndarray
    per_correspondence: np.ndarray
    directions: np.ndarray
    weak: np.ndarray


def degeneracy(H: np.ndarray, n: int, degenerate_eigen: float = DEGENERATE_EIGEN) -> Degeneracy:
    """Which eigen-directions of ``H`` (``normal_equations``, ``n`` correspondences; n = 1
    for H already divided by them) the fit leaves unconstrained: λ / N below
    ``degenerate_eigen``."""
    lam, vec = np.linalg.eigh(H)
    lam_n = lam / n
    return Degeneracy(lam, lam_n, vec, lam_n < degenerate_eigen)


def rejected(prior: np.ndarray, fitness: float = 0.0) -> Alignment:
    """The prior, rejected: nothing (or too little) to register against."""
    return Alignment(prior.copy(), fitness, float("inf"), np.zeros(6), 6, False, np.eye(6))


def fuse(prior: np.ndarray, fit: Fit, target_normals: np.ndarray, cfg: IcpConfig, *,
         prior_information: np.ndarray | None = None, systematic: np.ndarray | None = None,
         keep_prior_where_degenerate: bool = True) -> Alignment:
    """A fit's ``Alignment``: its degenerate directions from the point-to-plane normal
    equations of its correspondences (``target_normals``: the target's unit normals, indexed
    by ``fit.correspondences[:, 1]``) and its result fused with the ``prior`` (4 × 4, source
    → target) by information (module docstring). ``prior_information``: Λ (6 × 6) of the
    prior over the world twist T = Exp(δ)·prior, δ = (ω, v): ω the rotation (1/rad², target
    axes) about the source's origin (the camera), v that origin's translation (1/m²); None:
    no information. ``systematic``: Σ_s (6 × 6; rad², m²) of the fit's own error beyond
    σ²·H⁻¹, ω about the source centroid and v the centroid's translation; None: none. With
    ``keep_prior_where_degenerate`` the fit gives no information in its weakly constrained
    directions (there the prior decides, or is kept where it says nothing either), else its
    result stands there unless the prior informs them. A fit failing fitness or RMSE is the
    prior."""
    corr = fit.correspondences
    if len(corr) < MIN_CORRESPONDENCES:
        return rejected(prior, fit.fitness)
    T = fit.T
    src = (fit.points[corr[:, 0]] @ T[:3, :3].T) + T[:3, 3]
    normals = np.asarray(target_normals)[corr[:, 1]]
    H, c, length = normal_equations(src, normals)
    lam, lam_n, vec, weak = degeneracy(H, len(corr), cfg.degenerate_eigen)
    accepted = fit.fitness >= cfg.min_fitness and fit.rmse <= cfg.max_rmse_m
    if not accepted:
        return Alignment(prior.copy(), fit.fitness, fit.rmse, lam_n, int(weak.sum()), False, vec[:, weak].T)
    to_a = np.r_[np.full(3, 1.0 / length), np.ones(3)]              # (ω, v) -> (ω·L, v): divide rows by this
    # ICP's information over its constrained eigen-directions, with the systematic error added
    keep = ~weak if keep_prior_where_degenerate else np.ones(6, bool)
    v = vec[:, keep]
    sigma2 = max(fit.rmse, 1e-3) ** 2
    cov = np.diag(sigma2 / np.maximum(lam[keep], 1e-12 * max(float(lam.max()), 1e-300)))
    if systematic is not None:
        sys_a = np.asarray(systematic, float) / to_a[:, None] / to_a[None, :]
        cov = cov + v.T @ sys_a @ v
    h_icp = v @ np.linalg.solve(cov, v.T)
    if keep_prior_where_degenerate:
        # translations weakly constrained even with the rotation held (the translation block's
        # eigen-directions): where a prior fixes the rotation, ICP's translation there is noise too
        translation = degeneracy(H[3:, 3:], len(corr), cfg.degenerate_eigen)
        weak_t = translation.directions[:, translation.weak]
        if weak_t.shape[1]:  # marginalise them out (Schur complement): the rest is ICP's, unbiased by them
            u = np.vstack([np.zeros((3, weak_t.shape[1])), weak_t])
            hu = h_icp @ u
            m_lam, m_vec = np.linalg.eigh(u.T @ hu)
            ok = m_lam > 1e-9 * max(float(np.abs(h_icp).max()), 1e-300)  # not already without information
            w = hu @ m_vec[:, ok]
            h_icp = h_icp - (w / m_lam[ok]) @ w.T
    # the prior's information over its twist about the camera, in (ω·L, v): finite components
    # weigh, components of at least EXACT_INFORMATION are constraints
    info_p = np.zeros((6, 6)) if prior_information is None else np.asarray(prior_information, float)
    lam_p, u_p = np.linalg.eigh(info_p)
    exact = lam_p >= 0.5 * EXACT_INFORMATION
    lam_f = to_a[:, None] * ((u_p[:, ~exact] * lam_p[~exact]) @ u_p[:, ~exact].T) * to_a[None, :]
    c_exact = u_p[:, exact].T * to_a[None, :]                     # rows: exact components of (ω·L, v)

    def prior_jacobian(est: np.ndarray) -> np.ndarray:
        """The prior's twist (about the camera at ``est``) from the centroid twist (both (ω·L, v))."""
        return twist_shift(est[:3, 3] - c) * to_a[None, :] / to_a[:, None]

    # directions neither informs keep the prior
    j0 = prior_jacobian(prior)
    scale = max(float(np.abs(h_icp).max()), 1.0)                 # exact rows weigh like ICP's strongest
    informed = h_icp + j0.T @ (lam_f + scale * c_exact.T @ c_exact) @ j0
    lam_a, vec_a = np.linalg.eigh(informed / max(float(np.abs(informed).max()), 1e-300))
    none = lam_a <= 1e-12
    # weighted least squares on SE(3) under the exact components as constraints (KKT):
    # Gauss-Newton steps, each linearised at the estimate, the prior's residual taken exactly
    # about the camera (the first step from the prior is the linear fusion; the second removes
    # its second-order error, ~½·|ω|²·|camera − c|)
    est = prior
    for _ in range(2):
        inv = np.linalg.inv(est)
        j = prior_jacobian(est)
        r_p = twist_about(prior @ inv, est[:3, 3], length)
        con = np.vstack([c_exact @ j, vec_a[:, none].T])
        d = np.concatenate([c_exact @ r_p, vec_a[:, none].T @ twist_about(prior @ inv, c, length)])
        a = h_icp + j.T @ lam_f @ j
        rhs = h_icp @ twist_about(T @ inv, c, length) + j.T @ lam_f @ r_p
        n = len(con)
        kkt = np.block([[a, con.T], [con, np.zeros((n, n))]])
        x = np.linalg.solve(kkt, np.concatenate([rhs, d]))[:6]
        est = from_twist_about(x, c, length) @ est
    return Alignment(est, fit.fitness, fit.rmse, lam_n, int(weak.sum()), True, vec[:, weak].T,
                     _unscale(h_icp, to_a), c, T)


def _unscale(h_a: np.ndarray, to_a: np.ndarray) -> np.ndarray:
    """Information over (ω·L, v) as information over (ω, v)."""
    return h_a * (1.0 / to_a)[:, None] * (1.0 / to_a)[None, :]
