"""``tofmap demo``: the pipeline, as far as it exists, on the bundled recording."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import open3d as o3d
from tqdm import tqdm

from tofmap.atomic import atomic_write_text
from tofmap.export import write_point_cloud
from tofmap.read.info import format_summary, summarise
from tofmap.read.recording import Recording, open_recording
from tofmap.trajectory import Trajectory, write_tum

BUNDLED = Path(__file__).resolve().parents[1] / "data" / "demo"
MAP_VOXEL_M = 0.02


def camera_trajectory(rec: Recording) -> tuple[Trajectory, np.ndarray]:
    """Ground-truth camera poses (world ← camera) at the frame times, using the known
    clock offset; frames outside the ground truth's span are left out."""
    gt = rec.ground_truth
    t_nav = rec.frames.timestamps - rec.camera_offset_s
    inside = (t_nav >= gt.t[0]) & (t_nav <= gt.t[-1])
    body = gt.interpolate(t_nav[inside])
    poses = body.matrices() @ rec.camera.T_body_camera
    return Trajectory.from_matrices(rec.frames.timestamps[inside], poses), np.flatnonzero(inside)


def ground_truth_map(rec: Recording, voxel: float = MAP_VOXEL_M) -> tuple[o3d.geometry.PointCloud, Trajectory]:
    """All frames placed by the ground-truth poses, voxel-downsampled (m)."""
    traj, indices = camera_trajectory(rec)
    merged = o3d.geometry.PointCloud()
    for k, (i, pose) in enumerate(zip(tqdm(indices, desc="map from ground truth", unit="frame"), traj.matrices())):
        pts = rec.frames[int(i)].points()
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).transform(pose)
        merged += cloud.voxel_down_sample(voxel)
        if k % 20 == 19:
            merged = merged.voxel_down_sample(voxel)
    return merged.voxel_down_sample(voxel), traj


def run_demo(rec_path: Path | None, out: Path) -> Iterator[str]:
    """Run the demo and yield the lines it prints."""
    started = time.perf_counter()
    rec_path = rec_path or BUNDLED
    rec = open_recording(rec_path)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(rec)
    atomic_write_text(out / "info.json", json.dumps(summary, indent=2) + "\n")
    yield format_summary(summary)
    yield ""
    written = [("info.json", "what the recording holds (tofmap info --json)")]
    if rec.frames is not None and rec.ground_truth is not None:
        cloud, traj = ground_truth_map(rec)
        write_point_cloud(out / "groundtruth_map.ply", cloud)
        write_tum(out / "groundtruth_camera.tum", traj, comment="ground-truth camera poses, world <- camera, camera clock")
        written += [("groundtruth_map.ply", f"{len(cloud.points)} points: every frame placed by the ground truth "
                     f"({MAP_VOXEL_M * 100:.0f} cm voxels); what registration should reproduce"),
                    ("groundtruth_camera.tum", f"{len(traj)} camera poses (TUM)")]
    yield f"outputs in {out}/:"
    for name, what in written:
        yield f"  {name:24s} {what}"
    yield "registration (methods 1-4), navigation fusion and evaluation are not built yet."
    yield f"done in {time.perf_counter() - started:.1f} s"
