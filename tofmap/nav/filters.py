"""Moving-average and single-pole IIR filters (scipy.signal), causal or zero-phase.

The IIR low-pass is the study's y[k] = (1 − α)·x[k] + α·y[k−1] with α = e^(−ωc),
ωc = 2π·f_c / f_s (rad/sample). Its complementary high-pass is x − low-pass(x).
``zero_phase=True`` runs a filter forward and backward (scipy.signal.filtfilt-style,
offline only; squared magnitude, no delay). tofmap's default is zero-phase, since it
processes recordings offline: a causal filter delays the signal (for the IIR by about
α/(1−α) samples at low frequency), which shows up as attitude lag against the frames.
All filters start from the first sample (no transient from zero) and work on 1-D
arrays or on the columns of 2-D arrays (axis 0 = time).
"""
from __future__ import annotations

import math

import numpy as np
from scipy import signal


def iir_alpha(cutoff_hz: float, rate_hz: float) -> float:
    """α = e^(−ωc) for a cutoff (Hz) at a sample rate (Hz)."""
    if not 0 < cutoff_hz < rate_hz / 2:
        raise ValueError(f"cutoff {cutoff_hz} Hz must lie in (0, {rate_hz / 2}) Hz (Nyquist)")
    return math.exp(-2.0 * math.pi * cutoff_hz / rate_hz)


def run_filter(b: np.ndarray, a: np.ndarray, x: np.ndarray, zero_phase: bool) -> np.ndarray:
    """Apply the filter b/a along axis 0, started at the first sample (no transient)."""
    x = np.asarray(x, dtype=float)
    if len(x) == 0:
        return x.copy()
    if zero_phase:
        # filtfilt with Gustafsson's initial conditions: no edge transients, no padding artefacts
        if len(x) < 3:
            return x.copy()
        return signal.filtfilt(b, a, x, axis=0, method="gust")
    zi = signal.lfilter_zi(b, a)
    zi = zi.reshape((-1,) + (1,) * (x.ndim - 1)) * x[:1]
    y, _ = signal.lfilter(b, a, x, axis=0, zi=zi)
    return y


def single_pole(x: np.ndarray, alpha: float, zero_phase: bool = True) -> np.ndarray:
    """y[k] = (1 − α)·x[k] + α·y[k−1], for a given α in [0, 1)."""
    return run_filter(np.array([1.0 - alpha]), np.array([1.0, -alpha]), x, zero_phase)


def iir_lowpass(x: np.ndarray, cutoff_hz: float, rate_hz: float, zero_phase: bool = True) -> np.ndarray:
    """Single-pole low-pass y[k] = (1 − α)·x[k] + α·y[k−1], α from the cutoff (Hz)."""
    return single_pole(x, iir_alpha(cutoff_hz, rate_hz), zero_phase)


def iir_highpass(x: np.ndarray, cutoff_hz: float, rate_hz: float, zero_phase: bool = True) -> np.ndarray:
    """The complement of ``iir_lowpass``: x − low-pass(x)."""
    x = np.asarray(x, dtype=float)
    return x - iir_lowpass(x, cutoff_hz, rate_hz, zero_phase)


def moving_average(x: np.ndarray, window: int, zero_phase: bool = True) -> np.ndarray:
    """Mean of the last ``window`` samples (causal), or centred (zero-phase: the causal
    average run forward and backward, a triangular window of 2·window − 1 samples).
    The start is padded with the first sample."""
    if window < 1:
        raise ValueError("moving-average window must be at least 1 sample")
    b = np.full(window, 1.0 / window)
    return run_filter(b, np.array([1.0]), x, zero_phase)
