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
