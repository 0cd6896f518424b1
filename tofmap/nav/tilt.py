"""Tilt (roll and pitch) from an accelerometer alone: the navigation prior of a
recording whose only inertial stream is an accelerometer (TUM RGB-D's Kinect, a rig
without a gyroscope).

At rest or at constant velocity the accelerometer measures the specific force
f_S = R_WSᵀ·(0, 0, +g) in its own axes S: its direction is "up" seen from the sensor.
Under motion f also carries the sensor's acceleration, which tilts the apparent up
direction by about |a_horizontal| / g. So:

1. samples whose magnitude is off 1 g by more than ``trust_width_g`` (NavConfig's
   ``accel_trust_width_g``, 0.1 g) are not used (linearly interpolated over, counted);
2. the vector is low-passed zero-phase (offline) at ``cutoff_hz``: 0.5 Hz keeps the
   slow tilt changes of a hand-held or flying camera and averages the faster motion
   accelerations out (no gyroscope can carry the fast part here — in registration
   method 4 ICP does);
3. the tilt's uncertainty per sample is σ = rms(|f| − g) / g over the same low-pass:
   an acceleration of size a changes |f| by about a along gravity and tilts f by about
   a / g across it, so the magnitude's deviation says how far the direction can be
   trusted. It is floored at ``min_sigma_rad``.

Yaw and position are unobservable from an accelerometer: the result's ``known`` is
("tilt",); its rotation is the minimal rotation taking the measured up direction to
the world's z (so its yaw is arbitrary but continuous), velocity and position NaN.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from tofmap.errors import TofmapError
from tofmap.nav.config import NavConfig
from tofmap.nav.filters import iir_lowpass
from tofmap.nav.inputs import NavInputs, NavResult, segments_between_gaps
from tofmap.read.navdata_text import NavData
from tofmap.units import STANDARD_GRAVITY

UP_W = np.array([0.0, 0.0, 1.0])


@dataclass
class TiltConfig:
    """Settings of ``estimate_tilt`` (Hz, g, rad)."""

    cutoff_hz: float = 0.5
    trust_width_g: float = NavConfig().accel_trust_width_g
    #: floor of the per-sample tilt σ (a 12-bit 2 g accelerometer resolves ~1e-3 g ≈ 0.06°;
    #: mounting and bias errors are larger: 0.5° = 0.009 rad)
    min_sigma_rad: float = 0.009
    gap_s: float = NavConfig().gap_s


def up_rotation(up_s: np.ndarray) -> Rotation:
    """R_WS (N) taking each unit ``up_s`` (N, 3, sensor axes) to the world's +z by the
    smallest rotation (an up direction exactly opposite to +z turns about x)."""
    up_s = np.asarray(up_s, dtype=float)
    axis = np.cross(up_s, UP_W)
    s = np.linalg.norm(axis, axis=1)
    c = up_s @ UP_W
    angle = np.arctan2(s, c)
    unit = np.where(s[:, None] > 1e-12, axis / np.maximum(s, 1e-12)[:, None], np.array([1.0, 0.0, 0.0]))
    return Rotation.from_rotvec(unit * angle[:, None])


def estimate_tilt(nav: NavData, config: TiltConfig | None = None) -> NavResult:
    """Tilt-only navigation states from the accelerometer columns ``ax ay az`` (m/s²)
    of ``nav``, in ``nav.axes`` (the states' rotation is R_W·axes: world ← body for
    body-axis data, world ← camera for camera-axis data). Adds the column
    ``tilt_sigma_rad``; see the module docstring."""
    cfg = config or TiltConfig()
    table = nav.table
    if not all(c in table for c in ("ax", "ay", "az")):
        raise TofmapError("a tilt prior needs accelerometer columns ax ay az", path=nav.path)
    t = table["t"].to_numpy(dtype=float)
    f = table[["ax", "ay", "az"]].to_numpy(dtype=float)
    norm = np.linalg.norm(f, axis=1)
    ok = np.isfinite(norm) & (np.abs(norm - STANDARD_GRAVITY) <= cfg.trust_width_g * STANDARD_GRAVITY)
    if ok.sum() < 2:
        raise TofmapError(f"no accelerometer sample within {cfg.trust_width_g:g} g of 1 g: no tilt prior",
                          path=nav.path)
    notes = [f"tilt prior: {int((~ok).sum())} of {len(t)} accelerometer samples off 1 g by more than "
             f"{cfg.trust_width_g:g} g were interpolated over"]
    good = np.column_stack([np.interp(t, t[ok], f[ok, j]) for j in range(3)])
    dev2 = np.interp(t, t[np.isfinite(norm)], (norm[np.isfinite(norm)] - STANDARD_GRAVITY) ** 2)
    rate = nav.rate_hz()
    segments = segments_between_gaps(t, cfg.gap_s)
    low = good.copy()
    var = dev2.copy()
    for seg in segments:  # filters restart at gaps
        if seg.stop - seg.start >= 3:
            low[seg] = iir_lowpass(good[seg], cfg.cutoff_hz, rate)
            var[seg] = iir_lowpass(dev2[seg], cfg.cutoff_hz, rate)
    up = low / np.linalg.norm(low, axis=1, keepdims=True)
    sigma = np.maximum(np.sqrt(np.maximum(var, 0.0)) / STANDARD_GRAVITY, cfg.min_sigma_rad)
    rot = up_rotation(up)
    q = rot.as_quat()
    roll, pitch, yaw = rot.as_euler("ZYX")[:, ::-1].T
    segment = np.zeros(len(t), dtype=int)
    for k, seg in enumerate(segments):
        segment[seg] = k
    nan = np.full(len(t), np.nan)
    states = pd.DataFrame({"t": t, "roll": roll, "pitch": pitch, "yaw": yaw, "qx": q[:, 0], "qy": q[:, 1],
                           "qz": q[:, 2], "qw": q[:, 3], "vx": nan, "vy": nan, "vz": nan, "x": nan, "y": nan,
                           "z": nan, "segment": segment, "tilt_sigma_rad": sigma})
    gaps = [(float(t[a.stop - 1]), float(t[b.start])) for a, b in zip(segments[:-1], segments[1:])]
    inputs = NavInputs(t=t, rate_hz=rate, gyro=None, accel=good, mag=None, firmware=None, state=None,
                       odometry=None, altitude=None, segments=segments, gaps=gaps, still=None, calibration=None,
                       outliers={}, notes=notes)
    return NavResult(states, {"accel": rot}, inputs, "tilt", known=("tilt",))
