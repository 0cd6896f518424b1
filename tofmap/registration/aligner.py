"""The aligner seam: register a source cloud to a target (a local map, a segment cloud, a
keyframe) from an initial guess, and say how well the fit constrains each direction.

An ``Aligner`` returns an ``Alignment``: the pose T (4 × 4, source → target, metres), the
fitness and inlier RMSE (m), the 6 × 6 information of the fit and its degenerate
directions. Twists and information are in (rotation, translation) order, as the whole
registration stage uses them. The degenerate directions come from the point-to-plane
normal equations here, in one place (``normal_equations``, ``degeneracy``): callers that
need the equations at a pose of their own (the pose graph's ICP information) use the
same two functions. ``tofmap.registration.icp.Open3dPointToPlane`` is the first
implementation.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np
import open3d as o3d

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


class Aligner(Protocol):
    """Aligns ``source`` to ``target`` from ``init`` (4 × 4, source → target).
    ``prior_information``: Λ (6 × 6) of ``init`` over the world twist Exp(δ)·init, δ =
    (ω, v) about the source's origin (1/rad², 1/m²); None: none. ``systematic``: Σ_s
    (6 × 6; rad², m²) of the aligner's own error beyond its fit's; None: none. With
    ``keep_prior_where_degenerate`` the degenerate directions keep the prior."""

    def align(self, source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, init: np.ndarray, *,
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
