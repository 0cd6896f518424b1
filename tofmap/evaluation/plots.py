"""Trajectory evaluation figures (PNG, headless, written atomically).

matplotlib through its object API with the Agg canvas (no pyplot, no display).
Positions are metres in the ground truth's world frame (x, y horizontal).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from tofmap.atomic import atomic_path

DPI = 100
FIGSIZE_TOP = (8.0, 8.0)  # inches: 800 × 800 px


def plot_trajectory_top(est_xyz, gt_xyz, path: str | Path, title: str,
                        est_label: str = "estimate (aligned)", gt_label: str = "ground truth") -> Path:
    """Top view (x–y, equal axes, metres) of estimated and true positions (N, 3), with
    their start (circle) and end (square) marked; returns ``path``."""
    est_xyz = np.asarray(est_xyz, float)
    gt_xyz = np.asarray(gt_xyz, float)
    fig = Figure(figsize=FIGSIZE_TOP)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for xyz, label, style in ((gt_xyz, gt_label, {"color": "black", "linestyle": "--", "linewidth": 1.2}),
                              (est_xyz, est_label, {"color": "tab:blue", "linewidth": 1.5})):
        ax.plot(xyz[:, 0], xyz[:, 1], label=label, **style)
        ax.plot(xyz[0, 0], xyz[0, 1], "o", color=style["color"], markersize=6)
        ax.plot(xyz[-1, 0], xyz[-1, 1], "s", color=style["color"], markersize=6)
    ax.plot([], [], "o", color="grey", label="start")
    ax.plot([], [], "s", color="grey", label="end")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    return path
