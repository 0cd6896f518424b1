"""``tofmap demo``: the whole pipeline on the bundled recording — read, navigation,
registration (method 4, ``tofmap.register``), map and mesh, evaluation against the bundled ground truth
and scene, and the HTML report."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import open3d as o3d

from tofmap.atomic import atomic_write_text
from tofmap.config import RunConfig
from tofmap.evaluation.run import evaluate_against_recording, format_evaluation
from tofmap.export import write_point_cloud
from tofmap.inspect.report import write_report
from tofmap.inspect.recording import format_summary, summarise
from tofmap.read.recording import Recording, open_recording
from tofmap.registration.methods import RegistrationConfig
from tofmap.pipeline import register
from tofmap.run_files import format_run_summary
from tofmap.trajectory import Trajectory

BUNDLED = Path(__file__).resolve().parents[1] / "data" / "demo"
MAP_VOXEL_M = 0.02


def camera_trajectory(rec: Recording) -> tuple[Trajectory, np.ndarray]:
    """Ground-truth camera poses (world ← camera) at the frame times, using the known
    clock offset, and the indices of the frames inside the ground truth's span."""
    gt = rec.ground_truth
    t_nav = rec.frames.timestamps - rec.camera_offset_s
    inside = (t_nav >= gt.t[0]) & (t_nav <= gt.t[-1])
    body = gt.interpolate(t_nav[inside])
    poses = body.matrices() @ rec.camera.T_body_camera
    return Trajectory.from_matrices(rec.frames.timestamps[inside], poses), np.flatnonzero(inside)


def ground_truth_map(rec: Recording, voxel: float = MAP_VOXEL_M) -> o3d.geometry.PointCloud:
    """All frames placed by the ground-truth poses, voxel-downsampled (m): what a
    perfect registration would give."""
    traj, indices = camera_trajectory(rec)
    merged = o3d.geometry.PointCloud()
    for k, (i, pose) in enumerate(zip(indices, traj.matrices())):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rec.frames[int(i)].points())).transform(pose)
        merged += cloud.voxel_down_sample(voxel)
        if k % 20 == 19:
            merged = merged.voxel_down_sample(voxel)
    return merged.voxel_down_sample(voxel)


def run_demo(rec_path: Path | None, out: Path, shown_as: Path | None = None,
             command: str | None = None) -> Iterator[str]:
    """Run the demo into the folder ``out`` and yield the lines it prints, which name the
    folder ``shown_as`` (default ``out``: the CLI writes into a temporary folder that
    becomes ``shown_as`` at the end); ``command``: the command line, for config.toml."""
    started = time.perf_counter()
    shown = out if shown_as is None else shown_as
    rec = open_recording(rec_path or BUNDLED)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(rec)
    atomic_write_text(out / "info.json", json.dumps(summary, indent=2) + "\n")
    yield format_summary(summary)
    yield ""
    if rec.frames is None or not len(rec.frames):
        yield "the recording has no frames: nothing to register"
        return
    method = 4 if rec.navdata is not None and rec.navdata.axes == "body" else 3
    run = register(rec, RunConfig(registration=RegistrationConfig(method=method)), progress=True, nav_folder=out,
                   started=started)
    yield from format_run_summary(run.write(out, command), shown)
    if rec.ground_truth is not None:
        yield ""
        # the recording's ground truth, and its scene.ply (simulations) for the map's accuracy
        yield from format_evaluation(evaluate_against_recording(out, rec))
        write_point_cloud(out / "groundtruth_map.ply", ground_truth_map(rec))
        yield "wrote groundtruth_map.ply: the frames placed by the ground truth, to compare with map.ply"
    yield ""
    write_report(out, title=shown)
    yield f"wrote the report {shown / 'report.html'} (open it in a browser)"
    yield f"demo done in {time.perf_counter() - started:.1f} s; open {shown}/map.ply or {shown}/mesh.glb in a " \
          f"viewer (MeshLab, CloudCompare, Blender), or load the run in Python: tofmap.load_run(\"{shown}\")"
