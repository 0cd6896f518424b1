"""The files of a ``tofmap nav`` run: the fused states (CSV or Parquet), the body
trajectory (TUM, world ← body, navdata clock), a summary (JSON) with the accuracy
against ground truth where there is one, and plots (PNG)."""
from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from tofmap.atomic import atomic_write_text
from tofmap.evaluation.navigation import evaluate_navigation
from tofmap.nav.config import NavConfig
from tofmap.nav.inputs import NavResult
from tofmap.nav.outputs import write_states
from tofmap.read.recording import Recording
from tofmap.trajectory import Trajectory, write_tum


def summarise_navigation(result: NavResult, rec: Recording, cfg: NavConfig) -> dict:
    """Counts, settings, notes and — where the recording has ground truth — accuracy."""
    inp = result.inputs
    st = result.states
    t = st["t"].to_numpy()
    xyz = st[["x", "y", "z"]].to_numpy()
    summary = {
        "recording": str(rec.path), "read_options": rec.read_options, "method": result.method,
        "samples": int(len(st)),
        "rate_hz": round(inp.rate_hz, 3), "duration_s": round(float(t[-1] - t[0]), 3),
        "still_period_s": None if inp.still is None else [round(v - t[0], 3) for v in inp.still],
        "outliers_replaced": {k: v for k, v in inp.outliers.items() if any(v.values())},
        "gaps": [[round(a - t[0], 3), round(b - t[0], 3)] for a, b in inp.gaps],
        "config": asdict(cfg),
        "calibration": None if inp.calibration is None else {
            k: inp.calibration.sensors[k].bias for k in inp.calibration.sensors},
        "estimated_path_length_m": float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum()),
        "final_position_m": xyz[-1].tolist(),
        "notes": result.notes,
        "yaw_steps_removed": [{"source": s.source, "t_s": round(s.t, 3), "size_deg": round(math.degrees(s.size), 2)}
                              for s in inp.yaw_steps],
    }
    if rec.ground_truth is not None:
        summary["accuracy"] = evaluate_navigation(t, result.sources, xyz, rec.ground_truth,
                                                  with_body_offset=rec.format == "ardrone-mat")
    return summary


def plot_firmware_filter(t: np.ndarray, roll: np.ndarray, rate_hz: float, path: Path) -> Path:
    """The firmware roll (rad) over 6 s in the middle of ``t`` (s) before and after a
    20-sample moving average and a 2 Hz IIR low-pass (both zero-phase); returns ``path``."""
    from tofmap.nav import plots
    from tofmap.nav.filters import iir_lowpass, moving_average

    mid = t[len(t) // 2]
    win = np.flatnonzero((t >= mid - 3.0) & (t <= mid + 3.0))
    roll = roll[win]
    return plots.plot_filter_before_after(
        t[win], roll, {"moving average, 20 samples (zero-phase)": moving_average(roll, 20),
                       "IIR low-pass 2 Hz (zero-phase)": iir_lowpass(roll, 2.0, rate_hz)},
        "firmware roll", path)


def write_navigation_plots(out: Path, result: NavResult, rec: Recording, max_points: int = 6000) -> list[str]:
    """PNGs: the firmware roll before/after filtering (if the recording has a firmware
    attitude) and, with ground truth, attitude and position against it."""
    from tofmap.evaluation.attitude import align
    from tofmap.evaluation.navigation import overlap
    from tofmap.nav import plots

    inp, written = result.inputs, []
    t = result.states["t"].to_numpy()
    if inp.firmware is not None:
        plot_firmware_filter(inp.t, inp.firmware[:, 0], inp.rate_hz, out / "nav_filter.png")
        written.append("nav_filter.png")
    gt = rec.ground_truth
    if gt is not None:
        idx = np.flatnonzero(overlap(t, gt))
        idx = idx[:: max(1, len(idx) // max_points)]
        truth = gt.interpolate(t[idx])
        a, b = align(result.sources["fused"][idx], truth.rotations, with_body_offset=rec.format == "ardrone-mat")
        plots.plot_attitude_vs_truth(t[idx], {k: r[idx] for k, r in result.sources.items()}, truth.rotations,
                                     out / "nav_attitude.png", align=(a, b))
        xyz = result.states[["x", "y", "z"]].to_numpy()[idx]
        plots.plot_position_vs_truth(t[idx], a.apply(xyz - xyz[0]) + truth.positions[0], truth.positions,
                                     out / "nav_position.png", label=f"{result.method} estimate")
        written += ["nav_attitude.png", "nav_position.png"]
    return written


def write_navigation(out: Path, result: NavResult, rec: Recording, cfg: NavConfig,
                     states_name: str = "nav_states.csv", plot: bool = True) -> dict:
    """Write states, trajectory, summary and (``plot``) PNGs into ``out``; return the summary."""
    out.mkdir(parents=True, exist_ok=True)
    write_states(out / states_name, result)
    st = result.states
    write_tum(out / "nav_trajectory.tum", Trajectory(st["t"].to_numpy(), st[["x", "y", "z"]].to_numpy(),
                                                    result.rotations()),
              comment=f"tofmap nav ({result.method}): world <- body, navdata clock")
    summary = summarise_navigation(result, rec, cfg)
    summary["plots"] = write_navigation_plots(out, result, rec) if plot else []
    atomic_write_text(out / "nav_summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def format_navigation_summary(s: dict) -> list[str]:
    """A few lines for people: what was done and how good it is (degrees, metres)."""
    lines = [f"navigation ({s['method']}): {s['samples']} samples, {s['duration_s']:.1f} s at {s['rate_hz']:.0f} Hz"]
    if s["still_period_s"]:
        lines.append(f"  still period {s['still_period_s'][0]:.1f}–{s['still_period_s'][1]:.1f} s: biases removed")
    rep = s["outliers_replaced"]
    lines.append("  outliers replaced: " + (", ".join(f"{k} {v['outliers']} (+{v['nan']} NaN)" for k, v in rep.items())
                                          if rep else "none"))
    lines.append(f"  gaps: {len(s['gaps'])}")
    lines.append(f"  estimated path {s['estimated_path_length_m']:.2f} m, final position "
                 f"({', '.join(f'{v:.2f}' for v in s['final_position_m'])}) m")
    acc = s.get("accuracy")
    if acc:
        for name, e in acc["attitude"].items():
            lines.append(f"  attitude RMSE {name:10s} yaw {e['rmse_yaw_deg']:6.2f}°  pitch {e['rmse_pitch_deg']:5.2f}°"
                         f"  roll {e['rmse_roll_deg']:5.2f}°")
        pos = acc["position"]
        drift = f"{pos['drift_percent']:.1f} % of {pos['path_length_m']:.1f} m" if pos["drift_percent"] is not None \
            else "n/a (no travel)"
        lines.append(f"  position RMSE {pos['position_rmse_m']:.3f} m, final error {pos['position_final_error_m']:.3f} m,"
                     f" drift {drift}")
    for note in s["notes"]:
        lines.append(f"  note: {note}")
    return lines
