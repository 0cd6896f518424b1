"""The run folder's files: the map (PLY, PCD, LAS/LAZ), the meshes, the trajectory (TUM,
KITTI), the per-frame table, the navigation's files and summary.json, written from a
``RegistrationRun``; and the lines printed at the end of ``tofmap register``."""
from __future__ import annotations

import datetime
import json
import resource
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np

from tofmap.atomic import atomic_path, atomic_write_text
from tofmap.export import las_intensity, write_las, write_meshes, write_point_cloud
from tofmap.frames.prefetch import vm_hwm_mb, worker_peak_rss_mb
from tofmap.mapping.build import MapConfig
from tofmap.mapping.mesh import poisson_mesh
from tofmap.read.recording import Recording
from tofmap.registration.methods import RegistrationConfig
from tofmap.registration.pipeline import RegistrationRun, write_navigation_files
from tofmap.trajectory import Trajectory, write_kitti, write_tum


def peak_rss_mb() -> float:
    """Peak resident memory so far (MB): this process's (Linux's VmHWM, which starts
    afresh at exec — ``ru_maxrss`` would carry over the parent's peak into a child
    process) plus the largest of its closed frame-preparation workers'
    (``PreparedFrames``): an upper bound of the two together."""
    own = vm_hwm_mb() or resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return own + worker_peak_rss_mb()


def registration_seconds(timings: dict[str, float]) -> float:
    """The registration pass's time (s) from a run's timings, with or without the map."""
    return timings.get("registration_and_mapping", timings.get("registration", float("nan")))


def write_run(out: Path, run: RegistrationRun, rec: Recording, cfg: RegistrationConfig, map_cfg: MapConfig,
              started: float, extra_files: dict[str, Callable[[Path], None]] | None = None) -> dict:
    """Write the model, the trajectory, the per-frame table and the summary into ``out``;
    ``extra_files``: name → a function writing that file (given its path), listed too."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if run.mesher is not None and run.mesher.frames_without_depth:
        run.notes.append(f"{run.mesher.frames_without_depth} frames without depth within "
                         f"{run.mesher.depth_max:g} m added nothing to the TSDF")
    cloud, amplitude = run.map_points(map_cfg.min_voxel_count)
    write_point_cloud(out / "map.ply", cloud)
    write_point_cloud(out / "map.pcd", cloud)
    written = ["map.ply", "map.pcd"]
    if map_cfg.las != "none":
        write_las(out / f"map.{map_cfg.las}", np.asarray(cloud.points), las_intensity(amplitude, len(cloud.points)),
                  day=recording_day(run.trajectory))
        written.append(f"map.{map_cfg.las}")
        if amplitude is None:
            run.notes.append(f"map.{map_cfg.las}: intensity 0 (the frames have no amplitude)")
        elif run.voxel_map is None and run.mesher.frames_without_amplitude:
            run.notes.append(f"map.{map_cfg.las}: {run.mesher.frames_without_amplitude} frames had no amplitude "
                             "(their surfaces' intensity is the other frames' mean)")
    mesh = None
    if run.mesher is not None and map_cfg.mesh == "tsdf":
        mesh = run.mesher.mesh()
    elif map_cfg.mesh == "poisson" and len(cloud.points) >= 100:
        mesh = poisson_mesh(cloud)
    if mesh is not None:
        if len(mesh.triangles):
            write_meshes([out / f"mesh.{ext}" for ext in ("ply", "obj", "glb")], mesh)
            written += ["mesh.ply", "mesh.obj", "mesh.glb"]
        else:
            run.notes.append(f"the {map_cfg.mesh} mesh is empty")
    write_tum(out / "trajectory.tum", run.trajectory,
              comment=f"tofmap register method {cfg.method}: camera poses, world <- camera, camera clock")
    write_kitti(out / "trajectory.kitti", run.trajectory)
    with atomic_path(out / "frames.csv") as tmp:
        run.frames.assign(t=run.frames["t"].map("{:.6f}".format)).to_csv(tmp, index=False, float_format="%.6g")
    written += ["trajectory.tum", "trajectory.kitti", "frames.csv"]
    if run.nav_files:  # written into ``out`` during the run
        written += run.nav_files
    elif run.nav is not None and "position" in run.nav.known:
        written += write_navigation_files(out, run.nav)
    for name, write in (extra_files or {}).items():
        write(out / name)
        written.append(name)
    run.timings_s["export"] = time.perf_counter() - t0
    total = time.perf_counter() - started
    fr = run.frames
    summary = {
        "recording": str(Path(rec.path).resolve()), "read_options": rec.read_options,
        "method": cfg.method, "frames": int(len(fr)),
        "frames_per_second": round(len(fr) / total, 2) if total > 0 else None,
        "registration_frames_per_second": round(len(fr) / registration_seconds(run.timings_s), 2),
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "wall_time_s": round(total, 2), "timings_s": {k: round(v, 3) for k, v in run.timings_s.items()},
        "map_points": len(cloud.points), "map": "tsdf" if run.voxel_map is None else "voxel",
        "map_voxel_m": map_cfg.tsdf_voxel_m if run.voxel_map is None else map_cfg.voxel_m,
        "sources": fr["source"].value_counts().to_dict(),
        "icp_rejected": int((fr["icp_accepted"] == False).sum()),  # noqa: E712 (None = no ICP)
        "frames_with_degenerate_directions": int((fr["degenerate_directions"] > 0).sum()),
        "segments": int(fr["segment"].max()) + 1, "stitches": run.stitches,
        "path_length_m": round(run.trajectory.path_length(), 3),
        "config": asdict(cfg), "map_config": asdict(map_cfg), "files": written, "notes": run.notes,
    }
    weights = prior_weights(fr)
    if weights:
        summary["prior_weight"] = weights
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=float) + "\n")
    return summary


def prior_weights(frames) -> dict:
    """How much method 4's navigation prior counted against ICP (frames.csv
    ``prior_weight_*``, β/α of ``tofmap.registration.prior_check``), per block: the median,
    the least and the frames where it counted for less than stated; {} without the columns."""
    out = {}
    for name in ("rotation", "translation"):
        column = f"prior_weight_{name}"
        if column in frames:
            w = frames[column].to_numpy(dtype=float)
            w = w[np.isfinite(w)]
            if len(w):
                out[name] = {"median": round(float(np.median(w)), 4), "min": round(float(w.min()), 6),
                             "frames_down_weighted": int((w < 1.0).sum()), "frames": len(w)}
    return out


def recording_day(trajectory: Trajectory) -> datetime.date:
    """The UTC date of a trajectory's first time (s, Unix epoch): the creation date a
    run's LAS file carries, so that reruns give the same bytes."""
    try:
        return datetime.datetime.fromtimestamp(float(trajectory.t[0]), datetime.timezone.utc).date()
    except (OverflowError, OSError, ValueError):  # times that are no Unix time
        return datetime.date(1970, 1, 1)


def format_run_summary(s: dict, out: Path) -> list[str]:
    """Lines for people at the end of ``tofmap register``."""
    lines = [f"registered {s['frames']} frames by method {s['method']} in {s['wall_time_s']:.1f} s "
             f"({s['frames_per_second']:.1f} frames/s end to end, peak memory {s['peak_rss_mb']:.0f} MB)",
             f"  ICP rejected: {s['icp_rejected']}; frames with a direction kept from navigation: "
             f"{s['frames_with_degenerate_directions']}",
             f"  {s['segments']} segments; stitches accepted: {sum(st['accepted'] for st in s['stitches'])}"
             f"/{len(s['stitches'])}",
             f"  camera path {s['path_length_m']:.2f} m; map {s['map_points']} points "
             f"({s['map']} map, {s['map_voxel_m'] * 100:.0f} cm voxels)"]
    lines += [f"  note: {n}" for n in s["notes"]]
    lines.append(f"wrote {out}/: " + ", ".join(s["files"]) + ", summary.json")
    return lines
