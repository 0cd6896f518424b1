"""Operating ranges of the navdata sensors and the outlier thresholds derived from them.

Defaults are the study's Table 1 (uav-tof-lidar-mapping-2019): pitch/roll ±30°,
horizontal acceleration ±0.25 g, vertical acceleration 0.75–1.25 g, angular rate
±100°/s. A value is an outlier when it lies outside the range widened by
``THRESHOLD_FACTOR`` about its centre (±37.5°, ±0.3125 g, 0.6875–1.3125 g, ±125°/s).
Yaw is exempt. Ranges are in SI units (rad, m/s², rad/s).
"""
from __future__ import annotations

import math

import numpy as np
import pandas as pd

from tofmap.units import STANDARD_GRAVITY

THRESHOLD_FACTOR = 1.25
_DEG = math.pi / 180.0

#: column -> (low, high) operating range, SI units
OPERATING_RANGES: dict[str, tuple[float, float]] = {
    "roll": (-30 * _DEG, 30 * _DEG),
    "pitch": (-30 * _DEG, 30 * _DEG),
    "ax": (-0.25 * STANDARD_GRAVITY, 0.25 * STANDARD_GRAVITY),
    "ay": (-0.25 * STANDARD_GRAVITY, 0.25 * STANDARD_GRAVITY),
    "az": (0.75 * STANDARD_GRAVITY, 1.25 * STANDARD_GRAVITY),
    "gx": (-100 * _DEG, 100 * _DEG),
    "gy": (-100 * _DEG, 100 * _DEG),
    "gz": (-100 * _DEG, 100 * _DEG),
}


def thresholds(ranges: dict[str, tuple[float, float]] = OPERATING_RANGES,
               factor: float = THRESHOLD_FACTOR) -> dict[str, tuple[float, float]]:
    """Each range widened by ``factor`` about its centre."""
    out = {}
    for name, (lo, hi) in ranges.items():
        centre, half = (lo + hi) / 2, (hi - lo) / 2
        out[name] = (centre - factor * half, centre + factor * half)
    return out


def outlier_mask(table: pd.DataFrame, limits: dict[str, tuple[float, float]] | None = None) -> dict[str, np.ndarray]:
    """Per present column, a bool array marking values outside its threshold."""
    limits = thresholds() if limits is None else limits
    return {name: ((v := table[name].to_numpy()) < lo) | (v > hi)
            for name, (lo, hi) in limits.items() if name in table}


def neighbour_mean(values: np.ndarray, bad: np.ndarray, window: int) -> np.ndarray:
    """For each sample, the mean of the good samples among the ``window`` nearest
    (window // 2 each side, the sample itself excluded); NaN where there are none."""
    good = ~bad & np.isfinite(values)
    x = np.where(good, values, 0.0)
    half = window // 2
    csum = np.concatenate([[0.0], np.cumsum(x)])
    ccnt = np.concatenate([[0], np.cumsum(good)])
    idx = np.arange(len(values))
    lo = np.clip(idx - half, 0, len(values))
    hi = np.clip(idx + half + 1, 0, len(values))
    total = csum[hi] - csum[lo] - x
    count = ccnt[hi] - ccnt[lo] - good
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def replace_outliers(table: pd.DataFrame, limits: dict[str, tuple[float, float]] | None = None,
                     window: int = 100) -> tuple[pd.DataFrame, dict[str, dict[str, int]]]:
    """Replace each out-of-threshold or NaN value of the limited columns by the mean of
    about ``window`` neighbouring good samples. Returns a new table and, per column,
    the counts ``{"outliers": n, "nan": n, "unrepaired": n}`` (unrepaired: no good
    neighbour within the window; left NaN). Yaw is never touched."""
    out = table.copy()
    counts: dict[str, dict[str, int]] = {}
    for name, mask in outlier_mask(table, limits).items():
        v = table[name].to_numpy(dtype=float)
        nan = ~np.isfinite(v)
        bad = mask | nan
        if not bad.any():
            counts[name] = {"outliers": 0, "nan": 0, "unrepaired": 0}
            continue
        fixed = v.copy()
        fixed[bad] = neighbour_mean(v, bad, window)[bad]
        out[name] = fixed
        counts[name] = {"outliers": int(mask.sum()), "nan": int(nan.sum()),
                        "unrepaired": int((~np.isfinite(fixed)).sum())}
    return out, counts
