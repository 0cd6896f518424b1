"""Noise statistics of still data: standard deviation, noise density, Allan deviation
and bias instability (IEEE Std 952 conventions), per sensor axis: what the still
calibration (``tofmap.nav.calibration``) records."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Allan deviation at its minimum ≈ 0.664 × bias instability (flicker floor)
BIAS_INSTABILITY_FACTOR = math.sqrt(2 * math.log(2) / math.pi)
#: σ of a normal distribution per median absolute deviation (1 / Φ⁻¹(3/4))
MAD_TO_SIGMA = 1.482602218505602
#: ``white_sigma`` keeps first differences within this many σ
CLIP_SIGMAS = 3.0


@dataclass
class NoiseStats:
    """Statistics of one sensor axis over still data, in that axis' SI unit."""

    mean: float
    std: float                    # white-noise σ per sample (robust, from first differences: ``white_sigma``)
    noise_density: float          # white-noise density, unit/√Hz (= std / √rate)
    #: σ per sample with the bursts: the plain std of the first differences / √2 (``burst_sigma``)
    std_with_bursts: float
    density_with_bursts: float    # unit/√Hz (= std_with_bursts / √rate)
    bias_instability: float       # unit, from the Allan-deviation minimum
    allan_tau_min_s: float        # averaging time of the minimum (s)
    taus_s: np.ndarray
    allan_dev: np.ndarray


def allan_deviation(x: np.ndarray, rate_hz: float, taus_per_decade: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Overlapping Allan deviation of rate samples ``x`` at log-spaced averaging times
    from one sample to a ninth of the record; returns (taus in s, deviation)."""
    x = np.asarray(x, dtype=float)
    n = len(x)
    if n < 9:
        return np.empty(0), np.empty(0)
    theta = np.concatenate([[0.0], np.cumsum(x)]) / rate_hz  # integrated signal
    m_max = n // 9
    ms = np.unique(np.logspace(0, math.log10(m_max), max(2, int(taus_per_decade * math.log10(max(m_max, 2))) + 1))
                   .astype(int))
    devs = []
    for m in ms:
        tau = m / rate_hz
        d = theta[2 * m:] - 2 * theta[m:-m] + theta[:-2 * m]
        devs.append(math.sqrt(np.mean(d * d) / (2 * tau * tau)))
    return ms / rate_hz, np.array(devs)


def white_sigma(x: np.ndarray, clip: float = CLIP_SIGMAS, iterations: int = 5) -> float:
    """White-noise σ per sample of ``x`` from its first differences (σ·√2 for white
    noise; blind to slow bias drift), robust to bursts of larger noise: a σ from the
    differences' median absolute deviation (1.4826 × MAD), then the std of the
    differences within ``clip`` of that σ, corrected for the truncation of a normal
    distribution, repeated ``iterations`` times (a sigma-clipped std). A plain std of the
    differences grows with the bursts. Where their MAD is zero (data quantised more
    coarsely than its noise): their plain std, ddof 1."""
    d = np.diff(np.asarray(x, dtype=float))
    if len(d) < 2:
        return float("nan")
    centre = float(np.median(d))
    spread = MAD_TO_SIGMA * float(np.median(np.abs(d - centre)))
    if spread <= 0:
        return float(d.std(ddof=1)) / math.sqrt(2)
    # variance of a unit normal truncated to ±clip
    phi = math.exp(-clip * clip / 2) / math.sqrt(2 * math.pi)
    kept_var = 1.0 - 2 * clip * phi / math.erf(clip / math.sqrt(2))
    for _ in range(iterations):
        inside = d[np.abs(d - centre) <= clip * spread]
        if len(inside) < 2:
            break
        centre = float(inside.mean())
        spread = float(inside.std(ddof=1)) / math.sqrt(kept_var)
    return spread / math.sqrt(2)


def burst_sigma(x: np.ndarray) -> float:
    """σ per sample of ``x`` from the plain std (ddof 1) of its first differences / √2:
    ``white_sigma``'s σ with the bursts of larger noise it leaves out."""
    d = np.diff(np.asarray(x, dtype=float))
    return float(d.std(ddof=1)) / math.sqrt(2) if len(d) >= 2 else float("nan")


def noise_stats(x: np.ndarray, rate_hz: float) -> NoiseStats:
    """Statistics of one still axis (NaN samples ignored)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    taus, adev = allan_deviation(x - x.mean(), rate_hz)
    k = int(np.argmin(adev)) if len(adev) else 0
    std = white_sigma(x) if len(x) > 2 else float("nan")
    bursts = burst_sigma(x)
    return NoiseStats(
        mean=float(x.mean()), std=std, noise_density=std / math.sqrt(rate_hz),
        std_with_bursts=bursts, density_with_bursts=bursts / math.sqrt(rate_hz),
        bias_instability=float(adev[k] / BIAS_INSTABILITY_FACTOR) if len(adev) else float("nan"),
        allan_tau_min_s=float(taus[k]) if len(taus) else float("nan"), taus_s=taus, allan_dev=adev)
