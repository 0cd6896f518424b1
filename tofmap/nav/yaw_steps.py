"""Steps of an absolute yaw source (the firmware yaw, the magnetometer heading) found
against the integrated gyro, which has none, and removed.

d = unwrap(ψ_source − ψ_gyro) (rad) changes slowly (gyro drift, the source's own
error); a step is a change of d within a few samples. Per gap-free stretch: the
increment D_k = median(d[k, k+m)) − median(d[k−m, k)) over m = ``STEP_WINDOW_S``
(medians: spikes of a few samples that come back are no step); σ = 1.4826·MAD of D
over ``STEP_NOISE_WINDOW_S`` around k (its noise, which changes with attitude and
motion); a step where |D| exceeds max(``STEP_K_SIGMA``·σ,
``STEP_MIN_DEG``), located by a two-level least-squares fit of d, sized by the
medians of d over ``STEP_SIZE_WINDOW_S`` either side (``STEP_GUARD_S`` left out next
to it). Removing a step subtracts its size from the source from that sample on, so
that the source's offset to the gyro carries on across it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from numpy.lib.stride_tricks import sliding_window_view

from tofmap.nav.still_stats import MAD_TO_SIGMA
from tofmap.units import wrap_angle

#: samples compared on either side of a candidate step (s)
STEP_WINDOW_S = 0.1
#: threshold: this many robust σ of the windowed increments (σ over this long, s) ...
STEP_NOISE_WINDOW_S = 5.0
STEP_K_SIGMA = 8.0
#: ... but at least this (deg): smaller steps are within the sources' own error
STEP_MIN_DEG = 2.0
#: the size is the difference of the medians over this long either side (s) ...
STEP_SIZE_WINDOW_S = 0.25
#: ... leaving out this much next to the step (a change spread over a few samples)
STEP_GUARD_S = 0.025

FIRMWARE = "firmware yaw"
MAGNETOMETER = "magnetometer heading"


@dataclass(frozen=True)
class YawStep:
    """A step of ``source`` at sample ``index`` (of the recording), ``t`` (s since the
    first sample), ``size`` (rad, the source after minus before, against the gyro) and
    the threshold it passed (rad)."""

    source: str
    index: int
    t: float
    size: float
    threshold: float


def find_yaw_steps(t: np.ndarray, yaw: np.ndarray, ref: np.ndarray, segments: list[slice], rate_hz: float,
                   source: str) -> list[YawStep]:
    """Steps of ``yaw`` (N,) rad against the step-free ``ref`` (N,) rad (the integrated
    gyro's yaw, any offset per segment), within each of ``segments``; NaN samples skipped."""
    m = max(3, int(round(STEP_WINDOW_S * rate_hz)))
    w = max(m, int(round(STEP_SIZE_WINDOW_S * rate_hz)))
    g = int(round(STEP_GUARD_S * rate_hz))
    steps: list[YawStep] = []
    for seg in segments:
        idx = np.arange(seg.start, seg.stop)
        ok = np.isfinite(yaw[idx]) & np.isfinite(ref[idx])
        idx = idx[ok]
        if len(idx) < 2 * m + 1:
            continue
        d = np.unwrap(wrap_angle(yaw[idx] - ref[idx]))
        med = np.median(sliding_window_view(d, m), axis=1)   # med[j] = median(d[j:j+m])
        inc = med[m:] - med[:-m]                               # D_k for k = m … len(d) − m
        thr = np.maximum(STEP_K_SIGMA * local_sigma(inc, max(m, int(round(STEP_NOISE_WINDOW_S * rate_hz)))),
                         math.radians(STEP_MIN_DEG))
        above = np.abs(inc) > thr
        if not above.any():
            continue
        edges = np.flatnonzero(np.diff(np.r_[0, above.astype(int), 0]))
        found = []
        for a, b in zip(edges[::2], edges[1::2]):              # one run above threshold: one step
            found.append(_change_point(d, a, min(b - 1 + 2 * m, len(d))))  # inc[i] is D at k = i + m
        bounds = [0, *found, len(d)]
        for j, k in enumerate(found):
            before = d[max(bounds[j], k - w):max(bounds[j] + 1, k - g)]
            after = d[min(k + g, bounds[j + 2] - 1):min(bounds[j + 2], k + w)]
            size = float(wrap_angle(np.median(after) - np.median(before)))
            limit = float(thr[min(max(k - m, 0), len(thr) - 1)])
            if abs(size) > limit:
                steps.append(YawStep(source, int(idx[k]), float(t[idx[k]] - t[0]), size, limit))
    return steps


def local_sigma(x: np.ndarray, window: int) -> np.ndarray:
    """Robust σ of ``x`` around each sample: ``MAD_TO_SIGMA`` × the running median absolute
    deviation from the running median, over ``window`` samples (centred)."""
    s = pd.Series(x)
    centre = s.rolling(window, center=True, min_periods=1).median()
    return MAD_TO_SIGMA * (s - centre).abs().rolling(window, center=True, min_periods=1).median().to_numpy()


def _change_point(d: np.ndarray, lo: int, hi: int) -> int:
    """The k in (lo, hi) splitting d[lo:hi] into two constant levels best (least squares)."""
    x = d[lo:hi]
    n = len(x)
    c1, c2 = np.cumsum(x), np.cumsum(x * x)
    k = np.arange(1, n)
    left = c2[k - 1] - c1[k - 1] ** 2 / k
    right = (c2[-1] - c2[k - 1]) - (c1[-1] - c1[k - 1]) ** 2 / (n - k)
    return lo + int(k[np.argmin(left + right)])


def step_correction(n: int, steps: list[YawStep]) -> np.ndarray:
    """(n,) rad to subtract from the source: the sum of the sizes of the steps at or before each sample."""
    corr = np.zeros(n)
    for s in steps:
        corr[s.index:] += s.size
    return corr


def remove_steps(yaw: np.ndarray, steps: list[YawStep]) -> np.ndarray:
    """``yaw`` (rad) with ``steps`` removed, wrapped into (−π, π]."""
    if not steps:
        return yaw
    return wrap_angle(yaw - step_correction(len(yaw), steps))


def step_notes(steps: list[YawStep]) -> list[str]:
    """One note per source with steps, e.g. "firmware yaw: 1 step removed (t=3.20 s, +140.0°)"."""
    out = []
    for source in dict.fromkeys(s.source for s in steps):
        mine = [s for s in steps if s.source == source]
        items = "; ".join(f"t={s.t:.2f} s, {math.degrees(s.size):+.1f}°" for s in mine)
        out.append(f"{source}: {len(mine)} step{'s' if len(mine) > 1 else ''} removed ({items}; threshold "
                   f"{math.degrees(max(s.threshold for s in mine)):.1f}°)")
    return out
