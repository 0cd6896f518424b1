"""Navigation figures (PNG, headless): a filter's effect on a raw signal, attitude
sources against ground truth, and position against ground truth.

Inputs are SI (seconds, radians, metres; docs/conventions.md); the figures show
degrees and seconds and say so in the axis labels. Time axes run from the first
sample (``t − t[0]``). Every figure has a fixed size (``FIGSIZE_* × DPI`` pixels) and
is written atomically (``tofmap.atomic.atomic_path``); each function returns the path.

matplotlib is used through its object API with the Agg canvas (no pyplot, no display,
no global figure state).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy.spatial.transform import Rotation

from tofmap.atomic import atomic_path

DPI = 100
FIGSIZE_FILTER = (10.0, 4.5)        # inches: 1000 × 450 px
FIGSIZE_ATTITUDE = (11.0, 10.0)     # 1100 × 1000 px
FIGSIZE_POSITION = (12.0, 5.5)      # 1200 × 550 px

#: a fixed colour per source name, so figures of different recordings compare
SOURCE_COLOURS = {"gyro": "tab:orange", "accel_mag": "tab:green", "firmware": "tab:purple",
                  "fused": "tab:blue", "ekf": "tab:red"}
SOURCE_LABELS = {"gyro": "gyro only", "accel_mag": "accel/mag only", "firmware": "firmware only",
                 "fused": "fused (complementary)", "ekf": "EKF"}
TRUTH_STYLE = {"color": "black", "linewidth": 1.2, "linestyle": "--", "label": "ground truth", "zorder": 4}


def save_png(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    return path


def _rel(t) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    return t - t[0] if len(t) else t


def _colour(name: str, k: int) -> str:
    return SOURCE_COLOURS.get(name, f"C{(k + 5) % 10}")


def plot_filter_before_after(t, raw, filtered, label: str, path: str | Path, title: str | None = None) -> Path:
    """A raw angle (rad) against its filtered version(s), in degrees over seconds —
    like the study's figure of a firmware roll stretch before and after filtering.

    ``filtered`` is one array (labelled "filtered") or a mapping label → array (e.g.
    ``{"moving average, 5 samples": …, "IIR low-pass 2 Hz": …}``); ``label`` names the
    quantity ("roll", "firmware roll" …). A lower panel shows raw − filtered."""
    ts = _rel(t)
    raw_deg = np.degrees(np.asarray(raw, dtype=float))
    if not isinstance(filtered, Mapping):
        filtered = {"filtered": filtered}
    fig = Figure(figsize=FIGSIZE_FILTER)
    top, bottom = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1.3]})
    top.plot(ts, raw_deg, color="0.55", linewidth=0.8, label=f"raw {label}")
    for k, (name, y) in enumerate(filtered.items()):
        y_deg = np.degrees(np.asarray(y, dtype=float))
        top.plot(ts, y_deg, color=f"C{k}", linewidth=1.5, label=name)
        bottom.plot(ts, raw_deg - y_deg, color=f"C{k}", linewidth=0.8, label=name)
    top.set_ylabel(f"{label} [deg]")
    top.set_title(title or f"{label}: raw vs filtered")
    top.legend(loc="best", fontsize=9)
    top.grid(alpha=0.3)
    bottom.set_ylabel("raw − filtered [deg]")
    bottom.set_xlabel("time since start [s]")
    bottom.grid(alpha=0.3)
    fig.tight_layout()
    return save_png(fig, path)


def _euler_deg(r: Rotation) -> np.ndarray:
    """(N, 3) yaw, pitch, roll in degrees (intrinsic ZYX)."""
    return r.as_euler("ZYX", degrees=True)


def plot_attitude_vs_truth(t, sources: Mapping[str, Rotation], truth: Rotation, path: str | Path,
                           align: tuple[Rotation, Rotation] | None = None, title: str | None = None) -> Path:
    """Roll, pitch and yaw (deg) over time of each source (R_WB, aligned as
    ``truth ≈ A · source · B`` with ``align = (A, B)``) against the ground truth, in three
    stacked panels (y range: the truth's, plus a margin), and a fourth with each
    source's total angular error (deg, log scale, floored at 0.001°).

    Yaw is unwrapped along the truth; each source's yaw is drawn on the truth's branch
    (truth + its wrapped difference), so a ±180° wrap never shows as a jump."""
    a, b = align if align is not None else (Rotation.identity(), Rotation.identity())
    ts = _rel(t)
    e_truth = _euler_deg(truth)
    yaw_truth = np.degrees(np.unwrap(np.radians(e_truth[:, 0])))
    fig = Figure(figsize=FIGSIZE_ATTITUDE)
    axes = fig.subplots(4, 1, sharex=True, gridspec_kw={"height_ratios": [1, 1, 1, 0.9]})
    names = ("roll", "pitch", "yaw")
    cols = (2, 1, 0)
    for k, (name, r) in enumerate(sources.items()):
        aligned = a * r * b
        e = _euler_deg(aligned)
        colour = _colour(name, k)
        main = name in ("fused", "ekf")
        lw, z = (1.4, 3) if main else (0.9, 2)
        lab = SOURCE_LABELS.get(name, name)
        for ax, col in zip(axes[:3], cols):
            if col == 0:
                y = yaw_truth + (e[:, 0] - e_truth[:, 0] + 180.0) % 360.0 - 180.0
            else:
                y = e[:, col]
            ax.plot(ts, y, color=colour, linewidth=lw, label=lab, zorder=z)
        err = np.maximum(np.degrees((truth.inv() * aligned).magnitude()), 1e-3)
        axes[3].plot(ts, err, color=colour, linewidth=lw, label=lab, zorder=z)
    for ax, name, col in zip(axes[:3], names, cols):
        y = yaw_truth if col == 0 else e_truth[:, col]
        ax.plot(ts, y, **TRUTH_STYLE)
        ax.set_ylabel(f"{name} [deg]")
        ax.grid(alpha=0.3)
        if len(y):
            # the truth's range plus a margin: one wild source does not flatten the others
            lo, hi = float(np.min(y)), float(np.max(y))
            pad = max(3.0, 0.25 * (hi - lo))
            ax.set_ylim(lo - pad, hi + pad)
    axes[0].legend(loc="best", fontsize=8, ncol=3)
    axes[0].set_title(title or "attitude vs ground truth (aligned)")
    axes[3].set_yscale("log")
    axes[3].set_ylabel("angle error [deg] (log)")
    axes[3].set_xlabel("time since start [s]")
    axes[3].grid(alpha=0.3)
    fig.tight_layout()
    return save_png(fig, path)


def plot_position_vs_truth(t, est_xyz, truth_xyz, path: str | Path, title: str | None = None,
                           label: str = "estimate", estimates: Mapping[str, np.ndarray] | None = None) -> Path:
    """Top view (x–y, m, equal axes) and height z (m) over time of the estimated
    position (``label``) against the ground truth (both (N, 3), world frame, already
    aligned). ``estimates`` adds further labelled estimates (e.g. ``{"EKF": xyz}``)."""
    ts = _rel(t)
    series = {label: np.asarray(est_xyz, dtype=float)}
    series.update({k: np.asarray(v, dtype=float) for k, v in (estimates or {}).items()})
    truth_xyz = np.asarray(truth_xyz, dtype=float)
    fig = Figure(figsize=FIGSIZE_POSITION)
    top, height = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.4]})
    top.plot(truth_xyz[:, 0], truth_xyz[:, 1], **TRUTH_STYLE)
    height.plot(ts, truth_xyz[:, 2], **TRUTH_STYLE)
    for k, (name, xyz) in enumerate(series.items()):
        top.plot(xyz[:, 0], xyz[:, 1], color=f"C{k}", linewidth=1.2, label=name)
        height.plot(ts, xyz[:, 2], color=f"C{k}", linewidth=1.2, label=name)
    top.plot(truth_xyz[:1, 0], truth_xyz[:1, 1], "ko", markersize=5, label="start")
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("x [m]")
    top.set_ylabel("y [m]")
    top.set_title("top view (x–y)")
    top.grid(alpha=0.3)
    top.legend(loc="best", fontsize=8)
    height.set_xlabel("time since start [s]")
    height.set_ylabel("z [m]")
    height.set_title("height z over time")
    height.grid(alpha=0.3)
    height.legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_png(fig, path)
