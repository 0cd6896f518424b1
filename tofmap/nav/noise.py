"""Noise statistics of still data: standard deviation, noise density, Allan deviation
and bias instability (IEEE Std 952 conventions)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Allan deviation at its minimum ≈ 0.664 × bias instability (flicker floor)
BIAS_INSTABILITY_FACTOR = math.sqrt(2 * math.log(2) / math.pi)


@dataclass
class NoiseStats:
    """Statistics of one sensor axis over still data, in that axis' SI unit."""

    mean: float
    std: float                    # white-noise σ per sample (from first differences)
    noise_density: float          # white-noise density, unit/√Hz (= std / √rate)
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


def noise_stats(x: np.ndarray, rate_hz: float) -> NoiseStats:
    """Statistics of one still axis (NaN samples ignored)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    taus, adev = allan_deviation(x - x.mean(), rate_hz)
    k = int(np.argmin(adev)) if len(adev) else 0
    # white-noise σ from first differences (σ·√2 for white noise), blind to slow bias drift
    std = float(np.diff(x).std(ddof=1) / math.sqrt(2)) if len(x) > 2 else float("nan")
    return NoiseStats(
        mean=float(x.mean()), std=std, noise_density=std / math.sqrt(rate_hz),
        bias_instability=float(adev[k] / BIAS_INSTABILITY_FACTOR) if len(adev) else float("nan"),
        allan_tau_min_s=float(taus[k]) if len(taus) else float("nan"), taus_s=taus, allan_dev=adev)
