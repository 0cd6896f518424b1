"""What ``tofmap scan2d`` writes into OUT, and its printed summary.

- ``trajectory.tum``: the scans' world poses (z = 0, yaw about +z), world ← scanner
  (with ``--ekf`` the fused ones; ``trajectory_matcher.tum`` the matcher's alone);
- ``map.pgm`` + ``map.yaml`` (ROS map_server) and ``map.png``: occupancy grid of the key scans;
- ``lines.svg`` (``--matcher lines``): the merged line map (tofmap.scan2d.linemap);
- ``scans.csv``: per scan t, pose, iterations, time, residual, converged, key flag;
- ``summary.json``: inputs, options, counts, timings and (when the log has poses) the
  RPE of consecutive-scan motion and the end-point error against them.
Every file is written atomically.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from tofmap.atomic import atomic_write_text
from tofmap.scan2d.evaluate import end_error, rpe_summary
from tofmap.scan2d.grid import build_grid, write_grid
from tofmap.scan2d.pipeline import OdometryResult
from tofmap.scan2d.read.log import ScanLog
from tofmap.trajectory import Trajectory, write_tum


def write_line_map(path: Path, scans: list, poses: np.ndarray, trajectory: np.ndarray) -> str:
    """The key scans' segments merged into a line map (tofmap.scan2d.linemap), as SVG."""
    from tofmap.scan2d.lines import extract_segments
    from tofmap.scan2d.linemap import LineMap, write_svg

    line_map = LineMap()
    for scan, pose in zip(scans, poses):
        line_map.add(extract_segments(scan.points(), beam_index=np.flatnonzero(scan.valid)), pose)
    write_svg(path, line_map, trajectory)
    return path.name


def scan_table(log: ScanLog, result: OdometryResult) -> pd.DataFrame:
    """One row per scan: what its match reported (the first scan has no match)."""
    rows = []
    for k, (scan, pose, m) in enumerate(zip(log.scans, result.poses, result.matches)):
        rows.append({"scan": k, "t": scan.timestamp, "x": pose[0], "y": pose[1], "yaw_deg": np.degrees(pose[2]),
                     "key": bool(result.is_key[k]), "iterations": 0 if m is None else m.iterations,
                     "time_ms": np.nan if m is None else m.time_s * 1e3,
                     "residual_m": np.nan if m is None else m.residual_m,
                     "converged": m is None or bool(m.converged), "valid_returns": int(scan.valid.sum())})
    return pd.DataFrame(rows)


def write_run(out: str | Path, log: ScanLog, result: OdometryResult, grid_resolution_m: float = 0.05) -> dict:
    """Write every output into ``out``; returns the summary (also summary.json)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    poses = result.poses
    traj = Trajectory(np.array([s.timestamp for s in log.scans]), np.column_stack([poses[:, :2], np.zeros(len(poses))]),
                      Rotation.from_euler("z", poses[:, 2:3]))
    write_tum(out / "trajectory.tum", traj, comment=f"tofmap scan2d {result.config.matcher}: world <- scanner, z = 0")
    files.append("trajectory.tum")
    if result.config.ekf:
        write_tum(out / "trajectory_matcher.tum", Trajectory(traj.t, np.column_stack(
            [result.matcher_poses[:, :2], np.zeros(len(poses))]), Rotation.from_euler("z", result.matcher_poses[:, 2:3])),
            comment=f"tofmap scan2d {result.config.matcher} before the EKF: world <- scanner, z = 0")
        files.append("trajectory_matcher.tum")
    table = scan_table(log, result)
    atomic_write_text(out / "scans.csv", table.to_csv(index=False, float_format="%.6g"))
    files.append("scans.csv")
    keys = np.flatnonzero(result.is_key)
    grid = build_grid([log.scans[k] for k in keys], poses[keys], resolution_m=grid_resolution_m)
    files += write_grid(out, grid)
    if result.config.matcher == "lines":
        files.append(write_line_map(out / "lines.svg", [log.scans[k] for k in keys], poses[keys], poses))
    matched = table.iloc[1:]
    summary = {
        "log": str(log.path), "format": log.format, "scans": len(log), "matcher": result.config.matcher,
        "options": {"keyscan": result.config.keyscan, "key_translation_m": result.config.key_translation_m,
                    "key_rotation_deg": float(np.degrees(result.config.key_rotation_rad)),
                    "odom_noise": None if result.config.odom_noise is None else
                    {"sigma_xy_m": result.config.odom_noise[0],
                     "sigma_yaw_deg": float(np.degrees(result.config.odom_noise[1]))},
                    "odom_prior": result.config.odom_prior,
                    "coarse_search": result.config.uses_coarse(), "seed": result.config.seed,
                    "ekf": result.config.ekf},
        "ekf": result.ekf,
        "key_scans": int(len(keys)),
        "not_converged": int((~matched["converged"]).sum()),
        "iterations_mean": float(matched["iterations"].mean()),
        "time_per_pair_ms": {"mean": float(matched["time_ms"].mean()), "median": float(matched["time_ms"].median()),
                             "max": float(matched["time_ms"].max())},
        "residual_median_m": float(matched["residual_m"].median()),
        "elapsed_s": result.elapsed_s,
        "path_length_m": float(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1).sum()),
        "read_report": log.report.to_dict(), "notes": log.notes + result.notes,
        "files": files + ["summary.json"],
    }
    if log.has_poses:
        ref = np.array([s.pose for s in log.scans])
        err = end_error(poses, ref)
        summary["against_logged_poses"] = {"poses": log.pose_source, "rpe_consecutive": rpe_summary(poses, ref),
                                           "end_error": {"dx_m": float(err[0]), "dy_m": float(err[1]),
                                                         "dyaw_deg": float(np.degrees(err[2]))}}
        if result.config.ekf:
            summary["against_logged_poses"]["matcher_only_rpe_consecutive"] = rpe_summary(result.matcher_poses, ref)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def format_summary(summary: dict) -> list[str]:
    """A few lines for people (degrees, milliseconds)."""
    t = summary["time_per_pair_ms"]
    lines = [f"{summary['scans']} scans ({summary['format']}), matcher {summary['matcher']}: "
             f"{summary['key_scans']} key scans, path {summary['path_length_m']:.2f} m",
             f"per pair: {summary['iterations_mean']:.1f} iterations, {t['median']:.2f} ms median "
             f"({t['max']:.1f} ms max), residual {summary['residual_median_m'] * 100:.2f} cm median; "
             f"{summary['not_converged']} not converged"]
    against = summary.get("against_logged_poses")
    if against:
        r, e = against["rpe_consecutive"], against["end_error"]
        if r.get("pairs"):
            lines.append(f"vs {against['poses']}: consecutive RPE {r['trans_rmse_m'] * 100:.2f} cm, "
                         f"{r['rot_rmse_deg']:.2f}° RMSE; end error {e['dx_m'] * 100:.1f} cm, {e['dy_m'] * 100:.1f} cm, "
                         f"{e['dyaw_deg']:.2f}°")
    for f in summary["read_report"]:
        lines.append(f"read: {f['count']} {f['kind']} ({f['stream']})")
    lines += [f"note: {n}" for n in summary["notes"]]
    return lines
