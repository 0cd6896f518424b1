"""Figures of a registration run (PNG, headless, written atomically): camera paths in
top and side views, per-frame registration diagnostics, and point-cloud views.

Positions are metres in the world frame (x, y horizontal, z up; docs/conventions.md).
matplotlib through its object API with the Agg canvas (no pyplot, no display). The
navigation's figures (attitude against ground truth, filters) are
``tofmap.nav.plots``'; the evaluation's top view is ``tofmap.evaluation.plots``'.
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from tofmap.nav.plots import TRUTH_STYLE
from tofmap.nav.plots import save_png  # the same PNG writer (100 dpi, atomic) as the navigation's

FIGSIZE_VIEWS = (13.0, 6.0)          # inches: 1300 × 600 px
FIGSIZE_FRAMES = (13.0, 8.0)         # 1300 × 800 px
FIGSIZE_CLOUD = (13.0, 6.0)          # 1300 × 600 px


#: loop closures on the trajectory views: accepted, and rejected (by ICP or by the optimiser)
LOOP_STYLES = {True: {"color": "tab:green", "linestyle": "-", "linewidth": 1.2, "alpha": 0.9},
               False: {"color": "tab:red", "linestyle": ":", "linewidth": 1.0, "alpha": 0.7}}


def plot_trajectory_views(estimates: Mapping[str, np.ndarray], truth: np.ndarray | None, path: str | Path,
                          title: str, loops: list[tuple[np.ndarray, np.ndarray, bool]] = ()) -> Path:
    """Top view (x–y) and side view (x–z) of labelled camera paths (each (N, 3), m,
    already in the ground truth's frame) and the ground truth (or None), equal axes,
    start (circle) and end (square) marked; ``loops``: loop-closure candidates as (one
    end's position, the other's, accepted), each drawn as a line between them (same
    frame as the paths)."""
    fig = Figure(figsize=FIGSIZE_VIEWS)
    top, side = fig.subplots(1, 2)
    series = [(np.asarray(v, float), k, {"color": f"C{i}", "linewidth": 1.4}) for i, (k, v) in enumerate(estimates.items())]
    if truth is not None:
        series.insert(0, (np.asarray(truth, float), TRUTH_STYLE["label"],
                          {k: v for k, v in TRUTH_STYLE.items() if k != "label"}))
    for ax, (i, j), name in ((top, (0, 1), "top view (x–y)"), (side, (0, 2), "side view (x–z)")):
        for xyz, label, style in series:
            ax.plot(xyz[:, i], xyz[:, j], label=label, **style)
            ax.plot(xyz[0, i], xyz[0, j], "o", color=style["color"], markersize=5)
            ax.plot(xyz[-1, i], xyz[-1, j], "s", color=style["color"], markersize=5)
        for a, b, accepted in loops:
            ax.plot([a[i], b[i]], [a[j], b[j]], **LOOP_STYLES[bool(accepted)])
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]" if j == 1 else "z [m]")
        ax.set_title(name)
        ax.grid(alpha=0.3)
    top.plot([], [], "o", color="grey", label="start")
    top.plot([], [], "s", color="grey", label="end")
    for accepted in (True, False):
        n = sum(bool(x[2]) == accepted for x in loops)
        if n:
            top.plot([], [], **LOOP_STYLES[accepted], label=f"loop closures {'accepted' if accepted else 'rejected'} ({n})")
    top.legend(loc="best", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return save_png(fig, path)


def plot_registration_frames(frames: pd.DataFrame, positions: np.ndarray, path: str | Path, title: str) -> Path:
    """Per frame (``frames.csv``): ICP fitness and inlier RMSE (cm) over the frame
    index, with frames whose ICP result was rejected (the fallback pose used), frames
    with a direction kept from the navigation (degenerate) and frames the navigation
    did not cover marked; where the run has them, method 4's prior weights
    (``prior_weight_*``: how much the navigation counted against ICP, 1 as stated);
    beside them the camera path (x–y, m) coloured by fitness, rejected frames as red
    crosses."""
    k = frames["frame"].to_numpy()
    fitness = pd.to_numeric(frames["fitness"], errors="coerce").to_numpy(float)
    rmse_cm = 100 * pd.to_numeric(frames["rmse_m"], errors="coerce").to_numpy(float)
    rejected = (frames["icp_accepted"].astype(str) == "False").to_numpy()
    degenerate = (pd.to_numeric(frames["degenerate_directions"], errors="coerce").fillna(0) > 0).to_numpy()
    uncovered = (frames["nav_covered"].astype(str) == "False").to_numpy()
    weights = {name: pd.to_numeric(frames[f"prior_weight_{name}"], errors="coerce").to_numpy(float)
               for name in ("rotation", "translation") if f"prior_weight_{name}" in frames}
    fig = Figure(figsize=FIGSIZE_FRAMES)
    grid = fig.add_gridspec(3 if weights else 2, 2, width_ratios=[1.6, 1])
    ax_f, ax_r = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[1, 0])
    ax_p = fig.add_subplot(grid[:, 1])
    ax_r.sharex(ax_f)
    if weights:
        ax_w = fig.add_subplot(grid[2, 0], sharex=ax_f)
        for (name, w), colour in zip(weights.items(), ("tab:green", "tab:brown")):
            ax_w.plot(k, w, color=colour, linewidth=1.0, label=f"navigation prior's {name}")
        ax_w.set_yscale("log")
        ax_w.axhline(1.0, color="0.5", linewidth=0.8, linestyle="--")
        ax_w.set_ylabel("prior weight (1: as stated)")
        ax_w.legend(loc="lower left", fontsize=8)
        ax_w.grid(alpha=0.3)
    for ax, y, label in ((ax_f, fitness, "ICP fitness"), (ax_r, rmse_cm, "ICP inlier RMSE [cm]")):
        ax.plot(k, y, color="tab:blue", linewidth=1.0, marker=".", markersize=3, label=label)
        for mask, colour, name in ((degenerate, "tab:orange", "degenerate direction kept from navigation"),
                                   (uncovered, "tab:purple", "not covered by navigation"),
                                   (rejected, "tab:red", "ICP rejected: fallback pose")):
            if mask.any():
                ax.vlines(k[mask], 0, 1, transform=ax.get_xaxis_transform(), colors=colour, alpha=0.5,
                          linewidth=1.5, label=f"{name} ({int(mask.sum())})")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    ax_f.set_ylim(0, 1.05)
    ax_f.legend(loc="lower left", fontsize=8)
    (ax_w if weights else ax_r).set_xlabel("frame")
    p = np.asarray(positions, float)
    ax_p.plot(p[:, 0], p[:, 1], color="0.7", linewidth=0.8, zorder=1)
    has = np.isfinite(fitness)
    sc = ax_p.scatter(p[has, 0], p[has, 1], c=fitness[has], cmap="viridis", vmin=0, vmax=1, s=12, zorder=2)
    if rejected.any():
        ax_p.plot(p[rejected, 0], p[rejected, 1], "x", color="tab:red", markersize=8, label="ICP rejected", zorder=3)
        ax_p.legend(loc="best", fontsize=8)
    fig.colorbar(sc, ax=ax_p, label="ICP fitness", shrink=0.8)
    ax_p.set_aspect("equal", adjustable="datalim")
    ax_p.set_xlabel("x [m]")
    ax_p.set_ylabel("y [m]")
    ax_p.set_title("camera path (estimate), coloured by fitness")
    ax_p.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return save_png(fig, path)


def plot_cloud_views(points: np.ndarray, path: str | Path, title: str, max_points: int = 150_000,
                     seed: int = 0) -> Path:
    """Top view (x–y) and side view (x–z) of a point cloud (N, 3, m) coloured by
    height z; at most ``max_points`` random points are drawn, lowest first in the top
    view (so the top view shows the highest surface at each place)."""
    p = np.asarray(points, float)
    if len(p) > max_points:
        p = p[np.random.default_rng(seed).choice(len(p), max_points, replace=False)]
    lo, hi = np.quantile(p[:, 2], [0.01, 0.99]) if len(p) else (0.0, 1.0)
    fig = Figure(figsize=FIGSIZE_CLOUD)
    top, side = fig.subplots(1, 2)
    order = np.argsort(p[:, 2])
    for ax, (i, j), q, name in ((top, (0, 1), p[order], "top view (x–y)"),
                                (side, (0, 2), p[np.argsort(-p[:, 1])], "side view (x–z), seen from −y")):
        sc = ax.scatter(q[:, i], q[:, j], c=q[:, 2], cmap="viridis", vmin=lo, vmax=hi, s=0.3, linewidths=0,
                        rasterized=True)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]" if j == 1 else "z [m]")
        ax.set_title(name)
        ax.grid(alpha=0.3)
    fig.colorbar(sc, ax=[top, side], label="height z [m]", shrink=0.8)
    fig.suptitle(f"{title}, {len(p)} points drawn")
    return save_png(fig, path)
