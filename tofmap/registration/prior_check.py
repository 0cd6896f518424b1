"""A navigation prior and the aligner checked against each other: the innovations of the
last frames scale both stated noises where the data say they are off (covariance matching:
Mehra, "Approaches to adaptive filtering", IEEE TAC 1972; Mohamed & Schwarz, "Adaptive
Kalman filtering for INS/GPS", J. Geodesy 1999).

For a frame, the aligner's own fit F (information H over (ω about the source centroid c,
target axes; c's translation), 1/rad², 1/m²) and the prior P (information Λ over (ω, v) about
the camera, moved to c) differ by δ, the twist of F·P⁻¹ about c. Their consistency is the
least joint cost q = min_x (x − δ)ᵀH(x − δ) + xᵀΛx = δᵀMδ, M = H − H(H + Λ)⁺H, χ² with
d = rank H + rank Λ − rank(H + Λ) degrees of freedom where both noise models hold. Where the
prior's covariance is really α·Λ⁺ and the aligner's β·H⁺, q/d has the expectation
α·a + β·b, a = tr(MΛ⁺)/d and b = tr(MH⁺)/d (a + b = 1): frames where the prior's stated
noise dominates measure α, frames where the aligner's does (a still camera, whose prior is
all but exact) measure β. Over the last ``window`` frames (α, β) ∈ [1, ``max_scale``]² are
fitted by least absolute deviations of q / median(χ²_d) from α·a + β·b, a robust fit of the
median; among fits within 2 % of the best the smallest α is taken, so where the frames cannot
tell the two apart (a still camera: every frame with the same shares) the prior keeps its
stated noise and the aligner is taken to be the noisier. The fusion then weighs the prior by β/α against the aligner: a prior no worse than
stated keeps its weight, a worse one is down-weighted, and an aligner more confident than
its data makes the prior count for more. The rotation and the translation are checked apart
(each with the other's prior information left out), so a drifting velocity does not cost
the gyroscope its weight.
"""
from __future__ import annotations

from collections import deque

import numpy as np
from scipy.stats import chi2

from tofmap.registration.aligner import Alignment
from tofmap.rigid import twist_about, twist_shift

#: frames of the sliding window; the largest scale (of the variance) a prior is given
WINDOW_FRAMES = 25
MAX_SCALE = 1e4
BLOCKS = {"rotation": slice(0, 3), "translation": slice(3, 6)}
_GRID = 29                 # scales tried per factor, log-spaced
#: fits within this factor of the least cost count as equally good
NEAR_BEST = 1.02


class PriorCheck:
    """The scales (≥ 1, of the variance) of a prior's and of the aligner's stated noise, for
    the rotation and the translation apart, from the innovations of the last ``window``
    frames whose fit was accepted."""

    def __init__(self, window: int = WINDOW_FRAMES, max_scale: float = MAX_SCALE):
        self.grid = np.geomspace(1.0, max_scale, _GRID)
        self.prior_scale = {name: 1.0 for name in BLOCKS}
        self.aligner_scale = {name: 1.0 for name in BLOCKS}
        self._seen = {name: deque(maxlen=window) for name in BLOCKS}

    def weight(self, name: str) -> float:
        """How much the prior's block ``name`` counts against the aligner's, β/α."""
        return self.aligner_scale[name] / self.prior_scale[name]

    def columns(self) -> dict[str, float]:
        """frames.csv's columns of the scales now: ``prior_scale_*`` α, ``aligner_scale_*`` β and
        ``prior_weight_*`` β/α, per block."""
        return {**{f"prior_scale_{n}": self.prior_scale[n] for n in BLOCKS},
                **{f"aligner_scale_{n}": self.aligner_scale[n] for n in BLOCKS},
                **{f"prior_weight_{n}": self.weight(n) for n in BLOCKS}}

    def scaled(self, information: np.ndarray) -> np.ndarray:
        """``information`` (6 × 6 over (ω, v)) weighed as the fusion uses it: each block's
        times ``weight`` (the aligner's own information stays as it states it)."""
        d = np.repeat([self.weight("rotation") ** 0.5, self.weight("translation") ** 0.5], 3)
        return information * d[:, None] * d[None, :]

    def observe(self, res: Alignment, prior: np.ndarray, information: np.ndarray) -> None:
        """Add a frame: the aligner's result ``res`` (its ``fit_T`` and ``information``) from
        the prior pose ``prior`` (4 × 4, T_WC) whose stated information is ``information``
        (6 × 6 over (ω, v) about the camera, before scaling); then update the scales."""
        if not res.accepted or res.fit_T is None or not np.any(res.information):
            return
        c = res.centre
        delta = twist_about(res.fit_T @ np.linalg.inv(prior), c, 1.0)
        move = twist_shift(prior[:3, 3] - c)                 # centroid twist -> camera twist
        for name, block in BLOCKS.items():
            lam = np.zeros((6, 6))
            lam[block, block] = information[block, block]
            seen = _statistics(res.information, move.T @ lam @ move, delta)
            if seen is not None:
                self._seen[name].append(seen)
                self.prior_scale[name], self.aligner_scale[name] = self._fit(name)

    def _fit(self, name: str) -> tuple[float, float]:
        """(α, β) on the grid minimising Σ |n − α·a − β·b| over the window."""
        n, a, b = np.array(self._seen[name]).T
        alpha, beta = self.grid[:, None, None], self.grid[None, :, None]
        cost = np.abs(n[None, None, :] - alpha * a[None, None, :] - beta * b[None, None, :]).sum(axis=2)
        # where the frames cannot tell the two apart (all with the same shares a, b: a still
        # camera) the prior keeps its stated noise: the smallest α among the near-best fits
        near = np.argwhere(cost <= NEAR_BEST * cost.min() + 1e-12)
        i, j = min(map(tuple, near))
        return float(self.grid[i]), float(self.grid[j])


def _statistics(h: np.ndarray, lam: np.ndarray, delta: np.ndarray):
    """(q / median(χ²_d), a, b) of a frame (module docstring), in coordinates scaled to unit
    diagonal of H + Λ (none of them changes), or None where the two share no direction."""
    diag = np.diag(h + lam)
    if not np.all(np.isfinite(diag)) or diag.max() <= 0:
        return None
    s = 1.0 / np.sqrt(np.maximum(diag, 1e-12 * diag.max()))
    h, lam, delta = h * s[:, None] * s[None, :], lam * s[:, None] * s[None, :], delta / s
    dof = _rank(h) + _rank(lam) - _rank(h + lam)
    if dof <= 0:
        return None
    m = h - h @ np.linalg.pinv(h + lam, rcond=1e-10, hermitian=True) @ h
    a = np.trace(m @ np.linalg.pinv(lam, rcond=1e-10, hermitian=True)) / dof
    b = np.trace(m @ np.linalg.pinv(h, rcond=1e-10, hermitian=True)) / dof
    return float(delta @ m @ delta) / float(chi2.median(dof)), float(a), float(b)


def _rank(a: np.ndarray) -> int:
    w = np.linalg.eigvalsh(a)
    return int((w > 1e-9 * max(float(w.max()), 1e-300)).sum())
